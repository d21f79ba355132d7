"""Configuration: the YAML reader, the profile models, the backend registry and the run config."""
