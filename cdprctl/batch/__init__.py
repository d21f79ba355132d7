"""Batched simulation: N closed-loop runs of the simulated robot advanced together as arrays.

:mod:`.kernels` (rigid motions, features and ``L_s`` for N runs), :mod:`.control`
(the control laws), :mod:`.sensor` (true views, visibility, per-run noise),
:mod:`.plant` (the kinematic plant, behind the :class:`~.plant.BatchPlant`
interface), :mod:`.elastic` (the elastic plant: N equilibrium solves together)
and :mod:`.engine` (the run loop: :func:`~.engine.simulate`).
"""

from .engine import ABORTS, STATUSES, BatchResults, RunSpec, check_supported, run_config, simulate

__all__ = ["ABORTS", "BatchResults", "RunSpec", "STATUSES", "check_supported", "run_config", "simulate"]
