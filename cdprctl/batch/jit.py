"""Compiled forms of the batched engine's heaviest per-period kernels, when numba is installed (optional).

The numpy kernels (:mod:`.kernels`, :func:`cdprctl.geometry.kinematics.jacobians`) stay the definition
and the fallback; these compute the same thing run by run in compiled loops, where numpy pays one array
operation per matrix entry over the batch: the true views and the tag's visibility, the noisy measurement,
the features and ``L_s``, the controller's cable velocities ``Â Â_d v_c``, the plant's true twist ``A⁺ l̇``
(the Jacobian, the normal equations by Cholesky as ``dposv``) and the pose update by the exponential map. They agree with the numpy kernels to rounding (tests/test_batch_jit.py checks 1e-12).

:data:`ENABLED` says whether they are used: numba importable and ``CDPRCTL_NUMBA`` not ``0``. Compiled
code is cached next to this module (numba's ``cache=True``), so only the first process pays the compile.
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

numba: Any
try:  # pragma: no cover - which branch runs depends on the environment
    numba = importlib.import_module("numba")
except ImportError:  # pragma: no cover
    numba = None

#: Whether the compiled kernels are used (numba installed and not switched off with CDPRCTL_NUMBA=0).
ENABLED: bool = numba is not None and os.environ.get("CDPRCTL_NUMBA", "1") != "0"


def _jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``numba.njit`` (cached, no Python objects) when numba is there, the plain function otherwise."""
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


