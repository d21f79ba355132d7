"""The measurements every run logs: ``/cdpr/winches`` (the winches' reading) and ``/camera/tag`` (each tag
measurement), on the simulated and the hil backend; and the simulated robot built from another profile
(``adapters.sim.truth``)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from test_sim import NOISE_OFF

from cdprctl.adapter import create
from cdprctl.errors import ProfileError
from cdprctl.geometry import kinematics, se3
from cdprctl.runlog import TAG_SCHEMA, WINCHES_SCHEMA, read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import load_robot, shipped_dir


def _matrix(p: dict) -> np.ndarray:
    q = p["orientation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [p["position"][k] for k in "xyz"]
    return T


def _run(tmp_path, name, cfg):
    out = experiment.run_experiment(cfg, tmp_path / name)
    return out, read_messages(out.log_path)


def _required_keys_present(messages, schema):
    for m in messages:
        assert set(schema["required"]) <= set(m)


def test_sim_logs_every_winch_reading_and_every_tag_measurement(tmp_path):
    cfg = config.build(controller="classic").with_adapter_settings(
        "sim", {"noise": dict(NOISE_OFF), "encoders": {"reads": "geometric", "offset_m": 0.0125, "noise_m": 0.0}}
    )
    out, msgs = _run(tmp_path, "r", cfg)
    winches, tags, truth = msgs["/cdpr/winches"], msgs["/camera/tag"], msgs["/sim/truth"]
    _required_keys_present(winches, WINCHES_SCHEMA)
    _required_keys_present(tags, TAG_SCHEMA)
    assert len(winches) == len(truth) == out.result.iterations + 1  # one per iteration, the last one too
    assert len(tags) == len(truth)  # the tag is seen all along this run
    lengths = np.array([w["lengths"] for w in winches])
    true_lengths = np.array([m["cable_lengths"] for m in truth])
    np.testing.assert_allclose(lengths - true_lengths, 0.0125, atol=1e-12)
    robot = cfg.robot
    pTc = se3.pose_to_matrix(robot.camera.hand_eye)
    bTo = se3.pose_to_matrix(cfg.task.tag_pose_base)
    for tag, tr in zip(tags[::17], truth[::17]):
        assert tag["t"] == tag["stamp"] == tr["t"]
        cTo = _matrix(tag["tag_pose_camera"])
        expected = se3.inverse(_matrix(tr["platform_pose"]) @ pTc) @ bTo
        np.testing.assert_allclose(cTo, expected, atol=1e-9)
        x, y = cTo[0, 3] / cTo[2, 3], cTo[1, 3] / cTo[2, 3]
        np.testing.assert_allclose(tag["center_xy"], [x, y], atol=1e-12)


def test_paid_out_readings_differ_from_the_geometric_ones_by_the_plants_drift(tmp_path):
    cfg = config.build(controller="classic").with_adapter_settings("sim", {"noise": dict(NOISE_OFF)})
    _, msgs = _run(tmp_path, "r", cfg)
    lengths = np.array([w["lengths"] for w in msgs["/cdpr/winches"]])
    true_lengths = np.array([m["cable_lengths"] for m in msgs["/sim/truth"]])
    np.testing.assert_allclose(lengths[0], true_lengths[0], atol=1e-12)  # the drums start at the true lengths
    drift = np.abs(lengths - true_lengths).max()
    assert 1e-4 < drift < 5e-3  # the kinematic plant's least-squares motion: why identification reads geometric


def test_a_lost_tag_logs_no_tag_measurement(tmp_path):
    cfg = config.build(controller="classic").with_adapter_settings(
        "sim", {"faults": [{"kind": "tag_loss", "start_s": 1.0, "duration_s": 0.3}]}
    )
    _, msgs = _run(tmp_path, "r", cfg)
    stamps = [m["stamp"] for m in msgs["/camera/tag"]]
    assert len(stamps) == len(msgs["/cdpr/winches"]) - 6
    assert not any(1.0 <= s < 1.3 - 1e-9 for s in stamps)


def test_hil_logs_the_emulated_encoders(tmp_path):
    cfg = config.build(adapter="hil", controller="classic")
    _, msgs = _run(tmp_path, "hil", cfg)
    lengths = np.array([w["lengths"] for w in msgs["/cdpr/winches"]], dtype=float)  # null (before a TPDO): NaN
    true_lengths = np.array([m["cable_lengths"] for m in msgs["/sim/truth"]])
    assert len(lengths) == len(true_lengths) and len(msgs["/camera/tag"]) == len(true_lengths)
    # the loop reads after its command; a reading without complete values is tolerated once
    complete = np.flatnonzero(np.all(np.isfinite(lengths), axis=1))
    assert len(complete) >= len(lengths) - 1 and complete[0] <= 1
    k = complete[0]
    np.testing.assert_allclose(lengths[k], true_lengths[k], atol=5e-3)  # the TPDOs: up to a period old
    assert np.abs(lengths[complete] - true_lengths[complete]).max() < 0.01


# ------------------------------------------------------------ the truth from another profile


def _believed_profile(tmp_path, shift=0.004, truth="acrobot"):
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["name"] = "acrobot-believed"
    data["geometry"]["exit_points_m"] = [[x + shift, y, z] for x, y, z in data["geometry"]["exit_points_m"]]
    data["adapters"]["sim"]["truth"] = truth
    path = tmp_path / "believed.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_simulated_robot_can_come_from_another_profile(tmp_path):
    cfg = config.build(robot=_believed_profile(tmp_path))
    backend = create(cfg)
    true = load_robot("acrobot")
    plant = backend.winches.plant
    np.testing.assert_array_equal(plant.cables.a, np.array(true.geometry.exit_points_m))
    assert cfg.robot.geometry.exit_points_m[0][0] == pytest.approx(true.geometry.exit_points_m[0][0] + 0.004)
    backend.close()
    assert "truth: acrobot" in cfg.to_yaml()
    assert "truth" not in config.build().to_yaml()  # off: the resolved config of every other run is unchanged


def test_a_run_on_another_true_robot_logs_that_robots_cable_lengths(tmp_path):
    cfg = config.build(robot=_believed_profile(tmp_path), controller="classic")
    _, msgs = _run(tmp_path, "r", cfg)
    true = load_robot("acrobot")
    cables = kinematics.CableGeometry(true.geometry.exit_points_m, true.geometry.anchor_points_m)
    for m in msgs["/sim/truth"][::20]:
        np.testing.assert_allclose(m["cable_lengths"], cables.lengths(_matrix(m["platform_pose"])), atol=1e-12)


def test_an_unknown_true_robot_is_a_profile_error_naming_the_field(tmp_path):
    cfg = config.build(robot=_believed_profile(tmp_path, truth="no-such-robot"))
    with pytest.raises(ProfileError) as ei:
        create(cfg)
    assert ei.value.field == "adapters.sim.truth"
