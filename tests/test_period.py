"""The period driver (cdprctl/runner/period.py) on a fake clock: phase order, late periods, the skip policy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cdprctl.adapter import Backend, Camera, Clock, WallClock, Winches, WinchState
from cdprctl.errors import Interrupted, SafetyStop
from cdprctl.runlog import read_messages
from cdprctl.runner import experiment
from cdprctl.runner.loop import StopRequest
from cdprctl.runner.period import LATE_NOTE_INTERVAL_S, MAX_LATE_IN_A_ROW, Period, PeriodDriver
from cdprctl.runner.progress import Progress
from cdprctl.settings import config

DT = 0.05


class FakeClock(Clock):
    """Wall time that passes only when told: ``work(s)`` is time spent in a phase; waiting jumps ahead."""

    def __init__(self, events: list[tuple[str, float]], start: float = 1.0):
        self.t = start
        self.events = events
        self.oversleep: dict[int, float] = {}  #: by period index: how late the wait for its start returns
        self.t0: float | None = None

    def now(self) -> float:
        return self.t

    def work(self, s: float) -> None:
        self.t += s

    def wait_until(self, t: float) -> None:
        self.events.append(("wait", t))
        k = round((t - (self.t0 or 0.0)) / DT)
        self.t = max(self.t, t) + self.oversleep.get(k, 0.0)


class FakeWinches(Winches):
    """Records each period's send (``start_period``) with the clock's time: the SYNC instants."""

    def __init__(self, clock: FakeClock, events: list[tuple[str, float]]):
        super().__init__(1.0, 2)
        self.clock, self.events = clock, events
        self.sends: list[float] = []

    def start_period(self) -> None:
        self.sends.append(self.clock.now())
        self.events.append(("send", self.clock.now()))

    def _enable(self) -> None:
        pass

    def _send(self, cable_velocities: np.ndarray) -> None:
        pass

    def _read(self) -> WinchState:
        return WinchState(self.clock.now(), np.zeros(2), np.zeros(2))

    def _disable(self) -> None:
        pass


class NoCamera(Camera):
    def _measure(self):
        return None


class Body:
    """Records its phases; ``cost[k]`` is the time period k's control phase takes; done after ``periods``."""

    def __init__(self, clock: FakeClock, winches: FakeWinches, events, periods: int, cost: dict[int, float]):
        self.clock, self.winches, self.events, self.periods, self.cost = clock, winches, events, periods, cost
        self.skips: list[tuple[int, float]] = []
        self.seen: list[int] = []

    def sense(self, p: Period) -> None:
        self.events.append(("sense", p.t))

    def estimate(self, p: Period) -> None:
        self.events.append(("estimate", p.t))

    def control(self, p: Period) -> bool:
        self.events.append(("control", p.t))
        self.seen.append(p.k)
        self.clock.work(self.cost.get(p.k, 0.001))
        if len(self.seen) > self.periods:
            return True
        self.winches.command(np.zeros(2))
        return False

    def log(self, p: Period, done: bool) -> None:
        self.events.append(("log", p.t))

    def progress(self, p: Period) -> Progress:
        return Progress(p.k, p.t, 0.0, np.zeros(2), self.winches.max_speed)

    def skipped(self, n: int, dt: float) -> None:
        self.skips.append((n, dt))


class Log:
    def __init__(self, events):
        self.events = events
        self.lines: list[tuple[float, str, str]] = []

    def log(self, t: float, level: str, text: str) -> None:
        self.lines.append((t, level, text))

    def tick(self) -> None:
        self.events.append(("tick", 0.0))


def driven(periods: int, cost: dict[int, float] | None = None, stop=None):
    events: list[tuple[str, float]] = []
    clock = FakeClock(events)
    winches = FakeWinches(clock, events)
    backend = Backend(name="fake", winches=winches, camera=NoCamera(), clock=clock)
    body = Body(clock, winches, events, periods, cost or {})
    log = Log(events)
    reports: list[Progress] = []

    def report(p: Progress) -> None:
        reports.append(p)
        events.append(("report", p.t))

    driver = PeriodDriver(backend, DT, body, log=log, stop=stop, on_step=report)
    return driver, body, winches, log, events, reports


