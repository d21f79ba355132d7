"""Deterministic point sets of the workspace maps: Halton points, sphere points, rotations about axes.

All are pure functions of their arguments (no random state): the maps and
their tests are reproducible. :func:`halton` sets are *nested* (the first n
points of 2n are the n points), :func:`fibonacci_sphere` is near-uniform but
has no antipodal pairs, :func:`signed_axis_rotations` lists ``R(u, θ)`` and
``R(u, −θ)`` for every axis so the set it gives is symmetric.
"""

from __future__ import annotations

import math

import numpy as np


def sphere_points(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Area-preserving map of the unit square to the unit sphere: ``z = 1 − 2u``, ``φ = 2πv``."""
    z = 1.0 - 2.0 * u
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = 2.0 * math.pi * v
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def halton(n: int, dims: int) -> np.ndarray:
    """Points 1…n of the unscrambled Halton sequence in ``dims`` dimensions (n×dims, in [0, 1))."""
    from scipy.stats import qmc

    eng = qmc.Halton(d=dims, scramble=False)
    eng.fast_forward(1)
    return eng.random(n)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit vectors (the Fibonacci lattice), deterministic."""
    i = np.arange(n) + 0.5
    return sphere_points(i / n, (i * (1.0 + math.sqrt(5.0)) / 2.0) % 1.0)


def axis_angle_batch(axes: np.ndarray, angles: np.ndarray | float) -> np.ndarray:
    """Rotations (n×3×3) of ``angles`` rad about unit ``axes`` (n×3), Rodrigues' formula."""
    axes = np.asarray(axes, dtype=float)
    ang = np.broadcast_to(np.asarray(angles, dtype=float), axes.shape[:-1])
    K = np.zeros(axes.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axes[..., 2], axes[..., 1], -axes[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(ang)[..., None, None], (1.0 - np.cos(ang))[..., None, None]
    return np.eye(3) + s * K + c * (K @ K)


def signed_axis_rotations(axes: np.ndarray, angle: float) -> np.ndarray:
    """Rotations by ``+angle`` about every axis, then by ``−angle`` (2n×3×3): an antipodally symmetric set."""
    return np.concatenate([axis_angle_batch(axes, angle), axis_angle_batch(axes, -angle)])
