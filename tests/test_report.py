"""Reports: report.md and PNGs for run and sweep folders, numbers equal to summary.csv, damaged logs flagged."""

from __future__ import annotations

import csv
import json
import re
import shutil
import signal
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from cdprctl import sweep
from cdprctl.cli.app import main
from cdprctl.report import check_log, collect, load_trajectory, write_report
from cdprctl.runner import experiment
from cdprctl.settings import config

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR", f"{path} is not a PNG"
    assert data[-8:-4] == b"IEND"
    return struct.unpack(">II", data[16:24])


def assert_figure(path: Path) -> None:
    w, h = png_size(path)
    assert 900 <= w <= 3000 and 600 <= h <= 2000, (w, h)
    assert path.stat().st_size > 30_000  # a blank canvas compresses to a few kB


def md_table(text: str, heading: str) -> list[dict[str, str]]:
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in ln.strip("|").split("|")))) for ln in lines[2:]]


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rep") / "s"
    plan = sweep.plan_sweep(controllers=["classic", "tracking"], perturbations=["none", "V1"], seeds=[0, 1])
    sweep.run_sweep(plan, out, jobs=2)
    return out


def test_sweep_report_tables_equal_summary(sweep_dir, tmp_path):
    rep = write_report(sweep_dir, tmp_path / "r")
    assert rep.runs == 8 and rep.problems == {}
    text = rep.report_path.read_text()
    with open(sweep_dir / "summary.csv", newline="") as f:
        summary = {r["run"]: r for r in csv.DictReader(f)}
    table = md_table(text, "Runs")
    assert sorted(r["run"] for r in table) == sorted(summary)
    cols = {  # px as in summary.csv, 3D deviations in mm (summary.csv keeps m)
        "image max (px)": ("image_dev_max_px", 1.0),
        "image mean (px)": ("image_dev_mean_px", 1.0),
        "3D max (mm)": ("camera_dev_max_m", 1000.0),
        "3D mean (mm)": ("camera_dev_mean_m", 1000.0),
    }
    for row in table:
        for head, (col, scale) in cols.items():
            assert float(row[head]) == pytest.approx(float(summary[row["run"]][col]) * scale, abs=0.51e-3)
    groups = md_table(text, "Deviations by group")
    assert [g["group"] for g in groups] == ["A", "B", "C", "D"]
    ratios = {r["perturbation"]: r for r in md_table(text, "Classic / tracking")}
    c = [float(summary[f"classic-V1-s{s}"]["image_dev_mean_px"]) for s in (0, 1)]
    t = [float(summary[f"tracking-V1-s{s}"]["image_dev_mean_px"]) for s in (0, 1)]
    assert ratios["V1"]["image mean ratio"].endswith("×")
    assert float(ratios["V1"]["image mean ratio"].rstrip("×")) == pytest.approx(sum(c) / sum(t), abs=0.006)
    bare = write_report(sweep_dir, tmp_path / "bare", figures=False)  # --no-figures: the same tables
    assert not bare.figures and not list((tmp_path / "bare").glob("*.png"))
    for heading in ("Runs", "Deviations by group", "Classic / tracking"):
        assert md_table(bare.report_path.read_text(), heading) == md_table(text, heading)
    names = sorted(p.name for p in rep.figures)
    assert names == ["fig6_trajectories.png", "fig7_deviations.png"]
    for fig in rep.figures:
        assert_figure(fig)
        assert f"]({fig.name})" in text


@pytest.mark.slow
def test_run_folder_report_and_trajectory_matches_metrics(tmp_path):
    out = experiment.run_experiment(config.build(controller="classic", perturbation="V1", seed=3), tmp_path / "run")
    tr = load_trajectory(out.out_dir)
    # the ideal lines the figures draw are the ones the metrics measure against
    assert tr.image_deviation.max() == pytest.approx(out.metrics["image_deviation_px"]["max"], rel=1e-9)
    assert tr.camera_deviation.mean() == pytest.approx(out.metrics["camera_deviation_m"]["mean"], rel=1e-9)
    assert np.all(tr.tag_px[:, 1] >= 0)
    rep = write_report(out.out_dir)
    assert rep.report_path == out.out_dir / "report.md"
    assert [p.name for p in rep.figures][0] == "fig6_trajectories.png"
    assert "fig_gain.png" in [p.name for p in rep.figures]  # and the per-run figures (tests/test_plots.py)
    experiment.check_out_dir(out.out_dir, force=True)  # its report's files do not stop --force replacing it
    assert_figure(rep.figures[0])
    row = md_table(rep.report_path.read_text(), "Runs")[0]
    assert row["status"] == "converged" and row["log"] == "ok"
    bare = write_report(out.out_dir, tmp_path / "bare", figures=False)
    assert not bare.figures and md_table(bare.report_path.read_text(), "Runs") == [row]
    assert float(row["image max (px)"]) == pytest.approx(out.metrics["image_deviation_px"]["max"], abs=6e-4)


