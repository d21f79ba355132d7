"""The forward geometric model: the platform pose from measured cable lengths.

The inverse geometric model (:mod:`.kinematics`, eq. 1) gives the lengths
``l(T)`` of a pose; the forward model inverts it in the least-squares sense,

    T* = argmin_T  ½ Σ_i (l_i(T) − l_i^meas)²,

by Levenberg–Marquardt on SE(3). A step is a body twist ``ξ`` (F_p) applied
as ``T ← T·exp(ξ)`` (:func:`~.se3.exp_map`), so the residual's Jacobian is
the cable Jacobian ``A(T)`` of eq. 5 itself (``l̇ = A·pv_p``). Each iteration
solves ``(AᵀA + μ·diag(AᵀA)) ξ = −Aᵀ r``; ``μ = 0`` is the Gauss–Newton step,
``μ`` grows when a step raises the cost and shrinks when one lowers it.
Warm-started from the previous pose, one or two iterations suffice per
control period.

With eight cables and six unknowns the fit is overdetermined: the residual
left at the optimum says how consistent the lengths are with the geometry,
and the condition number of ``A`` how well the lengths pin the pose down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from . import se3
from .kinematics import CableGeometry

_DIAG6 = np.arange(6)


@dataclass(frozen=True)
class ForwardSolution:
    """A forward-model solve: the pose, how it went, and the Jacobian at the pose."""

    bTp: np.ndarray
    converged: bool
    iterations: int
    rms_residual_m: float
    condition: float
    jacobian: np.ndarray


def residual_and_jacobian(cables: CableGeometry, bTp: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(l(T) − l^meas, A(T))``: the residual and its derivative w.r.t. the body twist of ``T·exp(ξ)``."""
    A, model_lengths = cables.jacobian_and_lengths(bTp)
    return model_lengths - lengths, A


def solve(
    cables: CableGeometry,
    lengths: np.ndarray,
    bTp_guess: np.ndarray,
    *,
    max_iterations: int = 20,
    step_tolerance: float = 1e-6,
) -> ForwardSolution:
    """The pose whose cable lengths best match ``lengths``, by Levenberg–Marquardt from ``bTp_guess``.

    Converged when a step is shorter than ``step_tolerance`` (norm of the
    twist, m and rad) or the residual is below 1e-12 m; ``converged`` is False
    when ``max_iterations`` ran out first or a step failed (singular normal
    equations). ``condition`` is ``σ_max/σ_min`` of ``A`` at the returned pose.
    """
    lengths = np.asarray(lengths, dtype=float)
    T = np.array(bTp_guess, dtype=float)
    r, A = residual_and_jacobian(cables, T, lengths)
    cost = float(r @ r)
    mu = 0.0
    converged = cost < 1e-24
    it = 0
    while not converged and it < max_iterations:
        it += 1
        At = A.T
        H = At.dot(A)
        if mu > 0.0:
            H[_DIAG6, _DIAG6] *= 1.0 + mu
        # H is symmetric: its transpose is the Fortran-ordered array LAPACK takes without a copy
        _, x, info = lapack.dposv(H.T, At.dot(r), overwrite_a=1)
        if info != 0:  # not positive definite: A is rank deficient here
            break
        step = -x
        if math.sqrt(float(step @ step)) < step_tolerance:
            converged = True  # nothing left to move (at a non-zero residual the cost is flat to rounding here)
            break
        T_new = T.dot(se3.exp_map(step, 1.0))
        r_new, A_new = residual_and_jacobian(cables, T_new, lengths)
        cost_new = float(r_new @ r_new)
        if cost_new <= cost * (1.0 + 1e-12):  # a rise at rounding level is no rise
            T, r, A, cost = T_new, r_new, A_new, cost_new
            mu = mu / 4.0 if mu > 1e-9 else 0.0
            converged = cost < 1e-24
        else:
            mu = 1e-3 if mu == 0.0 else mu * 8.0
            if mu > 1e12:
                break
    eig = np.linalg.eigvalsh(A.T.dot(A))  # the squared singular values of A, ascending
    condition = math.sqrt(eig[-1] / eig[0]) if eig[0] > 0.0 else math.inf
    return ForwardSolution(T, converged, it, math.sqrt(cost / len(r)), condition, A)


def solve_batch(
    exit_points: np.ndarray,
    anchor_points: np.ndarray,
    lengths: np.ndarray,
    bTp_guess: np.ndarray,
    *,
    iterations: int = 12,
    step_tolerance: float = 1e-12,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N×4×4) whose cable lengths best match ``lengths`` (N×m), from ``bTp_guess`` (N×4×4), all at once.

    The least squares of :func:`solve` for many length sets: Gauss–Newton
    steps ``ξ = −(AᵀA)⁻¹ Aᵀ r`` with every pose's cable Jacobian ``A`` from
    :func:`~.kinematics.jacobians` (body twists, ``l̇ = A·pv_p``), applied as
    ``R ← R·Exp(ω)``, ``t ← t + R·v`` (the first-order retraction of
    ``T·exp(ξ)``: the same fixed point), until the largest step component is
    below ``step_tolerance`` or ``iterations`` ran out. No damping: from a
    guess within centimetres of the pose (the camera's view, a previous
    pose) Gauss–Newton converges in a few steps. Returns the poses and each
    pose's RMS length residual (m). ``weights`` (N×m, 0 or 1): which lengths
    count (0: a slack cable's reading); a pose with fewer than six counted
    lengths keeps its guess, and the RMS is over the counted ones (0 with none).
    """
    from scipy.spatial.transform import Rotation

    from .kinematics import jacobians

    a = np.asarray(exit_points, dtype=float)
    b = np.asarray(anchor_points, dtype=float)
    lengths = np.asarray(lengths, dtype=float)
    T0 = np.asarray(bTp_guess, dtype=float)
    R, t = T0[:, :3, :3].copy(), T0[:, :3, 3].copy()

    def residual() -> np.ndarray:
        d = a[None] - t[:, None] - np.einsum("kij,mj->kmi", R, b)
        return np.linalg.norm(d, axis=-1) - lengths

    w = np.ones(lengths.shape) if weights is None else np.asarray(weights, dtype=float)
    free = w.sum(axis=1) >= 6  # poses the counted lengths determine
    for _ in range(iterations):
        A = jacobians(a, b, R, t) * w[..., None]
        At = np.transpose(A, (0, 2, 1))
        H = At @ A + 1e-12 * np.eye(6)
        step = -np.linalg.solve(H, (At @ (w * residual())[..., None]))[..., 0] * free[:, None]
        t = t + np.einsum("kij,kj->ki", R, step[:, :3])
        R = R @ Rotation.from_rotvec(step[:, 3:]).as_matrix()
        if float(np.max(np.abs(step))) < step_tolerance:
            break
    rms = np.sqrt(np.sum(w * residual() ** 2, axis=1) / np.maximum(w.sum(axis=1), 1.0))
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return T, rms
