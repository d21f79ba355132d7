"""Sweeps: the matrix, identical metrics to single runs, resume, failures recorded, bad input before any run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from cdprctl import config, experiment, sweep

SMALL = dict(controllers=["classic", "tracking"], perturbations=["none", "V1"], seeds=[0, 1],
             sets=["task.tracking.t_full_s=6,9"])


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> sweep.SweepResult:
    """2 controllers x 2 perturbations x 2 t_full values x 2 seeds = 16 runs, on 2 workers."""
    out = tmp_path_factory.mktemp("sweep") / "s"
    return sweep.run_sweep(sweep.plan_sweep(**SMALL), out, jobs=2)


def test_matrix_rows_and_columns(small):
    summary = rows(small.summary_path)
    assert len(summary) == 16
    assert list(summary[0])[:10] == ["run", "controller", "perturbation", "seed", "task.tracking.t_full_s", "status",
                                     "image_dev_max_px", "image_dev_mean_px", "camera_dev_max_m", "camera_dev_mean_m"]
    combos = {(r["controller"], r["perturbation"], r["task.tracking.t_full_s"], r["seed"]) for r in summary}
    assert len(combos) == 16
    assert {r["status"] for r in summary} == {"converged"}
    for r in summary:  # every row has its run folder (DESIGN §8)
        assert {p.name for p in (small.out_dir / r["run"]).iterdir()} >= {"log.mcap", "metrics.json", "config.yaml"}
    agg = rows(small.aggregate_path)
    assert len(agg) == 8
    assert {a["group"] for a in agg} == {"A", "B", "C", "D"}
    assert all(a["runs"] == a["ok"] == "2" for a in agg)
    # the aggregate is the statistics of the summary's rows
    a = next(a for a in agg if a["controller"] == "tracking" and a["perturbation"] == "V1"
             and a["task.tracking.t_full_s"] == "6")
    xs = [float(r["image_dev_max_px"]) for r in summary if r["controller"] == "tracking"
          and r["perturbation"] == "V1" and r["task.tracking.t_full_s"] == "6"]
    assert float(a["image_dev_max_px_mean"]) == pytest.approx(sum(xs) / 2)
    assert float(a["image_dev_max_px_max"]) == max(xs)
    assert float(a["image_dev_max_px_std"]) == pytest.approx(abs(xs[0] - xs[1]) / 2 ** 0.5)


def test_the_axis_changes_tracking_only(small):
    by = {(r["controller"], r["perturbation"], r["task.tracking.t_full_s"], r["seed"]): r for r in rows(small.summary_path)}
    c6, c9 = by[("classic", "V1", "6", "0")], by[("classic", "V1", "9", "0")]
    t6, t9 = by[("tracking", "V1", "6", "0")], by[("tracking", "V1", "9", "0")]
    assert c6["image_dev_max_px"] == c9["image_dev_max_px"]  # the classic law has no t_full
    assert t6["image_dev_max_px"] != t9["image_dev_max_px"]
    assert float(t9["duration_s"]) > 9.0 > float(t6["duration_s"])


def test_metrics_equal_single_runs(small, tmp_path):
    for rec in small.records[::5]:
        cfg = config.build(controller=rec.run.controller, perturbation=rec.run.perturbation, seed=rec.run.seed)
        cfg.task.tracking.t_full_s = float(rec.run.settings["task.tracking.t_full_s"])
        single = experiment.run_experiment(cfg, tmp_path / rec.run.name)
        assert single.metrics == rec.metrics
        assert json.loads((small.out_dir / rec.run.name / "metrics.json").read_text()) == single.metrics


def test_resume_skips_finished_runs(small, tmp_path):
    plan = sweep.plan_sweep(controllers=["classic", "tracking"], perturbations=["V1"], seeds=[0, 1, 2])
    out = tmp_path / "s"
    first = sweep.run_sweep(plan, out, jobs=2)
    assert (first.executed, first.skipped) == (6, 0)
    before = (out / "summary.csv").read_text()
    (out / "classic-V1-s1" / "metrics.json").unlink()  # interrupted mid-run
    cfg_path = out / "tracking-V1-s2" / "config.yaml"  # planned differently last time
    cfg_path.write_text(cfg_path.read_text().replace("seed: 2", "seed: 9"))
    m_path = out / "tracking-V1-s0" / "metrics.json"  # cut short by a signal: aborted, but not finished
    m = json.loads(m_path.read_text())
    m_path.write_text(json.dumps({**m, "status": "aborted", "stop_reason": "interrupted by SIGTERM"}))
    seen = []
    again = sweep.run_sweep(plan, out, jobs=2, on_result=seen.append)
    assert (again.executed, again.skipped) == (3, 3)
    assert sorted(r.run.name for r in again.records if not r.skipped) == [
        "classic-V1-s1", "tracking-V1-s0", "tracking-V1-s2"]
    assert len(seen) == 6
    assert (out / "summary.csv").read_text() == before


def test_a_failing_run_is_recorded_and_the_sweep_completes(tmp_path):
    plan = sweep.plan_sweep(controllers=["classic", "tracking"], perturbations=["none"], seeds=[0, 1])
    out = tmp_path / "s"
    out.mkdir()
    (out / "sweep.json").write_text("{}")
    (out / "tracking-none-s0").write_text("in the way")  # the worker cannot create this run folder
    result = sweep.run_sweep(plan, out, jobs=2)
    status = {r["run"]: r for r in rows(out / "summary.csv")}
    assert status["tracking-none-s0"]["status"] == "failed"
    assert "InputError" in status["tracking-none-s0"]["error"]
    assert "not a folder" in status["tracking-none-s0"]["error"]
    assert status["tracking-none-s0"]["image_dev_max_px"] == ""
    assert [status[n]["status"] for n in ("classic-none-s0", "classic-none-s1", "tracking-none-s1")] == ["converged"] * 3
    assert result.count("failed") == 1
    agg = {(a["controller"]): a for a in rows(out / "aggregate.csv")}
    assert (agg["tracking"]["ok"], agg["tracking"]["failed"]) == ("1", "1")


def test_an_exception_in_process_is_recorded(tmp_path, monkeypatch):
    real = sweep.run_experiment

    def flaky(cfg, out, **kw):
        if cfg.seed == 1:
            raise RuntimeError("winch on fire\nsecond line")
        return real(cfg, out, **kw)

    monkeypatch.setattr(sweep, "run_experiment", flaky)
    plan = sweep.plan_sweep(controllers=["classic"], perturbations=["none"], seeds=[0, 1, 2])
    result = sweep.run_sweep(plan, tmp_path / "s", jobs=1)
    assert [r.status for r in result.records] == ["converged", "failed", "converged"]
    assert result.records[1].error == "RuntimeError: winch on fire second line"




@pytest.mark.parametrize("args, message", [
    (["--controller", "pid"], "--controller: unknown controller 'pid'"),
    (["--perturbation", "V3"], "--perturbation: unknown perturbation profile 'V3'"),
    (["--perturbation", "V1", "--perturbation", "missing.yaml"], "missing.yaml: no such file"),
    (["--set", "task.tracking.t_fulls=3"], "unknown task setting 'task.tracking.t_fulls'"),
    (["--set", "task.tracking.t_full_s=9,-1"], "task.tracking.t_full_s: Input should be greater than 0"),
    (["--set", "task.nope.x=1"], "unknown task setting 'task.nope.x'"),
    (["--set", "t_full_s"], "expected task.SETTING=VALUE"),
    (["--repeat", "2", "--seeds", "1,2"], "give --repeat or --seeds, not both"),
    (["--seeds", "1,a"], "--seeds: '" + "a' is not a seed"),
])
def test_bad_input_exits_2_before_any_run(monkeypatch, cli, tmp_path, args, message):
    out = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", str(out), *args)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert "Traceback" not in err
    assert not out.exists()


def test_cli_sweep_and_not_a_sweep_folder(monkeypatch, cli, tmp_path):
    out = tmp_path / "s"
    code, stdout, _ = cli("sweep", "-q", "--out", str(out), "--controller", "tracking",
                           "-p", "V2", "--seeds", "3-4", "--jobs", "2")
    assert code == 0
    assert [r["run"] for r in rows(out / "summary.csv")] == ["tracking-V2-s3", "tracking-V2-s4"]
    assert "F     tracking   V2" in stdout
    code, stdout, _ = cli("sweep", "-q", "--out", str(out), "--controller", "tracking",
                           "-p", "V2", "--seeds", "3-4")
    assert code == 0 and "0 run now, 2 already done" in stdout
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    code, _, err = cli("sweep", "-q", "--out", str(other), "--seeds", "0")
    assert code == 2 and "holds no sweep" in err


def test_the_full_default_matrix(monkeypatch, cli, tmp_path):
    """The paper's 90 runs with the defaults: all converge, and tracking deviates less on average under V1/V2."""
    out = tmp_path / "paper"
    code, _, err = cli("sweep", "-q", "--out", str(out))
    assert code == 0, err
    summary = rows(out / "summary.csv")
    assert len(summary) == 90
    assert {r["status"] for r in summary} == {"converged"}
    assert len({(r["controller"], r["perturbation"], r["seed"]) for r in summary}) == 90
    groups = {(r["controller"], r["perturbation"]): r for r in rows(out / "aggregate.csv")}
    assert len(groups) == 6
    for p in ("V1", "V2"):
        c, t = groups[("classic", p)], groups[("tracking", p)]
        for col in ("image_dev_mean_px_mean", "camera_dev_mean_m_mean", "camera_dev_max_m_mean"):
            assert float(t[col]) * 3 < float(c[col]), (p, col)


