"""The per-step maths of the closed loop for N runs at once: rigid motions, 2½D features and ``L_s``.

Each function is the batched form of a per-run function named in its
docstring, evaluated on stacked arrays (a leading axis of N runs) with the
same formula and the same branches (as ``np.where`` on the same tests). The
per-run functions are written out in scalars for the speed of one run and
stay the definition the paper's reproduction runs; these agree with them to
rounding (tests/test_batch.py checks 1e-12).
"""

from __future__ import annotations

import numpy as np


def exp_maps(twists: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.exp_map` of N body twists (N×6) held for ``dt``: N×4×4."""
    w = twists * (dt if np.ndim(dt) == 0 else np.asarray(dt)[:, None])
    vx, vy, vz, x, y, z = w.T
    theta2 = x * x + y * y + z * z
    small = theta2 < 1e-16
    theta = np.sqrt(np.where(small, 1.0, theta2))
    s, co = np.sin(theta), np.cos(theta)
    a = np.where(small, 1.0, s / theta)
    b = np.where(small, 0.5, (1.0 - co) / np.where(small, 1.0, theta2))
    c = np.where(small, 1.0 / 6.0, (theta - s) / (np.where(small, 1.0, theta2) * theta))
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    px, py, pz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    qx, qy, qz = y * pz - z * py, z * px - x * pz, x * py - y * px
    T = np.empty((len(w), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = vx + b * px + c * qx, vy + b * py + c * qy, vz + b * pz + c * qz
    T[:, 3, :3] = 0.0
    T[:, 3, 3] = 1.0
    return T


def inverses(T: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.inverse` of N rigid transforms (N×4×4)."""
    out = np.empty_like(T)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, T[:, :3, 3])
    out[:, 3, :3] = 0.0
    out[:, 3, 3] = 1.0
    return out


def rotations_from_theta_u(tu: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.rotation_rows_from_theta_u` of N θu vectors (N×3): N×3×3."""
    x, y, z = tu.T
    theta2 = x * x + y * y + z * z
    small = theta2 < 1e-16
    theta = np.sqrt(np.where(small, 1.0, theta2))
    a = np.where(small, 1.0, np.sin(theta) / theta)
    b = np.where(small, 0.5, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta2))
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    R = np.empty((len(tu), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)
    return R


def theta_us(R: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.theta_u_of` of N rotations (N×3×3, or the rotations of N×4×4): N×3."""
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cos_t = np.clip(0.5 * (r00 + r11 + r22 - 1.0), -1.0, 1.0)
    theta = np.arccos(cos_t)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    regular = np.pi - theta > 1e-4
    k = np.where(theta < 1e-6, 0.5, theta / (2.0 * np.sin(np.where(regular & (theta >= 1e-6), theta, 1.0))))
    out = w * k[:, None]
    near_pi = np.flatnonzero(~regular)
    if len(near_pi):  # the axis from R + I = 2 u uᵀ (up to 1 − cos θ), its sign from the antisymmetric part
        Rn = R[near_pi, :3, :3]
        B = 0.5 * (Rn + np.swapaxes(Rn, 1, 2)) - cos_t[near_pi, None, None] * np.eye(3)
        i = np.argmax(np.diagonal(B, axis1=1, axis2=2), axis=1)
        rows = np.arange(len(near_pi))
        u = B[rows, :, i] / np.sqrt(np.maximum(B[rows, i, i], 1e-300))[:, None]
        u /= np.sqrt((u * u).sum(axis=1))[:, None]
        u *= np.where((u * w[near_pi]).sum(axis=1) < 0.0, -1.0, 1.0)[:, None]
        out[near_pi] = u * theta[near_pi, None]
    return out


def _sinc(x: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.servo.features.sinc` elementwise."""
    tiny = np.abs(x) < 1e-6
    return np.where(tiny, 1.0 - x * x / 6.0, np.sin(x) / np.where(tiny, 1.0, x))


def servo_features(cTo: np.ndarray, cdTo: np.ndarray, center_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cdprctl.servo.features.servo_features` of N measurements: ``(s, L_s)``, N×6 and N×6×6.

    ``cTo`` N×4×4 (measured), ``cdTo`` 4×4 (the goal), ``center_xy`` N×2 (normalized).
    """
    rel = np.einsum("ij,njk->nik", cdTo[:3], inverses(cTo))  # first three rows of c*Tc = c*To·(cTo)⁻¹
    tu = theta_us(rel)
    x, y = center_xy[:, 0], center_xy[:, 1]
    s = np.stack([rel[:, 0, 3], rel[:, 1, 3], rel[:, 2, 3], x, y, tu[:, 2]], axis=1)
    iz = 1.0 / cTo[:, 2, 3]
    theta = np.sqrt((tu * tu).sum(axis=1))
    zero = theta < 1e-12
    safe = np.where(zero, 1.0, theta)
    u = np.where(zero[:, None], 0.0, tu / safe[:, None])
    h = np.where(zero, 0.0, 0.5 * theta)
    c = np.where(zero, 0.0, 1.0 - _sinc(safe) / _sinc(0.5 * safe) ** 2)
    ux, uy, uz = u.T
    L = np.zeros((len(cTo), 6, 6))
    L[:, :3, :3] = rel[:, :, :3]
    L[:, 3, 0] = -iz
    L[:, 3, 2] = x * iz
    L[:, 3, 3] = x * y
    L[:, 3, 4] = -(1.0 + x * x)
    L[:, 3, 5] = y
    L[:, 4, 1] = -iz
    L[:, 4, 2] = y * iz
    L[:, 4, 3] = 1.0 + y * y
    L[:, 4, 4] = -x * y
    L[:, 4, 5] = -x
    L[:, 5, 3] = -h * uy + c * uz * ux
    L[:, 5, 4] = h * ux + c * uz * uy
    L[:, 5, 5] = 1.0 + c * (uz * uz - 1.0)
    return s, L


def platform_twists(A: np.ndarray, cable_velocities: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.kinematics.platform_twist` of N Jacobians (N×m×6) and velocities (N×m): N×6.

    The normal equations ``AᵀA x = Aᵀ l̇``; a rank-deficient A raises :class:`numpy.linalg.LinAlgError`
    (the caller finds which run it is with :func:`singular`).
    """
    At = np.swapaxes(A, 1, 2)
    return np.linalg.solve(At @ A, np.einsum("nij,nj->ni", At, cable_velocities)[..., None])[..., 0]


def solve6(L: np.ndarray, r: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.servo.controllers.solve6` of N systems (N×6×6, N×6): ``L⁻¹ r`` by LU."""
    return np.linalg.solve(L, r[..., None])[..., 0]


def solve6_checked(L: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve6` that does not raise: ``(x, singular)``, NaN rows where LU finds ``L`` singular.

    The check (:func:`singular`) runs only when LAPACK reported a singular matrix among them.
    """
    try:
        return solve6(L, r), np.zeros(len(L), dtype=bool)
    except np.linalg.LinAlgError:
        bad = singular(L)
        x = np.full(r.shape, np.nan)
        ok = np.flatnonzero(~bad)
        x[ok] = solve6(L[ok], r[ok])
        return x, bad


def singular(M: np.ndarray) -> np.ndarray:
    """Which of N square matrices LU cannot solve with (a zero pivot or non-finite entries): a bool mask."""
    bad = ~np.isfinite(M).all(axis=(1, 2))
    ok = np.flatnonzero(~bad)
    if len(ok):
        with np.errstate(all="ignore"):
            s = np.linalg.svd(M[ok], compute_uv=False)
        bad[ok] = ~(s[:, -1] > s[:, 0] * 1e-15)
    return bad
