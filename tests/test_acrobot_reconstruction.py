"""The shipped ACROBOT reconstruction against what the paper publishes (docs/acrobot.md)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cdprctl.geometry import kinematics, se3
from cdprctl.settings import profiles

# Zake et al. 2020, §VI-D: the tag pose measured at the initial platform pose
PAPER_MEASURED_CPO = [-0.022, 0.136, 0.449, -157.0, -18.0, -176.0]


@pytest.fixture(scope="module")
def shipped():
    return profiles.load_robot("acrobot"), profiles.load_task("paper")


def _pose(p):
    """4×4 from a pose vector, built with scipy (R = Rx·Ry·Rz, intrinsic XYZ) rather than cdprctl.geometry.se3."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("XYZ", p[3:], degrees=True).as_matrix()
    T[:3, 3] = p[:3]
    return T


def _predicted_cTo(robot, task, platform_pose, hand_eye=None):
    bTc = _pose(platform_pose) @ _pose(hand_eye or robot.camera.hand_eye)
    return np.linalg.inv(bTc) @ _pose(task.tag_pose_base)


def _angle_deg(Ra, Rb):
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def test_points_fit_the_published_frame_and_platform(shipped):
    robot, _ = shipped
    a = np.array(robot.geometry.exit_points_m)
    b = np.array(robot.geometry.anchor_points_m)
    assert a.shape == b.shape == (8, 3)
    # exit points: all at one height inside the 1.2 m cube, centred on the floor's centre
    assert np.all(np.abs(a[:, :2]) < 0.6) and np.allclose(a[:, 2], 1.165)
    np.testing.assert_allclose((a.min(0) + a.max(0))[:2] / 2, [0.0, 0.0], atol=1e-12)
    # anchors: spanning the 0.10 × 0.10 × 0.07 m platform, centred on its frame
    np.testing.assert_allclose(b.max(0) - b.min(0), [0.10, 0.10, 0.07], atol=1e-9)
    np.testing.assert_allclose((b.min(0) + b.max(0)) / 2, [0.0, 0.0, 0.0], atol=1e-9)
    assert robot.platform.mass_kg == 1.5


@pytest.mark.parametrize("which,expected", [("initial_platform_pose", 0.079), ("goal_platform_pose", 0.086)])
def test_jacobian_is_well_conditioned_at_the_papers_poses(shipped, which, expected):
    robot, task = shipped
    A = kinematics.jacobian(
        se3.pose_to_matrix(getattr(task, which)),
        np.array(robot.geometry.exit_points_m),
        np.array(robot.geometry.anchor_points_m),
    )
    assert np.linalg.svd(A, compute_uv=False).min() == pytest.approx(expected, abs=0.001)


def test_nearest_corner_anchors_would_be_badly_conditioned(shipped):
    """Why the crossed pattern: anchors at the platform corner nearest each exit point lose rotation stiffness."""
    robot, task = shipped
    a = np.array(robot.geometry.exit_points_m)
    near = np.c_[np.sign(a[:, 0]) * 0.05, np.sign(a[:, 1]) * 0.05, np.where(np.arange(8) % 2 == 0, 0.035, -0.035)]
    T = se3.pose_to_matrix(task.initial_platform_pose)
    crossed = np.linalg.svd(kinematics.jacobian(T, a, np.array(robot.geometry.anchor_points_m)), compute_uv=False)
    nearest = np.linalg.svd(kinematics.jacobian(T, a, near), compute_uv=False)
    assert nearest.min() < crossed.min() / 10


def test_goal_puts_the_camera_at_the_desired_tag_pose(shipped):
    robot, task = shipped
    cTo = _predicted_cTo(robot, task, task.goal_platform_pose)
    np.testing.assert_allclose(cTo, _pose(task.desired_tag_pose_camera), atol=1e-12)
    assert cTo[2, 3] == pytest.approx(0.09)


def test_hand_eye_reproduces_the_papers_measured_initial_tag_pose(shipped):
    robot, task = shipped
    cTo = _predicted_cTo(robot, task, task.initial_platform_pose)
    measured = _pose(PAPER_MEASURED_CPO)
    assert np.abs(cTo[:3, 3] - measured[:3, 3]).max() < 0.02
    assert _angle_deg(cTo[:3, :3], measured[:3, :3]) < 4.5  # 4.1°: the rotation between the two
    # the numbers docs/acrobot.md quotes
    quoted = se3.matrix_to_pose(cTo)
    np.testing.assert_allclose(quoted[:3], [-0.0366, 0.1396, 0.4338], atol=1e-4)
    np.testing.assert_allclose(quoted[3:], [-158.83, -18.75, -172.90], atol=0.01)


def test_the_mirror_hand_eye_is_ruled_out_by_the_measured_pose(shipped):
    """Rx(180°) alone also looks down from 3 cm below, but flips x and y of the tag: farther from cpo."""
    robot, task = shipped
    mirror = [0.0, 0.0, -0.03, 180.0, 0.0, 0.0]
    measured = _pose(PAPER_MEASURED_CPO)
    chosen = _predicted_cTo(robot, task, task.initial_platform_pose)
    flipped = _predicted_cTo(robot, task, task.initial_platform_pose, mirror)
    np.testing.assert_allclose(flipped[:2, 3], -chosen[:2, 3], atol=1e-12)
    assert np.linalg.norm(flipped[:3, 3] - measured[:3, 3]) > 5 * np.linalg.norm(chosen[:3, 3] - measured[:3, 3])
    assert _angle_deg(flipped[:3, :3], measured[:3, :3]) > 30
    # and at the goal it does not give c*po*
    goal = _predicted_cTo(robot, task, task.goal_platform_pose, mirror)
    assert _angle_deg(goal[:3, :3], _pose(task.desired_tag_pose_camera)[:3, :3]) == pytest.approx(180.0)
