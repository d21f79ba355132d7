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
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..adapter import Backend
from ..errors import Interrupted, SafetyStop
from ..geometry import se3
from ..runlog import RunLog, pose
from ..settings.profiles import MotionLimits
from .loop import StopRequest, close_backend, ended_by
from .moves import MovePlan
from .progress import Progress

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


def camera_pose(backend: Backend, bTo: np.ndarray, pTc: np.ndarray) -> np.ndarray | None:
    """The platform pose the camera sees, ``bTo · (cTo)⁻¹ · (pTc)⁻¹``, or None when the tag is not detected."""
    meas = backend.camera.measure()
    if meas is None:
        return None
    return bTo @ se3.inverse(meas.cTo) @ se3.inverse(pTc)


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

    With ``bTo`` and ``pTc`` the pose the camera sees after the stop is in
    the result (``camera_bTp``).
    """
    winches, camera, clock, dt = backend.winches, backend.camera, backend.clock, plan.dt
    targets = plan.lengths
    n = len(targets) - 1
    feedforward = plan.velocities.tolist()
    gain, tol = limits.gain_per_s, limits.tolerance_m
    settle_periods = math.ceil(limits.settle_timeout_s / dt) if plan.settle else 0
    max_err = limits.max_tracking_error_m
    zero = np.zeros(winches.n_cables)
    status, reason, interrupted, failure = "aborted", "not started", False, ""
    k, t0, err, peak_cmd, peak_err = 0, 0.0, math.nan, 0.0, 0.0
    motion = log.add_channel(MOTION_TOPIC, "cdprctl.Motion", MOTION_SCHEMA) if log is not None else None

    def note(level: str, text: str) -> None:
        if log is not None:
            log.log(t0 + k * dt, level, text)

    note("INFO", f"start: {plan.kind}, {n} periods of {dt:g} s, peak cable speed {plan.peak_speed_m_s:.4g} m/s")
    try:
        if stop:
            raise Interrupted(stop.reason or "a signal")
        winches.enable()
        t0 = clock.now()
        while True:
            if stop:
                raise Interrupted(stop.reason or "a signal")
            i = min(k, n)
            tl = t0 + k * dt
            if log is not None:  # the sensors first, as the run loop logs them: what a calibration reads
                meas = camera.measure()
                if meas is not None:
                    log.tag(
                        tl,
                        stamp=meas.t,
                        tag_id=meas.tag_id,
                        cTo=meas.cTo,
                        center_xy=meas.center_xy,
                        center_px=meas.center_px,
                    )
                reading = winches.read()
                log.winches(
                    tl,
                    stamp=reading.t,
                    lengths=reading.lengths,
                    velocities=reading.velocities,
                    tensions=reading.tensions,
                )
                truth = backend.truth() if backend.truth is not None else None
                if truth is not None:
                    log.truth(
                        tl,
                        bTp=pose(truth.bTp),
                        camera_position_base=truth.bTc[:3, 3].copy(),
                        tag_center_px=truth.tag_center_px,
                        cable_lengths=truth.cable_lengths,
                        tensions=truth.tensions,
                        free_lengths=truth.free_lengths,
                    )
            else:
                reading = winches.read()
            lengths = reading.lengths
            error = targets[i] - lengths
            err = float(np.abs(error).max())
            peak_err = max(peak_err, err)
            if err > max_err:
                raise SafetyStop(
                    f"cable {int(np.argmax(np.abs(error))) + 1} is {err * 1000:.1f} mm from its planned "
                    f"length (limit {max_err * 1000:g} mm, motion.max_tracking_error_m)"
                )
            if k >= n:
                if not plan.settle or err <= tol:
                    status, reason = (
                        "done",
                        (
                            f"every cable within {tol * 1000:g} mm of its final length"
                            if plan.settle
                            else ("jog complete" if plan.kind.startswith("jog") else f"{plan.kind} complete")
                        ),
                    )
                    break
                if k >= n + settle_periods:
                    status, reason = (
                        "timeout",
                        (
                            f"cables not within {tol * 1000:g} mm of their final lengths "
                            f"{limits.settle_timeout_s:g} s after the plan (largest error "
                            f"{err * 1000:.3f} mm)"
                        ),
                    )
                    break
            cmd = (np.asarray(feedforward[k]) if k < n else zero) + gain * error
            sent = winches.command(cmd)
            peak_cmd = max(peak_cmd, float(np.abs(sent).max()))
            if motion is not None and log is not None:
                motion.publish(
                    tl,
                    {
                        "t": tl,
                        "planned_lengths": targets[i],
                        "lengths": lengths,
                        "cable_velocity_cmd": sent,
                        "tracking_error_m": err,
                        "clipped": bool(winches.last_clipped),
                    },
                )
                log.estimate(tl, bTp=pose(plan.poses[i]))
                log.tick()
            if on_step is not None:
                on_step(
                    Progress(
                        k,
                        k * dt,
                        err,
                        sent,
                        winches.max_speed,
                        clipped=bool(winches.last_clipped),
                        fault=winches.fault,
                        error_unit="m",
                    )
                )
            k += 1
            clock.wait_until(t0 + k * dt)
    except (Exception, KeyboardInterrupt, Interrupted) as exc:  # noqa: BLE001 - a safe stop with its reason
        status = "aborted"
        reason, interrupted, failure = ended_by(exc)
    t_end = t0 + k * dt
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
        status, reason, k, k * dt, peak_cmd, peak_err, err, winches.clipped_count, interrupted, seen, truth_pose
    )


def _stop_winches(winches: Any) -> str:
    try:
        winches.stop()
    except BaseException as exc:  # noqa: BLE001 - the backend's close still runs and reports
        return f"winch stop failed: {type(exc).__name__}: {exc}"
    return ""
