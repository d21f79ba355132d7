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
        # With pTb = bTp⁻¹ and w_i = pRb a_i + ptb, the unnormalised rows [d_i, b_i × d_i] (d_i = b_i − w_i)
        # are affine in the 12 entries of pTb[:3]: rows = [vec(pTb[:3]), 1] @ K, K built once here.
        a_h = np.hstack([self.a, np.ones((m, 1))])
        K = np.zeros((13, 6 * m))
        for j in range(12):
            w = a_h @ np.eye(12)[j].reshape(3, 4).T  # w_i for a unit entry of pTb[:3]
            K[j] = np.hstack([-w, -np.cross(self.b, w)]).ravel()
        K[12] = np.hstack([self.b, np.zeros((m, 3))]).ravel()
        self._K = K

    def vectors(self, bTp: np.ndarray) -> np.ndarray:
        """Vectors ``A_i B_i`` expressed in the platform frame (m×3), eq. 2."""
        # p b_i − pRb (b a_i − b t_p); row-wise (a − t) R gives the rows Rᵀ (a_i − t)
        return self.b - (self.a - bTp[:3, 3]) @ bTp[:3, :3]

    def lengths(self, bTp: np.ndarray) -> np.ndarray:
        """Cable lengths ``l_i`` (m), eq. 1."""
        d = self.vectors(bTp)
        return np.sqrt((d * d) @ _ONES3)

    def jacobian(self, bTp: np.ndarray) -> np.ndarray:
        """Forward Jacobian A (m×6) with ``l̇ = A · pv_p``, rows ``[u_iᵀ, (b_i × u_i)ᵀ]`` (eq. 5)."""
        return self.jacobian_and_lengths(bTp)[0]

    def jacobian_and_lengths(self, bTp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, l)`` at one pose: one matrix product for the unnormalised rows, then the lengths."""
        (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z), _ = bTp.tolist()
        rows = (np.array([
            r00, r10, r20, -(r00 * x + r10 * y + r20 * z),
            r01, r11, r21, -(r01 * x + r11 * y + r21 * z),
            r02, r12, r22, -(r02 * x + r12 * y + r22 * z),
            1.0,
        ]) @ self._K).reshape(self.m, 6)
        d = rows[:, :3]
        lengths = np.sqrt((d * d) @ _ONES3)
        rows /= lengths[:, None]
        return rows, lengths


def cable_vectors(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vectors ``A_i B_i`` expressed in the platform frame (m×3), eq. 2."""
    return CableGeometry(a, b).vectors(bTp)


def cable_lengths(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cable lengths ``l_i`` (m), eq. 1."""
    return CableGeometry(a, b).lengths(bTp)


def jacobian(bTp: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Forward Jacobian A (m×6), eq. 5 (see :meth:`CableGeometry.jacobian`)."""
    return CableGeometry(a, b).jacobian(bTp)


def platform_twist(A: np.ndarray, cable_velocities: np.ndarray) -> np.ndarray:
    """``A⁺ l̇``: the platform twist (in F_p) that best explains cable velocities (eq. 16).

    Solved through the normal equations by Cholesky, equal to the Moore–Penrose
    pseudo-inverse for the full-column-rank A of a working CDPR.
    """
    _, x, info = lapack.dposv(A.T @ A, A.T @ cable_velocities)
    if info != 0:
        raise np.linalg.LinAlgError("cable Jacobian A is rank deficient (singular pose)")
    return x


def wrench_matrix(A: np.ndarray) -> np.ndarray:
    """Wrench matrix ``W = −Aᵀ`` (6×m) mapping cable tensions to the platform wrench (§V)."""
    return -A.T
