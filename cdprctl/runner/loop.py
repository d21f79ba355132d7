"""The run loop every backend goes through: measure, control, command, log, wait.

One iteration at ``t = k·Δt``: take the newest tag measurement (logged as
it came, ``/camera/tag``), compute the features, stop if converged or timed
out, otherwise compute the camera twist, map it to cable velocities with the
estimated model (``l̇ = Â Â_d v_c``), send them, log (with the winches'
reading, ``/cdpr/winches``), advance the pose estimate by the twist actually
sent (eq. 33) and wait for the next period. The task's ``estimator`` corrects
the pose estimate with the cable lengths and the tag measurement at the start
of each period (:mod:`~cdprctl.servo.estimation`; the paper's ``integrate``
does not), and ``fused`` may also correct the hand-eye the twist mapping
``Â_d`` uses. Any :class:`~cdprctl.errors.SafetyStop`, exception or Ctrl-C
ends in a safe stop of the winches before the loop returns.
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..adapter import Backend, WinchState
from ..errors import Interrupted, SafetyStop
from ..geometry import kinematics, se3
from ..runlog import RunLog, pose
from ..servo import controllers, estimation, features
from ..servo.model import ControllerModel, controller_model
from ..servo.planclock import PlanClock
from ..settings.config import RunConfig
from ..shield import ABANDONED, shielded
from .progress import Progress
from .safety import SafetyMonitor


@dataclass
class Trace:
    """Per-iteration samples kept in memory for the metrics (truth where the backend has it)."""

    tag_center_px: list[np.ndarray] = field(default_factory=list)
    camera_position: list[np.ndarray] = field(default_factory=list)
    #: elastic cables only: the true tensions (N) and slack lengths ``max(0, L − l)`` (m) per iteration
    tensions: list[np.ndarray] = field(default_factory=list)
    slack_m: list[np.ndarray] = field(default_factory=list)


#: How the loop ends a run (``LoopResult.status``, metrics.json ``status``).
STATUSES: tuple[str, ...] = ("converged", "timeout", "aborted")


@dataclass
class LoopResult:
    """How the loop ended and what it saw."""

    status: str  # one of STATUSES
    stop_reason: str
    iterations: int
    duration_s: float
    final_error_norm: float
    trace: Trace
    metric_source: str
    goal_camera_position: np.ndarray
    desired_center_px: np.ndarray
    interrupted: bool = False
    clipped_commands: int = 0


class StopRequest:
    """Set by a signal handler, polled by the run loop once per iteration.

    Signals only set it: nothing is raised in the middle of a log write or a
    CAN transfer, and the loop stops at the start of its next period (within
    Δt). A second Ctrl-C raises KeyboardInterrupt at once, for a hung backend.
    """

    def __init__(self) -> None:
        self.reason: str | None = None

    def __bool__(self) -> bool:
        return self.reason is not None


def run_loop(
    run: RunConfig,
    backend: Backend,
    log: RunLog,
    on_step: Callable[[Progress], None] | None = None,
    stop: StopRequest | None = None,
) -> LoopResult:
    """Run one experiment on ``backend``, logging to ``log``. Always leaves the winches stopped.

    Safety (task ``safety`` settings, robot ``workspace``, checked by a
    :class:`~cdprctl.runner.safety.SafetyMonitor`): a missing, stale or rejected
    measurement holds the robot still (zero cable velocity, the plan's
    :class:`~cdprctl.servo.planclock.PlanClock` paused) up to
    ``tag_loss_timeout_s``; a measurement whose features jump more than
    ``max_feature_jump`` is rejected; one whose timestamp has not advanced for
    ``max_measurement_age_s`` is stale; an error norm that stays
    ``divergence_margin`` above its best for ``divergence_time_s`` aborts; so
    does a pose estimate outside the workspace box. ``stop`` (truthy when a
    signal asked for it, see :class:`StopRequest`) is
    polled once per period; ``on_step`` gets each period's
    :class:`~cdprctl.runner.progress.Progress` (a status display). Every abort, exception and interruption ends in
    ``backend.close()`` (zero velocity, drives disabled) with the reason
    recorded.
    """
    task = run.task
    dt = task.dt_s
    model: ControllerModel = controller_model(run.robot, task, run.perturbation, run.seed)
    cables_hat = kinematics.CableGeometry(model.exit_points, model.anchor_points)
    Ad_hat = se3.twist_transform(model.pTc)
    pTc_hat = model.pTc
    cdTo = se3.pose_to_matrix(task.desired_tag_pose_camera)
    s_fin = features.final_features(task.desired_center)
    s_fin_list = s_fin.tolist()
    ctrl = controllers.build(run.controller, task, s_fin)
    threshold, timeout = task.stop.threshold, task.stop.timeout_s
    k_int = run.robot.camera.intrinsics
    desired_center_px = np.array([k_int.fx * s_fin[3] + k_int.cx, k_int.fy * s_fin[4] + k_int.cy])
    estimator = estimation.build(task, model, lambda t, msg: log.log(t, "WARNING", msg))
    read_winches = estimator.uses_winches
    monitor = SafetyMonitor(task.safety, run.robot.workspace, run.robot.tag.id, log, run.robot.cables, cables_hat)
    plan = PlanClock()
    truth_fn = backend.truth
    winches, camera, clock = backend.winches, backend.camera, backend.clock
    hold, no_twist = np.zeros(winches.n_cables), np.zeros(6)
    trace = Trace()
    status, reason = "aborted", "not started"
    interrupted = False
    failure = ""
    k = 0
    t = 0.0
    t0 = 0.0
    err_norm = math.nan
    goal_cam = np.full(3, math.nan)
    last_s: np.ndarray | None = None
    last_out: controllers.ControlOutput | None = None
    last_center = np.full(2, math.nan)

    log.log(
        0.0,
        "INFO",
        f"start: controller={run.controller} perturbation={run.perturbation.name} "
        f"seed={run.seed} adapter={run.adapter}",
    )
    try:
        if stop:  # a signal during setup: do not even enable
            raise Interrupted(stop.reason or "a stop request")
        winches.enable()
        # a hardware clock counts from the backend's creation: the periods start after enabling,
        # and the log keeps that one time base (t0 = 0 in simulation)
        t0 = clock.now()
        while True:
            t = k * dt
            tl = t0 + t
            if stop:
                raise Interrupted(stop.reason or "a stop request")
            # 1. measure (and log the state first: every sample the metrics use is in the log)
            meas = camera.measure()
            truth = truth_fn() if truth_fn is not None else None
            if meas is not None:
                log.tag(
                    tl,
                    stamp=meas.t,
                    tag_id=meas.tag_id,
                    cTo=meas.cTo,
                    center_xy=meas.center_xy,
                    center_px=meas.center_px,
                )
            reading = winches.read() if read_winches else None  # the estimator's, and then the log's
            bTp_hat = estimator.correct(tl, reading, meas)
            if estimator.corrects_hand_eye and (hand_eye := estimator.hand_eye) is not None:
                Ad_hat = se3.twist_transform(hand_eye)
            est_pose = pose(bTp_hat)
            log.estimate(tl, bTp=est_pose)
            if k == 0:
                goal_cam = _log_static_frames(log, tl, pTc_hat, truth, cdTo, goal_cam)
            _log_truth(log, tl, est_pose, truth, trace)
            monitor.check_workspace(est_pose["position"])
            s = L_hat = None
            if meas is not None and monitor.fresh(t, tl, meas):
                s, L_hat = features.servo_features(meas.cTo, cdTo, meas.center_xy)
                s_list = s.tolist()
                if not monitor.plausible(tl, s_list):
                    s = None

            if s is None:  # hold still, pause the plan
                monitor.hold(t, tl)
                if t >= timeout:
                    status, reason = "timeout", f"no convergence within {timeout:g} s (tag not seen)"
                    _log_winches(log, tl, winches, reading)
                    break
                sent = winches.command(hold)
                estimator.hold(dt)
                plan.pause(dt)  # a no-op before the plan started
                if last_out is not None:
                    log.control(
                        tl,
                        s=last_s,
                        s_star=last_out.s_star,
                        error=last_out.error,
                        gain=0.0,
                        camera_velocity_cmd=no_twist,
                        cable_velocity_cmd=sent,
                        tag_center_px=last_center,
                        clipped=False,
                        holding=True,
                    )
            else:
                assert meas is not None and L_hat is not None  # s comes from a measurement, with its L_s
                monitor.accept(t, tl, s_list)
                last_s, last_center = s, meas.center_px
                if truth is None:
                    bTc_hat = bTp_hat.dot(pTc_hat)
                    trace.tag_center_px.append(meas.center_px)
                    trace.camera_position.append(bTc_hat[:3, 3])
                if not plan.started:
                    ctrl.start(s)
                    plan.start(t)
                    if truth is None:
                        goal_cam = _goal_camera_position(bTc_hat, meas.cTo, cdTo)
                t_plan = plan.plan_time(t)
                err_norm = math.dist(s_list, s_fin_list)
                if ctrl.finished(t_plan, err_norm, threshold):
                    status, reason = "converged", f"||s - s*_fin|| = {err_norm:.3g} < {threshold:g}"
                    _log_winches(log, tl, winches, reading)
                    break
                if t >= timeout:
                    status, reason = "timeout", f"no convergence within {timeout:g} s (||s - s*_fin|| = {err_norm:.3g})"
                    _log_winches(log, tl, winches, reading)
                    break
                monitor.check_progress(t, err_norm)

                # 2. control
                out = last_out = ctrl.step(t_plan, s, L_hat)
                A_hat = cables_hat.jacobian(bTp_hat)
                # ndarray.dot, not @: half the call cost on arrays this small, and it releases the GIL around
                # BLAS, so a backend's CAN threads run during the step (hil: p99 period jitter 0.7–2.6 ms
                # over six runs, against 1.6–3.0 ms and three missed periods with np.matmul)
                twist_hat = Ad_hat.dot(out.camera_velocity)
                # 3. command: l̇ = Â Â_d v_c (eq. 17 / 20)
                sent = winches.command(A_hat.dot(twist_hat))
                clipping = monitor.note_clipping(tl, winches.last_clipped)
                # 4. log
                log.control(
                    tl,
                    s=s,
                    s_star=out.s_star,
                    error=out.error,
                    gain=out.gain,
                    camera_velocity_cmd=out.camera_velocity,
                    cable_velocity_cmd=sent,
                    tag_center_px=meas.center_px,
                    clipped=clipping,
                )
            held = s is None
            if on_step is not None:
                on_step(
                    Progress(
                        k,
                        t,
                        err_norm,
                        sent,
                        winches.max_speed,
                        gain=0.0 if held else out.gain,
                        clipped=not held and bool(winches.last_clipped),
                        holding=held,
                        fault=winches.fault,
                    )
                )
            # 5. what the next period needs and the log, off the time-critical part
            if not held:
                # eq. 33 with the twist actually sent: Â⁺ l̇ = Â_d v_c scaled as the command was
                estimator.update(twist_hat * winches.last_scale if clipping else twist_hat, dt)
            # the winches' reading: after the command went out, unless the estimator read them this period
            monitor.check_tensions(t, _log_winches(log, tl, winches, reading), truth, bTp_hat)
            # 6. wait
            k += 1
            log.tick()
            clock.wait_until(t0 + k * dt)
    except (Exception, KeyboardInterrupt, Interrupted) as exc:  # noqa: BLE001 - a safe stop with its reason
        status = "aborted"
        reason, interrupted, failure = ended_by(exc)
    with shielded():  # the stop sequence and its record complete whatever the next two signals
        close_error = close_backend(backend, log, t0 + t)  # first: on hardware every millisecond counts
        if failure:
            log.log(t0 + t, "ERROR", reason + "\n" + failure)
        if close_error:
            reason += f"; {close_error}"
        log.log(t0 + t, "INFO" if status == "converged" else "WARNING", f"stop: {status}: {reason}")
    source = "truth" if truth_fn is not None else "measured"
    return LoopResult(
        status, reason, k, t, err_norm, trace, source, goal_cam, desired_center_px, interrupted, winches.clipped_count
    )


def _log_winches(log: RunLog, tl: float, winches: Any, reading: WinchState | None) -> WinchState:
    """Log the period's winch reading (``/cdpr/winches``): the one the estimator took, else one taken now."""
    reading = winches.read() if reading is None else reading
    log.winches(tl, stamp=reading.t, lengths=reading.lengths, velocities=reading.velocities, tensions=reading.tensions)
    return reading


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
        true_pose = pose(truth.bTp)
        cam_pos = truth.bTc[:3, 3].copy()  # contiguous: logged and kept for the metrics
        log.truth(
            tl,
            bTp=true_pose,
            camera_position_base=cam_pos,
            tag_center_px=truth.tag_center_px,
            cable_lengths=truth.cable_lengths,
            tensions=truth.tensions,
            free_lengths=truth.free_lengths,
            twist=truth.twist,
        )
        if truth.tensions is not None and truth.free_lengths is not None:
            trace.tensions.append(truth.tensions)
            trace.slack_m.append(np.maximum(truth.free_lengths - truth.cable_lengths, 0.0))
        log.transforms(tl, [("base", "platform", true_pose), ("base", "platform_estimate", est_pose)])
        trace.tag_center_px.append(truth.tag_center_px)
        trace.camera_position.append(cam_pos)
    else:
        log.transforms(tl, [("base", "platform_estimate", est_pose)])


