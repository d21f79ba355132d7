"""Tests of the simulated camera's parts: the pinhole and the plant's pose history.

Expected values come from the pinhole formula written out, scipy's matrix
exponential and independent runs of the plant, never from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from cdprctl_adapters.sim.pinhole import Pinhole
from cdprctl_adapters.sim.plant import PoseHistory

from test_sim import hat, pose_T


def test_pinhole_projects_as_the_formula_and_mirrors_behind_the_camera():
    p = Pinhole(600.0, 610.0, 320.0, 240.0, 640, 480)
    assert p.project(0.01, -0.02, 0.5) == pytest.approx((600 * 0.02 + 320, 610 * -0.04 + 240))
    assert p.project(0.01, 0.0, -0.5) == pytest.approx((600 * -0.02 + 320, 240.0))
    u, v = p.project(0.01, -0.01, 0.0)
    assert u == math.inf and v == -math.inf


@pytest.mark.parametrize("u_corner, seen", [(639.0, True), (639.01, False)])
def test_pinhole_sees_the_square_only_with_every_corner_inside(u_corner, seen):
    p = Pinhole(600.0, 600.0, 320.0, 240.0, 640, 480)
    h, z = 0.02, 0.3
    x = (u_corner - 320.0) * z / 600.0 - h  # the right corners at u_corner
    rows = pose_T([x, 0.0, z, 0, 0, 0]).tolist()
    assert p.sees_square(rows, h) is seen
    assert p.sees_square(pose_T([0.0, 0.0, -z, 0, 0, 0]).tolist(), h) is False


def _twist(seed):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.3, 0.3, 3)])


def test_pose_history_before_the_first_step_is_the_pose_at_rest():
    T0 = pose_T([0.1, 0.2, 0.3, 10, 20, 30])
    hist = PoseHistory(T0, 0.5)
    assert hist.pose_at(-0.2) is T0 and hist.pose_at(0.0) is T0
    hist.record(0.0, T0, _twist(0), 0.05)
    assert hist.pose_at(-1.0) is T0


def test_pose_history_gives_step_starts_exactly_and_moves_along_a_step_by_its_twist():
    T, h = pose_T([0.1, 0.2, 0.3, 10, 20, 30]), 0.05
    hist = PoseHistory(T, 1.0)
    poses = []
    for k in range(6):
        xi = _twist(k)
        poses.append((k * h, T, xi))
        hist.record(k * h, T, xi, h)
        T = T @ expm(hat(xi) * h)
    for t0, T0, xi in poses:
        assert hist.pose_at(t0) is T0
        assert hist.pose_at(t0 + 1e-12) is T0  # within the time tolerance
        for frac in (0.25, 0.5, 0.999):
            np.testing.assert_allclose(hist.pose_at(t0 + frac * h), T0 @ expm(hat(xi) * frac * h), atol=1e-12)


def test_pose_history_forgets_what_can_no_longer_be_asked_for():
    T, h, span = np.eye(4), 0.01, 0.1
    hist = PoseHistory(T, span)
    for k in range(1000):
        hist.record(k * h, T, np.zeros(6), h)
    assert len(hist.steps) <= span / h + 2
    assert hist.pose_at(1000 * h - span) is not None
    with pytest.raises(ValueError, match="no longer holds"):
        hist.pose_at(1000 * h - span - 2 * h)