@_jit
def _exp_times(T: np.ndarray, w: np.ndarray, dt: float, out: np.ndarray) -> None:
    """``out = T · exp_map(w, dt)`` (4×4, :func:`cdprctl.geometry.se3.exp_map`), last row exact."""
    vx, vy, vz = w[0] * dt, w[1] * dt, w[2] * dt
    x, y, z = w[3] * dt, w[4] * dt, w[5] * dt
    xx, yy, zz = x * x, y * y, z * z
    theta2 = xx + yy + zz
    if theta2 < 1e-16:
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        theta = math.sqrt(theta2)
        s, co = math.sin(theta), math.cos(theta)
        a, b, c = s / theta, (1.0 - co) / theta2, (theta - s) / (theta2 * theta)
    xy, xz, yz = x * y, x * z, y * z
    px, py, pz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    qx, qy, qz = y * pz - z * py, z * px - x * pz, x * py - y * px
    E = np.empty((3, 4))
    E[0, 0], E[0, 1], E[0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    E[1, 0], E[1, 1], E[1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
    E[2, 0], E[2, 1], E[2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)
    E[0, 3], E[1, 3], E[2, 3] = vx + b * px + c * qx, vy + b * py + c * qy, vz + b * pz + c * qz
    for i in range(3):
        for j in range(4):
            acc = T[i, 0] * E[0, j] + T[i, 1] * E[1, j] + T[i, 2] * E[2, j]
            out[i, j] = acc + T[i, 3] if j == 3 else acc
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@_jit
def move(bTp: np.ndarray, twists: np.ndarray, dt: float) -> np.ndarray:
    """``bTp_i · exp_map(twist_i, dt)`` of N poses (N×4×4) and body twists (N×6): eq. 33, the plant's step."""
    out = np.empty_like(bTp)
    for n in range(bTp.shape[0]):
        _exp_times(bTp[n], twists[n], dt, out[n])
    return out


@_jit
def _jacobian(a: np.ndarray, b: np.ndarray, T: np.ndarray, A: np.ndarray) -> None:
    """``A`` (m×6) at pose ``T`` of exit points ``a`` and anchors ``b`` (m×3): :func:`kinematics.jacobians`."""
    tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
    for i in range(a.shape[0]):
        q0, q1, q2 = a[i, 0] - tx, a[i, 1] - ty, a[i, 2] - tz
        dx = b[i, 0] - (q0 * T[0, 0] + q1 * T[1, 0] + q2 * T[2, 0])
        dy = b[i, 1] - (q0 * T[0, 1] + q1 * T[1, 1] + q2 * T[2, 1])
        dz = b[i, 2] - (q0 * T[0, 2] + q1 * T[1, 2] + q2 * T[2, 2])
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        ux, uy, uz = dx / length, dy / length, dz / length
        A[i, 0], A[i, 1], A[i, 2] = ux, uy, uz
        A[i, 3] = b[i, 1] * uz - b[i, 2] * uy
        A[i, 4] = b[i, 2] * ux - b[i, 0] * uz
        A[i, 5] = b[i, 0] * uy - b[i, 1] * ux


@_jit
def cable_rates(
    a_hat: np.ndarray, b_hat: np.ndarray, bTp_hat: np.ndarray, Ad_hat: np.ndarray, v_c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(l̇ = Â·Â_d·v_c, Â_d·v_c)`` of N runs (eq. 17): each run's estimated geometry (N×m×3) at its pose
    estimate (N×4×4), its hand-eye twist transform (N×6×6) and camera twist (N×6)."""
    n, m = a_hat.shape[0], a_hat.shape[1]
    v = np.empty((n, m))
    twist = np.empty((n, 6))
    A = np.empty((m, 6))
    for r in range(n):
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += Ad_hat[r, i, j] * v_c[r, j]
            twist[r, i] = acc
        _jacobian(a_hat[r], b_hat[r], bTp_hat[r], A)
        for i in range(m):
            acc = 0.0
            for j in range(6):
                acc += A[i, j] * twist[r, j]
            v[r, i] = acc
    return v, twist


@_jit
def platform_twists(
    a: np.ndarray, b: np.ndarray, bTp: np.ndarray, cable_velocities: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(A⁺ l̇, failed)`` of N true poses (N×4×4) of one robot (``a``, ``b`` m×3) and cable velocities (N×m):
    :func:`cdprctl.geometry.kinematics.platform_twist` (Cholesky of ``AᵀA``); a failed run's twist is zero."""
    n, m = bTp.shape[0], a.shape[0]
    out = np.zeros((n, 6))
    failed = np.zeros(n, dtype=np.bool_)
    A = np.empty((m, 6))
    G = np.empty((6, 6))
    y = np.empty(6)
    for r in range(n):
        _jacobian(a, b, bTp[r], A)
        for j in range(6):
            for k in range(j + 1):
                acc = 0.0
                for i in range(m):
                    acc += A[i, j] * A[i, k]
                G[j, k] = acc
            acc = 0.0
            for i in range(m):
                acc += A[i, j] * cable_velocities[r, i]
            y[j] = acc
        ok = True
        for j in range(6):  # G = L Lᵀ in the lower triangle; the diagonal holds 1 / L_jj
            d = G[j, j]
            for k in range(j):
                d -= G[j, k] * G[j, k]
            if not d > 0.0:
                ok = False
                break
            inv = 1.0 / math.sqrt(d)
            G[j, j] = inv
            for i in range(j + 1, 6):
                e = G[i, j]
                for k in range(j):
                    e -= G[i, k] * G[j, k]
                G[i, j] = e * inv
        if not ok:
            failed[r] = True
            continue
        for i in range(6):  # L z = y
            e = y[i]
            for k in range(i):
                e -= G[i, k] * y[k]
            y[i] = e * G[i, i]
        for i in range(5, -1, -1):  # Lᵀ x = z
            e = y[i]
            for k in range(i + 1, 6):
                e -= G[k, i] * out[r, k]
            out[r, i] = e * G[i, i]
    return out, failed


@_jit
def views(
    bTp: np.ndarray, pTc: np.ndarray, bTo: np.ndarray, camera: np.ndarray, half_size: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(cTo, centre px, camera position, seen)`` of N true poses (:meth:`.sensor.TagSensor.views` and
    :meth:`~.sensor.TagSensor.sees`); ``camera`` is ``(fx, fy, cx, cy, u_max, v_max)``."""
    n = bTp.shape[0]
    fx, fy, cx, cy, umax, vmax = camera[0], camera[1], camera[2], camera[3], camera[4], camera[5]
    cTo = np.empty((n, 4, 4))
    center = np.empty((n, 2))
    cam = np.empty((n, 3))
    seen = np.empty(n, dtype=np.bool_)
    C = np.empty((3, 4))
    inv = np.empty((3, 4))
    corners = ((-half_size, half_size), (half_size, half_size), (half_size, -half_size), (-half_size, -half_size))
    for r in range(n):
        T = bTp[r]
        for i in range(3):  # bTc = bTp · pTc
            for j in range(4):
                acc = T[i, 0] * pTc[0, j] + T[i, 1] * pTc[1, j] + T[i, 2] * pTc[2, j]
                C[i, j] = acc + T[i, 3] if j == 3 else acc
        x, y, z = C[0, 3], C[1, 3], C[2, 3]
        cam[r, 0], cam[r, 1], cam[r, 2] = x, y, z
        for i in range(3):  # (bTc)⁻¹ = [Rᵀ, −Rᵀ t]
            inv[i, 0], inv[i, 1], inv[i, 2] = C[0, i], C[1, i], C[2, i]
            inv[i, 3] = -(C[0, i] * x + C[1, i] * y + C[2, i] * z)
        out = cTo[r]
        for i in range(3):  # cTo = (bTc)⁻¹ · bTo
            for j in range(4):
                acc = inv[i, 0] * bTo[0, j] + inv[i, 1] * bTo[1, j] + inv[i, 2] * bTo[2, j]
                out[i, j] = acc + inv[i, 3] if j == 3 else acc
        out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0
        tz = out[2, 3]
        center[r, 0] = fx * out[0, 3] / tz + cx  # at infinity for z = 0 (numpy's division, as Pinhole.project)
        center[r, 1] = fy * out[1, 3] / tz + cy
        ok = True
        for a, b in corners:  # Pinhole.sees_square: every corner in front and inside the image
            zc = out[2, 0] * a + out[2, 1] * b + out[2, 3]
            if not zc > 1e-6:
                ok = False
                break
            u = fx * (out[0, 0] * a + out[0, 1] * b + out[0, 3]) / zc + cx
            v = fy * (out[1, 0] * a + out[1, 1] * b + out[1, 3]) / zc + cy
            if not (u >= 0.0 and v >= 0.0 and u <= umax and v <= vmax):
                ok = False
                break
        seen[r] = ok
    return cTo, center, cam, seen


@_jit
def noisy(cTo: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """``N·cTo`` of N measurements and their noise rows (N×8): the per-run sensor's noisy pose
    (``N = [Rn, t + n·z − Rn·t]``, ``Rn`` the rotation of the θu in ``noise[3:6]``)."""
    n = cTo.shape[0]
    out = np.empty_like(cTo)
    M = np.empty((3, 4))
    for r in range(n):
        T, w = cTo[r], noise[r]
        x, y, z = w[3], w[4], w[5]
        xx, yy, zz = x * x, y * y, z * z
        theta2 = xx + yy + zz
        if theta2 < 1e-16:
            a, b = 1.0, 0.5
        else:
            theta = math.sqrt(theta2)
            a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
        xy, xz, yz = x * y, x * z, y * z
        M[0, 0], M[0, 1], M[0, 2] = 1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y
        M[1, 0], M[1, 1], M[1, 2] = b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x
        M[2, 0], M[2, 1], M[2, 2] = b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)
        tx, ty, tz = T[0, 3], T[1, 3], T[2, 3]
        for i in range(3):
            M[i, 3] = T[i, 3] + w[i] * tz - (M[i, 0] * tx + M[i, 1] * ty + M[i, 2] * tz)
        o = out[r]
        for i in range(3):
            for j in range(4):
                acc = M[i, 0] * T[0, j] + M[i, 1] * T[1, j] + M[i, 2] * T[2, j]
                o[i, j] = acc + M[i, 3] if j == 3 else acc
        o[3, 0], o[3, 1], o[3, 2], o[3, 3] = 0.0, 0.0, 0.0, 1.0
    return out


@_jit
def _sinc(x: float) -> float:
    return 1.0 - x * x / 6.0 if abs(x) < 1e-6 else math.sin(x) / x


@_jit
def servo_features(
    cTo: np.ndarray, cdTo: np.ndarray, center_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s, L_s, near_pi)`` of N measurements (:func:`.kernels.servo_features`); the runs whose θu is
    within 1e-4 of π are only flagged (``near_pi``: their rows are to be computed by the numpy kernel)."""
    n = cTo.shape[0]
    s = np.empty((n, 6))
    L = np.zeros((n, 6, 6))
    near_pi = np.zeros(n, dtype=np.bool_)
    inv = np.empty((3, 4))
    rel = np.empty((3, 4))
    for r in range(n):
        T = cTo[r]
        x0, y0, z0 = T[0, 3], T[1, 3], T[2, 3]
        for i in range(3):
            inv[i, 0], inv[i, 1], inv[i, 2] = T[0, i], T[1, i], T[2, i]
            inv[i, 3] = -(T[0, i] * x0 + T[1, i] * y0 + T[2, i] * z0)
        for i in range(3):  # c*Tc = c*To · (cTo)⁻¹
            for j in range(4):
                acc = cdTo[i, 0] * inv[0, j] + cdTo[i, 1] * inv[1, j] + cdTo[i, 2] * inv[2, j]
                rel[i, j] = acc + cdTo[i, 3] if j == 3 else acc
        cos_t = 0.5 * (rel[0, 0] + rel[1, 1] + rel[2, 2] - 1.0)
        cos_t = max(-1.0, min(1.0, cos_t))
        theta = math.acos(cos_t)
        wx, wy, wz = rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]
        if theta < 1e-6:
            k = 0.5
        elif math.pi - theta > 1e-4:
            k = theta / (2.0 * math.sin(theta))
        else:
            near_pi[r] = True
            continue
        tx, ty, tz = wx * k, wy * k, wz * k
        x, y = center_xy[r, 0], center_xy[r, 1]
        s[r, 0], s[r, 1], s[r, 2], s[r, 3], s[r, 4], s[r, 5] = rel[0, 3], rel[1, 3], rel[2, 3], x, y, tz
        iz = 1.0 / z0
        th = math.sqrt(tx * tx + ty * ty + tz * tz)
        if th < 1e-12:
            ux = uy = uz = h = c = 0.0
        else:
            ux, uy, uz, h = tx / th, ty / th, tz / th, 0.5 * th
            c = 1.0 - _sinc(th) / _sinc(h) ** 2
        Lr = L[r]
        for i in range(3):
            for j in range(3):
                Lr[i, j] = rel[i, j]
        Lr[3, 0], Lr[3, 2], Lr[3, 3], Lr[3, 4], Lr[3, 5] = -iz, x * iz, x * y, -(1.0 + x * x), y
        Lr[4, 1], Lr[4, 2], Lr[4, 3], Lr[4, 4], Lr[4, 5] = -iz, y * iz, 1.0 + y * y, -x * y, -x
        Lr[5, 3] = -h * uy + c * uz * ux
        Lr[5, 4] = h * ux + c * uz * uy
        Lr[5, 5] = 1.0 + c * (uz * uz - 1.0)
    return s, L, near_pi
