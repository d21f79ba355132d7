"""The robot drawn for Foxglove (/scene): cables from the logged truth, coloured by their tensions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cdprctl.runlog.reader import read_messages
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl_adapters.sim.scene import tension_colour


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
