"""Running a :class:`~cdprctl.runner.moves.MovePlan` on a backend: cable-length tracking with the run's safe stop.

Each control period: with a log, take the camera's tag measurement (logged
on ``/camera/tag`` when the tag is seen, every period, moving or still: the
calibration pairs each with the encoder lengths at its exposure time), read
the cable lengths (logged on ``/cdpr/winches``) and the simulator's truth;
stop if a cable is further than ``motion.max_tracking_error_m`` from its
planned length, command the plan's velocity for the period plus
``gain_per_s`` times the length error (``l̇ = (l[k+1] − l[k]) / Δt +
K (l[k] − l_read)``), log, wait. A goto then
holds its last lengths until every cable is within ``tolerance_m`` (status
``done``) or ``settle_timeout_s`` passes (``timeout``). Exactly as the run
loop (:func:`cdprctl.runner.loop.run_loop`): the winches' own checks (fault
flags, limits, clipping) apply to every command, and any
:class:`~cdprctl.errors.SafetyStop`, exception, signal or Ctrl-C ends in
the winches' safe stop (zero velocity, drives disabled) with the reason
recorded; the backend is closed on every path.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..adapter import Backend
from ..errors import Interrupted, SafetyStop
from ..geometry import se3
from ..runlog import RunLog, pose
from ..settings.profiles import MotionLimits
from ..shield import ABANDONED, shielded
from .loop import StopRequest, close_backend, ended_by
from .moves import MovePlan
from .period import Period, PeriodDriver
from .progress import Progress
from .sensor_log import log_tag, log_truth, log_winches

#: How a move ends (``MoveResult.status``).
MOVE_STATUSES: tuple[str, ...] = ("done", "timeout", "aborted")

MOTION_TOPIC = "/cdpr/motion"
MOTION_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Motion",
    "description": "One control period of an operator move (hw goto, hw jog)",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "Seconds since the move's start"},
        "planned_lengths": {"type": "array", "items": {"type": "number"}, "description": "m"},
        "lengths": {"type": "array", "items": {"type": "number"}, "description": "read from the winches, m"},
        "cable_velocity_cmd": {"type": "array", "items": {"type": "number"}, "description": "sent, m/s"},
        "tracking_error_m": {"type": "number", "description": "largest |planned - read| length"},
        "clipped": {"type": "boolean", "description": "the command was scaled to the speed limit"},
    },
    "required": ["t", "planned_lengths", "lengths", "cable_velocity_cmd", "tracking_error_m", "clipped"],
}


@dataclass
class MoveResult:
    """How a move ended, what it commanded and where the platform is afterwards."""

    status: str  #: one of MOVE_STATUSES
    stop_reason: str
    iterations: int
    duration_s: float
    max_command_m_s: float
    max_tracking_error_m: float
    final_tracking_error_m: float
    clipped_commands: int
    interrupted: bool
    camera_bTp: np.ndarray | None = None  #: the platform pose from the last tag measurement, if the tag was seen
    truth_bTp: np.ndarray | None = None  #: the true pose (simulated backends)
    epoch_ns: int = 0  #: the log's time 0 as Unix ns, when the backend's clock is the wall clock
    #: the driver's overrun figures: ``late_periods``, ``skipped_periods``, ``max_lateness_ms``
    overruns: dict[str, Any] = field(default_factory=dict)


def camera_pose(backend: Backend, bTo: np.ndarray, pTc: np.ndarray) -> np.ndarray | None:
    """The platform pose the camera sees, ``bTo · (cTo)⁻¹ · (pTc)⁻¹``, or None when the tag is not detected."""
    meas = backend.camera.measure()
    if meas is None:
        return None
    return bTo @ se3.inverse(meas.cTo) @ se3.inverse(pTc)


class MovePeriod:
    """What one period of a move does, phase by phase (module doc); ``status`` and ``reason`` say how it ended.

    sense: the tag (logged when seen), the winches and the truth (logged
    with a log); estimate: the tracking error against the plan, a safety
    stop beyond ``max_tracking_error_m``; control: the end tests (plan done,
    settled, settle timeout), else the command; log: ``/cdpr/motion`` and
    the plan's pose on ``/cdpr/estimate``. With a backend that sends a
    command one period later (``latency_periods``), the feedforward is the
    plan's velocity of the period the command will be sent in.
    """

    def __init__(self, backend: Backend, plan: MovePlan, limits: MotionLimits, log: RunLog | None):
        self.backend, self.plan, self.rlog = backend, plan, log
        self.winches, self.camera = backend.winches, backend.camera
        self.dt = plan.dt
        self.targets = plan.lengths
        self.n = len(self.targets) - 1
        self.feedforward = plan.velocities  # rows are the periods' feed-forward (views, no copy)
        self.latency = self.winches.latency_periods
        self.limits = limits
        self.gain, self.tol = limits.gain_per_s, limits.tolerance_m
        self.settle_periods = math.ceil(limits.settle_timeout_s / self.dt) if plan.settle else 0
        self.max_err = limits.max_tracking_error_m
        self.zero = np.zeros(self.winches.n_cables)
        self.status, self.reason = "aborted", "not started"
        self.err, self.peak_cmd, self.peak_err = math.nan, 0.0, 0.0
        self.motion = log.add_channel(MOTION_TOPIC, "cdprctl.Motion", MOTION_SCHEMA) if log is not None else None
        self.i = 0
        self.lengths = self.zero
        self.error = self.zero
        self.sent = self.zero

    def sense(self, p: Period) -> None:
        """With a log, the sensors as the run loop logs them (what a calibration reads); the cable lengths."""
        log, tl = self.rlog, p.tl
        if log is not None:
            meas = self.camera.measure()
            if meas is not None:
                log_tag(log, tl, meas)
            reading = log_winches(log, tl, self.winches)
            truth_fn = self.backend.truth
            truth = truth_fn() if truth_fn is not None else None
            if truth is not None:  # with the dynamic plant's twist, as the servo period logs it
                log_truth(log, tl, truth)
        else:
            reading = self.winches.read()
        self.lengths = reading.lengths

    def estimate(self, p: Period) -> None:
        """The tracking error against the plan; a safety stop when a cable is too far from it."""
        self.i = min(p.k, self.n)
        error = self.error = self.targets[self.i] - self.lengths
        err = self.err = float(np.abs(error).max())
        self.peak_err = max(self.peak_err, err)
        if err > self.max_err:
            raise SafetyStop(
                f"cable {int(np.argmax(np.abs(error))) + 1} is {err * 1000:.1f} mm from its planned "
                f"length (limit {self.max_err * 1000:g} mm, motion.max_tracking_error_m)"
            )

    def control(self, p: Period) -> bool:
        """Done (plan over, settled), timed out, or ``l̇ = feedforward + K (l_planned − l_read)`` commanded."""
        k, n, plan, tol, err = p.k, self.n, self.plan, self.tol, self.err
        if k >= n:
            if not plan.settle or err <= tol:
                self.status = "done"
                if plan.settle:
                    self.reason = f"every cable within {tol * 1000:g} mm of its final length"
                else:
                    self.reason = "jog complete" if plan.kind.startswith("jog") else f"{plan.kind} complete"
                return True
            if k >= n + self.settle_periods:
                self.status, self.reason = (
                    "timeout",
                    (
                        f"cables not within {tol * 1000:g} mm of their final lengths "
                        f"{self.limits.settle_timeout_s:g} s after the plan (largest error "
                        f"{err * 1000:.3f} mm)"
                    ),
                )
                return True
        j = k + self.latency  # the period the command is sent in
        ff = self.feedforward[j] if j < n else self.zero
        self.sent = self.winches.command(ff + self.gain * self.error)
        self.peak_cmd = max(self.peak_cmd, float(np.abs(self.sent).max()))
        return False

    def log(self, p: Period, done: bool) -> None:
        """``/cdpr/motion`` and the plan's pose (``/cdpr/estimate``) of a commanded period."""
        log, motion, tl = self.rlog, self.motion, p.tl
        if done or motion is None or log is None:
            return
        motion.publish(
            tl,
            {
                "t": tl,
                "planned_lengths": self.targets[self.i],
                "lengths": self.lengths,
                "cable_velocity_cmd": self.sent,
                "tracking_error_m": self.err,
                "clipped": bool(self.winches.last_clipped),
            },
        )
        log.estimate(tl, bTp=pose(self.plan.poses[self.i]))

    def progress(self, p: Period) -> Progress:
        """The period for a status display (the error in m)."""
        winches = self.winches
        return Progress(
            p.k,
            p.t,
            self.err,
            self.sent,
            winches.max_speed,
            clipped=bool(winches.last_clipped),
            fault=winches.fault,
            error_unit="m",
        )

    def skipped(self, n: int, dt: float) -> None:
        """Nothing to catch up: the plan's index follows the period grid and the feedback the lengths."""