def test_aggregate_statistics_against_the_statistics_module():
    """mean, sample std and max over the runs with metrics: failed, pending and NaN values left out."""
    import math
    import statistics

    vals = [3.0, 1.5, 4.25, 2.0, 9.5]
    rows_ = [{"controller": "tracking", "perturbation": "V1", "status": "converged",
              **{c: v * (i + 1) for i, c in enumerate(sweep.AGGREGATED)}} for v in vals]
    rows_[2]["image_dev_mean_px"] = math.nan  # a metric that could not be computed
    rows_ += [{"controller": "tracking", "perturbation": "V1", "status": s, **{c: 1e9 for c in sweep.AGGREGATED}}
              for s in (sweep.FAILED, sweep.PENDING)]
    rows_.append({"controller": "classic", "perturbation": "V1", "status": "timeout",
                  **{c: 7.0 for c in sweep.AGGREGATED}})
    tracking, classic = sweep.aggregate(rows_, [])
    assert (tracking["runs"], tracking["ok"], tracking["failed"], tracking["pending"]) == (7, 5, 1, 1)
    for i, col in enumerate(sweep.AGGREGATED):
        xs = [v * (i + 1) for k, v in enumerate(vals) if not (col == "image_dev_mean_px" and k == 2)]
        assert tracking[f"{col}_mean"] == pytest.approx(statistics.fmean(xs))
        assert tracking[f"{col}_std"] == pytest.approx(statistics.stdev(xs))
        assert tracking[f"{col}_max"] == max(xs)
    assert classic["ok"] == 1 and classic["image_dev_max_px_mean"] == 7.0
    assert math.isnan(classic["image_dev_max_px_std"])  # one run: no sample std
