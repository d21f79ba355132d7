"""Plans of the operator's moves, forward kinematics, length offsets and the status line, against independent truths."""

from __future__ import annotations

import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from cdprctl.cli.status import StatusLine, format_status
from cdprctl.errors import InputError
from cdprctl.geometry import kinematics, se3
from cdprctl.runner import lengths, moves
from cdprctl.runner.progress import Progress
from cdprctl.settings import config
from cdprctl.workspace import RobotModel, sfw_lp

CFG = config.build(adapter="hil")
ROBOT, TASK = CFG.robot, CFG.task
CABLES = kinematics.CableGeometry(ROBOT.geometry.exit_points_m, ROBOT.geometry.anchor_points_m)
T_INIT = se3.pose_to_matrix(TASK.initial_platform_pose)
T_GOAL = se3.pose_to_matrix(TASK.goal_platform_pose)


@pytest.mark.parametrize("v, a", [(0.3, 0.5), (2.0, 0.5)])  # trapezoid, triangle
def test_trapezoid_against_numerical_derivatives(v, a):
    tr = moves.Trapezoid(1.0, v, a)
    t = np.linspace(0.0, tr.duration, 20001)
    s = tr.position(t)
    speed = np.gradient(s, t)
    accel = np.gradient(speed, t)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.diff(s) >= -1e-15)
    assert speed.max() == pytest.approx(min(v, np.sqrt(a)), rel=1e-3)  # the triangle peaks at sqrt(a·d)
    assert np.abs(accel).max() <= a * 1.001
    # distance = area under the speed curve (trapezoid rule, independent of the closed form)
    assert np.trapezoid(speed, t) == pytest.approx(1.0, rel=1e-4)


def test_interpolation_matches_scipy_slerp_and_a_straight_line():
    s = np.linspace(0.0, 1.0, 11)
    poses = moves.interpolate(T_INIT, T_GOAL, s)
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix([T_INIT[:3, :3], T_GOAL[:3, :3]]))
    np.testing.assert_allclose(poses[:, :3, :3], slerp(s).as_matrix(), atol=1e-12)
    line = T_INIT[:3, 3] + s[:, None] * (T_GOAL[:3, 3] - T_INIT[:3, 3])
    np.testing.assert_allclose(poses[:, :3, 3], line, atol=1e-15)


def test_goto_plan_is_within_its_limits_and_ends_where_asked():
    plan = moves.plan_goto(ROBOT, TASK.dt_s, T_INIT, T_GOAL)
    lim = ROBOT.motion
    assert plan.peak_speed_m_s <= lim.goto_speed_m_s * (1 + 1e-9)
    assert plan.peak_speed_m_s > 0.9 * lim.goto_speed_m_s  # and it uses them
    assert plan.peak_accel_m_s2 <= lim.goto_accel_m_s2 * (1 + 1e-9)
    np.testing.assert_allclose(plan.lengths[0], CABLES.lengths(T_INIT), atol=1e-12)
    np.testing.assert_allclose(plan.lengths[-1], CABLES.lengths(T_GOAL), atol=1e-12)
    # the defaults are well below the experiment's cable speed limit
    assert lim.goto_speed_m_s <= 0.2 * ROBOT.cables.max_speed_m_s
    moves.check_plan(ROBOT, plan)
    assert plan.sfw_slack_n.min() > 0


def test_a_plan_through_an_infeasible_pose_is_refused_and_the_lp_agrees():
    goal = se3.pose_to_matrix([0.0, 0.0, 0.35, 0.0, 0.0, 120.0])
    model = RobotModel.from_profiles(ROBOT, moves._NoTask)
    A_goal = kinematics.jacobians(model.exit_points, model.anchor_points, goal[None, :3, :3], goal[None, :3, 3])[0]
    from cdprctl.workspace import gravity_wrench

    assert sfw_lp(A_goal, gravity_wrench(goal[:3, :3], model.mass, model.com), model.tension_min, model.tension_max)
    plan = moves.plan_goto(ROBOT, TASK.dt_s, T_INIT, goal)
    with pytest.raises(InputError, match="outside the static feasible workspace") as info:
        moves.check_plan(ROBOT, plan)
    i = int(str(info.value).split("waypoint ")[1].split("/")[0])
    T = plan.poses[i]
    A = kinematics.jacobians(model.exit_points, model.anchor_points, T[None, :3, :3], T[None, :3, 3])[0]
    assert not sfw_lp(A, gravity_wrench(T[:3, :3], model.mass, model.com), model.tension_min, model.tension_max)
    assert info.value.field == "--pose"


def test_a_waypoint_outside_the_workspace_box_is_refused():
    out = se3.pose_to_matrix([0.3, 0.25, 0.03, 0, 0, 0])  # below the box's 5 cm floor
    with pytest.raises(InputError, match="workspace box"):
        moves.check_waypoints(ROBOT, out[None])


def test_forward_kinematics_recovers_a_pose_from_its_lengths():
    rng = np.random.default_rng(4)
    for _ in range(5):
        true = T_INIT @ se3.exp_map(rng.normal(0, [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]), 1.0)
        guess = true @ se3.exp_map(rng.normal(0, [0.02, 0.02, 0.02, 0.05, 0.05, 0.05]), 1.0)
        fit = lengths.forward_kinematics(CABLES, CABLES.lengths(true), guess)
        assert fit.residual_m < 1e-10
        np.testing.assert_allclose(fit.bTp, true, atol=1e-9)


