"""Rigid-body helpers: rotations, θu, the SE(3) exponential map, twist transforms.

Conventions (docs/conventions.md): ``aTb`` maps coordinates in frame b to frame a.
Pose vectors are ``[x, y, z, rx, ry, rz]`` with metres and ViSP ``vpRxyzVector``
angles, R = Rx(rx)·Ry(ry)·Rz(rz). Twists are ``(v, ω)`` body twists.
Everything here is written for 3×3 / 4×4 inputs and called every control
step, so it avoids generic linear-algebra routines where a closed form exists.
"""

from __future__ import annotations

import math

import numpy as np

_EYE3 = np.eye(3)


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[v]×`` such that ``[v]× w = v × w``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation of ``angle`` rad about ``axis`` (normalised here; must be non-zero)."""
    axis = np.asarray(axis, dtype=float)
    n = math.sqrt(float(axis @ axis))
    if n == 0.0:
        raise ValueError("rotation axis must be non-zero")
    return rotation_from_theta_u(axis * (angle / n))


def rotation_from_theta_u(tu: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation whose θu vector is ``tu``."""
    return np.array(rotation_rows_from_theta_u(float(tu[0]), float(tu[1]), float(tu[2])))


def rotation_rows_from_theta_u(x: float, y: float, z: float) -> list[list[float]]:
    """:func:`rotation_from_theta_u` of θu = (x, y, z), as nested lists (rows)."""
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-16:
        a, b = 1.0, 0.5
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    return _rodrigues(x, y, z, a, b)


