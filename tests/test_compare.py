"""Comparing runs: metrics and ratios from metrics.json, overlaid lines from the logs, config keys that changed."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

from cdprctl.cli.app import main
from cdprctl.plots.compare import compare_runs
from cdprctl.runner import experiment
from cdprctl.settings import config
from cdprctl.settings.dotted import differing, flatten


def md_rows(text: str, heading: str) -> list[dict[str, str]]:
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    return [dict(zip(head, (c.strip() for c in ln.strip("|").split("|")))) for ln in lines[2:]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("cmp")
    a = experiment.run_experiment(config.build(controller="classic", perturbation="V1", seed=0), base / "a")
    b = experiment.run_experiment(config.build(controller="tracking", perturbation="V1", seed=0), base / "b")
    cfg = config.build(controller="tracking", perturbation="V1", seed=3)
    cfg.robot.adapters["sim"].noise.center_px = 0.5
    c = experiment.run_experiment(cfg, base / "c")
    return a, b, c


def test_flatten_and_differing():
    assert flatten({"a": {"b": 1, "c": [1, 2]}, "d": {}}) == {"a.b": 1, "a.c": [1, 2], "d": {}}
    cfgs = [{"a.b": 1, "x": 2, "t": 5}, {"a.b": 1, "x": 3, "t": 6}, {"a.b": 1, "x": 2, "y": 0}]
    assert differing(cfgs, ignore=["t"]) == ["x", "y"]


@pytest.mark.slow
def test_compare_metrics_ratios_config_and_lines(runs, tmp_path):
    a, b, c = runs
    cmp = compare_runs([a.out_dir, b.out_dir, c.out_dir], tmp_path / "cmp")
    assert cmp.problems == {}
    text = cmp.report_path.read_text()
    rows = {r["metric"]: r for r in md_rows(text, "Metrics")}
    ma, mb, mc = (r.metrics for r in runs)
    assert float(rows["image max (px)"]["B"]) == pytest.approx(mb["image_deviation_px"]["max"], abs=6e-4)
    assert float(rows["3D mean (mm)"]["C"]) == pytest.approx(mc["camera_deviation_m"]["mean"] * 1000, abs=6e-4)
    ratio = mb["camera_deviation_m"]["max"] / ma["camera_deviation_m"]["max"]
    assert rows["3D max (mm)"]["ratio B/A"] == f"{ratio:.2f}×"
    assert rows["status"]["A"] == "converged"
    changed = {r["key"]: r for r in md_rows(text, "Configuration")}
    assert sorted(changed) == ["`controller`", "`robot.adapters.sim.noise.center_px`", "`seed`"]
    assert (changed["`controller`"]["A"], changed["`controller`"]["B"]) == ("classic", "tracking")
    assert (changed["`seed`"]["B"], changed["`seed`"]["C"]) == ("0", "3")
    assert cmp.changed["robot.adapters.sim.noise.center_px"] == [0.1, 0.1, 0.5]
    # every overlaid line is the run's logged data
    assert cmp.figure is not None and cmp.figure.path.stat().st_size > 30_000
    for name, run in zip(cmp.names, runs):
        with open(run.log_path, "rb") as f:
            truth = [
                json.loads(m.data)
                for _s, ch, m in make_reader(f).iter_messages(log_time_order=True)
                if ch.topic == "/sim/truth"
            ]
        u, v = cmp.figure.lines[f"tag centre in the image (dotted: straight segments)/{name}"]
        np.testing.assert_array_equal(np.c_[u, v], [m["tag_center_px"] for m in truth])
        xyz = cmp.figure.lines[f"camera path in F_b (dotted: straight segments)/{name}"]
        np.testing.assert_array_equal(np.column_stack(xyz), [m["camera_position_base"] for m in truth])


@pytest.mark.slow
def test_compare_cli(runs, tmp_path, monkeypatch, capsys):
    a, b, _ = runs
    monkeypatch.delenv("CDPRCTL_DEBUG", raising=False)
    for args, code in (
        ([str(a.out_dir), "--compare"], 2),  # one run: nothing to compare
        ([str(a.out_dir), str(b.out_dir)], 2),  # several PATHs need --compare
        ([str(a.out_dir), str(tmp_path), "--compare", "-o", str(tmp_path / "x")], 2),  # not a run folder
        ([str(a.out_dir), str(b.out_dir), "--compare", "-o", str(tmp_path / "ok")], 0),
    ):
        monkeypatch.setattr(sys, "argv", ["cdprctl", "report", *args])
        with pytest.raises(SystemExit) as info:
            main()
        _, err = capsys.readouterr()
        assert (info.value.code or 0) == code, (args, err)
        if code == 2:
            assert len(err.strip().splitlines()) == 1
    assert (tmp_path / "ok" / "compare.md").is_file() and not (tmp_path / "x").exists()
