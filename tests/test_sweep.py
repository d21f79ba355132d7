"""Sweeps: the matrix, identical metrics to single runs, resume, failures recorded, bad input before any run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from cdprctl import outputs, sweep
from cdprctl.errors import InputError
from cdprctl.runner import experiment
from cdprctl.settings import config

SMALL = dict(
    controllers=["classic", "tracking"], perturbations=["none", "V1"], seeds=[0, 1], sets=["task.tracking.t_full_s=6,9"]
)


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
    assert list(summary[0])[:10] == [
        "run",
        "controller",
        "perturbation",
        "seed",
        "task.tracking.t_full_s",
        "status",
        "image_dev_max_px",
        "image_dev_mean_px",
        "camera_dev_max_m",
        "camera_dev_mean_m",
    ]
    combos = {(r["controller"], r["perturbation"], r["task.tracking.t_full_s"], r["seed"]) for r in summary}
    assert len(combos) == 16
    assert {r["status"] for r in summary} == {"converged"}
    for r in summary:  # every row has its run folder
        assert {p.name for p in (small.out_dir / r["run"]).iterdir()} >= {"log.mcap", "metrics.json", "config.yaml"}
    agg = rows(small.aggregate_path)
    assert len(agg) == 8
    assert {a["group"] for a in agg} == {"A", "B", "C", "D"}
    assert all(a["runs"] == a["ok"] == "2" for a in agg)
    # the aggregate is the statistics of the summary's rows
    a = next(
        a
        for a in agg
        if a["controller"] == "tracking" and a["perturbation"] == "V1" and a["task.tracking.t_full_s"] == "6"
    )
    xs = [
        float(r["image_dev_max_px"])
        for r in summary
        if r["controller"] == "tracking" and r["perturbation"] == "V1" and r["task.tracking.t_full_s"] == "6"
    ]
    assert float(a["image_dev_max_px_mean"]) == pytest.approx(sum(xs) / 2)
    assert float(a["image_dev_max_px_max"]) == max(xs)
    assert float(a["image_dev_max_px_std"]) == pytest.approx(abs(xs[0] - xs[1]) / 2**0.5)


def test_the_axis_changes_tracking_only(small):
    by = {
        (r["controller"], r["perturbation"], r["task.tracking.t_full_s"], r["seed"]): r
        for r in rows(small.summary_path)
    }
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
        "classic-V1-s1",
        "tracking-V1-s0",
        "tracking-V1-s2",
    ]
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
    assert [status[n]["status"] for n in ("classic-none-s0", "classic-none-s1", "tracking-none-s1")] == [
        "converged"
    ] * 3
    assert result.count("failed") == 1
    agg = {(a["controller"]): a for a in rows(out / "aggregate.csv")}
    assert (agg["tracking"]["ok"], agg["tracking"]["failed"]) == ("1", "1")


def test_an_exception_in_process_is_recorded(tmp_path, monkeypatch):
    from cdprctl.sweep import execute

    real = execute.run_experiment

    def flaky(cfg, out, **kw):
        if cfg.seed == 1:
            raise RuntimeError("winch on fire\nsecond line")
        return real(cfg, out, **kw)

    monkeypatch.setattr(execute, "run_experiment", flaky)
    plan = sweep.plan_sweep(controllers=["classic"], perturbations=["none"], seeds=[0, 1, 2])
    result = sweep.run_sweep(plan, tmp_path / "s", jobs=1)
    assert [r.status for r in result.records] == ["converged", "failed", "converged"]
    assert result.records[1].error == "RuntimeError: winch on fire second line"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--controller", "pid"], "--controller: unknown controller 'pid'"),
        (["--perturbation", "V3"], "--perturbation: unknown perturbation profile 'V3'"),
        (["--perturbation", "V1", "--perturbation", "missing.yaml"], "missing.yaml: no such file"),
        (["--set", "task.tracking.t_fulls=3"], "unknown task setting 'task.tracking.t_fulls'"),
        (["--set", "task.tracking.t_full_s=9,-1"], "task.tracking.t_full_s: Input should be greater than 0"),
        (["--set", "task.nope.x=1"], "unknown task setting 'task.nope.x'"),
        (["--set", "t_full_s"], "expected task.SETTING=VALUE"),
        (["--repeat", "2", "--seeds", "1,2"], "give --repeat or --seeds, not both"),
        (["--seeds", "1,a"], "--seeds: '" + "a' is not a seed"),
    ],
)
def test_bad_input_exits_2_before_any_run(monkeypatch, cli, tmp_path, args, message):
    out = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", str(out), *args)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert "Traceback" not in err
    assert not out.exists()


def test_cli_sweep_and_not_a_sweep_folder(monkeypatch, cli, tmp_path):
    out = tmp_path / "s"
    code, stdout, _ = cli(
        "sweep", "-q", "--out", str(out), "--controller", "tracking", "-p", "V2", "--seeds", "3-4", "--jobs", "2"
    )
    assert code == 0
    assert [r["run"] for r in rows(out / "summary.csv")] == ["tracking-V2-s3", "tracking-V2-s4"]
    assert "F     tracking   V2" in stdout
    code, stdout, _ = cli("sweep", "-q", "--out", str(out), "--controller", "tracking", "-p", "V2", "--seeds", "3-4")
    assert code == 0 and "0 run now, 2 already done" in stdout
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    code, _, err = cli("sweep", "-q", "--out", str(other), "--seeds", "0")
    assert code == 2 and "holds no sweep" in err


@pytest.mark.slow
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
    rows_ = [
        {
            "controller": "tracking",
            "perturbation": "V1",
            "status": "converged",
            **{c: v * (i + 1) for i, c in enumerate(sweep.AGGREGATED)},
        }
        for v in vals
    ]
    rows_[2]["image_dev_mean_px"] = math.nan  # a metric that could not be computed
    rows_ += [
        {"controller": "tracking", "perturbation": "V1", "status": s, **{c: 1e9 for c in sweep.AGGREGATED}}
        for s in (sweep.FAILED, sweep.PENDING)
    ]
    rows_.append(
        {"controller": "classic", "perturbation": "V1", "status": "timeout", **{c: 7.0 for c in sweep.AGGREGATED}}
    )
    tracking, classic = sweep.aggregate(rows_, [])
    assert (tracking["runs"], tracking["ok"], tracking["failed"], tracking["pending"]) == (7, 5, 1, 1)
    for i, col in enumerate(sweep.AGGREGATED):
        xs = [v * (i + 1) for k, v in enumerate(vals) if not (col == "image_dev_mean_px" and k == 2)]
        assert tracking[f"{col}_mean"] == pytest.approx(statistics.fmean(xs))
        assert tracking[f"{col}_std"] == pytest.approx(statistics.stdev(xs))
        assert tracking[f"{col}_max"] == max(xs)
    assert classic["ok"] == 1 and classic["image_dev_max_px_mean"] == 7.0
    assert math.isnan(classic["image_dev_max_px_std"])  # one run: no sample std


@pytest.mark.parametrize("what", ["sweep", "run"])
def test_a_second_writer_of_a_locked_folder_is_refused(cli, tmp_path, what):
    """While one process writes a sweep or run folder (it holds the lock), another is refused, exit 2."""
    out = tmp_path / "x"
    out.mkdir()
    if what == "sweep":
        (out / "sweep.json").write_text("{}")
        args = ["sweep", "-q", "--out", out, "--controller", "classic", "-p", "none", "--seeds", "0"]
    else:
        args = ["run", "--out", out]
    with outputs.folder_lock(out, f"{what} folder"):
        code, _, err = cli(*args)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "in use by another cdprctl process" in err and str(out) in err
    assert sorted(p.name for p in out.iterdir()) == (["sweep.json"] if what == "sweep" else [])
    code, _, err = cli(*args)  # once the other writer is gone
    assert code == 0, err


def test_a_sweeps_run_folder_locked_by_another_writer_fails_that_run(tmp_path):
    plan = sweep.plan_sweep(controllers=["classic"], perturbations=["none"], seeds=[0, 1])
    out = tmp_path / "s"
    (out / "classic-none-s1").mkdir(parents=True)
    (out / "sweep.json").write_text("{}")
    with outputs.folder_lock(out / "classic-none-s1"):
        result = sweep.run_sweep(plan, out, jobs=1)
    assert [r.status for r in result.records] == ["converged", "failed"]
    assert "in use by another cdprctl process" in result.records[1].error


def test_reversed_seed_range_and_equal_values_are_refused(cli, tmp_path):
    with pytest.raises(InputError, match="reversed range"):
        sweep.parse_seeds("0,9-5")
    assert sweep.parse_seeds("0,5-9") == [0, 5, 6, 7, 8, 9]
    out = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", out, "--seeds", "0,9-5")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--seeds: '9-5' is a reversed range" in err, err
    code, _, err = cli("sweep", "-q", "--out", out, "--seeds", "0", "--set", "task.tracking.t_full_s=9,9.0,9e0")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "'9' and '9.0' are the same value" in err and not out.exists()


def test_huge_matrices_are_refused_before_anything_is_built(cli, tmp_path):
    out = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", out, "--seeds", "0-999999999")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "1,000,000,000 runs planned" in err and "limit of 10,000" in err and "--max-runs" in err
    code, _, err = cli("sweep", "-q", "--out", out, "--repeat", "1000000000")
    assert code == 2 and "6,000,000,000 runs planned" in err, err
    code, _, err = cli(
        "sweep",
        "-q",
        "--out",
        out,
        "--seeds",
        "0-99",
        "--set",
        "task.tracking.t_full_s=6,9",
        "--controller",
        "tracking",
        "-p",
        "none",
        "--max-runs",
        "100",
    )
    assert code == 2 and "200 runs planned" in err and "limit of 100" in err, err
    assert not out.exists()
    plan = sweep.plan_sweep(controllers=["tracking"], perturbations=["none"], seeds=range(150), max_runs=150)
    assert len(plan.runs) == 150


def test_jobs_are_capped_at_the_cores_and_the_runs(tmp_path):
    plan = sweep.plan_sweep(controllers=["classic"], perturbations=["none"], seeds=[0, 1])
    result = sweep.run_sweep(plan, tmp_path / "s", jobs=100000)
    assert result.jobs == min(2, sweep.default_jobs())
    assert result.count("converged") == 2


@pytest.mark.slow
def test_robot_settings_are_sweep_axes(cli, tmp_path):
    out = tmp_path / "s"
    code, stdout, err = cli(
        "sweep",
        "-q",
        "--out",
        out,
        "--controller",
        "classic",
        "-p",
        "V1",
        "--seeds",
        "0",
        "--set",
        "robot.cables.winch_lag_s=0.05,0.2",
        "--report",
    )
    assert code == 0, err
    summary = rows(out / "summary.csv")
    assert [r["robot.cables.winch_lag_s"] for r in summary] == ["0.05", "0.2"]
    assert [r["run"] for r in summary] == ["classic-V1-winch_lag_s0.05-s0", "classic-V1-winch_lag_s0.2-s0"]
    assert summary[0]["image_dev_max_px"] != summary[1]["image_dev_max_px"]  # the lag changes the run
    for r, lag in zip(summary, (0.05, 0.2)):
        cfg = config.load_run_config(out / r["run"] / "config.yaml")
        assert cfg.robot.cables.winch_lag_s == lag
    agg = rows(out / "aggregate.csv")
    assert [a["robot.cables.winch_lag_s"] for a in agg] == ["0.05", "0.2"]
    assert "winch_lag_s" in stdout
    report = (out / "report.md").read_text()
    assert "swept settings: robot.cables.winch_lag_s" in report
    # checked before any run, like the task keys
    bad = tmp_path / "bad"
    for spec, message in [
        ("robot.cables.winch_lag_s=0.1,-1", "robot.cables.winch_lag_s"),
        ("robot.cables.nope=1", "unknown robot setting 'robot.cables.nope'"),
        ("robot.adapters.sim.nope=1", "unknown robot setting 'robot.adapters.sim.nope'"),
    ]:
        code, _, err = cli("sweep", "-q", "--out", bad, "--seeds", "0", "--set", spec)
        assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, (spec, err)
    assert not bad.exists()


def test_settings_left_out_of_the_dump_while_off_are_sweep_axes():
    """``adapters.sim.latency_s`` is not in a config dump while it is 0, yet it is a setting to sweep."""
    plan = sweep.plan_sweep(
        controllers=["smooth"],
        perturbations=["V1"],
        seeds=[0],
        sets=["robot.adapters.sim.latency_s=0,0.1", "robot.adapters.sim.encoders.noise_m=0,1e-4"],
    )
    got = [
        (r.config.robot.adapters["sim"].latency_s, r.config.robot.adapters["sim"].encoders.noise_m) for r in plan.runs
    ]
    assert got == [(0.0, 0.0), (0.0, 1e-4), (0.1, 0.0), (0.1, 1e-4)]
    assert [r.settings["robot.adapters.sim.latency_s"] for r in plan.runs] == ["0", "0", "0.1", "0.1"]
    with pytest.raises(InputError, match="'0.1' and '1e-1' are the same value"):
        sweep.plan_sweep(
            controllers=["smooth"], perturbations=["V1"], seeds=[0], sets=["robot.adapters.sim.latency_s=0.1,1e-1"]
        )
    with pytest.raises(InputError, match="robot.adapters.sim.latency_s"):
        sweep.plan_sweep(
            controllers=["smooth"], perturbations=["V1"], seeds=[0], sets=["robot.adapters.sim.latency_s=-0.1"]
        )
    with pytest.raises(InputError, match="unknown robot setting 'robot.adapters.sim.latency_s.x'"):
        sweep.plan_sweep(
            controllers=["smooth"], perturbations=["V1"], seeds=[0], sets=["robot.adapters.sim.latency_s.x=1"]
        )


def test_resume_reruns_runs_whose_files_are_not_whole(tmp_path):
    """Intact metrics.json beside a damaged log, wrong types, a foreign config: not done, run again."""
    plan = sweep.plan_sweep(controllers=["classic"], perturbations=["none"], seeds=[0, 1, 2, 3])
    out = tmp_path / "s"
    sweep.run_sweep(plan, out, jobs=1)

    def files():  # the manifests record when the files were written: not part of the runs' bytes
        return {
            p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != outputs.MANIFEST
        }

    before = files()
    log = out / "classic-none-s0" / "log.mcap"
    log.write_bytes(log.read_bytes()[:-100])
    m = out / "classic-none-s1" / "metrics.json"
    m.write_text(m.read_text().replace('"iterations": ', '"iterations": "many", "was": '))
    m = out / "classic-none-s2" / "metrics.json"
    m.write_text(m.read_text().replace('"seed": 2', '"seed": 7'))
    again = sweep.run_sweep(plan, out, jobs=1)
    assert sorted(r.run.name for r in again.records if not r.skipped) == [
        "classic-none-s0",
        "classic-none-s1",
        "classic-none-s2",
    ]
    assert files() == before  # run again, byte-identical


def test_force_replaces_only_a_run_folder(cli, tmp_path):
    run_dir = tmp_path / "r"
    code, _, err = cli("run", "--controller", "classic", "--out", run_dir)
    assert code == 0, err
    code, _, err = cli("report", run_dir)
    assert code == 0 and (run_dir / "report.md").exists() and list(run_dir.glob("fig*.png")), err
    code, _, err = cli("run", "--controller", "classic", "--out", run_dir, "--force")  # a run folder, reported
    assert code == 0, err
    assert sorted(p.name for p in run_dir.iterdir()) == [outputs.MANIFEST, "config.yaml", "log.mcap", "metrics.json"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.yaml").write_text("my notes\n")
    (mine / "thesis.tex").write_text("chapter 1\n")
    sweep_dir = tmp_path / "s"
    code, _, err = cli("sweep", "-q", "--out", sweep_dir, "--controller", "classic", "-p", "none", "--seeds", "0")
    assert code == 0, err
    for target in (mine, sweep_dir):
        files = {p: p.read_bytes() for p in target.rglob("*") if p.is_file()}
        code, _, err = cli("run", "--out", target, "--force")
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "cdprctl did not write" in err and str(target) in err
        assert {p: p.read_bytes() for p in target.rglob("*") if p.is_file()} == files
