"""Tests of cdprctl.geometry.se3 against independent references (scipy, expm/logm, numerical integration)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation
from truth import hat as _hat

from cdprctl.geometry import se3


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _vee(X: np.ndarray) -> np.ndarray:
    return np.array([X[0, 3], X[1, 3], X[2, 3], X[2, 1], X[0, 2], X[1, 0]])


def _random_T(rng: np.random.Generator, trans: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-trans, trans, 3)
    return T


# --------------------------------------------------------------------------- skew
def test_skew_is_cross_product():
    rng = _rng(1)
    for _ in range(10):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(se3.skew(a) @ b, np.cross(a, b), atol=1e-14)


# --------------------------------------------------------------------------- Euler XYZ
def test_rotation_xyz_matches_scipy_intrinsic_xyz():
    rng = _rng(2)
    for _ in range(50):
        ang = rng.uniform(-180, 180, 3)
        ref = Rotation.from_euler("XYZ", ang, degrees=True).as_matrix()
        R = se3.rotation_xyz(*np.radians(ang))
        np.testing.assert_allclose(R, ref, atol=1e-13)


def test_pose_to_matrix_matches_scipy():
    rng = _rng(3)
    for _ in range(30):
        pose = np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-180, 180, 3)])
        T = se3.pose_to_matrix(pose)
        np.testing.assert_allclose(
            T[:3, :3], Rotation.from_euler("XYZ", pose[3:], degrees=True).as_matrix(), atol=1e-13
        )
        np.testing.assert_allclose(T[:3, 3], pose[:3], atol=0)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1], atol=0)


def test_matrix_to_pose_round_trip_away_from_gimbal_lock():
    rng = _rng(4)
    for _ in range(50):
        pose = np.concatenate(
            [rng.uniform(-2, 2, 3), rng.uniform(-179, 179, 1), rng.uniform(-85, 85, 1), rng.uniform(-179, 179, 1)]
        )
        back = se3.matrix_to_pose(se3.pose_to_matrix(pose))
        np.testing.assert_allclose(back, pose, atol=1e-9)
        # and agrees with scipy's own decomposition of the same matrix
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("XYZ", pose[3:], degrees=True).as_matrix()
        T[:3, 3] = pose[:3]
        np.testing.assert_allclose(
            se3.matrix_to_pose(T)[3:], Rotation.from_matrix(T[:3, :3]).as_euler("XYZ", degrees=True), atol=1e-9
        )


def test_matrix_to_pose_gimbal_lock_gives_same_rotation():
    for ry in (90.0, -90.0):
        pose = [0.1, 0.2, 0.3, 30.0, ry, 20.0]
        T = se3.pose_to_matrix(pose)
        back = se3.matrix_to_pose(T)
        np.testing.assert_allclose(se3.pose_to_matrix(back), T, atol=1e-9)


def test_paper_desired_tag_pose_rotation():
    T = se3.pose_to_matrix([0, 0, 0.09, -180, 0, -180])
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.09])


# --------------------------------------------------------------------------- theta-u
def _check_tu(R: np.ndarray, atol: float):
    tu = se3.theta_u(R)
    ref = Rotation.from_matrix(R).as_rotvec()
    np.testing.assert_allclose(tu, ref, atol=atol)
    assert np.linalg.norm(tu) <= math.pi + 1e-12


def test_theta_u_random_rotations():
    rng = _rng(5)
    for _ in range(200):
        _check_tu(Rotation.random(random_state=rng).as_matrix(), 1e-11)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 5e-7, 1e-6, 2e-6, 1e-5, 1e-3])
def test_theta_u_near_zero(angle):
    rng = _rng(6)
    for _ in range(10):
        rv = _unit(rng) * angle
        _check_tu(Rotation.from_rotvec(rv).as_matrix(), 1e-12)


@pytest.mark.parametrize("eps", [1e-2, 1e-3, 2e-4, 1.0001e-4, 9.999e-5, 1e-5, 1e-6, 1e-7])
def test_theta_u_near_pi(eps):
    rng = _rng(7)
    for _ in range(20):
        rv = _unit(rng) * (math.pi - eps)
        R = Rotation.from_rotvec(rv).as_matrix()
        tu = se3.theta_u(R)
        # the angle and the axis (with its sign) must be recovered
        np.testing.assert_allclose(tu, rv, atol=2e-8)


def test_theta_u_exactly_pi():
    rng = _rng(8)
    axes = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])] + [_unit(rng) for _ in range(20)]
    for u in axes:
        R = 2.0 * np.outer(u, u) - np.eye(3)  # rotation of exactly pi about u
        tu = se3.theta_u(R)
        # theta comes from acos of the trace, which near pi turns a rounding error
        # of ~eps in the trace into ~sqrt(eps) ~ 2e-8 rad: allow that, no more.
        assert abs(np.linalg.norm(tu) - math.pi) < 5e-8
        # the sign of the axis is ambiguous: compare the rotation it produces
        np.testing.assert_allclose(Rotation.from_rotvec(tu).as_matrix(), R, atol=1e-7)


# --------------------------------------------------------------------------- theta-u -> R
def test_rotation_from_theta_u_matches_scipy():
    rng = _rng(9)
    for angle in [0.0, 1e-10, 1e-8, 1e-7, 1e-3, 0.5, 2.0, 3.0, math.pi]:
        for _ in range(10):
            rv = _unit(rng) * angle
            np.testing.assert_allclose(se3.rotation_from_theta_u(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-13)
    for _ in range(50):
        rv = rng.normal(size=3) * 2.0
        np.testing.assert_allclose(se3.rotation_from_theta_u(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-13)


def test_rotation_from_axis_angle_non_unit_axis():
    rng = _rng(10)
    for _ in range(20):
        axis = rng.normal(size=3) * rng.uniform(0.01, 10.0)
        angle = rng.uniform(-4, 4)
        ref = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        np.testing.assert_allclose(se3.rotation_from_axis_angle(axis, angle), ref, atol=1e-13)


def test_rotation_from_axis_angle_zero_axis_raises():
    with pytest.raises(ValueError):
        se3.rotation_from_axis_angle(np.zeros(3), 0.3)


# --------------------------------------------------------------------------- exp map
def _twists(rng):
    out = [rng.normal(size=6) for _ in range(30)]
    for wn in [1e-9, 1e-10, 5e-9, 1e-12]:  # tiny rotations (|w dt| below 1e-8 -> series branch)
        out.append(np.concatenate([rng.normal(size=3), _unit(rng) * wn]))
    out.append(np.concatenate([rng.normal(size=3), np.zeros(3)]))  # pure translation
    out.append(np.concatenate([np.zeros(3), rng.normal(size=3)]))  # pure rotation
    out.append(np.concatenate([rng.normal(size=3), _unit(rng) * 3.0]))  # large rotation
    return out


def test_exp_map_matches_expm():
    rng = _rng(11)
    for tw in _twists(rng):
        for dt in (0.05, 1.0, 0.7):
            np.testing.assert_allclose(se3.exp_map(tw, dt), expm(_hat(tw) * dt), atol=1e-12)


def test_exp_map_pure_translation():
    v = np.array([0.3, -0.2, 0.5])
    T = se3.exp_map(np.concatenate([v, np.zeros(3)]), 2.0)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=0)
    np.testing.assert_allclose(T[:3, 3], 2.0 * v, atol=1e-15)


def _integrate_body_twist(T0: np.ndarray, tw: np.ndarray, duration: float, n: int) -> np.ndarray:
    """RK4 integration of dT/dt = T · hat(tw), independent of any closed-form exponential."""
    X = _hat(tw)
    h = duration / n
    T = T0.copy()
    f = lambda M: M @ X  # noqa: E731
    for _ in range(n):
        k1 = f(T)
        k2 = f(T + 0.5 * h * k1)
        k3 = f(T + 0.5 * h * k2)
        k4 = f(T + h * k3)
        T = T + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return T


def test_exp_map_right_multiplication_is_body_twist_integration():
    rng = _rng(12)
    for _ in range(5):
        T0 = _random_T(rng)
        tw = rng.normal(size=6)
        dt = 0.8
        ref = _integrate_body_twist(T0, tw, dt, 400)
        np.testing.assert_allclose(T0 @ se3.exp_map(tw, dt), ref, atol=1e-9)


# --------------------------------------------------------------------------- inverse
def test_inverse():
    rng = _rng(13)
    for _ in range(20):
        T = _random_T(rng, 3.0)
        Ti = se3.inverse(T)
        np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-13)
        np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-13)
        np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-13)


# --------------------------------------------------------------------------- twist transform
def test_twist_transform_camera_to_platform():
    """Camera moves with body twist cv_c; platform rigidly attached (pTc fixed).

    The platform's body twist, read off W_T_p(t)^-1 W_T_p(t+h) with a matrix log,
    must equal twist_transform(pTc) @ cv_c (the paper's A_d, eq. 15).
    """
    rng = _rng(14)
    for _ in range(20):
        WTc = _random_T(rng)
        pTc = _random_T(rng, 0.5)
        cTp = np.linalg.inv(pTc)
        cv_c = rng.normal(size=6)
        for h in (1e-3, 0.1):
            WTp0 = WTc @ cTp
            WTp1 = WTc @ expm(_hat(cv_c) * h) @ cTp
            pv_p = _vee(np.real(logm(np.linalg.inv(WTp0) @ WTp1))) / h
            np.testing.assert_allclose(se3.twist_transform(pTc) @ cv_c, pv_p, atol=1e-8)


def test_batched_twist_transforms_equal_the_single_pose_matrix_built_independently():
    rng = _rng(11)
    T = np.array([_random_T(rng) for _ in range(6)])
    M = se3.twist_transforms(T[:, :3, :3], T[:, :3, 3])
    assert M.shape == (6, 6, 6)
    for k in range(6):
        R, t = T[k, :3, :3], T[k, :3, 3]
        tx = np.cross(t, np.eye(3)).T  # [t]×: column j is t × e_j
        expected = np.block([[R, tx @ R], [np.zeros((3, 3)), R]])
        np.testing.assert_allclose(M[k], expected, atol=1e-14)
        np.testing.assert_array_equal(se3.twist_transform(T[k]), M[k])


def test_twist_transform_finite_difference_with_point_velocity():
    """Same relation checked with central finite differences of the platform pose."""
    rng = _rng(15)
    WTc = _random_T(rng)
    pTc = _random_T(rng, 0.5)
    cTp = np.linalg.inv(pTc)
    cv_c = rng.normal(size=6)
    h = 1e-5
    WTp = WTc @ cTp
    dWTp = (WTc @ expm(_hat(cv_c) * h) @ cTp - WTc @ expm(-_hat(cv_c) * h) @ cTp) / (2 * h)
    Xi = np.linalg.inv(WTp) @ dWTp  # body-twist matrix of the platform
    np.testing.assert_allclose(se3.twist_transform(pTc) @ cv_c, _vee(Xi), atol=1e-8)


# --------------------------------------------------------------------------- quaternions
def _check_quat(R: np.ndarray, atol: float = 1e-12):
    q = np.array(se3.quaternion_xyzw(R))
    ref = Rotation.from_matrix(R).as_quat()  # xyzw
    assert q[3] >= 0.0
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    err = min(np.max(np.abs(q - ref)), np.max(np.abs(q + ref)))
    assert err < atol, (q, ref)


def test_quaternion_random():
    rng = _rng(16)
    for _ in range(200):
        _check_quat(Rotation.random(random_state=rng).as_matrix())


def test_quaternion_each_branch_and_near_pi():
    rng = _rng(17)
    mats = [np.eye(3)]
    # trace <= 0 with the largest diagonal on x, y, z in turn (rotations of ~pi about near-axis directions)
    for axis in np.eye(3):
        for eps in (0.0, 1e-7, 1e-3, 0.3):
            u = axis + 0.2 * rng.normal(size=3) * (eps > 0)
            u /= np.linalg.norm(u)
            mats.append(Rotation.from_rotvec(u * (math.pi - eps)).as_matrix())
            mats.append(2.0 * np.outer(axis, axis) - np.eye(3))
    for _ in range(50):
        mats.append(Rotation.from_rotvec(_unit(rng) * (math.pi - rng.uniform(0, 1e-3))).as_matrix())
    branches = set()
    for R in mats:
        d = np.diag(R)
        if d.sum() > 0:
            branches.add("w")
        elif d[0] > d[1] and d[0] > d[2]:
            branches.add("x")
        elif d[1] > d[2]:
            branches.add("y")
        else:
            branches.add("z")
        _check_quat(R, 1e-10)
    assert branches == {"w", "x", "y", "z"}
