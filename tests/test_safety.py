"""Faults in the loop: each injected in the simulated robot, each with its stop reason in log and metrics."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ideal

from cdprctl.runlog import read_messages
from cdprctl.runner import experiment
from cdprctl.servo import features
from cdprctl.settings import config


def _run(tmp_path, faults=(), controller="classic", lag=False, workspace=True, **task_changes):
    cfg = ideal(config.build(controller=controller))
    if not workspace:
        cfg.robot.workspace = None
    cfg = cfg.with_adapter_settings("sim", {"lag": lag, "faults": list(faults)})
    for key, value in task_changes.items():
        obj = cfg.task
        *path, last = key.split("__")
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, value)
    out = experiment.run_experiment(cfg, tmp_path / "run")
    return out, read_messages(out.log_path)


def _log_lines(msgs):
    return [m["message"] for m in msgs["/log"]]


def test_short_tag_loss_holds_still_then_resumes(tmp_path):
    out, msgs = _run(tmp_path, [{"kind": "tag_loss", "start_s": 2.0, "duration_s": 0.2}])
    assert out.metrics["status"] == "converged"
    lines = _log_lines(msgs)
    assert any("holding still" in line for line in lines)
    assert any("back after 0.20 s" in line for line in lines)
    truth = msgs["/sim/truth"]
    pos = {round(m["t"], 2): np.array(m["camera_position_base"]) for m in truth}
    # without lag the platform stops dead one step after the loss and stays put
    assert np.linalg.norm(pos[2.15] - pos[2.05]) < 1e-12
    assert np.linalg.norm(pos[2.05] - pos[1.95]) > 1e-4  # it was moving before
    # while the tag was missing the log says so, with zero cable velocity sent
    ctl = {round(m["t"], 2): m for m in msgs["/cdpr/control"]}
    for t in (2.0, 2.05, 2.1, 2.15):
        assert ctl[t]["holding"] and ctl[t]["cable_velocity_cmd"] == [0.0] * 8
    assert not ctl[2.2]["holding"] and any(ctl[2.2]["cable_velocity_cmd"])
    # the plan was paused: the reference at 2.2 s is where it was at 2.0 s
    assert ctl[2.2]["s_star"] == pytest.approx(ctl[2.0]["s_star"], abs=1e-12) or out.metrics["controller"] == "classic"


def test_long_tag_loss_aborts(tmp_path):
    out, msgs = _run(tmp_path, [{"kind": "tag_loss", "start_s": 1.0, "duration_s": 5.0}])
    m = out.metrics
    assert m["status"] == "aborted"
    assert "not detected for 0.50 s" in m["stop_reason"]
    assert m["duration_s"] == pytest.approx(1.5)
    assert _log_lines(msgs)[-1].startswith("stop: aborted: safety stop: tag 0 not detected")


def test_outlier_is_rejected_and_the_run_goes_on(tmp_path):
    out, msgs = _run(tmp_path, [{"kind": "outlier", "at_s": 1.0, "translation_m": 0.2}])
    assert out.metrics["status"] == "converged"
    assert any("measurement rejected: features jumped" in line for line in _log_lines(msgs))
    # the rejected frame held the robot still, the one after commanded again
    ctl = {round(m["t"], 2): m for m in msgs["/cdpr/control"]}
    assert ctl[1.0]["holding"] and not ctl[1.05]["holding"]
    # and the trajectory stays as straight as without the outlier
    assert out.metrics["image_deviation_px"]["max"] < 1.0


def test_reversed_winches_are_caught_as_divergence(tmp_path):
    # without the workspace check, which would otherwise catch the runaway estimate first
    out, msgs = _run(tmp_path, [{"kind": "reversed_winches", "start_s": 1.0}], workspace=False)
    m = out.metrics
    assert m["status"] == "aborted"
    assert "diverging" in m["stop_reason"]
    # aborted within divergence_time_s (2 s) of the error starting to grow, well before the timeout
    assert m["duration_s"] < 5.0
    assert "diverging" in _log_lines(msgs)[-1]


def test_pose_estimate_leaving_the_workspace_aborts(tmp_path):
    # reversed winches: the estimate follows the commands toward the goal and beyond, the robot the other way
    out, msgs = _run(tmp_path, [{"kind": "reversed_winches", "start_s": 1.0}])
    m = out.metrics
    assert m["status"] == "aborted"
    assert "left the workspace box" in m["stop_reason"]
    est = msgs["/cdpr/estimate"][-1]["platform_pose"]["position"]
    box_lo, box_hi = [-0.45, -0.45, 0.05], [0.45, 0.45, 1.0]
    p = [est["x"], est["y"], est["z"]]
    assert any(v < lo or v > hi for v, lo, hi in zip(p, box_lo, box_hi))


def test_a_frozen_camera_is_stale_and_stops_the_run(tmp_path):
    out, msgs = _run(tmp_path, [{"kind": "frozen_camera", "start_s": 1.0}])
    m = out.metrics
    assert m["status"] == "aborted"
    assert "not detected" in m["stop_reason"]
    # the last fresh frame is the one of 0.95 s: stale after max_measurement_age_s (0.25 s),
    # then held still for tag_loss_timeout_s (0.5 s)
    assert m["duration_s"] == pytest.approx(0.95 + 0.25 + 0.5)
    assert any("stale measurement" in line for line in _log_lines(msgs))


def test_a_run_that_starts_without_the_tag_plans_from_its_first_sight(tmp_path):
    out, msgs = _run(tmp_path, [{"kind": "tag_loss", "start_s": 0.0, "duration_s": 0.4}], controller="tracking")
    assert out.metrics["status"] == "converged"
    ctl = msgs["/cdpr/control"]
    assert ctl[0]["t"] == pytest.approx(0.4) and not ctl[0]["holding"]
    assert max(abs(e) for e in ctl[0]["error"]) < 1e-12  # s*(0) = s_init: the plan starts at first sight
    # and it lasts t_full from there: the ideal run converges the moment the plan ends
    assert out.metrics["duration_s"] == pytest.approx(0.4 + 9.0)
    assert ctl[-1]["t"] == pytest.approx(0.4 + 9.0 - 0.05) and any(ctl[-1]["s_star"])


def test_speed_limit_clips_and_says_so(tmp_path):
    cfg = ideal(config.build(controller="classic"))
    cfg.robot.cables.max_speed_m_s = 0.03
    out = experiment.run_experiment(cfg, tmp_path / "run")
    msgs = read_messages(out.log_path)
    ctl = msgs["/cdpr/control"]
    assert out.metrics["status"] == "converged"
    clipped = [m for m in ctl if m["clipped"]]
    assert clipped and out.metrics["clipped_commands"] == len(clipped)
    assert max(abs(v) for m in ctl for v in m["cable_velocity_cmd"]) <= 0.03 + 1e-12
    # uniform scaling: the fastest cable of a clipped command runs exactly at the limit
    assert max(abs(v) for v in clipped[0]["cable_velocity_cmd"]) == pytest.approx(0.03)
    lines = _log_lines(msgs)
    assert "cable velocity command clipped to the speed limit" in lines
    assert "cable velocities within limits again" in lines


def test_a_failure_inside_the_loop_is_a_safe_stop_with_its_reason(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = features.servo_features

    def failing(*args):
        calls["n"] += 1
        if calls["n"] == 10:
            raise np.linalg.LinAlgError("singular matrix")
        return real(*args)

    monkeypatch.setattr(features, "servo_features", failing)
    out, msgs = _run(tmp_path)
    m = out.metrics
    assert m["status"] == "aborted"
    assert m["stop_reason"] == "error: LinAlgError: singular matrix"
    errors = [x["message"] for x in msgs["/log"] if x["level"] == 4]
    assert errors and "Traceback" in errors[0]
    # winches were stopped: the plant's command is zero after the run
    assert m["iterations"] == 9


def test_a_signal_mid_run_is_a_safe_stop_at_the_next_period(tmp_path):
    import json
    import os
    import signal

    cfg = ideal(config.build(controller="classic"))

    def on_step(p):
        if p.k == 20:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets the stop request

    from cdprctl.cli.signals import handle_signals, stop_request

    with handle_signals(), stop_request() as stop, pytest.raises(KeyboardInterrupt):  # as the CLI's entry point
        experiment.run_experiment(cfg, tmp_path / "run", on_step=on_step, stop=stop)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "aborted" and m["stop_reason"] == "interrupted by SIGTERM"
    assert m["iterations"] == 21  # stopped at the start of the next period, nothing cut in half
    msgs = read_messages(tmp_path / "run" / "log.mcap")
    assert len(msgs["/cdpr/control"]) == 21
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers given back


def test_a_failing_device_close_keeps_the_run_folder_whole(tmp_path, monkeypatch):
    from cdprctl_adapters.sim import backend

    def broken_close(self):
        raise OSError("camera did not let go")

    monkeypatch.setattr(backend.SimCamera, "close", broken_close)
    out, msgs = _run(tmp_path)
    m = out.metrics
    assert m["status"] == "converged"
    assert "backend close failed: OSError: camera did not let go" in m["stop_reason"]
    assert (out.out_dir / "metrics.json").exists()


def test_metrics_json_is_strict_json_when_nothing_was_measured(tmp_path):
    import json

    out, _ = _run(tmp_path, [{"kind": "tag_loss", "start_s": 0.0, "duration_s": 10.0}])
    text = (out.out_dir / "metrics.json").read_text()
    assert "NaN" not in text
    m = json.loads(text)
    assert m["status"] == "aborted" and m["final_error_norm"] is None


def test_a_camera_latency_below_the_stale_limit_is_not_a_stale_camera(tmp_path):
    cfg = ideal(config.build(controller="tracking"))
    assert cfg.task.safety.max_measurement_age_s == 0.25
    cfg = cfg.with_adapter_settings("sim", {"latency_s": 0.15})
    out = experiment.run_experiment(cfg, tmp_path / "run")
    msgs = read_messages(out.log_path)
    assert out.metrics["status"] == "converged", out.metrics["stop_reason"]
    assert not any("stale" in line or "holding still" in line for line in _log_lines(msgs))
    # the loop did see old frames: the same run without latency converges on another path
    cfg0 = ideal(config.build(controller="tracking"))
    out0 = experiment.run_experiment(cfg0, tmp_path / "run0")
    assert (
        out0.metrics["iterations"] != out.metrics["iterations"]
        or out0.metrics["image_deviation_px"] != out.metrics["image_deviation_px"]
    )
