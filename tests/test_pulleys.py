"""Tests of cdprctl.geometry.pulleys: the wrap against a brute-force search on the pulley's circle,
derivatives against finite differences, the point-exit limit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from truth import hat

from cdprctl.geometry import kinematics, pulleys
from cdprctl.settings.profiles import load_robot


@pytest.fixture(scope="module")
def robot() -> tuple[np.ndarray, np.ndarray]:
    r = load_robot("acrobot")
    return np.array(r.geometry.exit_points_m), np.array(r.geometry.anchor_points_m)


def _anchors(rng: np.random.Generator, n: int) -> np.ndarray:
    """Anchor points in ACROBOT's workspace (base frame)."""
    return np.c_[rng.uniform(-0.45, 0.45, (n, 2)), rng.uniform(0.05, 1.0, n)]


def _brute_force_wrap(a: np.ndarray, r: float, B: np.ndarray, entry: str) -> tuple[float, np.ndarray, float]:
    """(length, tangent point, wrap) by walking the circle from the entry point in the wrapping direction:
    the cable leaves at the first point from which the straight line to B does not cut into the pulley
    (found on a fine grid, then by bisection on (B − P)·(P − C))."""
    D = B - a
    h = np.array([D[0], D[1], 0.0]) / np.hypot(D[0], D[1])
    zeta = np.array([0.0, 0.0, 1.0 if entry == "above" else -1.0])  # the cable enters moving toward −ζ
    C = a + r * h

    def point(phi: float | np.ndarray) -> np.ndarray:
        phi = np.asarray(phi)
        return a + np.multiply.outer(r + r * np.cos(phi), h) + np.multiply.outer(r * np.sin(phi), zeta)

    def clear(phi: float | np.ndarray) -> np.ndarray:
        P = point(phi)
        return ((B - P) * (P - C)).sum(axis=-1)  # ≥ 0: the line to B leaves the circle outward

    grid = np.pi + np.linspace(0.0, 2.0 * np.pi, 20001)[1:-1]
    ok = clear(grid) >= 0.0
    i = int(np.argmax(ok))
    assert ok[i] and not ok[i - 1]
    lo, hi = grid[i - 1], grid[i]
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if clear(mid) >= 0.0 else (mid, hi)
    P = point(hi)
    wrap = hi - np.pi
    return float(r * wrap + np.linalg.norm(B - P)), P, float(wrap)


@pytest.mark.parametrize("entry", ["above", "below"])
def test_wrap_matches_brute_force(robot, entry):
    a = robot[0]
    rng = np.random.default_rng(4)
    radius = rng.uniform(0.01, 0.05, len(a))
    for _ in range(4):
        B = _anchors(rng, len(a))
        paths = pulleys.pulley_paths(a, radius, B, entry=entry)
        for i in range(len(a)):
            length, T, wrap = _brute_force_wrap(a[i], radius[i], B[i], entry)
            assert paths.lengths[i] == pytest.approx(length, abs=1e-12)
            np.testing.assert_allclose(paths.tangent_points[i], T, atol=1e-12)
            assert paths.wrap[i] == pytest.approx(wrap, abs=1e-9)
        # the straight part is tangent to the circle and ends at the anchor
        np.testing.assert_allclose(paths.tangent_points + paths.units * paths.straight[:, None], B, atol=1e-14)
        toward = (B - a) * [1.0, 1.0, 0.0]
        centres = a + radius[:, None] * toward / np.linalg.norm(toward, axis=1)[:, None]
        np.testing.assert_allclose(((paths.tangent_points - centres) * paths.units).sum(axis=1), 0.0, atol=1e-14)
        np.testing.assert_allclose(np.linalg.norm(paths.units, axis=1), 1.0, atol=1e-15)
    # from above the cable wraps less than a half turn toward a platform below; from below, more
    assert (paths.wrap < np.pi).all() if entry == "above" else (paths.wrap > np.pi / 2).all()


