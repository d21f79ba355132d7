"""The robot drawn for Foxglove (/scene): cables from the logged truth, coloured by their tensions."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from cdprctl.geometry import se3
from cdprctl.runlog.reader import read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl_adapters.sim.scene import SceneMessage, ScenePublisher, scene_update, tension_colour


def test_scene_draws_the_cables_of_the_logged_truth_coloured_by_their_tensions(tmp_path):
    """/scene, read back with the mcap reader: each cable from its exit point to the true anchor, its colour the
    tension's; the platform box at the true pose. On the elastic plant (no MuJoCo needed for the drawing)."""
    cfg = config.build(controller="tracking").with_adapter_settings("sim", {"plant": "elastic"})
    cfg = cfg.model_copy(
        update={"task": cfg.task.model_copy(update={"stop": cfg.task.stop.model_copy(update={"timeout_s": 0.5})})}
    )
    out = experiment.run_experiment(cfg, tmp_path / "run")
    msgs = read_messages(out.log_path)
    scenes, truths = msgs["/scene"], {round(m["t"], 6): m for m in msgs["/sim/truth"]}
    assert len(scenes) >= 5
    # 10 Hz: every second period of the paper's 50 ms, the first one included
    stamps = [
        round(m["entities"][0]["timestamp"]["sec"] + m["entities"][0]["timestamp"]["nsec"] * 1e-9, 6) for m in scenes
    ]
    assert stamps == sorted(truths)[::2][: len(stamps)] and len(stamps) >= len(truths) // 2
    robot = cfg.robot
    exits = np.array(robot.geometry.exit_points_m)
    anchors = np.array(robot.geometry.anchor_points_m)
    checked = 0
    for scene in scenes:
        platform, cables = scene["entities"]
        ts = platform["timestamp"]
        t = round(ts["sec"] + ts["nsec"] * 1e-9, 6)
        if t not in truths:
            continue
        truth = truths[t]
        p, q = truth["platform_pose"]["position"], truth["platform_pose"]["orientation"]
        R = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
        pts = np.array([[v["x"], v["y"], v["z"]] for v in cables["lines"][0]["points"]])
        np.testing.assert_allclose(pts[0::2], exits, atol=1e-12)
        np.testing.assert_allclose(pts[1::2], anchors.dot(R.T) + [p["x"], p["y"], p["z"]], atol=1e-9)
        colours = cables["lines"][0]["colors"][0::2]
        for c, tau in zip(colours, truth["tensions"]):
            assert (c["r"], c["g"], c["b"], c["a"]) == pytest.approx(tension_colour(tau, robot.cables.tension_max_n))
        box = platform["cubes"][0]["pose"]["position"]
        assert (box["x"], box["y"], box["z"]) == pytest.approx((p["x"], p["y"], p["z"]))
        checked += 1
    assert checked >= 5


def test_a_kinematic_run_has_no_scene(tmp_path):
    """Rigid cables have no tensions to colour: no /scene, the paper's log as it was."""
    cfg = config.build(controller="tracking")
    cfg = cfg.model_copy(
        update={"task": cfg.task.model_copy(update={"stop": cfg.task.stop.model_copy(update={"timeout_s": 0.2})})}
    )
    out = experiment.run_experiment(cfg, tmp_path / "run")
    assert "/scene" not in read_messages(out.log_path)


@pytest.mark.parametrize(
    ("tension", "rgba"),
    [
        (0.0, (0.6, 0.6, 0.6, 1.0)),
        (40.0, (1.0, 1.0, 0.0, 1.0)),
        (80.0, (1.0, 0.0, 0.0, 1.0)),
        (200.0, (1.0, 0.0, 0.0, 1.0)),
        (8.0, (0.2, 1.0, 0.0, 1.0)),
    ],
)
def test_tension_colours(tension, rgba):
    assert tension_colour(tension, 80.0) == pytest.approx(rgba)


