"""The one period driver of runs, operator moves and excitations: :class:`PeriodDriver`.

Each control period ``k`` (run time ``t = k·Δt`` after the first period)
goes through the same phases, in this order:

1. **send** — :meth:`~cdprctl.adapter.Winches.start_period`: a backend that
   latches its commands sends the one computed in the previous period now,
   at the period's start (the CAN backends: RPDOs, then SYNC). That is a
   fixed one-period latency between a command and its effect; a backend
   that applies a command at once (the simulation) sends nothing here.
2. **sense** — the body reads the camera, the winches, the truth;
3. **estimate** — the body's estimate of where the robot is;
4. **control** — the body's command (:meth:`~cdprctl.adapter.Winches.command`),
   or the end of the run;
5. **log** — the body's records of the period;
6. **report** — ``on_step`` with the body's :class:`~.progress.Progress`,
   then the log's tick (its hooks: the CAN frames; a flush on wall time);
7. **wait** — until the next period's start.

What a period does is its body's (:class:`PeriodBody`): the servo run's
(:mod:`.servo_period`) and the move's (:class:`.motion.MovePeriod`). The driver owns
the time grid and the overrun policy (:class:`Overruns`): a period whose
work ends after the next period's start is *late*; the driver then skips to
the next period boundary still ahead — a whole number of periods is
skipped, never two sends back to back; a period that begins more than
:data:`LATE_START_FRACTION` of a period after its boundary (the wait
overslept) is skipped the same way, so two sends are never closer than half
a period — counts it (``late_periods``,
``skipped_periods``, ``max_lateness_ms``), and writes a ``/log`` WARNING,
at most one a second of run time (with the number of late periods not
reported since). :data:`MAX_LATE_IN_A_ROW` late periods in a row mean the
machine cannot hold Δt: a safety stop with the figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from ..adapter import Backend
from ..errors import Interrupted, SafetyStop
from .progress import Progress

#: Late periods in a row after which the run stops: the machine does not hold the period.
MAX_LATE_IN_A_ROW = 10
#: A period that begins later than this fraction of a period after its boundary (a machine that stalled
#: during the wait) is skipped too: two sends are never closer than half a period.
LATE_START_FRACTION = 0.5
#: Shortest run time between two overrun WARNINGs in ``/log`` (s); the ones between are counted.
LATE_NOTE_INTERVAL_S = 1.0


@dataclass
class Period:
    """One control period: its index on the Δt grid, its run time and its log time."""

    k: int  #: index on the grid (skipped periods count)
    t: float  #: ``k·Δt``: seconds since the first period
    tl: float  #: the log's time of the period's start (``t0 + t``: the backend clock's time base)


class PeriodBody(Protocol):
    """What one kind of loop does in each phase of a period (the driver calls them in this order)."""

    def sense(self, p: Period) -> None:
        """Read the sensors (and log what they said)."""

    def estimate(self, p: Period) -> None:
        """Estimate the robot's state from what was sensed; may raise SafetyStop."""

    def control(self, p: Period) -> bool:
        """Command the winches for this period; True when the loop is over (nothing commanded)."""

    def log(self, p: Period, done: bool) -> None:
        """Write the period's records (``done``: the period that ended the loop)."""

    def progress(self, p: Period) -> Progress:
        """The period's figures for a status display."""

    def skipped(self, n: int, dt: float) -> None:
        """``n`` periods were skipped after a late one (the last command held for ``n·dt`` more)."""


