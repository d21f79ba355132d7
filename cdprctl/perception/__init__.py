"""The camera's side: tag detection and pose, rendered frames, calibration, accuracy checks."""
