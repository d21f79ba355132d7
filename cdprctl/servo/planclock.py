"""The tracking plan's clock: time since the plan started, paused while the robot holds still."""

from __future__ import annotations


class PlanClock:
    """``t_plan = t − t_start − held``: the plan starts at the first valid measurement and waits during holds.

    Holding still (no valid measurement) must not let the reference run away
    from a robot that does not move: every held period after the start is
    subtracted.
    """

    def __init__(self) -> None:
        self.t_start: float | None = None
        self.held = 0.0

    @property
    def started(self) -> bool:
        """True once :meth:`start` was called."""
        return self.t_start is not None

    def start(self, t: float) -> None:
        """The plan begins at loop time ``t``."""
        self.t_start = t

    def pause(self, dt: float) -> None:
        """One period of ``dt`` spent holding still (ignored before the start)."""
        if self.t_start is not None:
            self.held += dt

    def plan_time(self, t: float) -> float:
        """Plan time at loop time ``t`` (call after :meth:`start`)."""
        assert self.t_start is not None
        return t - self.t_start - self.held