def _rodrigues(x: float, y: float, z: float, a: float, b: float) -> list[list[float]]:
    """Rows of ``I + a [w]× + b [w]×²`` for w = (x, y, z), using ``[w]×² = wwᵀ − |w|² I``."""
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return [
        [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
        [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
        [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
    ]


def theta_u(R: np.ndarray) -> np.ndarray:
    """The θu (axis times angle, angle in [0, π]) vector of rotation ``R``."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (row[:3] for row in R.tolist()[:3])
    return np.array(theta_u_of(r00, r01, r02, r10, r11, r12, r20, r21, r22))


def theta_u_of(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float]:
    """:func:`theta_u` of the rotation with these entries (row by row), as three floats."""
    cos_t = max(-1.0, min(1.0, 0.5 * (r00 + r11 + r22 - 1.0)))
    theta = math.acos(cos_t)
    wx, wy, wz = r21 - r12, r02 - r20, r10 - r01
    if theta < 1e-6:
        return 0.5 * wx, 0.5 * wy, 0.5 * wz  # θ/(2 sin θ) → 1/2
    if math.pi - theta > 1e-4:
        k = theta / (2.0 * math.sin(theta))
        return wx * k, wy * k, wz * k
    # Near π the antisymmetric part vanishes: take the axis from R + I = 2 u uᵀ
    # (up to the 1 - cos θ factor), sign fixed by the antisymmetric part.
    R = np.array([[r00, r01, r02], [r10, r11, r12], [r20, r21, r22]])
    B = 0.5 * (R + R.T) - cos_t * _EYE3  # = (1 - cos θ) u uᵀ
    i = int(np.argmax(np.diag(B)))
    u = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
    u /= math.sqrt(float(u @ u))
    if float(u @ np.array([wx, wy, wz])) < 0.0:
        u = -u
    x, y, z = (u * theta).tolist()
    return x, y, z


def pose_to_matrix(pose: np.ndarray | list[float]) -> np.ndarray:
    """4×4 transform from ``[x, y, z, rx_deg, ry_deg, rz_deg]`` (R = Rx·Ry·Rz)."""
    x, y, z, rx, ry, rz = (float(p) for p in pose)
    T = np.eye(4)
    T[:3, :3] = rotation_xyz(math.radians(rx), math.radians(ry), math.radians(rz))
    T[:3, 3] = (x, y, z)
    return T


def rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rx(rx)·Ry(ry)·Rz(rz), angles in rad (ViSP ``vpRxyzVector``)."""
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return Rx @ Ry @ Rz


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_to_matrix`: ``[x, y, z, rx_deg, ry_deg, rz_deg]``."""
    R = T[:3, :3]
    # R = Rx Ry Rz  ⇒  R[0,2] = sin ry, R[0,0] = cy cz, R[0,1] = -cy sz,
    # R[1,2] = -sx cy, R[2,2] = cx cy
    sy = max(-1.0, min(1.0, float(R[0, 2])))
    ry = math.asin(sy)
    if abs(sy) < 1.0 - 1e-12:
        rx = math.atan2(-float(R[1, 2]), float(R[2, 2]))
        rz = math.atan2(-float(R[0, 1]), float(R[0, 0]))
    else:  # gimbal lock: put everything on rx
        rz = 0.0
        rx = math.atan2(float(R[2, 1]), float(R[1, 1]))
    return np.array([T[0, 3], T[1, 3], T[2, 3], math.degrees(rx), math.degrees(ry), math.degrees(rz)])


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, using Rᵀ."""
    (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z), _ = T.tolist()
    return inverse_of(r00, r01, r02, x, r10, r11, r12, y, r20, r21, r22, z)


def inverse_of(
    r00: float,
    r01: float,
    r02: float,
    x: float,
    r10: float,
    r11: float,
    r12: float,
    y: float,
    r20: float,
    r21: float,
    r22: float,
    z: float,
) -> np.ndarray:
    """:func:`inverse` of the rigid transform with these first three rows."""
    # a flat list and a reshape build the array faster than nested lists
    return np.array(
        [
            r00,
            r10,
            r20,
            -(r00 * x + r10 * y + r20 * z),
            r01,
            r11,
            r21,
            -(r01 * x + r11 * y + r21 * z),
            r02,
            r12,
            r22,
            -(r02 * x + r12 * y + r22 * z),
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    ).reshape(4, 4)


def exp_map(twist: np.ndarray, dt: float) -> np.ndarray:
    """Displacement ``exp([v, ω]·dt)`` of a body held at constant twist for ``dt``.

    Same result as ViSP's ``vpExponentialMap::direct``: the new pose is
    ``T · exp_map(v, dt)`` (right multiplication, eq. 33). Written out in
    scalars: it runs twice per control step.
    """
    vx, vy, vz, x, y, z = twist.tolist() if isinstance(twist, np.ndarray) else (float(c) for c in twist)
    vx, vy, vz, x, y, z = vx * dt, vy * dt, vz * dt, x * dt, y * dt, z * dt
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-16:
        a, b, c = 1.0, 0.5, 1.0 / 6.0  # sin θ/θ, (1 − cos θ)/θ², (θ − sin θ)/θ³
    else:
        theta = math.sqrt(theta2)
        s, co = math.sin(theta), math.cos(theta)
        a, b, c = s / theta, (1.0 - co) / theta2, (theta - s) / (theta2 * theta)
    # R = I + a [w]× + b [w]×²; translation V v = v + b (w × v) + c (w × (w × v))
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    px, py, pz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx
    qx, qy, qz = y * pz - z * py, z * px - x * pz, x * py - y * px
    return np.array(
        [
            1.0 - b * (yy + zz),
            b * xy - a * z,
            b * xz + a * y,
            vx + b * px + c * qx,
            b * xy + a * z,
            1.0 - b * (xx + zz),
            b * yz - a * x,
            vy + b * py + c * qy,
            b * xz - a * y,
            b * yz + a * x,
            1.0 - b * (xx + yy),
            vz + b * pz + c * qz,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    ).reshape(4, 4)


def twist_transform(aTb: np.ndarray) -> np.ndarray:
    """6×6 matrix mapping a twist expressed in frame b to the same motion in frame a.

    ``[[aRb, [atb]× aRb], [0, aRb]]`` — with ``aTb = pTc`` this is the paper's
    ``A_d`` (eq. 15): ``pv_p = A_d · cv_c``. :func:`twist_transforms` of one pose.
    """
    return twist_transforms(aTb[:3, :3], aTb[:3, 3])


def twist_transforms(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[[R, [t]× R], [0, R]]`` (…×6×6) for poses ``(R, t)`` (…×3×3, …×3): :func:`twist_transform` batched."""
    M = np.zeros(R.shape[:-2] + (6, 6))
    M[..., :3, :3] = R
    M[..., 3:, 3:] = R
    tx = np.zeros(R.shape[:-2] + (3, 3))
    tx[..., 0, 1], tx[..., 0, 2], tx[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    tx = tx - np.swapaxes(tx, -1, -2)
    M[..., :3, 3:] = tx @ R
    return M


def quaternion_xyzw(R: np.ndarray) -> list[float]:
    """Unit quaternion ``[x, y, z, w]`` (w ≥ 0) of rotation ``R`` (3×3, or the rotation of a 4×4)."""
    return quaternion_from_rows(R.tolist())


def quaternion_from_rows(rows: list[list[float]]) -> list[float]:
    """:func:`quaternion_xyzw` of a rotation given as nested lists (``R.tolist()``, 3×3 or 4×4)."""
    r0, r1, r2 = rows[0], rows[1], rows[2]
    m00, m01, m02 = r0[0], r0[1], r0[2]
    m10, m11, m12 = r1[0], r1[1], r1[2]
    m20, m21, m22 = r2[0], r2[1], r2[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    return [x, y, z, w]


def log_map(T: np.ndarray) -> np.ndarray:
    """The twist ``(v, ω)`` with ``exp_map(twist, 1) = T``: the inverse of :func:`exp_map` (rotation below π).

    ``ω`` is the θu vector of the rotation; ``v = V⁻¹ t`` with
    ``V = I + b[ω]× + c[ω]×²`` the matrix of :func:`exp_map`, whose inverse is
    ``I − ½[ω]× + (1 − θ sin θ / (2(1 − cos θ)))/θ² · [ω]×²``.
    """
    w = theta_u(T[:3, :3])
    t = T[:3, 3]
    theta2 = float(w @ w)
    W = skew(w)
    if theta2 < 1e-12:
        k = 1.0 / 12.0  # the limit of the coefficient below
    else:
        theta = math.sqrt(theta2)
        k = (1.0 - theta * math.sin(theta) / (2.0 * (1.0 - math.cos(theta)))) / theta2
    v = t - 0.5 * (W @ t) + k * (W @ (W @ t))
    return np.concatenate([v, w])
