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
    xx, yy, zz = x * x, y * y, z * z
    theta2 = xx + yy + zz
    small = theta2 < 1e-16
    if small.any():  # the series values where θ is too small for the closed forms
        safe = np.where(small, 1.0, theta2)
        theta = np.sqrt(safe)
        s, co = np.sin(theta), np.cos(theta)
        a = np.where(small, 1.0, s / theta)
        b = np.where(small, 0.5, (1.0 - co) / safe)
        c = np.where(small, 1.0 / 6.0, (theta - s) / (safe * theta))
    else:
        theta = np.sqrt(theta2)
        s, co = np.sin(theta), np.cos(theta)
        a, b, c = s / theta, (1.0 - co) / theta2, (theta - s) / (theta2 * theta)
    xy, xz, yz = x * y, x * z, y * z
    px, py, pz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    qx, qy, qz = y * pz - z * py, z * px - x * pz, x * py - y * px
    ax, ay, az = a * x, a * y, a * z
    T = np.empty((len(w), 4, 4))
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = 1.0 - b * (yy + zz), b * xy - az, b * xz + ay
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = b * xy + az, 1.0 - b * (xx + zz), b * yz - ax
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = b * xz - ay, b * yz + ax, 1.0 - b * (xx + yy)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = vx + b * px + c * qx, vy + b * py + c * qy, vz + b * pz + c * qz
    T[:, 3] = _LAST_ROW
    return T


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def rigid_products(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A·B`` for N stacked matrices and one constant one: ``A`` N×k×4 and ``B`` 4×4, or ``A`` k×4 and ``B``
    N×4×4 (N×k×4 either way); one matrix product over the whole stack instead of N small ones."""
    if B.ndim == 2:
        return (A.reshape(-1, 4) @ B).reshape(A.shape[:-1] + (4,))
    n = len(B)
    return np.swapaxes((np.swapaxes(B, 1, 2).reshape(-1, 4) @ A.T).reshape(n, 4, len(A)), 1, 2)


def inverses(T: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.inverse` of N rigid transforms (N×4×4)."""
    out = np.empty_like(T)
    Rt = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, :3] = Rt
    x, y, z = T[:, 0, 3], T[:, 1, 3], T[:, 2, 3]
    for i in range(3):  # −Rᵀt, summed in se3.inverse's order
        out[:, i, 3] = -(T[:, 0, i] * x + T[:, 1, i] * y + T[:, 2, i] * z)
    out[:, 3] = _LAST_ROW
    return out


