"""The period body of a visual servoing run (:class:`ServoPeriod`), driven by :class:`~.period.PeriodDriver`.

One period at ``t = k·Δt``, phase by phase:

- sense: the newest tag measurement (logged as it came, ``/camera/tag``),
  the truth where the backend has it, the winches' reading when the
  estimator uses it;
- estimate: the task's ``estimator`` corrects the pose estimate with the
  cable lengths and the tag (:mod:`~cdprctl.servo.estimation`; the paper's
  ``integrate`` does not), logged with the truth; the workspace check;
- control: the features, the safety monitor's checks, the stop tests
  (converged, timed out), then the camera twist mapped to cable velocities
  with the estimated model (``l̇ = Â Â_d v_c``) and commanded; without a
  valid measurement the robot holds still and the plan's clock pauses. The
  pose estimate advances by the twist actually sent (eq. 33);
- log: ``/cdpr/control`` and the winches' reading (``/cdpr/winches``).

The checks belong to :class:`~cdprctl.runner.safety.SafetyMonitor`; a check
that ends the run raises :class:`~cdprctl.errors.SafetyStop`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..adapter import Backend, WinchState
from ..geometry import kinematics, se3
from ..runlog import RunLog, pose
from ..servo import controllers, estimation, features
from ..servo.model import ControllerModel, controller_model
from ..servo.planclock import PlanClock
from ..settings.config import RunConfig
from .period import Period
from .progress import Progress
from .safety import SafetyMonitor
from .sensor_log import log_tag, log_truth, log_winches


@dataclass
class Trace:
    """Per-iteration samples kept in memory for the metrics (truth where the backend has it)."""

    tag_center_px: list[np.ndarray] = field(default_factory=list)
    camera_position: list[np.ndarray] = field(default_factory=list)
    #: elastic cables only: the true tensions (N), free lengths ``L`` and geometric lengths ``l`` (m) per iteration
    tensions: list[np.ndarray] = field(default_factory=list)
    free_lengths: list[np.ndarray] = field(default_factory=list)
    cable_lengths: list[np.ndarray] = field(default_factory=list)

    def slack_m(self) -> np.ndarray:
        """The slack lengths ``max(0, L − l)`` (m), iterations × cables (computed once, at the end)."""
        if not self.free_lengths:
            return np.empty((0, 0))
        return np.maximum(np.asarray(self.free_lengths) - np.asarray(self.cable_lengths), 0.0)


class ServoPeriod:
    """What one period of a servo run does (module doc); ``status`` and ``reason`` say how it ended."""

    def __init__(self, run: RunConfig, backend: Backend, log: RunLog):
        task = run.task
        self.dt = task.dt_s
        self.rlog = log
        model: ControllerModel = controller_model(run.robot, task, run.perturbation, run.seed)
        self.cables_hat = kinematics.CableGeometry(model.exit_points, model.anchor_points)
        self.Ad_hat = se3.twist_transform(model.pTc)
        self.pTc_hat = model.pTc
        self.cdTo = se3.pose_to_matrix(task.desired_tag_pose_camera)
        self.s_fin = s_fin = features.final_features(task.desired_center)
        self.s_fin_list = s_fin.tolist()
        self.ctrl = controllers.build(run.controller, task, s_fin)
        self.threshold, self.timeout = task.stop.threshold, task.stop.timeout_s
        k_int = run.robot.camera.intrinsics
        self.desired_center_px = np.array([k_int.fx * s_fin[3] + k_int.cx, k_int.fy * s_fin[4] + k_int.cy])
        self.estimator = estimation.build(task, model, lambda t, msg: log.log(t, "WARNING", msg))
        self.read_winches = self.estimator.uses_winches
        self.monitor = SafetyMonitor(
            task.safety, run.robot.workspace, run.robot.tag.id, log, run.robot.cables, self.cables_hat
        )
        self.plan = PlanClock()
        self.truth_fn = backend.truth
        self.winches, self.camera = backend.winches, backend.camera
        self.hold_cmd, self.no_twist = np.zeros(self.winches.n_cables), np.zeros(6)
        self.trace = Trace()
        self.status, self.reason = "aborted", "not started"
        self.err_norm = math.nan
        self.goal_cam = np.full(3, math.nan)
        self.last_s: np.ndarray | None = None
        self.last_out: controllers.ControlOutput | None = None
        self.last_center = np.full(2, math.nan)
        # the period's state, phase to phase
        self.meas: Any = None
        self.truth: Any = None
        self.reading: WinchState | None = None
        self.bTp_hat = np.eye(4)
        self.s: np.ndarray | None = None
        self.out: controllers.ControlOutput | None = None
        self.sent = self.hold_cmd
        self.twist_hat = self.no_twist
        #: the model's cable lengths at :attr:`bTp_hat` from the period's control step (None: a hold computed none)
        self.lengths_hat: np.ndarray | None = None
        self.clipping = False
        latency = self.winches.latency_periods
        #: the twists commanded but not yet in effect (None: a hold), with a backend that sends a period later
        self.in_flight: deque[np.ndarray | None] | None = deque([None] * latency) if latency else None
        self.applied: np.ndarray | None = None  #: the platform twist in effect during the period (None: still)

    # ------------------------------------------------------------------ phases

    def sense(self, p: Period) -> None:
        """The tag measurement (logged first: every sample the metrics use is in the log), truth, winches."""
        meas = self.meas = self.camera.measure()
        self.truth = self.truth_fn() if self.truth_fn is not None else None
        if meas is not None:
            log_tag(self.rlog, p.tl, meas)
        self.reading = self.winches.read() if self.read_winches else None  # the estimator's, and then the log's

    def estimate(self, p: Period) -> None:
        """Correct the pose estimate, log it with the truth, check the workspace box."""
        tl, log, estimator = p.tl, self.rlog, self.estimator
        self.bTp_hat = estimator.correct(tl, self.reading, self.meas)
        if estimator.corrects_hand_eye and (hand_eye := estimator.hand_eye) is not None:
            self.Ad_hat = se3.twist_transform(hand_eye)
        est_pose = pose(self.bTp_hat)
        log.estimate(tl, bTp=est_pose)
        if p.k == 0:
            self.goal_cam = _log_static_frames(log, tl, self.pTc_hat, self.truth, self.cdTo, self.goal_cam)
        _log_truth(log, tl, est_pose, self.truth, self.trace)
        self.monitor.check_workspace(est_pose["position"])

    def control(self, p: Period) -> bool:
        """Features, checks, the stop tests, then the command (or the hold); True when the run is over."""
        t, tl, monitor, meas = p.t, p.tl, self.monitor, self.meas
        s = L_hat = None
        if meas is not None and monitor.fresh(t, tl, meas):
            s, L_hat = features.servo_features(meas.cTo, self.cdTo, meas.center_xy)
            s_list = s.tolist()
            if not monitor.plausible(tl, s_list):
                s = None
        self.s = s
        self.lengths_hat = None
        if s is None:  # hold still, pause the plan
            monitor.hold(t, tl)
            if t >= self.timeout:
                self.status, self.reason = "timeout", f"no convergence within {self.timeout:g} s (tag not seen)"
                return True
            self.sent = self.winches.command(self.hold_cmd)
            self.plan.pause(self.dt)  # a no-op before the plan started
            return False
        assert meas is not None and L_hat is not None  # s comes from a measurement, with its L_s
        monitor.accept(t, tl, s_list)
        self.last_s, self.last_center = s, meas.center_px
        plan, ctrl = self.plan, self.ctrl
        if self.truth is None:
            bTc_hat = self.bTp_hat.dot(self.pTc_hat)
            self.trace.tag_center_px.append(meas.center_px)
            self.trace.camera_position.append(bTc_hat[:3, 3])
        if not plan.started:
            ctrl.start(s)
            plan.start(t)
            if self.truth is None:
                self.goal_cam = _goal_camera_position(bTc_hat, meas.cTo, self.cdTo)
        t_plan = plan.plan_time(t)
        err_norm = self.err_norm = math.dist(s_list, self.s_fin_list)
        if ctrl.finished(t_plan, err_norm, self.threshold):
            self.status, self.reason = "converged", f"||s - s*_fin|| = {err_norm:.3g} < {self.threshold:g}"
            return True
        if t >= self.timeout:
            self.status, self.reason = (
                "timeout",
                f"no convergence within {self.timeout:g} s (||s - s*_fin|| = {err_norm:.3g})",
            )
            return True
        monitor.check_progress(t, err_norm)
        out = self.out = self.last_out = ctrl.step(t_plan, s, L_hat)
        A_hat, self.lengths_hat = self.cables_hat.jacobian_and_lengths(self.bTp_hat)  # the lengths: the guard's
        # ndarray.dot, not @: half the call cost on arrays this small, and it releases the GIL around
        # BLAS, so a backend's CAN threads run during the step (hil: p99 period jitter 0.7–2.6 ms
        # over six runs, against 1.6–3.0 ms and three missed periods with np.matmul)
        twist_hat = self.twist_hat = self.Ad_hat.dot(out.camera_velocity)
        # l̇ = Â Â_d v_c (eq. 17 / 20)
        self.sent = self.winches.command(A_hat.dot(twist_hat))
        self.clipping = monitor.note_clipping(tl, self.winches.last_clipped)
        return False

    def log(self, p: Period, done: bool) -> None:
        """``/cdpr/control`` (a hold's record once the servo has run), the estimate's step, ``/cdpr/winches``."""
        tl, log = p.tl, self.rlog
        if not done:
            if self.s is None:
                last_out = self.last_out
                if last_out is not None:
                    log.control(
                        tl,
                        s=self.last_s,
                        s_star=last_out.s_star,
                        error=last_out.error,
                        gain=0.0,
                        camera_velocity_cmd=self.no_twist,
                        cable_velocity_cmd=self.sent,
                        tag_center_px=self.last_center,
                        clipped=False,
                        holding=True,
                    )
            else:
                out = self.out
                assert out is not None and self.meas is not None
                log.control(
                    tl,
                    s=self.s,
                    s_star=out.s_star,
                    error=out.error,
                    gain=out.gain,
                    camera_velocity_cmd=out.camera_velocity,
                    cable_velocity_cmd=self.sent,
                    tag_center_px=self.meas.center_px,
                    clipped=self.clipping,
                )
            self._advance(self.dt)
        # the winches' reading: after the command went out, unless the estimator read them this period
        reading = log_winches(log, tl, self.winches, self.reading)
        if not done:  # the tension guard, on what the winches report
            self.monitor.check_tensions(p.t, reading, self.truth, self.bTp_hat, self.lengths_hat)

    def progress(self, p: Period) -> Progress:
        """The period for a status display."""
        held = self.s is None
        winches = self.winches
        return Progress(
            p.k,
            p.t,
            self.err_norm,
            self.sent,
            winches.max_speed,
            gain=0.0 if held or self.out is None else self.out.gain,
            clipped=not held and bool(winches.last_clipped),
            holding=held,
            fault=winches.fault,
        )

    def skipped(self, n: int, dt: float) -> None:
        """The twist in effect held ``n·dt`` more: the estimate integrates it, a hold's plan clock pauses."""
        if self.s is None:
            self.plan.pause(n * dt)
        self._integrate(self.applied, n * dt)

    def _advance(self, dt: float) -> None:
        """Eq. 33 with the twist in effect during this period: the one commanded ``latency_periods`` ago.

        The twist sent is ``Â⁺ l̇ = Â_d v_c`` scaled as the command was
        (None for a hold); a backend with a one-period latency acts on it
        from the next period, and meanwhile on the previous one.
        """
        twist = None
        if self.s is not None:
            twist = self.twist_hat * self.winches.last_scale if self.clipping else self.twist_hat
        in_flight = self.in_flight
        if in_flight is not None:
            in_flight.append(twist)
            twist = in_flight.popleft()
        self.applied = twist
        self._integrate(twist, dt)

    def _integrate(self, twist: np.ndarray | None, dt: float) -> None:
        if twist is None:
            self.estimator.hold(dt)
        else:
            self.estimator.update(twist, dt)


def _log_static_frames(
    log: RunLog, tl: float, pTc_hat: np.ndarray, truth: Any, cdTo: np.ndarray, goal_cam: np.ndarray
) -> np.ndarray:
    """Rigid frames, once: Foxglove keeps the latest transform of each pair. Returns the goal camera position."""
    static: list[tuple[str, str, np.ndarray | dict[str, Any]]] = [("platform_estimate", "camera_estimate", pTc_hat)]
    if truth is not None:
        static += [("platform", "camera", se3.inverse(truth.bTp) @ truth.bTc), ("base", "tag", truth.bTo)]
        goal_cam = (truth.bTo @ se3.inverse(cdTo))[:3, 3]
    log.transforms(tl, static)
    return goal_cam


def _log_truth(log: RunLog, tl: float, est_pose: dict[str, Any], truth: Any, trace: Trace) -> None:
    """The truth where the backend has it (kept in ``trace`` for the metrics), and the poses' frames."""
    if truth is not None:
        true_pose, cam_pos = log_truth(log, tl, truth)  # cam_pos: a contiguous copy, kept for the metrics
        if truth.tensions is not None and truth.free_lengths is not None:
            trace.tensions.append(truth.tensions)  # (the truth's arrays are its own: kept, not copied)
            trace.free_lengths.append(truth.free_lengths)
            trace.cable_lengths.append(truth.cable_lengths)
        log.transforms(tl, [("base", "platform", true_pose), ("base", "platform_estimate", est_pose)])
        trace.tag_center_px.append(truth.tag_center_px)
        trace.camera_position.append(cam_pos)
    else:
        log.transforms(tl, [("base", "platform_estimate", est_pose)])


def _goal_camera_position(bTc_hat: np.ndarray, cTo: np.ndarray, cdTo: np.ndarray) -> np.ndarray:
    """Without ground truth, the goal ``bTc* = bTo·(c*To)⁻¹`` from the first measurement and the estimate."""
    return (bTc_hat @ cTo @ se3.inverse(cdTo))[:3, 3]