def test_the_hil_robot_is_drawn_too(tmp_path):
    """hil's elastic plant (its default) draws /scene as sim's does, from its own truth."""
    cfg = config.build(adapter="hil")
    cfg = cfg.model_copy(
        update={"task": cfg.task.model_copy(update={"stop": cfg.task.stop.model_copy(update={"timeout_s": 0.3})})}
    )
    out = experiment.run_experiment(cfg, tmp_path / "run")
    msgs = read_messages(out.log_path)
    truths = {round(m["t"], 6): m for m in msgs["/sim/truth"]}
    drawn = 0
    for scene in msgs["/scene"]:
        platform = scene["entities"][0]
        ts = platform["timestamp"]
        truth = truths.get(round(ts["sec"] + ts["nsec"] * 1e-9, 6))
        if truth is None:
            continue
        box = platform["cubes"][0]["pose"]["position"]
        p = truth["platform_pose"]["position"]
        assert (box["x"], box["y"], box["z"]) == pytest.approx((p["x"], p["y"], p["z"]), abs=1e-9)
        drawn += 1
    assert drawn >= 3


def test_the_scene_message_is_scene_update_byte_for_byte():
    """SceneMessage's text (slots in a template per colour pattern) is orjson's of scene_update's dicts, over
    random poses and tensions: slack, graded, at and above the maximum, NaN, tiny and large times."""
    cfg = config.build()
    robot = cfg.robot
    exits, anchors = np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m)
    tension_max = robot.cables.tension_max_n
    message = SceneMessage(exits, anchors, tension_max)
    rng = np.random.default_rng(7)
    bTp0 = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    times = [0.0, 1e-10, 2.5, 1e-5, 0.05 * 3, 123456.789, -1.0]
    for k in range(600):
        bTp = bTp0.dot(se3.exp_map(rng.normal(0.0, 0.4, 6), 1.0))
        taus = np.where(rng.random(8) < 0.3, 0.0, rng.uniform(0.0, 1.3 * tension_max, 8))
        taus[rng.integers(8)] = rng.choice([tension_max, 0.5 * tension_max, 1e-300, np.nan, -1.0])
        t = times[k] if k < len(times) else float(rng.uniform(0.0, 100.0))
        expected = orjson.dumps(scene_update(t, bTp, exits, anchors, taus, tension_max))
        assert message.build(t, bTp, taus) == expected, (t, taus)


def test_the_logged_scene_is_the_plants_drawn_at_ten_hertz(tmp_path, monkeypatch):
    """/scene read back from the MCAP with the mcap reader: each message is scene_update of the plant's pose and
    tensions when it was drawn, at every second period."""
    drawn = []
    build = SceneMessage.build

    def recording(self, t, bTp, tensions):
        drawn.append((t, bTp.copy(), tensions.copy()))
        return build(self, t, bTp, tensions)

    monkeypatch.setattr(SceneMessage, "build", recording)
    cfg = config.build(controller="tracking", perturbation="V1").with_adapter_settings("sim", {"plant": "elastic"})
    stop = cfg.task.stop.model_copy(update={"timeout_s": 1.0})
    cfg = cfg.model_copy(update={"task": cfg.task.model_copy(update={"stop": stop})})
    out = experiment.run_experiment(cfg, tmp_path / "run")
    logged = []
    with open(out.log_path, "rb") as f:
        for _, _channel, msg in make_reader(f).iter_messages(topics=["/scene"]):
            logged.append((msg.log_time, json.loads(msg.data)))
    robot = cfg.robot
    exits, anchors = np.array(robot.geometry.exit_points_m), np.array(robot.geometry.anchor_points_m)
    assert len(logged) == len(drawn) >= out.metrics["iterations"] // 2 > 5
    assert [round(t, 9) for t, *_ in drawn] == [round(0.1 * k, 9) for k in range(len(drawn))]
    for (log_time, message), (t, bTp, taus) in zip(logged, drawn, strict=True):
        expected = json.loads(orjson.dumps(scene_update(t, bTp, exits, anchors, taus, robot.cables.tension_max_n)))
        assert log_time == round(t * 1e9) and message == expected


def test_the_drawing_period_is_ten_hertz_or_every_period():
    """Every round(0.1 s / Δt)-th period, at least every one."""
    from types import SimpleNamespace

    for dt, every in ((0.05, 2), (0.02, 5), (0.03, 3), (0.1, 1), (0.2, 1)):
        plant = SimpleNamespace(control_dt=dt, cables=SimpleNamespace(a=np.zeros((8, 3)), b=np.zeros((8, 3))))
        assert ScenePublisher(plant, 80.0).every == every  # type: ignore[arg-type]