def rotations_from_theta_u(tu: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.rotation_rows_from_theta_u` of N θu vectors (N×3): N×3×3."""
    x, y, z = tu[:, 0], tu[:, 1], tu[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    theta2 = xx + yy + zz
    small = theta2 < 1e-16
    if small.any():
        safe = np.where(small, 1.0, theta2)
        theta = np.sqrt(safe)
        a = np.where(small, 1.0, np.sin(theta) / theta)
        b = np.where(small, 0.5, (1.0 - np.cos(theta)) / safe)
    else:
        theta = np.sqrt(theta2)
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta2
    xy, xz, yz = x * y, x * z, y * z
    ax, ay, az = a * x, a * y, a * z
    R = np.empty((len(tu), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = 1.0 - b * (yy + zz), b * xy - az, b * xz + ay
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = b * xy + az, 1.0 - b * (xx + zz), b * yz - ax
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = b * xz - ay, b * yz + ax, 1.0 - b * (xx + yy)
    return R


def theta_us(R: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.se3.theta_u_of` of N rotations (N×3×3, or the rotations of N×4×4): N×3."""
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cos_t = np.clip(0.5 * (r00 + r11 + r22 - 1.0), -1.0, 1.0)
    theta = np.arccos(cos_t)
    out = np.empty((len(R), 3))
    out[:, 0], out[:, 1], out[:, 2] = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    regular = np.pi - theta > 1e-4
    tiny = theta < 1e-6
    if tiny.any() or not regular.all():
        k = np.where(tiny, 0.5, theta / (2.0 * np.sin(np.where(regular & ~tiny, theta, 1.0))))
    else:
        k = theta / (2.0 * np.sin(theta))
    w = out.copy() if not regular.all() else out
    out *= k[:, None]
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
    if tiny.any():
        return np.where(tiny, 1.0 - x * x / 6.0, np.sin(x) / np.where(tiny, 1.0, x))
    return np.sin(x) / x


def servo_features(cTo: np.ndarray, cdTo: np.ndarray, center_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cdprctl.servo.features.servo_features` of N measurements: ``(s, L_s)``, N×6 and N×6×6.

    ``cTo`` N×4×4 (measured), ``cdTo`` 4×4 (the goal), ``center_xy`` N×2 (normalized).
    """
    n = len(cTo)
    rel = rigid_products(cdTo[:3], inverses(cTo))  # first three rows of c*Tc = c*To·(cTo)⁻¹
    tu = theta_us(rel)
    x, y = center_xy[:, 0], center_xy[:, 1]
    s = np.empty((n, 6))
    s[:, :3] = rel[:, :, 3]
    s[:, 3:5] = center_xy
    s[:, 5] = tu[:, 2]
    iz = 1.0 / cTo[:, 2, 3]
    tx, ty, tz = tu[:, 0], tu[:, 1], tu[:, 2]
    theta = np.sqrt(tx * tx + ty * ty + tz * tz)
    zero = theta < 1e-12
    if zero.any():  # θ = 0: u, θ/2 and the sinc term are all zero (features._l_omega_terms)
        safe = np.where(zero, 1.0, theta)
        h = np.where(zero, 0.0, 0.5 * theta)
        c = np.where(zero, 0.0, 1.0 - _sinc(safe) / _sinc(0.5 * safe) ** 2)
        ux, uy, uz = np.where(zero, 0.0, tx / safe), np.where(zero, 0.0, ty / safe), np.where(zero, 0.0, tz / safe)
    else:
        h = 0.5 * theta
        c = 1.0 - _sinc(theta) / _sinc(h) ** 2
        ux, uy, uz = tx / theta, ty / theta, tz / theta
    L = np.zeros((n, 6, 6))
    L[:, :3, :3] = rel[:, :, :3]
    xiz, yiz = x * iz, y * iz
    L[:, 3, 0] = L[:, 4, 1] = -iz
    L[:, 3, 2] = xiz
    xy = x * y
    L[:, 3, 3] = xy
    L[:, 3, 4] = -(1.0 + x * x)
    L[:, 3, 5] = y
    L[:, 4, 2] = yiz
    L[:, 4, 3] = 1.0 + y * y
    L[:, 4, 4] = -xy
    L[:, 4, 5] = -x
    cuz = c * uz
    L[:, 5, 3] = -h * uy + cuz * ux
    L[:, 5, 4] = h * ux + cuz * uy
    L[:, 5, 5] = 1.0 + c * (uz * uz - 1.0)
    return s, L


def platform_twists(A: np.ndarray, cable_velocities: np.ndarray) -> np.ndarray:
    """:func:`cdprctl.geometry.kinematics.platform_twist` of N Jacobians (N×m×6) and velocities (N×m): N×6.

    A rank-deficient A raises :class:`numpy.linalg.LinAlgError` (:func:`platform_twists_checked` does not).
    """
    x, failed = platform_twists_checked(A, cable_velocities)
    if failed.any():
        raise np.linalg.LinAlgError("cable Jacobian A is rank deficient (singular pose)")
    return x


def platform_twists_checked(A: np.ndarray, cable_velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`platform_twists` that does not raise: ``(x, failed)``, the rows where Cholesky fails NaN.

    The normal equations ``AᵀA x = Aᵀ l̇`` by Cholesky, as the per-run ``dposv``: a run fails where a pivot
    is not positive (or not a number), which is where LAPACK reports ``info > 0``.
    """
    At = np.swapaxes(A, 1, 2)
    return cholesky_solve6(At @ A, (At @ cable_velocities[..., None])[..., 0])


def cholesky_solve6(G: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``G⁻¹ r`` of N symmetric positive definite 6×6 systems (N×6×6, N×6) by Cholesky: ``(x, failed)``.

    Vectorised over the N systems (each entry of the factor is one array of N), far faster than N
    LAPACK calls on matrices this small; ``failed`` marks the systems with a pivot not > 0 (x NaN there).
    """
    g = np.ascontiguousarray(np.moveaxis(G, 0, -1))  # 6×6×N: entry (i, j) of every system, contiguous
    L: list[list[np.ndarray]] = [[] for _ in range(6)]
    inv = []
    bad = np.zeros(len(G), dtype=bool)
    for j in range(6):
        d = g[j, j].copy()
        for k in range(j):
            d -= L[j][k] * L[j][k]
        ok = d > 0.0
        if not ok.all():  # dpotrf stops there (info > 0): those systems fail, the others go on
            bad |= ~ok
            d = np.where(ok, d, 1.0)
        inv.append(1.0 / np.sqrt(d))
        for i in range(j + 1, 6):
            e = g[i, j].copy()
            for k in range(j):
                e -= L[i][k] * L[j][k]
            L[i].append(e * inv[j])
    rt = np.ascontiguousarray(r.T)
    y: list[np.ndarray] = []
    for i in range(6):  # L y = r
        e = rt[i].copy()
        for k in range(i):
            e -= L[i][k] * y[k]
        y.append(e * inv[i])
    x: list[np.ndarray] = [y[0]] * 6
    for i in range(5, -1, -1):  # Lᵀ x = y
        e = y[i]
        for k in range(i + 1, 6):
            e = e - L[k][i] * x[k]
        x[i] = e * inv[i]
    out = np.stack(x, axis=1)
    if bad.any():
        out[bad] = np.nan
    return out, bad


class InteractionSolver:
    """``r ↦ L⁻¹ r`` for N 2½D interaction matrices (N×6×6, upper right block zero), in closed form.

    ``L = [[C, 0], [B, D]]``: ``x₁ = C⁻¹ r₁``, ``x₂ = D⁻¹ (r₂ − B x₁)``, with the 3×3 inverses by their
    adjugates over their determinants, every entry an array over the N runs (a fixed number of array
    operations, no per-matrix LAPACK call). The same solution as LU (:func:`solve6`) to rounding.
    :attr:`singular` marks the runs where a block's determinant is zero or not finite (their x NaN).
    """

    def __init__(self, L: np.ndarray):
        Lt = np.ascontiguousarray(np.moveaxis(L, 0, -1))  # 6×6×N: each entry contiguous over the runs
        self.Ci, bad_c = _inverse3(Lt[:3, :3])
        self.Di, bad_d = _inverse3(Lt[3:, 3:])
        self.B = Lt[3:, :3]
        self.singular = bad_c | bad_d

    def solve(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(L⁻¹ r, singular)`` for right-hand sides ``r`` (N×6)."""
        rt = r.T
        Ci, Di, B = self.Ci, self.Di, self.B
        x = np.empty((6, r.shape[0]))
        r0, r1, r2 = rt[0], rt[1], rt[2]
        for i in range(3):
            x[i] = Ci[i][0] * r0 + Ci[i][1] * r1 + Ci[i][2] * r2
        x0, x1, x2 = x[0], x[1], x[2]
        q = [rt[3 + i] - (B[i, 0] * x0 + B[i, 1] * x1 + B[i, 2] * x2) for i in range(3)]
        for i in range(3):
            x[3 + i] = Di[i][0] * q[0] + Di[i][1] * q[1] + Di[i][2] * q[2]
        out = np.ascontiguousarray(x.T)  # runs first, as every other N×6 array
        if self.singular.any():
            out[self.singular] = np.nan
        return out, self.singular


def _inverse3(M: np.ndarray) -> tuple[list[list[np.ndarray]], np.ndarray]:
    """Inverses of N 3×3 matrices given entry by entry (3×3×N) by the adjugate over the determinant:
    the inverse's entries (3×3 nested lists of N-arrays), and which are singular."""
    (a, b, c), (d, e, f), (g, h, i) = M[0], M[1], M[2]
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g  # cofactors of the first row
    det = a * A + b * B + c * C
    bad = ~(np.isfinite(det) & (det != 0.0))
    if bad.any():
        det = np.where(bad, 1.0, det)
    r = 1.0 / det
    return [
        [A * r, (c * h - b * i) * r, (b * f - c * e) * r],
        [B * r, (a * i - c * g) * r, (c * d - a * f) * r],
        [C * r, (b * g - a * h) * r, (a * e - b * d) * r],
    ], bad


def block_triangular(L: np.ndarray) -> bool:
    """Whether every one of the N 6×6 matrices has a zero upper right 3×3 block (:class:`InteractionSolver`)."""
    return not L[:, :3, 3:].any()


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
