"""Reference constructions shared by the tests, written independently of cdprctl.geometry.se3."""

from __future__ import annotations

import numpy as np


def hat(twist: np.ndarray) -> np.ndarray:
    """4x4 matrix [[skew(w), v], [0, 0]] of a twist (v, w), built by hand (not with se3.skew)."""
    v, w = twist[:3], twist[3:]
    X = np.zeros((4, 4))
    X[0, 1], X[0, 2], X[1, 2] = -w[2], w[1], -w[0]
    X[1, 0], X[2, 0], X[2, 1] = w[2], -w[1], w[0]
    X[:3, 3] = v
    return X
