"""End-to-end simulated runs: the paper's claims, reproducibility, and the log read back."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from cdprctl.runlog import read_config, read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance of one point to a segment, written independently of cdprctl.runner.metrics."""
    ab = b - a
    s = min(1.0, max(0.0, float(np.dot(p - a, ab) / np.dot(ab, ab))))
    return float(np.linalg.norm(p - (a + s * ab)))


@pytest.mark.parametrize("controller", ["classic", "tracking"])
def test_converges_within_paper_bounds_without_perturbation(run_cache, controller):
    m = run_cache(controller).metrics
    assert m["status"] == "converged"
    assert m["image_deviation_px"]["max"] <= 10.0
    assert m["camera_deviation_m"]["max"] <= 0.01
    assert m["final_error_norm"] < 0.002
    assert m["metric_source"] == "truth"


@pytest.mark.parametrize("controller", ["classic", "tracking"])
def test_ideal_trajectories_are_straight(run_cache, controller):
    m = run_cache(controller, ideal_sim=True).metrics
    assert m["status"] == "converged"
    assert m["image_deviation_px"]["max"] < 1.0
    assert m["camera_deviation_m"]["max"] < 0.001


def test_classic_error_decays_exponentially_component_by_component(run_cache):
    out = run_cache("classic", ideal_sim=True)
    ctl = read_messages(out.log_path)["/cdpr/control"]
    e = np.array([msg["error"] for msg in ctl])
    gains = np.array([msg["gain"] for msg in ctl])
    e0 = e[0]
    big = np.abs(e0) > 1e-2  # components whose ratio is well defined
    assert big.sum() >= 4
    ratio = e[:, big] / e0[big]
    # every component follows the same decay r(t) ...
    spread = ratio.max(axis=1) - ratio.min(axis=1)
    assert spread.max() < 0.02  # 1.3 % measured: the twist is held constant over each 50 ms step
    r = ratio.mean(axis=1)
    assert np.all(np.diff(r) < 0) and r[-1] < 0.01
    # ... and that decay is r_{k+1} = r_k (1 - λ_k Δt) to first order
    predicted = np.cumprod(np.r_[1.0, 1.0 - gains[:-1] * 0.05])
    assert np.max(np.abs(predicted - r)) < 0.03


@pytest.mark.parametrize("perturbation", ["V1", "V2"])
def test_perturbed_runs_converge_and_tracking_deviates_less(run_cache, perturbation):
    classic = run_cache("classic", perturbation).metrics
    tracking = run_cache("tracking", perturbation).metrics
    assert classic["status"] == tracking["status"] == "converged"
    assert tracking["image_deviation_px"]["mean"] < classic["image_deviation_px"]["mean"]
    assert tracking["camera_deviation_m"]["mean"] < classic["camera_deviation_m"]["mean"]
    # the perturbation is felt: the classic controller strays visibly from the straight lines
    assert classic["image_deviation_px"]["max"] > 10.0


def test_same_seed_same_metrics_and_config_reproduces(tmp_path):
    cfg = config.build(controller="tracking", perturbation="V2", seed=7)
    a = experiment.run_experiment(cfg, tmp_path / "a")
    b = experiment.run_experiment(config.build(controller="tracking", perturbation="V2", seed=7), tmp_path / "b")
    c = experiment.run_experiment(config.load_run_config(tmp_path / "a" / "config.yaml"), tmp_path / "c")
    ma, mb, mc = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in "abc")
    assert ma == mb == mc
    assert a.metrics == ma

    # and the logs hold the same messages, byte for byte
    def payloads(p):
        with open(p, "rb") as f:
            return [(ch.topic, msg.log_time, msg.data) for _, ch, msg in make_reader(f).iter_messages()]

    assert payloads(a.log_path) == payloads(c.log_path)
    # bit for bit: the whole run folder, the log file included
    for name in ("log.mcap", "metrics.json", "config.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "c" / name).read_bytes(), name
    # the seed matters (noise and V2's random geometry)
    d = experiment.run_experiment(config.build(controller="tracking", perturbation="V2", seed=8), tmp_path / "d")
    assert d.metrics["image_deviation_px"] != ma["image_deviation_px"]
    del b


def test_log_read_back_recomputes_the_metrics(run_cache):
    out = run_cache("classic", "V1")
    msgs = read_messages(out.log_path)
    truth = msgs["/sim/truth"]
    ctl = msgs["/cdpr/control"]
    assert len(truth) == len(ctl) + 1 == out.metrics["iterations"] + 1
    cfg = config.load_run_config(out.out_dir / "config.yaml")
    k = cfg.robot.camera.intrinsics
    px = np.array([m["tag_center_px"] for m in truth])
    cam = np.array([m["camera_position_base"] for m in truth])
    # /sim/truth holds every sample the metrics use, the final (converged) one included
    desired = np.array([k.cx, k.cy])  # o* = (0, 0)
    goal = np.array(cfg.task.tag_pose_base[:3]) + np.array([0.0, 0.0, cfg.task.desired_tag_pose_camera[2]])
    d_img = [_segment_distance(p, px[0], desired) for p in px]
    d_cam = [_segment_distance(p, cam[0], goal) for p in cam]
    m = out.metrics
    assert max(d_img) == pytest.approx(m["image_deviation_px"]["max"], rel=1e-9)
    assert max(d_cam) == pytest.approx(m["camera_deviation_m"]["max"], rel=1e-9)
    assert np.mean(d_img) == pytest.approx(m["image_deviation_px"]["mean"], rel=1e-9)
    assert np.mean(d_cam) == pytest.approx(m["camera_deviation_m"]["mean"], rel=1e-9)
    # the control topic carries what the contract names
    first = ctl[0]
    assert {
        "t",
        "s",
        "s_star",
        "error",
        "gain",
        "camera_velocity_cmd",
        "cable_velocity_cmd",
        "tag_center_px",
    } <= first.keys()
    assert len(first["cable_velocity_cmd"]) == 8
    assert max(abs(v) for m_ in ctl for v in m_["cable_velocity_cmd"]) <= cfg.robot.cables.max_speed_m_s + 1e-12
    logs = [m_["message"] for m_ in msgs["/log"]]
    assert logs[0].startswith("start:") and logs[-1].startswith("stop: converged")
    assert read_config(out.log_path) == (out.out_dir / "config.yaml").read_text()


def test_tag_out_of_view_is_a_safety_stop(tmp_path):
    cfg = config.build(controller="classic")
    cfg.task.initial_platform_pose = [-0.3, -0.3, 0.5, 0.0, 0.0, 0.0]  # tag far outside the image
    out = experiment.run_experiment(cfg, tmp_path / "r")
    assert out.metrics["status"] == "aborted"
    assert "not detected" in out.metrics["stop_reason"]
    logs = read_messages(out.log_path)["/log"]
    assert "safety stop" in logs[-1]["message"]


def test_timeout_is_reported(tmp_path):
    cfg = config.build(controller="classic")
    cfg.task.stop.timeout_s = 1.0
    out = experiment.run_experiment(cfg, tmp_path / "r")
    assert out.metrics["status"] == "timeout"
    assert out.metrics["iterations"] == 20