def test_the_phases_run_in_order_send_first():
    driver, body, winches, log, events, reports = driven(periods=3)
    driver.run()
    kinds = [e for e, _ in events]
    period = ["send", "sense", "estimate", "control", "log", "report", "tick", "wait"]
    assert kinds == period * 3 + ["send", "sense", "estimate", "control", "log"]  # the last: done, no tick
    assert [r.k for r in reports] == [0, 1, 2]
    assert driver.iterations == 3 and driver.t == pytest.approx(3 * DT)
    assert driver.overruns.figures() == {"late_periods": 0, "skipped_periods": 0, "max_lateness_ms": 0.0}
    # each send at its period's start on the grid t0 + k·Δt
    np.testing.assert_allclose(np.array(winches.sends) - driver.t0, np.arange(4) * DT, atol=1e-12)


def test_a_late_period_skips_to_the_next_boundary_and_is_counted():
    # period 2's work takes 1.3 Δt: it ends 0.3 Δt after period 3's start, so period 3 is skipped
    driver, body, winches, log, events, _ = driven(periods=6, cost={2: 1.3 * DT})
    driver.run()
    assert body.seen == [0, 1, 2, 4, 5, 6, 7]
    assert body.skips == [(1, DT)]
    assert driver.overruns.figures() == {
        "late_periods": 1,
        "skipped_periods": 1,
        "max_lateness_ms": pytest.approx(15.0),
    }
    assert driver.iterations == driver.k - 1
    # never bunched: every send on the grid, at least one period apart
    grid = (np.array(winches.sends) - driver.t0) / DT
    np.testing.assert_allclose(grid, np.round(grid), atol=1e-9)
    assert np.diff(grid).min() >= 1 - 1e-9
    assert [round(g) for g in grid] == [0, 1, 2, 4, 5, 6, 7]
    (t, level, text), *_ = log.lines
    assert level == "WARNING" and text.startswith("period 2 late: ended 15.0 ms after the next period's start")
    assert "skipped 1 period to the next boundary" in text


def test_a_period_late_by_more_than_one_period_skips_every_boundary_already_past():
    driver, body, winches, *_ = driven(periods=3, cost={1: 2.5 * DT})  # ends 1.5 Δt after period 2's start
    driver.run()
    assert body.seen == [0, 1, 4, 5]  # 2 and 3 passed during the work; 4 is the next boundary ahead
    assert body.skips == [(2, DT)]
    grid = (np.array(winches.sends) - driver.t0) / DT
    assert [round(g) for g in grid] == [0, 1, 4, 5]


def test_late_warnings_are_rate_limited_and_count_the_ones_left_out():
    late = {k: 1.1 * DT for k in range(0, 120, 3)}  # k = 0, 3, 6…: each skips the next, the one after is on time
    driver, body, winches, log, *_ = driven(periods=40, cost=late)
    driver.run()
    lines = [(t - driver.t0, text) for t, level, text in log.lines if level == "WARNING"]
    assert driver.overruns.late_periods > len(lines) >= 2
    times = [t for t, _ in lines]
    assert min(np.diff(times)) >= LATE_NOTE_INTERVAL_S - 1e-9
    assert "more late since the last note" not in lines[0][1]
    assert "more late since the last note" in lines[1][1]
    n_left_out = int(lines[1][1].split("; ")[-1].split()[0])
    late_between = sum(1 for k in body.seen if k in late and times[0] < k * DT < times[1])
    assert n_left_out == late_between