def test_zero_radius_is_the_point_exit(robot):
    a, b = robot
    rng = np.random.default_rng(6)
    B = _anchors(rng, len(a))
    lengths, T, u = pulleys.pulley_lengths(a, 0.0, B)
    np.testing.assert_allclose(lengths, np.linalg.norm(B - a, axis=1), rtol=1e-15)
    np.testing.assert_array_equal(T, a)
    bTp = np.eye(4)
    bTp[:3, 3] = [0.1, -0.05, 0.4]
    A, lengths_at_pose = pulleys.pulley_jacobian(a, 0.0, b, bTp)
    np.testing.assert_allclose(A, kinematics.jacobian(bTp, a, b), atol=1e-15)
    np.testing.assert_allclose(lengths_at_pose, kinematics.cable_lengths(bTp, a, b), rtol=1e-15)
    # and a small radius is close to it: the length differs by O(r)
    small = pulleys.pulley_lengths(a, 1e-6, B)[0]
    assert np.abs(small - lengths).max() < 3e-6


@pytest.mark.parametrize("entry", ["above", "below"])
def test_gradient_and_hessian_of_the_length(robot, entry):
    """d length / d anchor = u, d u / d anchor = [(I − uuᵀ) − (ρ_T/ρ_B) n nᵀ] / f, by central differences."""
    a = robot[0]
    rng = np.random.default_rng(8)
    radius = 0.03
    B = _anchors(rng, len(a))
    paths = pulleys.pulley_paths(a, radius, B, entry=entry)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        up = pulleys.pulley_paths(a, radius, B + e, entry=entry)
        down = pulleys.pulley_paths(a, radius, B - e, entry=entry)
        np.testing.assert_allclose((up.lengths - down.lengths) / (2 * h), paths.units[:, k], atol=1e-8)
        du = (up.units - down.units) / (2 * h)
        for i in range(len(a)):
            u, n = paths.units[i], paths.normals[i]
            H = (np.eye(3) - np.outer(u, u) - paths.swivel_ratio[i] * np.outer(n, n)) / paths.straight[i]
            np.testing.assert_allclose(du[i], H[:, k], atol=1e-7)


def test_jacobian_by_finite_differences(robot):
    a, b = robot
    bTp = np.eye(4)
    bTp[:3, :3] = expm(hat(np.r_[0.0, 0.0, 0.0, 0.2, -0.1, 0.3]))[:3, :3]
    bTp[:3, 3] = [0.1, 0.2, 0.45]
    for entry in ("above", "below"):
        A, lengths = pulleys.pulley_jacobian(a, 0.025, b, bTp, entry=entry)
        h = 1e-6
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            up = pulleys.pulley_jacobian(a, 0.025, b, bTp @ expm(hat(e)), entry=entry)[1]
            down = pulleys.pulley_jacobian(a, 0.025, b, bTp @ expm(hat(-e)), entry=entry)[1]
            np.testing.assert_allclose((up - down) / (2 * h), A[:, j], atol=1e-8)


def test_bad_geometry_is_refused(robot):
    a = robot[0][:1]
    with pytest.raises(ValueError, match="swivel axis"):
        pulleys.pulley_paths(a, 0.02, a - [0.0, 0.0, 0.5])
    with pytest.raises(ValueError, match="inside its pulley's circle"):
        pulleys.pulley_paths(a, 0.02, a + [0.02, 0.0, -0.005])
    with pytest.raises(ValueError, match="entry"):
        pulleys.pulley_paths(a, 0.02, a + [0.2, 0.0, -0.5], entry="sideways")


def test_anchor_on_the_axis_of_a_point_exit(robot):
    """Radius 0 needs no pulley plane: an anchor right below its exit point is a plain straight cable."""
    a = robot[0][:2]
    B = a - [[0.0, 0.0, 0.5], [-0.2, 0.1, 0.6]]
    lengths, T, u = pulleys.pulley_lengths(a, np.array([0.0, 0.02]), B)
    assert lengths[0] == pytest.approx(0.5, abs=1e-15)
    np.testing.assert_array_equal(T[0], a[0])
    np.testing.assert_allclose(u[0], [0.0, 0.0, -1.0], atol=1e-15)
    assert lengths[1] > np.linalg.norm(B[1] - a[1])  # the wrap makes the pulley's path the longer
