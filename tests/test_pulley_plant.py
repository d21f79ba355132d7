"""Exit pulleys in the simulated robot (``geometry.pulley_radius_m``): the elastic plant's cables wrap them,
the controller's model keeps point exits; bad radii and plants that cannot wrap a pulley are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson
import pytest
import yaml
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from cdprctl.geometry import pulleys
from cdprctl.runner.experiment import run_experiment
from cdprctl.settings import config
from cdprctl.settings.profiles import shipped_dir
from cdprctl_adapters.sim.config import SimConfig
from cdprctl_adapters.sim.plant import SimPlant

RADIUS = 0.03  # m; ACROBOT's closest exit points are 0.074 m apart


def pulley_run(perturbation: str = "none", radius: float = RADIUS) -> config.RunConfig:
    """A tracking run on the elastic plant with exit pulleys of ``radius``."""
    cfg = config.build(controller="tracking", perturbation=perturbation)
    geometry = cfg.robot.geometry.model_copy(update={"pulley_radius_m": radius})
    robot = cfg.robot.model_copy(update={"geometry": geometry})
    return cfg.model_copy(update={"robot": robot}).with_adapter_settings("sim", {"plant": "elastic"})


def _truths(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/sim/truth"])]


def _pose(message: dict) -> np.ndarray:
    """The logged platform pose as a 4×4 matrix (scipy's quaternion conversion)."""
    p, q = message["platform_pose"]["position"], message["platform_pose"]["orientation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [p["x"], p["y"], p["z"]]
    return T


def test_the_radius_is_left_out_of_the_config_at_its_default():
    robot = config.build().robot
    assert "pulley_radius_m" not in robot.geometry.model_dump()
    dumped = pulley_run().robot.geometry.model_dump()
    assert dumped["pulley_radius_m"] == RADIUS


def test_the_plant_starts_in_equilibrium_over_the_pulleys():
    plant = SimPlant(pulley_run(), SimConfig(plant="elastic"))
    R, t = plant.bTp[:3, :3], plant.bTp[:3, 3]
    paths = pulleys.pulley_paths(plant.cables.a, RADIUS, plant.cables.b @ R.T + t)
    A, lengths = plant.kinematics()
    np.testing.assert_allclose(lengths, paths.lengths, rtol=0, atol=1e-12)
    # the taut cables' pull along their straight parts (tangent point → anchor) balances the weight
    taus = plant.platform.tensions
    assert taus is not None and taus.min() > 0.0
    force = -(paths.units * taus[:, None]).sum(axis=0) + [0.0, 0.0, -plant.platform.mass * 9.81]
    assert np.abs(force).max() < 1e-8 * 14.7
    # and the pulleys make the cables longer than point exits would, by millimetres
    extra = lengths - plant.cables.lengths(plant.bTp)
    assert extra.min() > 0.0 and extra.mean() > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("perturbation", ["none", "V1"])
def test_a_run_over_pulleys_converges_and_logs_their_lengths(tmp_path, perturbation):
    outcome = run_experiment(pulley_run(perturbation), tmp_path / "run")
    assert outcome.metrics["status"] == "converged", outcome.metrics["stop_reason"]
    cfg = pulley_run(perturbation)
    a = np.array(cfg.robot.geometry.exit_points_m)
    b = np.array(cfg.robot.geometry.anchor_points_m)
    truths = _truths(outcome.log_path)
    assert len(truths) == outcome.metrics["iterations"] + 1
    worst, extra = 0.0, []
    for m in truths:
        T = _pose(m)
        expected = pulleys.pulley_lengths(a, RADIUS, b @ T[:3, :3].T + T[:3, 3])[0]
        worst = max(worst, float(np.abs(np.array(m["cable_lengths"]) - expected).max()))
        extra.append(expected - np.linalg.norm(b @ T[:3, :3].T + T[:3, 3] - a, axis=1))
    assert worst < 1e-9
    # what the point-exit model of the controller leaves out: the wrap is never shorter than the chord A→B
    assert np.min(extra) > 0.0 and np.mean(extra) > 1e-3
    assert "pulley_radius_m" in (tmp_path / "run" / "config.yaml").read_text()


# ------------------------------------------------------------------ bad input


def _robot(tmp_path: Path, radius: float, plant: str | None) -> Path:
    data = yaml.safe_load((shipped_dir("robot") / "acrobot.yaml").read_text())
    data["geometry"]["pulley_radius_m"] = radius
    if plant is not None:
        data["adapters"]["sim"]["plant"] = plant
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    "radius, plant, needle",
    [
        (-0.01, "elastic", "greater than or equal to 0"),
        (0.04, "elastic", "do not fit the frame"),
        (RADIUS, None, "the kinematic plant's rigid cables leave point exits"),
        (RADIUS, "dynamic", "cannot wrap a swivelling pulley"),
    ],
    ids=["negative", "larger_than_the_frame", "kinematic_plant", "dynamic_plant"],
)
def test_bad_pulleys_exit_2_with_one_line(cli, tmp_path, radius, plant, needle):
    if plant == "dynamic":
        pytest.importorskip("mujoco")
    robot = _robot(tmp_path, radius, plant)
    out = tmp_path / "out"
    code, stdout, err = cli("run", "--robot", robot, "--out", out)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(robot) in lines[0] and "geometry.pulley_radius_m" in lines[0] and needle in lines[0], lines[0]
    assert "Traceback" not in err and not out.exists() and stdout == ""


def test_profiles_validate_refuses_a_pulley_larger_than_the_frame(cli, tmp_path):
    robot = _robot(tmp_path, 0.05, "elastic")
    code, _, err = cli("profiles", "validate", robot)
    assert code == 2 and "geometry.pulley_radius_m" in err and len(err.strip().splitlines()) == 1, err