def test_too_many_late_periods_in_a_row_are_a_safety_stop_with_the_figures():
    cost = {k: 1.2 * DT for k in range(0, 100)}
    driver, *_ = driven(periods=200, cost=cost)
    with pytest.raises(
        SafetyStop, match=rf"cannot hold its period of 50 ms: {MAX_LATE_IN_A_ROW} late periods in a row"
    ):
        driver.run()
    assert driver.overruns.late_periods == MAX_LATE_IN_A_ROW
    assert driver.overruns.max_lateness_s == pytest.approx(0.2 * DT)


def test_a_stop_request_ends_the_loop_at_a_periods_start_before_its_send():
    stop = StopRequest()
    driver, body, winches, *_ = driven(periods=10)
    body_control = body.control

    def control(p: Period) -> bool:
        if p.k == 2:
            stop.reason = "SIGINT"
        return body_control(p)

    body.control = control  # type: ignore[method-assign]
    driver.stop = stop
    with pytest.raises(Interrupted):
        driver.run()
    assert len(winches.sends) == 3 and body.seen == [0, 1, 2]


def test_clock_lag_is_positive_only_past_the_time():
    wall = WallClock()
    now = wall.now()
    assert wall.lag(now - 0.01) > 0.0
    assert wall.lag(now + 10.0) < 0.0


def test_a_sim_run_counts_late_periods_in_metrics_and_log(tmp_path, monkeypatch):
    """The driver's figures reach metrics.json and /log (the sim clock made to report two late periods)."""
    from cdprctl_adapters.sim.backend import SimClock

    lags = {5: 0.012, 9: 0.07}  # by period index k: 12 ms late, then 70 ms (skips 2)
    calls = {"n": 0}

    def lag(self, t):
        k = round(t / DT) - 1  # the period that is ending
        calls["n"] += 1
        return lags.get(k, -DT)

    monkeypatch.setattr(SimClock, "lag", lag)
    cfg = config.build(adapter="sim")
    cfg.task.stop.timeout_s = 1.0
    out = experiment.run_experiment(cfg, tmp_path / "run")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["late_periods"] == 2 and m["skipped_periods"] == 3 and m["max_lateness_ms"] == 70.0
    assert m["iterations"] == round(m["duration_s"] / DT) - 3
    notes = [x["message"] for x in read_messages(out.log_path)["/log"] if x["message"].startswith("period ")]
    assert notes[0].startswith("period 5 late: ended 12.0 ms") and len(notes) == 1  # the second within 1 s
    times = [c["t"] for c in read_messages(out.log_path)["/cdpr/control"]]
    steps = np.round(np.diff(times) / DT).astype(int)
    assert sorted(steps.tolist())[-2:] == [2, 3]  # the skipped boundaries: no control step there


def test_sim_with_a_one_period_command_latency_applies_a_command_at_the_next_periods_start():
    cfg = config.build(adapter="sim").with_adapter_settings("sim", {"command_latency_periods": 1})
    from cdprctl import adapter

    with adapter.create(cfg) as be:
        w = be.winches
        assert w.latency_periods == 1
        w.enable()
        v = np.full(w.n_cables, 0.01)
        w.command(v)
        assert not be.truth.__self__.cmd.any()  # latched
        w.start_period()
        np.testing.assert_array_equal(be.truth.__self__.cmd, v)
    assert "command_latency_periods" not in config.build(adapter="sim").to_yaml()  # omitted while off


# ------------------------------------------------------------- the two bodies


class Recorder:
    """Records what a body commands and asks of the winches, the latency the backend declares."""

    def __init__(self, latency: int, lengths: np.ndarray):
        self.latency_periods = latency
        self.n_cables = len(lengths)
        self.max_speed = np.ones(self.n_cables)
        self.lengths = lengths
        self.commands: list[np.ndarray] = []
        self.last_clipped, self.fault, self.last_scale = False, None, 1.0

    def command(self, v):
        self.commands.append(np.asarray(v, dtype=float).copy())
        return self.commands[-1]

    def read(self):
        return WinchState(0.0, self.lengths.copy(), np.zeros(self.n_cables))