def execute_move(
    backend: Backend,
    plan: MovePlan,
    limits: MotionLimits,
    *,
    log: RunLog | None = None,
    stop: StopRequest | None = None,
    on_step: Callable[[Progress], None] | None = None,
    bTo: np.ndarray | None = None,
    pTc: np.ndarray | None = None,
) -> MoveResult:
    """Run ``plan`` on ``backend`` (module doc); always leaves the winches stopped and the backend closed.

    The periods are :class:`MovePeriod`'s, driven by a
    :class:`~cdprctl.runner.period.PeriodDriver`. With ``bTo`` and ``pTc``
    the pose the camera sees after the stop is in the result
    (``camera_bTp``).
    """
    winches, dt = backend.winches, plan.dt
    body = MovePeriod(backend, plan, limits, log)
    driver = PeriodDriver(backend, dt, body, log=log, stop=stop, on_step=on_step)
    status, reason, interrupted, failure = "aborted", "not started", False, ""
    n = body.n

    def note(level: str, text: str) -> None:
        if log is not None:
            log.log(driver.t0 + driver.k * dt, level, text)

    note("INFO", f"start: {plan.kind}, {n} periods of {dt:g} s, peak cable speed {plan.peak_speed_m_s:.4g} m/s")
    try:
        driver.run()
        status, reason = body.status, body.reason
    except (Exception, KeyboardInterrupt, Interrupted) as exc:  # noqa: BLE001 - a safe stop with its reason
        status = "aborted"
        reason, interrupted, failure = ended_by(exc)
    k = driver.k
    t_end = driver.t0 + k * dt
    with shielded():  # the stop sequence and its record complete whatever the next two signals
        stop_error = _stop_winches(winches)  # first: on hardware every millisecond counts
        seen = truth_pose = None
        try:
            if bTo is not None and pTc is not None and not stop_error:
                seen = camera_pose(backend, bTo, pTc)
            if backend.truth is not None:
                truth_pose = backend.truth().bTp.copy()
        except Exception as exc:  # noqa: BLE001 - the pose after the stop is information, not part of the stop
            note("WARNING", f"no pose after the stop: {type(exc).__name__}: {exc}")
        close_error = close_backend(backend, log, t_end)
        if failure:
            note("ERROR", reason + "\n" + failure)
        for extra in (stop_error, close_error):
            if extra:
                reason += f"; {extra}"
        note("INFO" if status == "done" else "WARNING", f"stop: {status}: {reason}")
    return MoveResult(
        status,
        reason,
        driver.iterations,
        k * dt,
        body.peak_cmd,
        body.peak_err,
        body.err,
        winches.clipped_count,
        interrupted,
        seen,
        truth_pose,
        overruns=driver.overruns.figures(),
    )


def _stop_winches(winches: Any) -> str:
    try:
        with shielded():
            winches.stop()
    except BaseException as exc:  # noqa: BLE001 - the backend's close still runs and reports
        if isinstance(exc, KeyboardInterrupt) and str(exc).startswith(ABANDONED):
            return str(exc)
        return f"winch stop failed: {type(exc).__name__}: {exc}"
    return ""
