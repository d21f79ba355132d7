"""The visual-servoing law: features, plans, controllers and the controller's model and estimate."""