@pytest.mark.parametrize("latency", [0, 1])
def test_a_moves_feedforward_is_the_plan_velocity_of_the_period_it_is_sent_in(latency):
    from cdprctl.runner.motion import MovePeriod
    from cdprctl.runner.moves import MovePlan
    from cdprctl.settings.profiles import MotionLimits

    lengths = np.array([[1.0, 2.0], [1.001, 2.0], [1.003, 1.999], [1.006, 1.997]])  # 3 periods of 50 ms
    plan = MovePlan("goto", DT, lengths, np.repeat(np.eye(4)[None], 4, axis=0), False, 0.1, 0.1)
    winches = Recorder(latency, lengths[0])
    backend = Backend(name="fake", winches=winches, camera=NoCamera(), clock=FakeClock([]))  # type: ignore[arg-type]
    body = MovePeriod(backend, plan, MotionLimits(), None)
    for k in range(3):
        p = Period(k, k * DT, k * DT)
        body.sense(p)
        body.estimate(p)
        assert body.control(p) is False
        winches.lengths = lengths[k + 1]  # follows the plan exactly: the feedback term stays 0
    v = np.diff(lengths, axis=0) / DT
    expected = [v[k + latency] if k + latency < 3 else np.zeros(2) for k in range(3)]
    np.testing.assert_allclose(winches.commands, expected, atol=1e-12)


@pytest.mark.parametrize("latency", [0, 1])
def test_the_servo_estimate_integrates_the_twist_in_effect_in_each_period(tmp_path, latency):
    from cdprctl import adapter
    from cdprctl.runlog import RunLog
    from cdprctl.runner.servo_period import ServoPeriod

    cfg = config.build(adapter="sim").with_adapter_settings("sim", {"command_latency_periods": latency})
    calls: list[tuple[str, object]] = []

    class Estimator:
        def update(self, twist, dt):
            calls.append(("update", twist[0]))

        def hold(self, dt):
            calls.append(("hold", dt))

    with adapter.create(cfg) as be, RunLog(tmp_path / "log.mcap", config_yaml="x: 1\n") as log:
        body = ServoPeriod(cfg, be, log)
        body.estimator = Estimator()  # type: ignore[assignment]
        for twist in [1.0, 2.0, None, 3.0]:  # None: a hold (no valid measurement)
            body.s = None if twist is None else np.zeros(6)
            body.twist_hat = np.full(6, twist if twist is not None else np.nan)
            body._advance(DT)
    if latency == 0:
        assert calls == [("update", 1.0), ("update", 2.0), ("hold", DT), ("update", 3.0)]
    else:  # each twist a period later; the first period still (zero sent)
        assert calls == [("hold", DT), ("update", 1.0), ("update", 2.0), ("hold", DT)]


def test_a_start_more_than_half_a_period_late_is_skipped_one_less_late_is_kept():
    """The wait oversleeps: by 0.3 Δt before period 3 (kept), by 0.7 Δt before period 5 (skipped, as 6 is next)."""
    driver, body, winches, log, events, _ = driven(periods=6)
    clock = driver.backend.clock
    clock.t0 = clock.t  # the driver's t0: the clock's time at enable
    clock.oversleep = {3: 0.3 * DT, 5: 0.7 * DT}
    driver.run()
    assert body.seen == [0, 1, 2, 3, 4, 6, 7]
    assert body.skips == [(1, DT)]
    grid = (np.array(winches.sends) - driver.t0) / DT
    np.testing.assert_allclose(grid, [0, 1, 2, 3.3, 4, 6, 7], atol=1e-9)
    assert np.diff(grid).min() >= 0.5
    assert driver.overruns.figures() == {
        "late_periods": 1,
        "skipped_periods": 1,
        "max_lateness_ms": pytest.approx(35.0),
    }
    (_, level, text), *_ = log.lines
    assert text.startswith("period 5 late: started 35.0 ms late, more than 0.5 of a period; skipped 1 period")