class Overruns:
    """Counts late periods and their lateness, writes rate-limited WARNINGs, stops after too many in a row."""

    def __init__(self, dt: float, note: Callable[[float, str, str], None] | None):
        self.dt = dt
        self.note = note
        self.late_periods = 0
        self.skipped_periods = 0
        self.max_lateness_s = 0.0
        self.in_a_row = 0
        self._noted_at = -math.inf
        self._unnoted = 0

    def on_time(self) -> None:
        """The period ended before the next one's start."""
        self.in_a_row = 0

    def late(self, p: Period, lateness_s: float, *, start: bool = False) -> int:
        """Period ``p`` ended ``lateness_s`` after the next period's start (``start``: began that late);
        returns how many periods to skip to reach the next boundary ahead."""
        skip = int(lateness_s // self.dt) + 1
        self.late_periods += 1
        self.skipped_periods += skip
        self.max_lateness_s = max(self.max_lateness_s, lateness_s)
        self.in_a_row += 1
        if self.note is not None and p.t - self._noted_at >= LATE_NOTE_INTERVAL_S:
            since = f"; {self._unnoted} more late since the last note" if self._unnoted else ""
            what = (
                f"started {lateness_s * 1000:.1f} ms late, more than {LATE_START_FRACTION:g} of a period"
                if start
                else f"ended {lateness_s * 1000:.1f} ms after the next period's start"
            )
            self.note(
                p.tl,
                "WARNING",
                f"period {p.k} late: {what}; skipped {skip} period{'s' if skip > 1 else ''} to the next "
                f"boundary{since}",
            )
            self._noted_at, self._unnoted = p.t, 0
        else:
            self._unnoted += 1
        if self.in_a_row >= MAX_LATE_IN_A_ROW:
            raise SafetyStop(
                f"the control loop cannot hold its period of {self.dt * 1000:g} ms: {self.in_a_row} late periods "
                f"in a row ({self.late_periods} late in all, the latest {lateness_s * 1000:.1f} ms, "
                f"at most {self.max_lateness_s * 1000:.1f} ms)"
            )
        return skip

    def figures(self) -> dict[str, Any]:
        """``late_periods``, ``skipped_periods`` and ``max_lateness_ms``, for metrics.json and move.json."""
        return {
            "late_periods": self.late_periods,
            "skipped_periods": self.skipped_periods,
            "max_lateness_ms": round(self.max_lateness_s * 1000, 3),
        }


class PeriodDriver:
    """Runs a :class:`PeriodBody` on a backend, period after period (module doc), until the body is done.

    :meth:`run` enables the winches and returns when the body says it is
    done; a stop request, a safety stop or any exception is raised to the
    caller, which makes the safe stop. ``k`` is then the index of the next
    period (the periods begun, skipped ones included) and ``t`` the run time
    of the last one begun; ``t0`` the clock's time at the first period.
    """

    def __init__(
        self,
        backend: Backend,
        dt: float,
        body: PeriodBody,
        *,
        log: Any = None,
        stop: Any = None,
        on_step: Callable[[Progress], None] | None = None,
    ):
        self.backend, self.dt, self.body = backend, dt, body
        self.log, self.stop, self.on_step = log, stop, on_step
        self.k = 0
        self.t = 0.0
        self.t0 = 0.0
        note = log.log if log is not None else None
        self.overruns = Overruns(dt, note)

    @property
    def iterations(self) -> int:
        """Periods begun before the current one, skipped ones not counted."""
        return self.k - self.overruns.skipped_periods

    def run(self) -> None:
        """Enable the winches, then run periods until the body is done (raises what ended it otherwise)."""
        stop, body, dt = self.stop, self.body, self.dt
        winches, clock = self.backend.winches, self.backend.clock
        if stop:  # a signal during setup: do not even enable
            raise Interrupted(stop.reason or "a stop request")
        winches.enable()
        # a hardware clock counts from the backend's creation: the periods start after enabling,
        # and the log keeps that one time base (t0 = 0 in simulation)
        t0 = self.t0 = clock.now()
        tick = self.log.tick if self.log is not None else None
        on_step = self.on_step
        while True:
            t = self.t = self.k * dt
            p = Period(self.k, t, t0 + t)
            if stop:
                raise Interrupted(stop.reason or "a stop request")
            winches.start_period()  # 1. send: the previous period's command, where the backend latches it
            body.sense(p)  # 2.
            body.estimate(p)  # 3.
            done = body.control(p)  # 4.
            body.log(p, done)  # 5.
            if done:
                return
            if on_step is not None:  # 6. before the log's tick, which may write to disk
                on_step(body.progress(p))
            if tick is not None:
                tick()
            # 7. wait for the next period's start; a late period skips to the next boundary ahead
            self.k += 1
            lateness = clock.lag(t0 + self.k * dt)
            if lateness > 0.0:
                self._skip(self.overruns.late(p, lateness))
            else:
                self.overruns.on_time()
            while True:
                clock.wait_until(t0 + self.k * dt)
                started = clock.lag(t0 + self.k * dt)  # how late the wait returned
                if started <= LATE_START_FRACTION * dt:
                    break
                k = self.k
                self._skip(self.overruns.late(Period(k, k * dt, t0 + k * dt), started, start=True))

    def _skip(self, n: int) -> None:
        self.k += n
        self.body.skipped(n, self.dt)
