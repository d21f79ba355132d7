"""What a loop reports once per period to a progress display (the terminal status line of ``cdprctl.cli.status``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class Progress:
    """One period's state as the operator sees it: time, error, gain, the fastest cable, clipping, holding, faults.

    ``error`` is ``‖s − s*_fin‖`` in a run and the largest cable length
    error (m) in a move; ``gain`` is None where there is none (a move).
    """

    k: int
    t: float
    error: float
    sent: np.ndarray
    limits: np.ndarray
    gain: float | None = None
    clipped: bool = False
    holding: bool = False
    fault: str | None = None
    error_unit: str = ""

    @property
    def fastest(self) -> tuple[int, float, float]:
        """(cable number 1-based, |speed| m/s, its limit m/s) of the fastest commanded cable."""
        i = int(np.argmax(np.abs(self.sent))) if len(self.sent) else 0
        return (
            i + 1,
            float(abs(self.sent[i])) if len(self.sent) else 0.0,
            float(self.limits[i]) if len(self.limits) else 0.0,
        )
