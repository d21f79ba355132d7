"""Tests of cdprctl.geometry.kinematics: lengths from the base-frame geometry, A by finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from truth import hat as _hat

from cdprctl.geometry import kinematics


def _geometry(rng: np.random.Generator):
    """8 exit points near the top corners of a 1.2 m cube (z ≈ 1.165, base origin at the floor centre)
    and 8 anchors in a 0.1 × 0.1 × 0.07 box around the platform origin."""
    corners = np.array([[sx, sy] for sx in (-0.55, 0.55) for sy in (-0.55, 0.55)])
    a = []
    for c in corners:  # two exit points per corner, a few cm apart
        for d in (np.array([0.05, 0.0]), np.array([0.0, 0.05])):
            xy = c - np.sign(c) * d + rng.uniform(-0.01, 0.01, 2)
            a.append([xy[0], xy[1], 1.165 + rng.uniform(-0.005, 0.005)])
    a = np.array(a)
    b = rng.uniform([-0.05, -0.05, -0.035], [0.05, 0.05, 0.035], (8, 3))
    return a, b


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T[:3, :3] = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, 30))).as_matrix()
    T[:3, 3] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.7)]
    return T


def _jacobian_fd(T: np.ndarray, a: np.ndarray, b: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """dl/dξ for body twists ξ (T ← T·expm(ξ^)), by central differences of the directly computed lengths."""
    cols = []
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0
        lp = kinematics.cable_lengths(T @ expm(_hat(e) * h), a, b)
        lm = kinematics.cable_lengths(T @ expm(-_hat(e) * h), a, b)
        cols.append((lp - lm) / (2 * h))
    return np.array(cols).T


CASES = [(seed, k) for seed in range(4) for k in range(3)]


@pytest.mark.parametrize("seed,k", CASES)
def test_cable_lengths_base_frame(seed, k):
    rng = np.random.default_rng(100 * seed + k)
    a, b = _geometry(rng)
    T = _pose(rng)
    R, t = T[:3, :3], T[:3, 3]
    ref = np.array([np.linalg.norm(a[i] - (R @ b[i] + t)) for i in range(8)])
    np.testing.assert_allclose(kinematics.cable_lengths(T, a, b), ref, atol=1e-14)


@pytest.mark.parametrize("seed,k", CASES)
def test_cable_vectors_point_from_exit_to_anchor_in_platform_frame(seed, k):
    rng = np.random.default_rng(100 * seed + k)
    a, b = _geometry(rng)
    T = _pose(rng)
    R, t = T[:3, :3], T[:3, 3]
    d = kinematics.cable_vectors(T, a, b)
    for i in range(8):
        np.testing.assert_allclose(R @ d[i], (R @ b[i] + t) - a[i], atol=1e-14)


def test_batched_jacobians_and_the_loop_path_equal_finite_differences_pose_by_pose():
    """One batch of poses (and of perturbed point sets): each slice equals the finite differences at that pose,
    and the loop's per-step CableGeometry agrees with the batched kernel."""
    rng = np.random.default_rng(7)
    a, b = _geometry(rng)
    T = np.array([_pose(rng) for _ in range(5)])
    A = kinematics.jacobians(a, b, T[:, :3, :3], T[:, :3, 3])
    assert A.shape == (5, 8, 6)
    geometry = kinematics.CableGeometry(a, b)
    for k in range(5):
        np.testing.assert_allclose(A[k], _jacobian_fd(T[k], a, b), atol=1e-8)
        np.testing.assert_allclose(geometry.jacobian(T[k]), A[k], atol=1e-12)
    # per-pose point sets (…×m×3), as the workspace's perturbed models use them
    da, db = rng.normal(scale=0.01, size=(2, 5, 8, 3))
    A2 = kinematics.jacobians(a + da, b + db, T[:, :3, :3], T[:, :3, 3])
    for k in range(5):
        np.testing.assert_allclose(A2[k], _jacobian_fd(T[k], a + da[k], b + db[k]), atol=1e-8)


@pytest.mark.parametrize("seed,k", CASES)
def test_jacobian_finite_differences(seed, k):
    rng = np.random.default_rng(100 * seed + k)
    a, b = _geometry(rng)
    T = _pose(rng)
    A = kinematics.jacobian(T, a, b)
    assert A.shape == (8, 6)
    np.testing.assert_allclose(A, _jacobian_fd(T, a, b), atol=1e-8)


def test_jacobian_well_conditioned_geometry():
    # sanity of the fixture itself: A of full column rank
    rng = np.random.default_rng(7)
    a, b = _geometry(rng)
    A = kinematics.jacobian(_pose(rng), a, b)
    assert np.linalg.matrix_rank(A) == 6


@pytest.mark.parametrize("seed", range(5))
def test_platform_twist(seed):
    rng = np.random.default_rng(seed)
    a, b = _geometry(rng)
    A = kinematics.jacobian(_pose(rng), a, b)
    tw = rng.normal(size=6)
    np.testing.assert_allclose(kinematics.platform_twist(A, A @ tw), tw, atol=1e-10)
    v = rng.normal(size=8)  # generically not in the range of A
    assert np.linalg.norm(A @ np.linalg.pinv(A) @ v - v) > 1e-3
    np.testing.assert_allclose(kinematics.platform_twist(A, v), np.linalg.pinv(A) @ v, atol=1e-10)


def test_wrench_matrix():
    rng = np.random.default_rng(3)
    a, b = _geometry(rng)
    A = kinematics.jacobian(_pose(rng), a, b)
    W = kinematics.wrench_matrix(A)
    assert W.shape == (6, 8)
    np.testing.assert_array_equal(W, -A.T)


@pytest.mark.parametrize("m", [4, 6, 8, 12])
def test_jacobian_and_lengths_for_any_cable_count(m):
    """The one-product form of (A, l): lengths are base-frame distances, A matches finite differences."""
    rng = np.random.default_rng(m)
    a = rng.uniform([-0.6, -0.6, 1.0], [0.6, 0.6, 1.2], (m, 3))
    b = rng.uniform(-0.05, 0.05, (m, 3))
    T = _pose(rng)
    A, lengths = kinematics.CableGeometry(a, b).jacobian_and_lengths(T)
    R, t = T[:3, :3], T[:3, 3]
    np.testing.assert_allclose(lengths, np.linalg.norm(a - (b @ R.T + t), axis=1), atol=1e-14)
    np.testing.assert_allclose(A, _jacobian_fd(T, a, b), atol=1e-8)


def test_platform_twist_of_a_rank_deficient_jacobian_raises():
    """A Jacobian that loses a column (a singular pose) is an error, not a silent twist."""
    A = np.random.default_rng(3).normal(size=(8, 6))
    A[:, 4] = 0.0
    with pytest.raises(np.linalg.LinAlgError):
        kinematics.platform_twist(A, np.ones(8))
