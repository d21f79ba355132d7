"""Tests of cdprctl.servo.features: features from poses, and the interaction matrix by finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from truth import hat as _hat

from cdprctl.geometry import se3
from cdprctl.servo import features

CD_T_O = se3.pose_to_matrix([0, 0, 0.09, -180, 0, -180])  # the paper's c*To


def _so3(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _cTo_from_cdTc(cdTc: np.ndarray) -> np.ndarray:
    return np.linalg.inv(cdTc) @ CD_T_O


def _random_cTo(
    rng: np.random.Generator, max_t: float = 0.3, max_deg: float = 40.0, angle: float | None = None
) -> np.ndarray:
    """A current tag pose: the desired camera displaced by ≤ max_t and rotated by ≤ max_deg
    (or exactly ``angle`` rad), with the tag in front (Z > 0.05)."""
    while True:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        th = angle if angle is not None else math.radians(rng.uniform(0, max_deg))
        cdTc = np.eye(4)
        cdTc[:3, :3] = Rotation.from_rotvec(u * th).as_matrix()
        d = rng.normal(size=3)
        cdTc[:3, 3] = d / np.linalg.norm(d) * rng.uniform(0, max_t)
        cTo = _cTo_from_cdTc(cdTc)
        if cTo[2, 3] > 0.05:
            return cTo


def _s_of(cTo: np.ndarray) -> np.ndarray:
    """The feature function of the pose: tag centre = projection of the tag origin."""
    cto = cTo[:3, 3]
    s, _, _ = features.compute_features(cTo, CD_T_O, np.array([cto[0] / cto[2], cto[1] / cto[2]]))
    return s


# --------------------------------------------------------------------------- compute_features
@pytest.mark.parametrize("seed", range(10))
def test_compute_features(seed):
    rng = np.random.default_rng(seed)
    cTo = _random_cTo(rng)
    center = rng.uniform(-0.5, 0.5, 2)
    s, cdRc, tu = features.compute_features(cTo, CD_T_O, center)
    # camera origin: in the object frame, then in the desired camera frame
    o_cam = np.linalg.inv(cTo) @ np.array([0, 0, 0, 1.0])
    cd_cam = CD_T_O @ o_cam
    np.testing.assert_allclose(s[:3], cd_cam[:3], atol=1e-13)
    np.testing.assert_allclose(s[3:5], center, atol=0)
    # c*Rc = c*Ro · oRc
    cdRc_ref = CD_T_O[:3, :3] @ cTo[:3, :3].T
    np.testing.assert_allclose(cdRc, cdRc_ref, atol=1e-13)
    rv = Rotation.from_matrix(cdRc_ref).as_rotvec()
    np.testing.assert_allclose(tu, rv, atol=1e-10)
    np.testing.assert_allclose(s[5], rv[2], atol=1e-10)


@pytest.mark.parametrize("angle", [None, 0.0, 1e-7, 1e-3, 1.0, 3.0, math.pi - 1e-6, math.pi])
def test_servo_features_equal_the_reference_functions(angle):
    """What the loop runs (one pass) gives compute_features' s and interaction_matrix's L_s."""
    rng = np.random.default_rng(7 if angle is None else int(angle * 1e6) % 1000)
    for _ in range(5):
        cTo = _random_cTo(rng, angle=angle) if angle is not None else _random_cTo(rng)
        center = rng.uniform(-0.5, 0.5, 2)
        s, L = features.servo_features(cTo, CD_T_O, center)
        s_ref, cdRc, tu = features.compute_features(cTo, CD_T_O, center)
        L_ref = features.interaction_matrix(cdRc, tu, float(center[0]), float(center[1]), float(cTo[2, 3]))
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-15)
        np.testing.assert_allclose(L, L_ref, rtol=0, atol=1e-15)


def test_features_zero_at_goal_and_final_features():
    s = _s_of(CD_T_O)
    s_fin = features.final_features(np.array([0.0, 0.0]))
    np.testing.assert_allclose(s, s_fin, atol=1e-15)
    np.testing.assert_array_equal(features.final_features(np.array([0.1, -0.2])), [0, 0, 0, 0.1, -0.2, 0])


# --------------------------------------------------------------------------- interaction matrix
def _fd_interaction(cTo: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central differences of s when the camera moves with body twist e_j: cTo' = expm(-ξh) cTo."""
    L = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0
        sp = _s_of(np.linalg.inv(expm(_hat(e) * h)) @ cTo)
        sm = _s_of(np.linalg.inv(expm(-_hat(e) * h)) @ cTo)
        L[:, j] = (sp - sm) / (2 * h)
    return L


def _module_L(cTo: np.ndarray) -> np.ndarray:
    """L_s as the control loop computes it (servo_features), at the projected tag centre."""
    cto = cTo[:3, 3]
    return features.servo_features(cTo, CD_T_O, np.array([cto[0] / cto[2], cto[1] / cto[2]]))[1]