def test_no_figures_writes_tables_and_no_png(sweep_dir, tmp_path, monkeypatch, capsys):
    """report --no-figures: no PNG written, report.md says so (its tables equal the drawn ones: the tests above)."""
    monkeypatch.setattr(
        sys, "argv", ["cdprctl", "report", str(sweep_dir), "--out", str(tmp_path / "bare"), "--no-figures"]
    )
    with pytest.raises(SystemExit) as info:
        main()
    out, _ = capsys.readouterr()
    assert info.value.code in (0, None) and "figure " not in out and "report " in out
    bare = (tmp_path / "bare" / "report.md").read_text()
    assert not list((tmp_path / "bare").glob("*.png"))
    assert "Figures not drawn (`--no-figures`)." in bare and "![" not in bare
    run = sweep_dir / "classic-none-s0"
    monkeypatch.setattr(sys, "argv", ["cdprctl", "report", str(run), str(run), "--compare", "--no-figures"])
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 2 and "--no-figures" in capsys.readouterr().err


def test_damaged_log_is_flagged_and_the_others_reported(sweep_dir, tmp_path, monkeypatch, capsys):
    damaged = tmp_path / "s"
    shutil.copytree(sweep_dir, damaged)
    log = damaged / "tracking-V1-s0" / "log.mcap"
    data = log.read_bytes()
    log.write_bytes(data[: len(data) // 2])
    assert "damaged" in check_log(log, 1)
    monkeypatch.setattr(sys, "argv", ["cdprctl", "report", str(damaged)])
    with pytest.raises(SystemExit) as info:
        main()
    _, err = capsys.readouterr()
    assert info.value.code in (0, None)
    assert "tracking-V1-s0: log.mcap is damaged" in err
    text = (damaged / "report.md").read_text()
    table = {r["run"]: r for r in md_table(text, "Runs")}
    assert table["tracking-V1-s0"]["log"] == "**problem**"
    assert sum(r["log"] == "ok" for r in table.values()) == 7
    assert "`tracking-V1-s0`: log.mcap is damaged" in text.split("## Problems", 1)[1]
    # the group still has a trajectory: the other seed's
    assert re.search(r"D: tracking, V1 seed 1", text)
    assert_figure(damaged / "fig6_trajectories.png")


def test_check_log_counts_samples(sweep_dir):
    log = sweep_dir / "classic-none-s0" / "log.mcap"
    it = json.loads((sweep_dir / "classic-none-s0" / "metrics.json").read_text())["iterations"]
    assert check_log(log, it) is None
    assert "incomplete" in check_log(log, it + 5)


@pytest.mark.parametrize("make", ["empty", "files", "missing"])
def test_no_runs_exits_2(tmp_path, monkeypatch, capsys, make):
    target = tmp_path / "x"
    if make != "missing":
        target.mkdir()
    if make == "files":
        (target / "notes.txt").write_text("no runs here")
    monkeypatch.setattr(sys, "argv", ["cdprctl", "report", str(target)])
    monkeypatch.delenv("CDPRCTL_DEBUG", raising=False)
    with pytest.raises(SystemExit) as info:
        main()
    _, err = capsys.readouterr()
    assert info.value.code == 2
    assert len(err.strip().splitlines()) == 1 and str(target) in err
    assert not (target / "report.md").exists()


@pytest.mark.slow
def test_a_signal_interrupted_run_is_whole_in_every_report(tmp_path):
    """An interrupted loop writes one truth sample per iteration (not one more): not damaged, for RUN and FOLDER."""
    from conftest import interrupt_run

    runs = tmp_path / "runs"
    out = runs / "r"
    code, err = interrupt_run(["--realtime"], out, 0.5, signal.SIGTERM)
    assert code == 130, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "aborted" and m["stop_reason"] == "interrupted by SIGTERM" and m["iterations"] > 0
    assert check_log(out / "log.mcap", m["iterations"], aborted=True) is None
    assert "incomplete" in check_log(out / "log.mcap", m["iterations"] + 1, aborted=True)
    for target in (out, runs):
        rep = write_report(target, tmp_path / f"rep-{target.name}")
        assert rep.problems == {}, rep.problems
        assert md_table(rep.report_path.read_text(), "Runs")[0]["log"] == "ok"


def test_report_on_one_run_folder_checks_its_log(tmp_path):
    out = experiment.run_experiment(config.build(controller="classic", seed=0), tmp_path / "run")
    data = out.log_path.read_bytes()
    out.log_path.write_bytes(data[: len(data) // 2])
    rep = write_report(out.out_dir, tmp_path / "rep", figures=False)
    assert "log.mcap is damaged" in rep.problems["run"]
    assert md_table(rep.report_path.read_text(), "Runs")[0]["log"] == "**problem**"


@pytest.mark.parametrize(
    "damage, problem",
    [
        (
            lambda d: (d / "metrics.json").write_text(
                (d / "metrics.json").read_text().replace('"iterations": ', '"iterations": "x", "_": ')
            ),
            "metrics.json is damaged (iterations is not a non-negative integer)",
        ),
        (lambda d: (d / "metrics.json").write_text("[1, 2]"), "metrics.json is damaged (not a JSON object)"),
        (
            lambda d: (d / "config.yaml").write_text((d / "config.yaml").read_text().replace("seed: 0", "seed: zero")),
            "config.yaml is damaged",
        ),
        (
            lambda d: (d / "config.yaml").write_text((d / "config.yaml").read_text().replace("seed: 0", "seed: 4")),
            "metrics.json and config.yaml disagree on seed",
        ),
    ],
)
def test_wrong_typed_or_disagreeing_files_are_problems(tmp_path, damage, problem):
    out = experiment.run_experiment(config.build(controller="classic", seed=0), tmp_path / "run")
    damage(out.out_dir)
    for target in (out.out_dir, tmp_path):
        rep = write_report(target, tmp_path / "rep", figures=False)  # problems are found without drawing
        assert problem in rep.problems["run"], rep.problems


@pytest.mark.slow
def test_a_killed_run_keeps_its_group_from_config_yaml(tmp_path):
    """No metrics.json (killed): controller and seed come from config.yaml, and no '?' group row appears."""
    for c in ("classic", "tracking"):
        experiment.run_experiment(config.build(controller=c, perturbation="V1", seed=2), tmp_path / f"{c}")
    (tmp_path / "tracking" / "metrics.json").unlink()
    rep = write_report(tmp_path, tmp_path / "rep")
    text = rep.report_path.read_text()
    row = {r["run"]: r for r in md_table(text, "Runs")}["tracking"]
    assert (row["controller"], row["perturbation"], row["seed"]) == ("tracking", "V1", "2")
    assert "metrics.json is missing" in rep.problems["tracking"]
    groups = md_table(text, "Deviations by group")
    assert [(g["controller"], g["perturbation"]) for g in groups] == [("classic", "V1"), ("tracking", "V1")]
    (tmp_path / "tracking" / "config.yaml").unlink()  # nothing says what it was: it joins no group
    groups = md_table(write_report(tmp_path, tmp_path / "rep").report_path.read_text(), "Deviations by group")
    assert [(g["controller"], g["perturbation"]) for g in groups] == [("classic", "V1")]


def test_a_run_aborted_at_its_first_iteration_has_no_deviations(tmp_path):
    """One sample deviates from nothing: null deviations, left out of the group means."""
    cfg = config.build(controller="classic", seed=0)
    box = cfg.robot.workspace  # a box that the start is outside of
    box.min_m = [box.min_m[0] - 10.0, box.min_m[1], box.min_m[2]]
    box.max_m = [box.max_m[0] - 10.0, box.max_m[1], box.max_m[2]]
    out = experiment.run_experiment(cfg, tmp_path / "a")
    assert out.metrics["status"] == "aborted" and "workspace box" in out.metrics["stop_reason"]
    assert out.metrics["iterations"] == 0
    assert out.metrics["image_deviation_px"] == {"max": None, "mean": None}
    assert out.metrics["camera_deviation_m"] == {"max": None, "mean": None}
    good = experiment.run_experiment(config.build(controller="classic", seed=0), tmp_path / "b")
    assert collect(tmp_path / "a")[3] == {}  # whole: an aborted run with one sample
    rows = [collect(tmp_path / d)[1][0] for d in ("a", "b")]
    (agg,) = sweep.aggregate(rows, [])
    assert (agg["runs"], agg["ok"], agg["aborted"]) == (2, 1, 1)  # shown apart, never averaged in
    assert agg["image_dev_max_px_mean"] == good.metrics["image_deviation_px"]["max"]


def test_a_folder_of_runs_groups_by_adapter_plant_and_what_differs_and_keeps_aborted_runs_apart(tmp_path):
    """sim runs with different noise, and an aborted run, are not averaged into one group."""
    runs = tmp_path / "runs"
    for seed in (0, 1):
        experiment.run_experiment(config.build(controller="tracking", seed=seed), runs / f"quiet-s{seed}")
        cfg = config.build(controller="tracking", seed=seed)
        cfg.robot.adapters["sim"].noise.center_px = 1.0
        experiment.run_experiment(cfg, runs / f"noisy-s{seed}")
    # an aborted run of the quiet group (a copy whose metrics say a safety stop, with huge deviations)
    shutil.copytree(runs / "quiet-s1", runs / "aborted")
    m = json.loads((runs / "aborted" / "metrics.json").read_text())
    m.update(status="aborted", stop_reason="safety stop: test", camera_deviation_m={"max": 1.0, "mean": 1.0})
    (runs / "aborted" / "metrics.json").write_text(json.dumps(m))
    kind, rows, settings, problems = collect(runs)
    assert kind == "runs" and problems == {}
    assert settings == ["adapter", "plant", "robot.adapters.sim.noise.center_px"]
    text = write_report(runs, tmp_path / "rep", figures=False).report_path.read_text()
    groups = md_table(text, "Deviations by group")
    assert len(groups) == 2
    by_noise = {g["robot.adapters.sim.noise.center_px"]: g for g in groups}
    assert all(g["plant"] == "kinematic" and g["adapter"] == "sim" for g in groups)
    for name, value in (("noisy", "1.0"), ("quiet", "0.1")):
        ms = [json.loads((runs / f"{name}-s{s}" / "metrics.json").read_text()) for s in (0, 1)]
        mean = sum(m["camera_deviation_m"]["mean"] for m in ms) / 2 * 1000
        assert by_noise[value]["n"] == "2"
        assert float(by_noise[value]["3D mean (mm)"].split(" ± ")[0]) == pytest.approx(mean, abs=6e-4)
    assert by_noise["0.1"]["aborted"] == "1" and by_noise["1.0"]["aborted"] == "0"
    apart = md_table(text, "Not averaged")
    assert [r["run"] for r in apart] == ["aborted"] and apart[0]["stop reason or error"] == "safety stop: test"


def test_a_move_folder_is_reported_as_a_move(tmp_path):
    from cdprctl.runner.session import prepare_goto, run_move

    cfg = config.build(controller="classic", seed=0)
    prep = prepare_goto(cfg, "goal")
    out = tmp_path / "runs" / "move"
    result = run_move(prep, out=out)
    assert result.status == "done" and (out / "move.json").is_file()
    rep = write_report(out, tmp_path / "rep")
    assert rep.problems == {}
    text = rep.report_path.read_text()
    assert "metrics.json is missing" not in text and "## Move" in text
    fields = {r["field"]: r["value"] for r in md_table(text, "Move")}
    doc = json.loads((out / "move.json").read_text())
    assert fields["status"] == "done"
    assert float(fields["max_tracking_error (mm)"].split()[0]) == pytest.approx(
        doc["max_tracking_error_m"] * 1000, abs=6e-4
    )
    assert "fig_tracking_error.png" in [p.name for p in rep.figures]
    # in a folder of runs: listed under Moves, not as a failed run
    experiment.run_experiment(cfg, tmp_path / "runs" / "run")
    rep = write_report(tmp_path / "runs", tmp_path / "rep2", figures=False)
    text = rep.report_path.read_text()
    assert rep.problems == {}
    assert [r["move"] for r in md_table(text, "Moves")] == ["move"]
    assert [r["run"] for r in md_table(text, "Runs")] == ["run"]


@pytest.mark.slow
def test_groups_differing_only_past_what_a_cell_shows_stay_apart(tmp_path):
    """Two geometries whose lists differ in the last exit point: two groups, though their cells read alike."""
    runs = tmp_path / "runs"
    experiment.run_experiment(config.build(controller="classic", seed=0), runs / "a")
    cfg = config.build(controller="classic", seed=0)
    cfg.robot.geometry.exit_points_m[7][2] += 1e-4
    experiment.run_experiment(cfg, runs / "b")
    kind, rows, settings, _ = collect(runs)
    assert settings == ["adapter", "plant", "robot.geometry.exit_points_m"]
    groups = md_table(write_report(runs, tmp_path / "rep").report_path.read_text(), "Deviations by group")
    assert len(groups) == 2 and [g["n"] for g in groups] == ["1", "1"]
    cells = [g["robot.geometry.exit_points_m"] for g in groups]
    assert cells[0] == cells[1] and cells[0].endswith("…")  # the cell is cut; the groups are not merged
