"""CDPR kinematics: cable vectors, lengths and the forward Jacobian A (eq. 1–5).

``a`` holds the exit points ``b a_i`` (m×3, base frame), ``b`` the anchor
points ``p b_i`` (m×3, platform frame). ``u_i`` points from exit point A_i to
anchor B_i, so a cable lengthens when its anchor moves away from its exit.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

_ONES3 = np.ones(3)


class CableGeometry:
    """Exit and anchor points of a CDPR, with the per-step kinematics evaluated at a pose.

    Built once per run; the methods are what the control loop and the plant
    call every step.
    """

    def __init__(self, exit_points: np.ndarray, anchor_points: np.ndarray):
        self.a = np.ascontiguousarray(exit_points, dtype=float)
        self.b = np.ascontiguousarray(anchor_points, dtype=float)
        self.m = m = len(self.a)
        # Everything per step comes from one product f @ K, f = [vec(pTb[:3]), 1, btp, |btp|²] (17 entries,
        # pTb = bTp⁻¹). With w_i = pRb a_i + ptb and d_i = b_i − w_i (eq. 2), the unnormalised rows
        # [d_i, b_i × d_i] = [b_i − w_i, −b_i × w_i] are affine in vec(pTb[:3]), and
        # l_i² = |b_i|² + |a_i|² − 2 b_i·w_i − 2 a_i·btp + |btp|² is affine in f. Its relative rounding
        # error is ≈ eps·(|a_i|² + |b_i|² + |btp|²)/l_i²: 1e-15 at ACROBOT's scale, 2e-12 for a 1 cm cable.
        a_h = np.hstack([self.a, np.ones((m, 1))])
        K = np.zeros((17, 7 * m))
        for j in range(12):
            w = a_h @ np.eye(12)[j].reshape(3, 4).T  # w_i for a unit entry of pTb[:3]
            K[j, : 6 * m] = np.hstack([-w, -np.cross(self.b, w)]).ravel()
            K[j, 6 * m :] = -2.0 * self.b[:, j // 4] * a_h[:, j % 4]
        K[12, : 6 * m] = np.hstack([self.b, np.zeros((m, 3))]).ravel()
        K[12, 6 * m :] = (self.a * self.a).sum(axis=1) + (self.b * self.b).sum(axis=1)
        K[13:16, 6 * m :] = -2.0 * self.a.T
        K[16, 6 * m :] = 1.0
        self._K = K

    def vectors(self, bTp: np.ndarray) -> np.ndarray:
        """Vectors ``A_i B_i`` expressed in the platform frame (m×3), eq. 2."""
        return cable_vectors(bTp, self.a, self.b)

    def lengths(self, bTp: np.ndarray) -> np.ndarray:
        """Cable lengths ``l_i`` (m), eq. 1."""
        return cable_lengths(bTp, self.a, self.b)

    def jacobian(self, bTp: np.ndarray) -> np.ndarray:
        """Forward Jacobian A (m×6), eq. 5: :func:`jacobians` at ``bTp``, from the one product below."""
        return self.jacobian_and_lengths(bTp)[0]

    def jacobian_and_lengths(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, l)`` at one pose, from one matrix product (see the constructor)."""
        (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z), _ = bTp.tolist()
        m6 = 6 * self.m
        out = np.array(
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
                1.0,
                x,
                y,
                z,
                x * x + y * y + z * z,
            ]
        ).dot(self._K)  # .dot: half the call cost of @ on arrays this small
        lengths = np.sqrt(out[m6:])
        rows = out[:m6].reshape(self.m, 6)
        rows /= lengths[:, None]
        return rows, lengths

    def jacobians_and_lengths(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, l)`` at N poses (N×4×4): N×m×6 and N×m, from one product ``F @ K`` (N×17 by 17×7m).

        :meth:`jacobian_and_lengths` for many poses (the batched simulation's plant), equal to it to rounding.
        """
        R, t = bTp[:, :3, :3], bTp[:, :3, 3]
        n, m6 = len(bTp), 6 * self.m
        F = np.empty((n, 17))
        for i in range(3):  # row i of pTb[:3] = [Rᵀ | −Rᵀ t]
            F[:, 4 * i : 4 * i + 3] = R[:, :, i]
            F[:, 4 * i + 3] = -(R[:, 0, i] * t[:, 0] + R[:, 1, i] * t[:, 1] + R[:, 2, i] * t[:, 2])
        F[:, 12] = 1.0
        F[:, 13:16] = t
        F[:, 16] = t[:, 0] * t[:, 0] + t[:, 1] * t[:, 1] + t[:, 2] * t[:, 2]
        out = F @ self._K
        lengths = np.sqrt(out[:, m6:])
        rows = out[:, :m6].reshape(n, self.m, 6)
        rows /= lengths[:, :, None]
        return rows, lengths


def cable_vectors(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vectors ``A_i B_i`` expressed in the platform frame (m×3), eq. 2."""
    # p b_i − pRb (b a_i − b t_p); row-wise (a − t) R gives the rows Rᵀ (a_i − t)
    return b - (a - bTp[:3, 3]) @ bTp[:3, :3]


def cable_lengths(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cable lengths ``l_i`` (m), eq. 1 (directly, not through :class:`CableGeometry`'s product)."""
    d = cable_vectors(bTp, a, b)
    return np.sqrt((d * d) @ _ONES3)


def jacobians(exit_points: np.ndarray, anchor_points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Forward Jacobians A (…×m×6) at poses ``bTp = (R, t)`` (…×3×3, …×3), eq. 5; points m×3 or …×m×3.

    Rows ``[u_iᵀ, (b_i × u_i)ᵀ]`` with ``l̇ = A · pv_p``: the one definition of A. :func:`jacobian`
    evaluates it at one pose; :class:`CableGeometry` is the per-step path of the loop, equal to it.
    """
    # rows of p b_i − pRb (b a_i − b t_p): (a − t) R row-wise gives Rᵀ (a − t), written out per component
    # (elementwise products over the stack are several times faster than einsum's loop on 3-vectors)
    q = exit_points - t[..., None, :]
    q0, q1, q2 = q[..., 0], q[..., 1], q[..., 2]
    Re = R[..., None, :, :]  # one rotation per pose, against every cable
    bx, by, bz = anchor_points[..., 0], anchor_points[..., 1], anchor_points[..., 2]
    dx = bx - (q0 * Re[..., 0, 0] + q1 * Re[..., 1, 0] + q2 * Re[..., 2, 0])
    dy = by - (q0 * Re[..., 0, 1] + q1 * Re[..., 1, 1] + q2 * Re[..., 2, 1])
    dz = bz - (q0 * Re[..., 0, 2] + q1 * Re[..., 1, 2] + q2 * Re[..., 2, 2])
    J = np.empty(q.shape[:-1] + (6,))
    J[..., 0], J[..., 1], J[..., 2] = dx, dy, dz
    d = J[..., :3]
    length = np.sqrt(np.einsum("...i,...i->...", d, d))
    ux, uy, uz = dx / length, dy / length, dz / length
    J[..., 0], J[..., 1], J[..., 2] = ux, uy, uz
    J[..., 3] = by * uz - bz * uy
    J[..., 4] = bz * ux - bx * uz
    J[..., 5] = bx * uy - by * ux
    return J


def jacobian(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Forward Jacobian A (m×6) at one pose ``bTp`` (4×4), eq. 5: :func:`jacobians` of one pose."""
    return jacobians(a, b, bTp[:3, :3], bTp[:3, 3])


def platform_twist(A: np.ndarray, cable_velocities: np.ndarray) -> np.ndarray:
    """``A⁺ l̇``: the platform twist (in F_p) that best explains cable velocities (eq. 16).

    Solved through the normal equations by Cholesky, equal to the Moore–Penrose
    pseudo-inverse for the full-column-rank A of a working CDPR.
    """
    At = A.T
    # AᵀA is symmetric: its transpose is the Fortran-ordered array LAPACK takes without a copy.
    # Cholesky, not LU: it fails on a numerically rank-deficient A far more often (a safer test).
    _, x, info = lapack.dposv(At.dot(A).T, At.dot(cable_velocities), overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError("cable Jacobian A is rank deficient (singular pose)")
    return x


def wrench_matrix(A: np.ndarray) -> np.ndarray:
    """Wrench matrix ``W = −Aᵀ`` (6×m) mapping cable tensions to the platform wrench (§V)."""
    return -A.T