def test_length_offsets_make_the_drives_read_the_pose_lengths():
    # a drive reads offset + direction·counts·m_per_count; new offsets with the same counts read the pose lengths
    m_per_count, direction = 3.07e-6, np.array([1, -1] * 4)
    counts = np.array([1000, -2000, 3000, 0, 12, -7, 55555, 1])
    old = np.full(8, 0.3)
    read = old + direction * counts * m_per_count
    pose_l = CABLES.lengths(T_INIT)
    new = lengths.length_offsets(old, read, pose_l)
    np.testing.assert_allclose(new + direction * counts * m_per_count, pose_l, atol=1e-15)


def test_base_frame_jog_moves_along_the_base_axis_only():
    plan = moves.plan_jog_axis(ROBOT, TASK.dt_s, T_INIT, "x", 0.01, "base", 1.0)
    d = plan.poses[-1][:3, 3] - T_INIT[:3, 3]
    rate = moves._cable_rate(CABLES, T_INIT, np.eye(6)[0], "base", se3.pose_to_matrix(ROBOT.camera.hand_eye))
    ramp_s = 0.01 * rate / ROBOT.motion.jog_accel_m_s2  # time to reach 0.01 m/s: the ramps lose half of it each
    assert d[0] == pytest.approx(0.01 * (1.0 - ramp_s), rel=0.05)
    assert abs(d[1]) < 1e-12 and abs(d[2]) < 1e-12
    np.testing.assert_allclose(plan.poses[-1][:3, :3], T_INIT[:3, :3], atol=1e-12)
    assert plan.peak_accel_m_s2 <= ROBOT.motion.jog_accel_m_s2 * 1.05


def test_a_jog_faster_than_the_cable_limit_is_refused():
    with pytest.raises(InputError, match="jog_speed_m_s") as info:
        moves.plan_jog_axis(ROBOT, TASK.dt_s, T_INIT, "z", 0.5, "base", 0.5)
    assert info.value.field == "--velocity"


def test_camera_frame_jog_moves_along_the_camera_axis():
    plan = moves.plan_jog_axis(ROBOT, TASK.dt_s, T_INIT, "z", 0.01, "camera", 0.5)
    pTc = se3.pose_to_matrix(ROBOT.camera.hand_eye)
    cam0, cam1 = (T_INIT @ pTc), (plan.poses[-1] @ pTc)
    d = cam1[:3, 3] - cam0[:3, 3]
    axis = cam0[:3, 2]
    assert np.linalg.norm(d - (d @ axis) * axis) < 1e-9 and d @ axis > 0
    np.testing.assert_allclose(cam1[:3, :3], cam0[:3, :3], atol=1e-12)


def test_cable_jog_changes_one_cable_only():
    l0 = CABLES.lengths(T_INIT)
    plan = moves.plan_jog_cable(ROBOT, TASK.dt_s, T_INIT, l0, 3, -0.005, 1.0)
    change = plan.lengths[-1] - l0
    assert change[2] < 0 and np.count_nonzero(np.abs(change) > 0) == 1
    assert plan.peak_speed_m_s == pytest.approx(0.005, rel=1e-9)


def test_status_line_only_on_a_terminal(monkeypatch):
    monkeypatch.setenv("COLUMNS", "120")  # the line is cut to the terminal's width (80 under pytest-xdist)
    assert StatusLine.for_terminal(io.StringIO()) is None

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    line = StatusLine.for_terminal(tty)
    p = Progress(
        10,
        0.5,
        0.0123,
        np.array([0.01, -0.15, 0.0]),
        np.full(3, 0.2),
        gain=0.4,
        clipped=True,
        holding=False,
        fault="drive 2: EMCY 0x2310",
    )
    line(p)
    assert line.wait_written()
    text = tty.getvalue()
    assert text.startswith("\r") and "\n" not in text
    for part in ("0.50 s", "error 0.0123", "gain 0.4", "cable 2 0.150/0.200 m/s", "CLIPPED", "FAULT: drive 2"):
        assert part in text
    assert "HOLDING" not in format_status(p)
    line.clear()
    assert tty.getvalue().endswith("\r") and line.shown == 0


def test_a_stalled_terminal_never_holds_up_the_loop():
    """The stream's write blocks (a stalled SSH session): every call of the loop returns, the line waits alone."""
    import threading

    release, entered = threading.Event(), threading.Event()

    class Stalled(io.StringIO):
        def isatty(self) -> bool:
            return True

        def write(self, text: str) -> int:
            entered.set()
            release.wait(10)
            return super().write(text)

    tty = Stalled()
    line = StatusLine.for_terminal(tty)
    assert line is not None
    try:
        for k in range(200):
            line(Progress(k, 0.05 * k, 0.01, np.zeros(3), np.full(3, 0.2), fault="drive 1: EMCY" if k == 3 else None))
        assert entered.wait(5)  # the line's thread is inside the blocked write…
        line(Progress(200, 10.0, 0.01, np.zeros(3), np.full(3, 0.2)))  # …and the loop's call still returns
        assert not line.wait_written(0.2)
        line.clear(timeout=0.2)  # bounded too
    finally:
        release.set()
    import time

    deadline = time.monotonic() + 5
    while not tty.getvalue().endswith("\r") and time.monotonic() < deadline:  # released: it writes, wipes, ends
        time.sleep(0.01)
    assert tty.getvalue().startswith("\r") and tty.getvalue().endswith("\r")
