"""2½D visual-servoing features and their interaction matrix (eq. 9–12).

Features ``s = [c*t_c, x_o, y_o, θu_z]``: the translation of the current camera
frame in the desired one, the normalized image coordinates of the tag centre,
and the third component of θu of ``c*Rc``. The interaction matrix relates
``ṡ`` to the camera body twist ``(v, ω)`` in the current camera frame.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import se3


def _relative(cTo: np.ndarray, cdTo: np.ndarray) -> tuple[list[list[float]], tuple[float, float, float], float]:
    """The first three rows of ``c*Tc = c*To · (cTo)⁻¹``, θu of ``c*Rc`` and the tag depth ``Z`` in the camera."""
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = cTo.tolist()
    rows = cdTo.dot(se3.inverse_of(r00, r01, r02, tx, r10, r11, r12, ty, r20, r21, r22, tz)).tolist()[:3]
    (c00, c01, c02, _), (c10, c11, c12, _), (c20, c21, c22, _) = rows
    return rows, se3.theta_u_of(c00, c01, c02, c10, c11, c12, c20, c21, c22), tz


def compute_features(
    cTo: np.ndarray, cdTo: np.ndarray, center_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(s, c*Rc, θu)`` from the measured tag pose and centre.

    ``cdTo`` is the desired tag pose in the desired camera frame ``c*To``;
    ``c*Tc = c*To · (cTo)⁻¹``.
    """
    rows, tu, _ = _relative(cTo, cdTo)
    s = np.array([rows[0][3], rows[1][3], rows[2][3], float(center_xy[0]), float(center_xy[1]), tu[2]])
    return s, np.array([r[:3] for r in rows]), np.array(tu)


def servo_features(cTo: np.ndarray, cdTo: np.ndarray, center_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(s, L_s)`` of one measurement, as the control loop needs them every step.

    The same as :func:`compute_features` followed by :func:`interaction_matrix`,
    without building ``c*Rc`` and θu as arrays in between.
    """
    rows, tu, Z = _relative(cTo, cdTo)
    (c00, c01, c02, X), (c10, c11, c12, Y), (c20, c21, c22, Zc) = rows
    x, y = center_xy.tolist()
    s = np.array([X, Y, Zc, x, y, tu[2]])
    return s, _interaction(c00, c01, c02, c10, c11, c12, c20, c21, c22, tu, x, y, Z)


def final_features(desired_center_xy: np.ndarray | tuple[float, float]) -> np.ndarray:
    """``s*_fin = [0, 0, 0, x_o*, y_o*, 0]``."""
    return np.array([0.0, 0.0, 0.0, float(desired_center_xy[0]), float(desired_center_xy[1]), 0.0])


def sinc(x: float) -> float:
    """sin(x)/x (not numpy's normalized sinc)."""
    return 1.0 - x * x / 6.0 if abs(x) < 1e-6 else math.sin(x) / x


def _l_omega_terms(tu: np.ndarray | tuple[float, float, float]) -> tuple[float, float, float, float, float]:
    """``(u_x, u_y, u_z, θ/2, 1 − sinc θ / sinc²(θ/2))`` for ``L_ω``; θ = 0 gives zeros."""
    x, y, z = tu if isinstance(tu, tuple) else (float(tu[0]), float(tu[1]), float(tu[2]))
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    return x / theta, y / theta, z / theta, 0.5 * theta, 1.0 - sinc(theta) / sinc(0.5 * theta) ** 2


def l_omega(tu: np.ndarray) -> np.ndarray:
    """Interaction matrix of θu of ``c*Rc`` with respect to ω in the current camera frame.

    ``L_ω = I + θ/2 [u]× + (1 − sinc θ / sinc²(θ/2)) [u]×²``. The paper's
    eq. 12 prints ``−θ/2``, which is the matrix for θu of ``cRc*``; the sign
    used here is the one finite differences of θu(c*Rc·exp(ω dt)) give.
    """
    ux, uy, uz, h, c = _l_omega_terms(tu)
    u = np.array([ux, uy, uz])
    K = se3.skew(u)
    return np.eye(3) + h * K + c * (K @ K)


def interaction_matrix(cdRc: np.ndarray, tu: np.ndarray, x: float, y: float, Z: float) -> np.ndarray:
    """The 6×6 interaction matrix ``L_s`` of eq. 9 (top-left block ``c*Rc``, not ``cRc``)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = cdRc.tolist()
    return _interaction(r00, r01, r02, r10, r11, r12, r20, r21, r22, tu, x, y, Z)


def _interaction(
    r00: float,
    r01: float,
    r02: float,
    r10: float,
    r11: float,
    r12: float,
    r20: float,
    r21: float,
    r22: float,
    tu: np.ndarray | tuple[float, float, float],
    x: float,
    y: float,
    Z: float,
) -> np.ndarray:
    """:func:`interaction_matrix` from the entries of ``c*Rc`` (row by row)."""
    iz = 1.0 / Z
    # third row of L_ω: e_z + θ/2 (−u_y, u_x, 0) + c (u_z u_x, u_z u_y, u_z² − 1), as [u]×² = uuᵀ − I
    ux, uy, uz, h, c = _l_omega_terms(tu)
    return np.array(
        [
            r00,
            r01,
            r02,
            0.0,
            0.0,
            0.0,
            r10,
            r11,
            r12,
            0.0,
            0.0,
            0.0,
            r20,
            r21,
            r22,
            0.0,
            0.0,
            0.0,
            -iz,
            0.0,
            x * iz,
            x * y,
            -(1.0 + x * x),
            y,
            0.0,
            -iz,
            y * iz,
            1.0 + y * y,
            -x * y,
            -x,
            0.0,
            0.0,
            0.0,
            -h * uy + c * uz * ux,
            h * ux + c * uz * uy,
            1.0 + c * (uz * uz - 1.0),
        ]
    ).reshape(6, 6)
