"""Figures and comparisons drawn from run logs: per-run plots, runs compared, the units a person reads.

- :mod:`.series`: a run's (or move's) time series read from its ``log.mcap``;
- :mod:`.figures`: the per-run PNGs (feature error, gain, camera twist, cable
  velocities, tensions, image trajectory, camera path);
- :mod:`.compare`: several runs side by side (``cdprctl report --compare``);
- :mod:`.units`: px for image deviations, mm for 3D ones, ratios without unit;
- :mod:`.output`: the one place these write files through.
"""
