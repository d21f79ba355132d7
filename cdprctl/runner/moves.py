"""Plans of the operator's moves (``hw goto``, ``hw jog``): cable lengths per control period, checked before motion.

A goto is a straight line in pose space, position linear and orientation
along the geodesic (``R(s) = R₀ · R(s · θu(R₀ᵀ R₁))``), timed by a
trapezoidal velocity profile of the path parameter ``s`` whose peak speed
and acceleration are chosen so that the fastest cable stays under the
profile's ``motion`` limits. A jog is a constant velocity of one cable or of
the platform along one axis, ramped up and down. Either becomes a
:class:`MovePlan`: the cable lengths at every control period, which
:func:`check_plan` tests against the static feasible workspace and the
robot's workspace box at every waypoint before anything moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry import kinematics, se3
from ..settings.profiles import MotionLimits, RobotProfile

#: Re-timings of a goto plan at most, to bring its discrete peaks under the limits.
RETIME_ITERATIONS = 12


@dataclass
class Trapezoid:
    """A trapezoidal (or triangular) velocity profile covering distance ``distance`` from rest to rest."""

    distance: float
    v_max: float
    a_max: float

    def __post_init__(self) -> None:
        d, v, a = self.distance, self.v_max, self.a_max
        if d * a >= v * v:  # reaches v_max
            self.t_acc, self.v_peak = v / a, v
            self.t_flat = d / v - v / a
        else:
            self.t_acc = math.sqrt(d / a)
            self.v_peak, self.t_flat = a * self.t_acc, 0.0
        self.duration = 2.0 * self.t_acc + self.t_flat

    def position(self, t: np.ndarray) -> np.ndarray:
        """Distance covered at times ``t`` (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        a, ta, tf, vp = self.a_max, self.t_acc, self.t_flat, self.v_peak
        up = 0.5 * a * t**2
        flat = 0.5 * a * ta**2 + vp * (t - ta)
        tr = self.duration - t
        down = self.distance - 0.5 * a * tr**2
        return np.where(t < ta, up, np.where(t < ta + tf, flat, down))


@dataclass
class MovePlan:
    """Cable lengths at every control period of a move (``lengths[k]`` at ``t = k·dt``), with the poses they come from.

    ``poses`` are the platform poses of a goto or an axis jog; a cable jog
    has the poses its lengths best fit (the platform follows the other
    cables' tension). ``settle``: the move ends only when every cable is
    within ``motion.tolerance_m`` of its last length (a goto).
    """

    kind: str  #: "goto", "jog cable N", "jog axis"
    dt: float
    lengths: np.ndarray  #: (N+1)×m
    poses: np.ndarray  #: (N+1)×4×4
    settle: bool
    limit_speed_m_s: float
    limit_accel_m_s2: float
    target: np.ndarray | None = None  #: bTp the move ends at (goto)
    sfw_slack_n: np.ndarray = field(default_factory=lambda: np.empty(0))

    @property
    def duration_s(self) -> float:
        """Planned time from the first to the last waypoint."""
        return (len(self.lengths) - 1) * self.dt

    @property
    def velocities(self) -> np.ndarray:
        """Cable velocity of each period (N×m): ``(l[k+1] − l[k]) / dt``, what the move commands ahead of feedback."""
        return np.diff(self.lengths, axis=0) / self.dt

    @property
    def peak_speed_m_s(self) -> float:
        """The fastest planned cable speed."""
        v = self.velocities
        return float(np.abs(v).max()) if v.size else 0.0

    @property
    def peak_accel_m_s2(self) -> float:
        """The largest planned change of a cable's velocity per second (from and to rest)."""
        v = self.velocities
        if not v.size:
            return 0.0
        padded = np.vstack([np.zeros((1, v.shape[1])), v, np.zeros((1, v.shape[1]))])
        return float(np.abs(np.diff(padded, axis=0)).max() / self.dt)


def interpolate(bTp0: np.ndarray, bTp1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses (len(s)×4×4) on the straight line from ``bTp0`` to ``bTp1``: position linear, rotation geodesic."""
    p0, p1 = bTp0[:3, 3], bTp1[:3, 3]
    R0 = bTp0[:3, :3]
    tu = se3.theta_u(R0.T @ bTp1[:3, :3])
    out = np.empty((len(s), 4, 4))
    for i, si in enumerate(np.asarray(s, dtype=float).tolist()):
        T = np.eye(4)
        T[:3, :3] = R0 @ se3.rotation_from_theta_u(tu * si)
        T[:3, 3] = p0 + si * (p1 - p0)
        out[i] = T
    return out


def cable_geometry(robot: RobotProfile) -> kinematics.CableGeometry:
    """The robot profile's cable geometry (exit and anchor points)."""
    g = robot.geometry
    return kinematics.CableGeometry(
        np.asarray(g.exit_points_m, dtype=float), np.asarray(g.anchor_points_m, dtype=float)
    )


def _lengths(cables: kinematics.CableGeometry, poses: np.ndarray) -> np.ndarray:
    return np.array([cables.lengths(T) for T in poses])


def plan_goto(robot: RobotProfile, dt: float, bTp0: np.ndarray, bTp1: np.ndarray) -> MovePlan:
    """A goto from ``bTp0`` to ``bTp1`` under ``robot.motion``'s speed and acceleration, sampled every ``dt``.

    The path parameter's peak speed and acceleration start from the largest
    ``|dl/ds|`` along the line and are lowered until the sampled plan's
    fastest cable and largest velocity step are within the limits (the
    curvature of ``l(s)`` adds to the acceleration).
    """
    limits: MotionLimits = robot.motion
    cables = cable_geometry(robot)
    fine = np.linspace(0.0, 1.0, 201)
    dl_ds = np.abs(np.diff(_lengths(cables, interpolate(bTp0, bTp1, fine)), axis=0)).max() * (len(fine) - 1)
    if dl_ds < 1e-9:  # already there
        poses = interpolate(bTp0, bTp1, np.zeros(1))
        return MovePlan(
            "goto", dt, _lengths(cables, poses), poses, True, limits.goto_speed_m_s, limits.goto_accel_m_s2, target=bTp1
        )
    v_s, a_s = limits.goto_speed_m_s / dl_ds, limits.goto_accel_m_s2 / dl_ds
    for _ in range(RETIME_ITERATIONS):
        profile = Trapezoid(1.0, v_s, a_s)
        n = max(1, math.ceil(profile.duration / dt - 1e-9))
        stretch = profile.duration / (n * dt)  # the last waypoint on a period: slower by this factor
        s = profile.position(np.arange(n + 1) * dt * stretch)
        s[-1] = 1.0
        poses = interpolate(bTp0, bTp1, s)
        plan = MovePlan(
            "goto", dt, _lengths(cables, poses), poses, True, limits.goto_speed_m_s, limits.goto_accel_m_s2, target=bTp1
        )
        over_v = plan.peak_speed_m_s / limits.goto_speed_m_s
        over_a = plan.peak_accel_m_s2 / limits.goto_accel_m_s2
        if over_v <= 1.0 + 1e-9 and over_a <= 1.0 + 1e-9:
            return plan
        v_s /= max(1.0, over_v) * 1.001
        a_s /= max(1.0, over_a) * 1.001
    raise InputError(
        f"no plan within goto_speed_m_s {limits.goto_speed_m_s:g} and goto_accel_m_s2 "
        f"{limits.goto_accel_m_s2:g} after {RETIME_ITERATIONS} re-timings",
        field="motion",
    )


def with_take_up(plan: MovePlan, read: np.ndarray, robot: RobotProfile) -> MovePlan:
    """``plan`` preceded by a take-up: every cable from the length it reads to the plan's first length, on one
    trapezoid in time under the goto limits, the platform at the plan's first pose (the slack cables of an
    elastic robot are reeled in until they are taut there; the taut ones already are)."""
    limits: MotionLimits = robot.motion
    d = plan.lengths[0] - np.asarray(read, dtype=float)
    distance = float(np.abs(d).max())
    if distance < 1e-9:
        return plan
    profile = Trapezoid(distance, limits.goto_speed_m_s, limits.goto_accel_m_s2)
    n = max(1, math.ceil(profile.duration / plan.dt - 1e-9))
    s = profile.position(np.arange(n + 1) * plan.dt * profile.duration / (n * plan.dt)) / distance
    s[-1] = 1.0
    ramp = np.asarray(read, dtype=float)[None] + s[:, None] * d[None]
    return MovePlan(
        plan.kind,
        plan.dt,
        np.vstack([ramp, plan.lengths[1:]]),
        np.concatenate([np.repeat(plan.poses[:1], n, axis=0), plan.poses]),
        plan.settle,
        plan.limit_speed_m_s,
        plan.limit_accel_m_s2,
        target=plan.target,
    )


#: Axis names of ``hw jog --axis`` and the twist component each moves (v_x … ω_z).
AXES: dict[str, int] = {"x": 0, "y": 1, "z": 2, "rx": 3, "ry": 4, "rz": 5}


def velocity_ramp(speed: float, accel: float, duration: float, dt: float) -> np.ndarray:
    """Per-period speeds (``duration/dt`` of them) ramping from 0 to ``speed`` at ``accel``, holding, ramping down."""
    n = max(1, round(duration / dt))
    t = (np.arange(n) + 0.5) * dt
    ramp = np.minimum(1.0, np.minimum(t, n * dt - t) * accel / max(abs(speed), 1e-12))
    return speed * np.clip(ramp, 0.0, 1.0)


def plan_jog_axis(
    robot: RobotProfile, dt: float, bTp0: np.ndarray, axis: str, velocity: float, frame: str, duration: float
) -> MovePlan:
    """Jog the platform along (or about) one axis of the camera or base frame at ``velocity`` (m/s or rad/s).

    The twist is constant in that frame: in the camera frame it moves with
    the platform (``pv_p = A_d · cv_c``, eq. 15), in the base frame it is
    about the platform origin along a fixed base axis.
    """
    limits = robot.motion
    cables = cable_geometry(robot)
    pTc = se3.pose_to_matrix(robot.camera.hand_eye)
    unit = np.zeros(6)
    unit[AXES[axis]] = 1.0
    rate = _cable_rate(cables, bTp0, unit, frame, pTc)
    if rate * abs(velocity) > limits.jog_speed_m_s:
        raise InputError(
            f"the fastest cable would run at {rate * abs(velocity):.4g} m/s, above "
            f"motion.jog_speed_m_s {limits.jog_speed_m_s:g} m/s",
            field="--velocity",
        )
    speeds = velocity_ramp(velocity, limits.jog_accel_m_s2 / max(rate, 1e-9), duration, dt)
    poses = [bTp0]
    for v in speeds.tolist():
        T = poses[-1]
        poses.append(T @ se3.exp_map(_platform_twist(unit * v, frame, T, pTc), dt))
    P = np.array(poses)
    plan = MovePlan(
        f"jog {axis} ({frame} frame)", dt, _lengths(cables, P), P, False, limits.jog_speed_m_s, limits.jog_accel_m_s2
    )
    return plan


def _platform_twist(twist: np.ndarray, frame: str, bTp: np.ndarray, pTc: np.ndarray) -> np.ndarray:
    """The platform-frame twist of a camera-frame twist, or of a base-frame one about the platform origin."""
    if frame == "camera":
        return se3.twist_transform(pTc) @ twist
    R = bTp[:3, :3]
    return np.concatenate([R.T @ twist[:3], R.T @ twist[3:]])


def _cable_rate(
    cables: kinematics.CableGeometry, bTp: np.ndarray, unit: np.ndarray, frame: str, pTc: np.ndarray
) -> float:
    """The fastest cable's speed per unit of axis velocity at ``bTp`` (m/s per m/s or per rad/s)."""
    return float(np.abs(cables.jacobian(bTp) @ _platform_twist(unit, frame, bTp, pTc)).max())


def plan_jog_cable(
    robot: RobotProfile, dt: float, bTp0: np.ndarray, lengths0: np.ndarray, cable: int, velocity: float, duration: float
) -> MovePlan:
    """Jog cable ``cable`` (1-based) at ``velocity`` m/s, the others held; poses: where the lengths fit best."""
    from .lengths import forward_kinematics

    limits = robot.motion
    cables = cable_geometry(robot)
    speeds = velocity_ramp(velocity, limits.jog_accel_m_s2, duration, dt)
    lengths = np.repeat(np.asarray(lengths0, dtype=float)[None, :], len(speeds) + 1, axis=0)
    lengths[1:, cable - 1] += np.cumsum(speeds) * dt
    poses = [bTp0]
    for row in lengths[1:]:
        poses.append(forward_kinematics(cables, row, poses[-1]).bTp)
    return MovePlan(
        f"jog cable {cable}", dt, lengths, np.array(poses), False, limits.jog_speed_m_s, limits.jog_accel_m_s2
    )


def check_waypoints(robot: RobotProfile, poses: np.ndarray, field_name: str = "--pose") -> np.ndarray:
    """Refuse (InputError, exit 2) poses (P×4×4) with one outside the SFW or the workspace box; returns the slacks (N)."""
    from ..workspace import RobotModel, evaluate

    positions, rotations = poses[:, :3, 3], poses[:, :3, :3]
    model = RobotModel.from_profiles(robot, _NoTask)
    res = evaluate(model, positions, rotations, kinds=("sfw",))
    sfw, slack = res.sfw, res.sfw_slack
    assert sfw is not None and slack is not None  # computed: kinds has "sfw"
    n = len(poses)

    def where(i: int) -> str:
        return f"at waypoint {i}/{n - 1} " if n > 1 else ""

    bad = np.flatnonzero(~sfw)
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"pose {_fmt(poses[i])} {where(i)}is outside the static feasible workspace (tension slack "
            f"{slack[i]:.3g} N): refused, nothing moved",
            field=field_name,
        )
    box = robot.workspace
    if box is not None:
        lo, hi = np.array(box.min_m), np.array(box.max_m)
        out = np.flatnonzero(((positions < lo) | (positions > hi)).any(axis=1))
        if out.size:
            i = int(out[0])
            raise InputError(
                f"pose {_fmt(poses[i])} {where(i)}is outside the workspace box {box.min_m}..{box.max_m}: "
                "refused, nothing moved",
                field=field_name,
            )
    return np.asarray(slack)


def check_plan(robot: RobotProfile, plan: MovePlan, field_name: str = "--pose") -> None:
    """Refuse (InputError, exit 2) a plan with a waypoint outside the SFW or the workspace box, or above its limits."""
    plan.sfw_slack_n = check_waypoints(robot, plan.poses, field_name)
    if plan.peak_speed_m_s > plan.limit_speed_m_s * (1 + 1e-9):
        raise InputError(
            f"the move's fastest cable would run at {plan.peak_speed_m_s:.4g} m/s, above the "
            f"limit {plan.limit_speed_m_s:g} m/s (robot profile motion)",
            field=field_name,
        )


class _NoTask:
    """What :class:`~cdprctl.workspace.RobotModel` needs of a task for the SFW alone (the goal relation is unused)."""

    desired_tag_pose_camera = [0.0, 0.0, 0.1, 180.0, 0.0, 0.0]
    desired_center = (0.0, 0.0)


def _fmt(T: np.ndarray) -> str:
    p = se3.matrix_to_pose(T)
    return "[" + ", ".join(f"{v:.3f}" for v in p[:3]) + " m, " + ", ".join(f"{v:.1f}" for v in p[3:]) + " deg]"


def pose_text(T: np.ndarray) -> str:
    """A pose as ``[x, y, z m, rx, ry, rz deg]`` for the operator."""
    return _fmt(T)


def pose_error(bTp: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation angle (deg) between two poses."""
    d = np.linalg.norm(bTp[:3, 3] - target[:3, 3])
    angle = np.linalg.norm(se3.theta_u(target[:3, :3].T @ bTp[:3, :3]))
    return float(d), float(math.degrees(angle))