@pytest.mark.parametrize("seed", range(15))
def test_interaction_matrix_finite_differences_random(seed):
    rng = np.random.default_rng(1000 + seed)
    cTo = _random_cTo(rng)
    np.testing.assert_allclose(_module_L(cTo), _fd_interaction(cTo), atol=1e-6)


@pytest.mark.parametrize("angle", [1e-4, 1e-2, 0.5, 1.5, 2.5, 3.0])
def test_interaction_matrix_finite_differences_angles(angle):
    rng = np.random.default_rng(int(angle * 1e4))
    for _ in range(3):
        cTo = _random_cTo(rng, max_t=0.05, angle=angle)
        np.testing.assert_allclose(_module_L(cTo), _fd_interaction(cTo), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_paper_printed_top_left_block_fails_finite_differences(seed):
    """Pins the block correction: eq. 9 prints cRc (the identity) where c*Rc belongs."""
    rng = np.random.default_rng(2000 + seed)
    cTo = _random_cTo(rng, angle=0.6)
    fd = _fd_interaction(cTo)
    L = _module_L(cTo)
    printed = L.copy()
    printed[:3, :3] = np.eye(3)
    cdRc = CD_T_O[:3, :3] @ cTo[:3, :3].T
    # the printed block misses the derivative of c*t_c by c*Rc − I ...
    assert np.max(np.abs(printed - fd)) > 0.5 * np.max(np.abs(cdRc - np.eye(3)))
    # ... which the module's block does not
    np.testing.assert_allclose(L[:3, :3], fd[:3, :3], atol=1e-6)
    np.testing.assert_allclose(L[:3, :3], cdRc, atol=1e-12)


# --------------------------------------------------------------------------- L_omega
def _fd_l_omega(cdRc: np.ndarray, h: float = 1e-6) -> np.ndarray:
    M = np.zeros((3, 3))
    for j in range(3):
        w = np.zeros(3)
        w[j] = 1.0
        tp = se3.theta_u(cdRc @ expm(_so3(w) * h))
        tm = se3.theta_u(cdRc @ expm(-_so3(w) * h))
        M[:, j] = (tp - tm) / (2 * h)
    return M


def _rot_with_angle(rng, angle):
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    return Rotation.from_rotvec(u * angle).as_matrix()


@pytest.mark.parametrize("angle", [0.0, 1e-6, 1e-4, 0.1, 0.7, 1.5, 2.5, 3.0])
def test_l_omega_full_matrix_finite_differences(angle):
    rng = np.random.default_rng(int(angle * 1000) + 5)
    for _ in range(4):
        R = _rot_with_angle(rng, angle)
        tu = se3.theta_u(R)
        np.testing.assert_allclose(features.l_omega(tu), _fd_l_omega(R), atol=1e-6)


def _paper_eq12(tu: np.ndarray) -> np.ndarray:
    """Eq. 12 exactly as printed: I − θ/2 [u]× + (1 − sinc θ / sinc²(θ/2)) [u]×²."""
    th = np.linalg.norm(tu)
    u = tu / th
    K = _so3(u)
    sinc = lambda x: math.sin(x) / x  # noqa: E731
    return np.eye(3) - th / 2 * K + (1 - sinc(th) / sinc(th / 2) ** 2) * K @ K


@pytest.mark.parametrize("angle", [0.5, 1.5, 2.5])
def test_paper_printed_eq12_fails_finite_differences(angle):
    """Pins the sign correction: the printed −θ/2 is not the derivative of θu(c*Rc)."""
    rng = np.random.default_rng(11)
    R = _rot_with_angle(rng, angle)
    tu = se3.theta_u(R)
    fd = _fd_l_omega(R)
    # the printed form is off by θ[u]× (entries of order θ·|u_k|)
    assert np.max(np.abs(_paper_eq12(tu) - fd)) > 0.2 * angle
    # ... and the module is not
    assert np.max(np.abs(features.l_omega(tu) - fd)) < 1e-6


# --------------------------------------------------------------------------- sinc
def test_sinc_unnormalized():
    for x in [0.1, 0.5, 1.0, 2.0, 3.0, -1.3, 10.0, 1e-3, 2e-6]:
        assert features.sinc(x) == pytest.approx(math.sin(x) / x, rel=1e-14, abs=0)
    assert features.sinc(0.0) == 1.0
    assert features.sinc(1e-9) == pytest.approx(1.0, abs=1e-15)
    assert features.sinc(1e-7) == pytest.approx(1.0 - 1e-14 / 6, abs=1e-16)
    assert features.sinc(math.pi) == pytest.approx(0.0, abs=1e-15)
    assert abs(features.sinc(1.0) - float(np.sinc(1.0))) > 0.8  # not numpy's normalized sinc
