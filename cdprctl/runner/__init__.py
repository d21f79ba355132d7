"""Running one experiment: the loop, its safety monitor, the run folder, metrics and run checks."""
