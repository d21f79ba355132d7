"""The safety monitor and the plan clock on their own, with a recording log and made-up measurements."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from cdprctl.errors import SafetyStop
from cdprctl.runner.safety import SafetyMonitor
from cdprctl.servo.planclock import PlanClock
from cdprctl.settings.profiles import SafetySettings, WorkspaceBox


class Lines:
    """Stands in for a RunLog: keeps ``(time, level, text)`` of every log line."""

    def __init__(self):
        self.lines = []

    def log(self, t, level, text):
        self.lines.append((t, level, text))


def _monitor(box=None, **settings):
    log = Lines()
    return SafetyMonitor(SafetySettings(**settings), box, 7, log), log


def test_workspace_box_inside_edge_and_outside():
    m, _ = _monitor(WorkspaceBox(min_m=[-1, -1, 0], max_m=[1, 1, 1]))
    m.check_workspace({"x": 0.0, "y": 0.0, "z": 0.5})
    m.check_workspace({"x": 1.0, "y": -1.0, "z": 0.0})  # the faces belong to the box
    with pytest.raises(SafetyStop, match=r"\(0\.000, 0\.000, 1\.200\) m left the workspace box"):
        m.check_workspace({"x": 0.0, "y": 0.0, "z": 1.2})
    free, _ = _monitor(None)
    free.check_workspace({"x": 9.0, "y": 9.0, "z": 9.0})


def test_stale_when_the_timestamp_stops_advancing():
    m, log = _monitor(max_measurement_age_s=0.25)
    assert m.fresh(0.0, 0.0, SimpleNamespace(t=0.0))
    assert m.fresh(0.2, 0.2, SimpleNamespace(t=0.0))  # same frame, 0.2 s old: still usable
    assert not m.fresh(0.25, 0.25, SimpleNamespace(t=0.0))
    assert "0.25 s old" in log.lines[-1][2]
    m.hold(0.25, 0.25)
    n = len(log.lines)
    assert not m.fresh(0.3, 0.3, SimpleNamespace(t=0.0))
    assert len(log.lines) == n  # logged once per hold
    assert m.fresh(0.35, 0.35, SimpleNamespace(t=0.35))  # a new frame


def test_outlier_is_measured_against_the_last_accepted_features():
    m, log = _monitor(max_feature_jump=0.05)
    s0 = [0.0] * 6
    assert m.plausible(0.0, s0)  # nothing to compare with yet
    m.accept(0.0, 0.0, s0)
    assert m.plausible(0.05, [0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    assert not m.plausible(0.05, [0.0, 0.0, 0.0, -0.06, 0.0, 0.0])
    assert "jumped 0.06" in log.lines[-1][2]
    # a rejected measurement does not become the reference
    assert not m.plausible(0.1, [0.0, 0.0, 0.0, -0.06, 0.0, 0.0])


def test_hold_times_out_and_accept_ends_it():
    m, log = _monitor(tag_loss_timeout_s=0.5)
    m.hold(1.0, 1.0)
    assert m.holding and log.lines[-1][2] == "no valid tag measurement: holding still"
    m.hold(1.45, 1.45)
    m.accept(1.5, 1.5, [0.0] * 6)
    assert not m.holding and log.lines[-1][2] == "tag measurement back after 0.50 s"
    m.hold(2.0, 2.0)
    with pytest.raises(SafetyStop, match=r"tag 7 not detected for 0\.50 s \(limit 0\.5 s\)"):
        m.hold(2.5, 2.5)


def test_divergence_needs_margin_and_duration():
    m, _ = _monitor(divergence_margin=0.05, divergence_time_s=2.0)
    m.check_progress(0.0, 1.0)
    m.check_progress(0.1, 0.5)  # new best
    m.check_progress(0.2, 0.54)  # above, within the margin: fine, forever
    m.check_progress(1.0, 0.56)  # beyond the margin from here ...
    m.check_progress(2.9, 0.6)
    m.check_progress(3.0, 0.52)  # ... back within it: the count restarts
    m.check_progress(3.1, 0.6)
    m.check_progress(5.0, 0.6)
    with pytest.raises(SafetyStop, match="diverging"):
        m.check_progress(5.2, 0.6)


def test_clipping_changes_are_logged_once():
    m, log = _monitor()
    assert m.note_clipping(0.0, False) is False and log.lines == []
    assert m.note_clipping(0.1, True) is True
    m.note_clipping(0.2, True)
    m.note_clipping(0.3, False)
    assert [(level, text.split()[-1]) for _, level, text in log.lines] == [("WARNING", "limit"), ("INFO", "again")]


def test_plan_clock_pauses_only_after_the_start():
    c = PlanClock()
    assert not c.started
    c.pause(0.05)  # before the plan starts: nothing to pause
    c.start(0.5)
    assert c.started and c.plan_time(0.5) == 0.0
    c.pause(0.05)
    c.pause(0.05)
    assert c.plan_time(1.5) == pytest.approx(0.9)
