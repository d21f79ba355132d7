"""The first-order lag of a velocity loop, followed exactly over a step (the simulated winches, the emulated drives).

Kept apart from :mod:`.plant` so that what needs only this (the emulated drives' own process) imports no plant.
"""

from __future__ import annotations

import math


def lag_factors(h: float, tau: float) -> tuple[float, float]:
    """``(e^(−h/τ), τ/h·(1 − e^(−h/τ)))``: a first-order lag followed exactly over ``h`` from ``v0`` to a goal.

    End velocity ``goal + (v0 − goal)·first``, mean over the step
    ``goal + (v0 − goal)·second`` (the winches here, the emulated drives).
    """
    decay = math.exp(-h / tau)
    return decay, (tau / h) * (1.0 - decay)
