"""The controller's estimate of the platform pose, eq. 33.

``bT̂p ← bT̂p · exp(pv̂_p Δt)``, integrated from the twist that was actually
sent. With cable velocities ``l̇`` sent after clipping, that twist is
``Â⁺ l̇``; without clipping it equals the commanded ``Â_d v_c``.
"""

from __future__ import annotations

import numpy as np

from ..geometry import se3


class PoseEstimator:
    """Dead-reckoning estimate of ``bTp`` from a coarse initial pose."""

    def __init__(self, bTp_initial: np.ndarray):
        self.bTp = np.array(bTp_initial, dtype=float)

    def update(self, platform_twist: np.ndarray, dt: float) -> np.ndarray:
        """Advance by a body twist (F_p) held for ``dt``; returns the new estimate."""
        self.bTp = self.bTp.dot(se3.exp_map(platform_twist, dt))
        return self.bTp