def _goal_camera_position(bTc_hat: np.ndarray, cTo: np.ndarray, cdTo: np.ndarray) -> np.ndarray:
    """Without ground truth, the goal ``bTc* = bTo·(c*To)⁻¹`` from the first measurement and the estimate."""
    return (bTc_hat @ cTo @ se3.inverse(cdTo))[:3, 3]


def ended_by(exc: BaseException) -> tuple[str, bool, str]:
    """Why a loop ended early: ``(reason, interrupted by the operator, traceback)`` for the exception that ended it.

    A safety stop and an interruption (Ctrl-C, a signal) are expected ends
    with no traceback; any other exception is a failure whose traceback goes
    to ``/log``.
    """
    if isinstance(exc, SafetyStop):
        return f"safety stop: {exc.reason}", False, ""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted by the operator (SIGINT)", True, ""
    if isinstance(exc, Interrupted):
        return f"interrupted by {exc.signal_name}", True, ""
    return f"error: {type(exc).__name__}: {exc}", False, traceback.format_exc()


def close_backend(backend: Backend, log: RunLog | None, t: float) -> str:
    """Stop and release the backend; returns what went wrong doing so ('' if nothing).

    The close is shielded (:mod:`cdprctl.shield`): only a third signal cuts
    it short, and the message returned then says the stop was abandoned.
    """
    try:
        with shielded():
            backend.close()
    except BaseException as exc:  # noqa: BLE001 - recorded, and the log still gets finished
        abandoned = isinstance(exc, KeyboardInterrupt) and str(exc).startswith(ABANDONED)
        msg = str(exc) if abandoned else f"backend close failed: {type(exc).__name__}: {exc}"
        if log is not None:
            log.log(t, "ERROR", msg)
        return msg
    return ""
