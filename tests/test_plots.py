"""Per-run figures: every line drawn is the log's data (read here with the mcap reader), not only a file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from cdprctl.cli.app import main
from cdprctl.geometry import se3
from cdprctl.plots.figures import FIGURES, plot_run
from cdprctl.plots.series import load_series
from cdprctl.report import write_report
from cdprctl.runner import experiment
from cdprctl.runner.metrics import distance_to_segment
from cdprctl.settings import config

pytestmark = pytest.mark.slow


def topics(log: Path) -> dict[str, list[dict]]:
    """Every message of an MCAP file by topic, read with the mcap library directly."""
    out: dict[str, list[dict]] = {}
    with open(log, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def col(msgs: list[dict], key: str, i: int | None = None) -> np.ndarray:
    return np.array([m[key] if i is None else m[key][i] for m in msgs], dtype=float)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> experiment.RunOutcome:
    return experiment.run_experiment(
        config.build(controller="classic", perturbation="V1", seed=0), tmp_path_factory.mktemp("p") / "run"
    )


def test_every_figure_is_drawn_from_the_log(run, tmp_path):
    msgs = topics(run.log_path)
    ctl, truth, win = msgs["/cdpr/control"], msgs["/sim/truth"], msgs["/cdpr/winches"]
    drawn = {d.path.name: d for d in plot_run(load_series(run.out_dir), tmp_path)}
    # no tensions in a kinematic run's log, no move: those two are not drawn
    assert sorted(drawn) == sorted(set(FIGURES) - {"fig_tensions.png", "fig_tracking_error.png"})
    for d in drawn.values():
        assert d.path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and d.path.stat().st_size > 20_000

    t = col(ctl, "t")
    lines = drawn["fig_error.png"].lines
    for i, name in enumerate(("t_x (m)", "t_y (m)", "t_z (m)", "x_o", "y_o", "θu_z (rad)")):
        x, y = lines[f"feature error components s − s*/{name}"]
        np.testing.assert_array_equal(x, t)
        np.testing.assert_array_equal(y, col(ctl, "error", i))
    cfg = config.load_run_config(run.out_dir / "config.yaml")
    xd, yd = cfg.task.desired_center
    s = np.array([m["s"] for m in ctl])
    to_goal = np.linalg.norm(s - [0, 0, 0, xd, yd, 0], axis=1)
    np.testing.assert_allclose(lines["feature error norm/‖s − s*_fin‖ (to the goal)"][1], to_goal, rtol=1e-12)

    np.testing.assert_array_equal(drawn["fig_gain.png"].lines["gain λ/λ"][1], col(ctl, "gain"))
    lines = drawn["fig_twist.png"].lines
    np.testing.assert_array_equal(
        lines["camera twist: translation velocity v/v_z"][1], col(ctl, "camera_velocity_cmd", 2)
    )
    np.testing.assert_array_equal(lines["camera twist: rotation velocity ω/ω_x"][1], col(ctl, "camera_velocity_cmd", 3))
    lines = drawn["fig_cable_velocities.png"].lines
    for i in range(8):
        np.testing.assert_array_equal(
            lines[f"cable velocities, commanded/cable {i + 1}"][1], col(ctl, "cable_velocity_cmd", i)
        )
        np.testing.assert_array_equal(lines[f"cable velocities, reported/cable {i + 1}"][1], col(win, "velocities", i))

    lines = drawn["fig_image_trajectory.png"].lines
    px = np.array([m["tag_center_px"] for m in truth])
    u, v = lines["tag centre in the 640×480 px image/tag centre (truth)"]
    np.testing.assert_array_equal(np.c_[u, v], px)
    k = cfg.robot.camera.intrinsics
    desired = [k.fx * xd + k.cx, k.fy * yd + k.cy]
    seg = lines["tag centre in the 640×480 px image/straight segment"]
    np.testing.assert_allclose(np.c_[seg[0], seg[1]], [px[0], desired], rtol=1e-12)
    dev = lines["image deviation from the straight segment/distance to the segment"][1]
    assert dev.max() == pytest.approx(run.metrics["image_deviation_px"]["max"], rel=1e-9)

    lines = drawn["fig_camera_path.png"].lines
    cam = np.array([m["camera_position_base"] for m in truth])
    np.testing.assert_array_equal(np.column_stack(lines["camera path in the base frame F_b/camera (truth)"]), cam)
    goal = (
        se3.pose_to_matrix(cfg.task.tag_pose_base) @ np.linalg.inv(se3.pose_to_matrix(cfg.task.desired_tag_pose_camera))
    )[:3, 3]
    seg = np.column_stack(lines["camera path in the base frame F_b/straight segment"])
    np.testing.assert_allclose(seg, [cam[0], goal], atol=1e-12)
    dev_mm = lines["3D deviation from the straight segment/distance to the segment"][1]
    assert dev_mm.max() == pytest.approx(run.metrics["camera_deviation_m"]["max"] * 1000, rel=1e-9)
    np.testing.assert_allclose(dev_mm, distance_to_segment(cam, cam[0], goal) * 1000, rtol=1e-12)


def _with_tensions(src: Path, dst: Path) -> np.ndarray:
    """Copy a log, adding a ``tensions`` field to every /cdpr/winches message; returns the tensions written."""
    rng = np.random.default_rng(4)
    written = []
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        w = Writer(f_out)
        w.start()
        ids: dict[int, int] = {}
        schemas: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in ids:
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            data = message.data
            if channel.topic == "/cdpr/winches":
                doc = json.loads(data)
                doc["tensions"] = (20 + 5 * rng.random(8)).tolist()
                written.append(doc["tensions"])
                data = json.dumps(doc).encode()
            w.add_message(ids[channel.id], message.log_time, data, message.publish_time, message.sequence)
        w.finish()
    return np.array(written)


def test_tensions_are_drawn_when_the_winches_report_them(run, tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.yaml").write_bytes((run.out_dir / "config.yaml").read_bytes())
    tensions = _with_tensions(run.log_path, d / "log.mcap")
    drawn = {x.path.name: x for x in plot_run(load_series(d), tmp_path / "out")}
    lines = drawn["fig_tensions.png"].lines
    for i in range(8):
        np.testing.assert_array_equal(
            lines[f"cable tensions, reported (/cdpr/winches)/cable {i + 1}"][1], tensions[:, i]
        )


def test_report_on_a_run_writes_the_figures_beside_it_and_links_them(run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "rep"
    monkeypatch.setattr(sys, "argv", ["cdprctl", "report", str(run.out_dir), "--out", str(out)])
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code in (0, None)
    printed = capsys.readouterr().out
    text = (out / "report.md").read_text()
    for name in (
        "fig_error.png",
        "fig_gain.png",
        "fig_twist.png",
        "fig_cable_velocities.png",
        "fig_image_trajectory.png",
        "fig_camera_path.png",
    ):
        assert (out / name).is_file() and f"]({name})" in text and str(out / name) in printed


def test_per_run_figures_of_a_folder_of_runs(run, tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    for c in ("classic", "tracking"):
        experiment.run_experiment(config.build(controller=c, seed=1), runs / c)
    rep = write_report(runs, tmp_path / "rep", per_run=True)
    assert sorted(rep.pages) == [tmp_path / "rep" / c / "report.md" for c in ("classic", "tracking")]
    for c in ("classic", "tracking"):
        assert (tmp_path / "rep" / c / "fig_gain.png").is_file()
        assert "](fig_gain.png)" in (tmp_path / "rep" / c / "report.md").read_text()
    assert "[page](classic/report.md)" in rep.report_path.read_text()
