"""The run loop every backend goes through (:func:`run_loop`), and the safe end shared with the move loop.

A run is a :class:`~cdprctl.runner.period.PeriodDriver` (send, sense,
estimate, control, log, wait; the overrun policy) driving a
:class:`~cdprctl.runner.servo_period.ServoPeriod` (what one period of
visual servoing does). Any :class:`~cdprctl.errors.SafetyStop`, exception
or Ctrl-C ends in a safe stop of the winches before the loop returns
(:func:`close_backend`, the reason from :func:`ended_by`).
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..adapter import Backend
from ..errors import Interrupted, SafetyStop
from ..runlog import RunLog
from ..settings.config import RunConfig
from ..shield import ABANDONED, shielded
from .period import PeriodDriver
from .progress import Progress
from .servo_period import ServoPeriod, Trace

__all__ = ["STATUSES", "LoopResult", "StopRequest", "Trace", "close_backend", "ended_by", "run_loop"]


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
    #: the driver's overrun figures: ``late_periods``, ``skipped_periods``, ``max_lateness_ms``
    overruns: dict[str, Any] = field(default_factory=dict)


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

    The periods are :class:`~cdprctl.runner.servo_period.ServoPeriod`'s,
    driven by a :class:`~cdprctl.runner.period.PeriodDriver` (late periods
    counted in ``LoopResult.overruns``). Safety (task ``safety`` settings,
    robot ``workspace``, checked by a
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
    body = ServoPeriod(run, backend, log)
    driver = PeriodDriver(backend, run.task.dt_s, body, log=log, stop=stop, on_step=on_step)
    interrupted = False
    failure = ""
    log.log(
        0.0,
        "INFO",
        f"start: controller={run.controller} perturbation={run.perturbation.name} "
        f"seed={run.seed} adapter={run.adapter}",
    )
    try:
        driver.run()
        status, reason = body.status, body.reason
    except (Exception, KeyboardInterrupt, Interrupted) as exc:  # noqa: BLE001 - a safe stop with its reason
        status = "aborted"
        reason, interrupted, failure = ended_by(exc)
    t_end = driver.t0 + driver.t
    with shielded():  # the stop sequence and its record complete whatever the next two signals
        close_error = close_backend(backend, log, t_end)  # first: on hardware every millisecond counts
        if failure:
            log.log(t_end, "ERROR", reason + "\n" + failure)
        if close_error:
            reason += f"; {close_error}"
        log.log(t_end, "INFO" if status == "converged" else "WARNING", f"stop: {status}: {reason}")
    source = "truth" if backend.truth is not None else "measured"
    return LoopResult(
        status,
        reason,
        driver.iterations,
        driver.t,
        body.err_norm,
        body.trace,
        source,
        body.goal_cam,
        body.desired_center_px,
        interrupted,
        backend.winches.clipped_count,
        driver.overruns.figures(),
    )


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
