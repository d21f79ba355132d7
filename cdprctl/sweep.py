"""Experiment matrices: controllers × perturbations × task-setting axes × seeds, run in parallel.

A sweep folder (DESIGN §8) holds one run folder per run, ``sweep.json`` (the
plan), ``summary.csv`` (a row per run) and ``aggregate.csv`` (mean, std and
max over seeds per group). Everything is validated by :func:`plan_sweep`
before any run starts; :func:`run_sweep` then executes the plan in worker
processes. A run that raises is recorded with status ``failed`` and its error
message and the sweep goes on. Running the same plan again on the same folder
resumes it: a run folder whose ``metrics.json`` exists and whose
``config.yaml`` equals the planned one is not run again.
"""

from __future__ import annotations

import copy
import csv
import io
import itertools
import json
import math
import multiprocessing
import os
import signal
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import yaml
from pydantic import ValidationError

from . import __version__
from . import adapter
from .config import CONTROLLERS, RunConfig, build
from .errors import InputError, ProfileError
from .experiment import atomic_write, run_experiment, sanitize
from .profiles import TaskProfile, validation_error
from .yamlio import parse_yaml

#: Controllers, perturbations and repetitions of the paper's matrix (§VI-D, Fig. 7).
DEFAULT_CONTROLLERS: tuple[str, ...] = ("classic", "tracking")
DEFAULT_PERTURBATIONS: tuple[str, ...] = ("none", "V1", "V2")
DEFAULT_REPEAT = 15

#: The paper's Fig. 7 group letters by (controller, perturbation name).
PAPER_GROUPS: dict[tuple[str, str], str] = {
    ("classic", "none"): "A", ("tracking", "none"): "B",
    ("classic", "V1"): "C", ("tracking", "V1"): "D",
    ("classic", "V2"): "E", ("tracking", "V2"): "F",
}

#: The four deviation figures: summary.csv column -> (metrics.json key, statistic).
METRICS: dict[str, tuple[str, str]] = {
    "image_dev_max_px": ("image_deviation_px", "max"),
    "image_dev_mean_px": ("image_deviation_px", "mean"),
    "camera_dev_max_m": ("camera_deviation_m", "max"),
    "camera_dev_mean_m": ("camera_deviation_m", "mean"),
}
#: Columns aggregated over seeds in aggregate.csv.
AGGREGATED: tuple[str, ...] = (*METRICS, "duration_s")

SUMMARY = "summary.csv"
AGGREGATE = "aggregate.csv"
MANIFEST = "sweep.json"
FAILED = "failed"
PENDING = "pending"


# ------------------------------------------------------------------ planning


@dataclass(frozen=True)
class Axis:
    """A swept task setting: a dotted path into the task profile and its values (``--set``)."""

    path: str  # always starts with "task."
    values: tuple[Any, ...]
    texts: tuple[str, ...]  # the values as the user wrote them, for folder names and columns

    @property
    def leaf(self) -> str:
        """Last component of the path (``t_full_s``), used in run folder names."""
        return self.path.rsplit(".", 1)[-1]


@dataclass
class PlannedRun:
    """One run of a sweep: its folder name, what it varies, and its fully resolved config."""

    name: str
    controller: str
    perturbation: str
    seed: int
    settings: dict[str, str]  # axis path -> value text
    config: RunConfig

    @property
    def group(self) -> tuple[str, ...]:
        """Key of the run's group: everything but the seed."""
        return (self.controller, self.perturbation, *self.settings.values())


@dataclass
class SweepPlan:
    """A validated experiment matrix, in execution order (perturbation, controller, settings, seed)."""

    runs: list[PlannedRun]
    axes: list[Axis]
    controllers: list[str]
    perturbations: list[str]
    seeds: list[int]

    @property
    def setting_columns(self) -> list[str]:
        """summary.csv columns of the swept task settings."""
        return [a.path for a in self.axes]


def _split_values(text: str) -> list[str]:
    """Split ``6,9,15`` on commas outside brackets, so list values like ``[1,2]`` stay whole."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return [p.strip() for p in parts]


def parse_axis(spec: str, task: TaskProfile) -> Axis:
    """Parse one ``--set task.PATH=V1,V2,...`` against the task model; bad input is an InputError.

    Each value is read as YAML (``9`` a number, ``null`` none, ``[1, 2]`` a
    list) and the task with it must validate.
    """
    where = f"--set {spec}"
    if "=" not in spec:
        raise InputError("expected task.SETTING=VALUE[,VALUE...] (e.g. task.tracking.t_full_s=6,9,15)", field=where)
    key, _, raw = spec.partition("=")
    key = key.strip()
    path = key if key.startswith("task.") else f"task.{key}"
    parts = path.split(".")[1:]
    node: Any = task.model_dump(mode="json")
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            known = ", ".join(sorted(node)) if isinstance(node, dict) else "none (not a section)"
            prefix = ".".join(["task", *parts[:i]])
            raise InputError(f"unknown task setting '{path}' ({prefix} has: {known})", field=where)
        node = node[part]
    texts = _split_values(raw)
    if not raw.strip() or any(t == "" for t in texts):
        raise InputError("empty value", field=where)
    if len(set(texts)) != len(texts):
        raise InputError("a value is given twice", field=where)
    values = []
    for text in texts:
        try:
            values.append(parse_yaml(text))
        except ProfileError as exc:
            raise InputError(f"cannot read value '{text}': {exc.detail}", field=where) from None
    return Axis(path, tuple(values), tuple(texts))


def _with_settings(task: TaskProfile, settings: Sequence[tuple[Axis, int]]) -> TaskProfile:
    """The task with each axis set to its value number ``i``; validation errors name the --set option."""
    data = task.model_dump(mode="json")
    for axis, i in settings:
        node = data
        parts = axis.path.split(".")[1:]
        for part in parts[:-1]:
            node = node[part]
        node[parts[-1]] = copy.deepcopy(axis.values[i])
    try:
        return TaskProfile.model_validate(data)
    except ValidationError as exc:
        err = validation_error(exc, None)
        given = ", ".join(f"{a.path}={a.texts[i]}" for a, i in settings)
        raise InputError(f"task.{err.field}: {err.detail}", field=f"--set {given}") from None


def parse_seeds(text: str) -> list[int]:
    """``0,1,5`` or ``0-14`` or a mix of both into a list of distinct non-negative seeds."""
    seeds: list[int] = []
    for part in _split_values(text):
        lo, dash, hi = part.partition("-")
        try:
            rng = range(int(lo), int(hi) + 1) if dash else [int(part)]
        except ValueError:
            raise InputError(f"'{part}' is not a seed or a range a-b of seeds", field="--seeds") from None
        seeds.extend(rng)
    if not seeds:
        raise InputError("no seeds", field="--seeds")
    if any(s < 0 for s in seeds):
        raise InputError("seeds must be non-negative", field="--seeds")
    if len(set(seeds)) != len(seeds):
        raise InputError("a seed is given twice", field="--seeds")
    return seeds


def plan_sweep(*, controllers: Sequence[str] = DEFAULT_CONTROLLERS,
               perturbations: Sequence[str | Path] = DEFAULT_PERTURBATIONS,
               seeds: Iterable[int] = range(DEFAULT_REPEAT), sets: Sequence[str] = (),
               robot: str | Path = "acrobot", task: str | Path = "paper") -> SweepPlan:
    """Resolve and validate a whole matrix; raises InputError before anything runs.

    ``sets`` are ``task.PATH=V1,V2`` strings: each is an axis, and the matrix
    is the product of controllers, perturbations, all axes and seeds.
    """
    seeds = list(seeds)
    if not controllers:
        raise InputError("no controller", field="--controller")
    for c in controllers:
        if c not in CONTROLLERS:
            raise InputError(f"unknown controller '{c}' (one of {', '.join(CONTROLLERS)})", field="--controller")
    if len(set(controllers)) != len(controllers):
        raise InputError("a controller is given twice", field="--controller")
    if not perturbations:
        raise InputError("no perturbation", field="--perturbation")
    if not seeds:
        raise InputError("no seeds", field="--repeat")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise InputError("seeds must be distinct non-negative integers", field="--seeds")

    bases: dict[tuple[str, str], RunConfig] = {}
    names: list[str] = []
    for p in perturbations:
        for c in controllers:
            cfg = build(robot=robot, task=task, perturbation=p, controller=c, seed=seeds[0])
            bases[(str(p), c)] = cfg
        name = bases[(str(p), controllers[0])].perturbation.name
        if name in names:
            raise InputError(f"two perturbations are named '{name}': run folders and groups would clash",
                             field="--perturbation")
        names.append(name)

    first = next(iter(bases.values()))
    if getattr(adapter.resolve_config(first.robot.adapters, first.adapter), "needs_confirmation", False):
        raise InputError("sweeps run in simulation only; this robot's 'sim' adapter moves hardware", field="--robot")
    base_task = first.task
    axes = [parse_axis(s, base_task) for s in sets]
    if len({a.path for a in axes}) != len(axes):
        raise InputError("the same task setting is swept twice", field="--set")
    combos = list(itertools.product(*[range(len(a.values)) for a in axes]))
    tasks = {combo: _with_settings(base_task, list(zip(axes, combo))) for combo in combos}

    runs: list[PlannedRun] = []
    for p, pname in zip(perturbations, names):
        for c in controllers:
            base = bases[(str(p), c)]
            for combo in combos:
                settings = {a.path: a.texts[i] for a, i in zip(axes, combo)}
                tag = "".join(f"-{a.leaf}{a.texts[i]}" for a, i in zip(axes, combo))
                for seed in seeds:
                    cfg = base.model_copy(update={"seed": seed, "task": tasks[combo].model_copy(deep=True)},
                                          deep=True)
                    runs.append(PlannedRun(sanitize(f"{c}-{pname}{tag}-s{seed}"), c, pname, seed, settings, cfg))
    if len({r.name for r in runs}) != len(runs):
        raise InputError("two runs would share a folder name (axis values that differ only in punctuation?)",
                         field="--set")
    return SweepPlan(runs, axes, list(controllers), names, seeds)


# ----------------------------------------------------------------- execution


@dataclass
class RunRecord:
    """What became of one planned run."""

    run: PlannedRun
    status: str  # converged | timeout | aborted | failed | pending
    metrics: dict[str, Any] | None = None
    error: str = ""
    skipped: bool = False  # finished in an earlier invocation (resumed)
    cpu_s: float = math.nan  # CPU time of the worker process for this run
    wall_s: float = math.nan


@dataclass
class SweepResult:
    """A finished (or interrupted) sweep: one record per planned run, in plan order."""

    out_dir: Path
    plan: SweepPlan
    records: list[RunRecord]
    wall_s: float
    jobs: int

    @property
    def summary_path(self) -> Path:
        """The sweep's summary.csv."""
        return self.out_dir / SUMMARY

    @property
    def aggregate_path(self) -> Path:
        """The sweep's aggregate.csv."""
        return self.out_dir / AGGREGATE

    def count(self, status: str) -> int:
        """Number of runs with this status."""
        return sum(r.status == status for r in self.records)

    @property
    def skipped(self) -> int:
        """Runs found finished from an earlier invocation and not run again."""
        return sum(r.skipped for r in self.records)

    @property
    def executed(self) -> int:
        """Runs executed by this invocation (failed ones included)."""
        return sum(not r.skipped and r.status != PENDING for r in self.records)


def _init_worker() -> None:
    """Workers leave Ctrl-C to the parent, which stops handing out runs and lets the current ones finish."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _execute(cfg: RunConfig, out_dir: str) -> tuple[str, dict[str, Any] | None, str, float, float]:
    """Run one experiment (in a worker); returns (status, metrics, error, cpu_s, wall_s) and never raises."""
    c0, w0 = time.process_time(), time.perf_counter()
    try:
        outcome = run_experiment(cfg, Path(out_dir), force=True)
        status, metrics, error = str(outcome.metrics["status"]), outcome.metrics, ""
    except Exception as exc:  # noqa: BLE001 - recorded in summary.csv, the sweep goes on
        status, metrics, error = FAILED, None, error_text(exc)
    return status, metrics, error, time.process_time() - c0, time.perf_counter() - w0


def error_text(exc: BaseException) -> str:
    """A failure as one line (``Type: message``, whitespace collapsed), as summary.csv records it."""
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def finished_metrics(run_dir: Path, planned_yaml: str) -> dict[str, Any] | None:
    """The metrics of a run folder that already holds this exact run, else None."""
    try:
        if (run_dir / "config.yaml").read_text(encoding="utf-8") != planned_yaml:
            return None
        metrics = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(metrics, dict) or "status" not in metrics:
        return None
    if metrics["status"] == "aborted" and str(metrics.get("stop_reason", "")).startswith("interrupted"):
        return None  # cut short by Ctrl-C or a signal: run it again
    return metrics


def _manifest(plan: SweepPlan) -> str:
    doc = {
        "cdprctl_version": __version__,
        "controllers": plan.controllers,
        "perturbations": plan.perturbations,
        "seeds": plan.seeds,
        "axes": {a.path: list(a.texts) for a in plan.axes},
        "runs": [r.name for r in plan.runs],
    }
    return json.dumps(doc, indent=2) + "\n"


def prepare_sweep_dir(out_dir: Path) -> None:
    """Check the sweep folder can be used: new, empty, or an earlier sweep's (then it is resumed)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", file=out_dir, field="--out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / MANIFEST).is_file():
        raise InputError(f"folder is not empty and holds no sweep (no {MANIFEST})", file=out_dir, field="--out")


def default_jobs() -> int:
    """Worker processes by default: the machine's cores."""
    return os.cpu_count() or 1


def run_sweep(plan: SweepPlan, out_dir: Path, *, jobs: int | None = None,
              on_start: Callable[[int, int], None] | None = None,
              on_result: Callable[[RunRecord], None] | None = None,
              runner: Callable[[list[RunRecord], Path, Callable[[], None], Callable[[RunRecord, Any], None]], None]
              | None = None) -> SweepResult:
    """Execute ``plan`` into ``out_dir`` and write summary.csv and aggregate.csv.

    ``jobs`` worker processes (default: the cores); ``jobs=1`` runs in this
    process. ``on_start(total, to_run)`` is called once the finished runs are
    known, ``on_result`` after each run (resumed ones first). On Ctrl-C the
    runs in progress finish, the summary is written with the others
    ``pending``, and KeyboardInterrupt is raised again. ``runner(todo, out_dir,
    started, finish)``, when given, executes the runs to do instead of the
    local processes (e.g. :class:`cdprctl.distributed.DaskRunner`); ``jobs``
    is then only reported.
    """
    out_dir = Path(out_dir)
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise InputError("must be at least 1", field="--jobs")
    prepare_sweep_dir(out_dir)
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / MANIFEST, _manifest(plan))

    records = [RunRecord(r, PENDING) for r in plan.runs]
    todo: list[RunRecord] = []
    for rec in records:
        done = finished_metrics(out_dir / rec.run.name, rec.run.config.to_yaml())
        if done is not None:
            rec.status, rec.metrics, rec.skipped = str(done["status"]), done, True
        else:
            todo.append(rec)

    def started() -> None:
        if on_start is not None:
            on_start(len(records), len(todo))
        if on_result is not None:
            for rec in records:
                if rec.skipped:
                    on_result(rec)

    def finish(rec: RunRecord, res: tuple[str, dict[str, Any] | None, str, float, float]) -> None:
        rec.status, rec.metrics, rec.error, rec.cpu_s, rec.wall_s = res
        if on_result is not None:
            on_result(rec)

    interrupted = False
    try:
        if runner is not None:
            runner(todo, out_dir, started, finish)
        elif jobs == 1 or len(todo) <= 1:
            started()
            for rec in todo:
                finish(rec, _execute(rec.run.config, str(out_dir / rec.run.name)))
        else:
            _run_pool(todo, out_dir, min(jobs, len(todo)), started, finish)
    except KeyboardInterrupt:
        interrupted = True
    result = SweepResult(out_dir, plan, records, time.perf_counter() - t0, jobs)
    write_tables(result)
    if interrupted:
        raise KeyboardInterrupt
    return result


def _run_pool(todo: list[RunRecord], out_dir: Path, jobs: int, started: Callable[[], None],
              finish: Callable[[RunRecord, Any], None]) -> None:
    """Run ``todo`` on ``jobs`` worker processes, calling ``started`` once they exist, ``finish`` per run."""
    # fork where there is one: workers inherit the imported library and start in
    # milliseconds. With fork, the executor forks every worker at the first
    # submit, before its own thread starts; ``started`` (which may start the
    # progress bar's thread) runs only after that, so no worker inherits a
    # thread's lock.
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker)
    futures: dict[Future, RunRecord] = {}
    try:
        for rec in todo:
            futures[pool.submit(_execute, rec.run.config, str(out_dir / rec.run.name))] = rec
        started()
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                rec = futures[fut]
                try:
                    res = fut.result()
                except BrokenProcessPool as exc:
                    res = (FAILED, None, " ".join(f"worker process died: {exc}".split()), math.nan, math.nan)
                except Exception as exc:  # noqa: BLE001 - e.g. a result that does not unpickle
                    res = (FAILED, None, error_text(exc), math.nan, math.nan)
                finish(rec, res)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        # runs that completed while shutting down still count
        for fut, rec in futures.items():
            if rec.status == PENDING and fut.done() and not fut.cancelled() and fut.exception() is None:
                finish(rec, fut.result())
        raise
    pool.shutdown(wait=True)


# -------------------------------------------------------------------- tables


def _fmt(v: Any) -> str:
    """CSV text of a value: floats in their shortest exact form, NaN and None as empty."""
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def summary_row(rec: RunRecord, setting_columns: Sequence[str]) -> dict[str, Any]:
    """One summary.csv row (typed values) for a run record."""
    r, m = rec.run, rec.metrics or {}
    row: dict[str, Any] = {"run": r.name, "controller": r.controller, "perturbation": r.perturbation,
                           "seed": r.seed}
    row.update({c: r.settings.get(c, "") for c in setting_columns})
    row["status"] = rec.status
    for col, (key, stat) in METRICS.items():
        row[col] = (m.get(key) or {}).get(stat)
    row["iterations"] = m.get("iterations")
    row["duration_s"] = m.get("duration_s")
    row["final_error_norm"] = m.get("final_error_norm")
    row["stop_reason"] = m.get("stop_reason", "")
    row["error"] = rec.error
    return row


def summary_columns(setting_columns: Sequence[str]) -> list[str]:
    """Column order of summary.csv (DESIGN §8 columns first, then the settings, then the rest)."""
    return ["run", "controller", "perturbation", "seed", *setting_columns, "status", *METRICS,
            "iterations", "duration_s", "final_error_norm", "stop_reason", "error"]


def _std(xs: list[float]) -> float:
    """Sample standard deviation (n − 1); NaN for fewer than two values."""
    if len(xs) < 2:
        return math.nan
    mu = sum(xs) / len(xs)
    return math.sqrt(sum((x - mu) ** 2 for x in xs) / (len(xs) - 1))


def aggregate(rows: Sequence[dict[str, Any]], setting_columns: Sequence[str]) -> list[dict[str, Any]]:
    """Aggregate summary rows by group (controller, perturbation, settings): mean, std, max over seeds.

    Only runs with metrics count in the statistics (``ok``); ``failed`` and
    ``pending`` runs are counted apart. Groups keep the order of first
    appearance. ``group`` is the paper's Fig. 7 letter where one applies.
    """
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row in rows:
        key = (str(row["controller"]), str(row["perturbation"]), *(str(row[c]) for c in setting_columns))
        groups.setdefault(key, []).append(row)
    out = []
    for key, members in groups.items():
        ok = [m for m in members if m["status"] not in (FAILED, PENDING)]
        agg: dict[str, Any] = {"group": PAPER_GROUPS.get((key[0], key[1]), ""), "controller": key[0],
                               "perturbation": key[1]}
        agg.update(dict(zip(setting_columns, key[2:])))
        agg.update({"runs": len(members), "ok": len(ok),
                    "converged": sum(m["status"] == "converged" for m in members),
                    "failed": sum(m["status"] == FAILED for m in members),
                    "pending": sum(m["status"] == PENDING for m in members)})
        for col in AGGREGATED:
            xs = [float(m[col]) for m in ok if m[col] is not None and not math.isnan(float(m[col]))]
            agg[f"{col}_mean"] = sum(xs) / len(xs) if xs else math.nan
            agg[f"{col}_std"] = _std(xs)
            agg[f"{col}_max"] = max(xs) if xs else math.nan
        out.append(agg)
    return out


def aggregate_columns(setting_columns: Sequence[str]) -> list[str]:
    """Column order of aggregate.csv."""
    stats = [f"{c}_{s}" for c in AGGREGATED for s in ("mean", "std", "max")]
    return ["group", "controller", "perturbation", *setting_columns, "runs", "ok", "converged", "failed",
            "pending", *stats]


def ratios(agg_rows: Sequence[dict[str, Any]], setting_columns: Sequence[str]) -> list[dict[str, Any]]:
    """Classic / tracking ratio of each deviation figure's mean over seeds, per perturbation and settings."""
    by_key = {(r["controller"], r["perturbation"], *(r[c] for c in setting_columns)): r for r in agg_rows}
    out = []
    for r in agg_rows:
        if r["controller"] != "classic":
            continue
        rest = (r["perturbation"], *(r[c] for c in setting_columns))
        t = by_key.get(("tracking", *rest))
        if t is None:
            continue
        row: dict[str, Any] = {"perturbation": r["perturbation"], **{c: r[c] for c in setting_columns}}
        for col in METRICS:
            a, b = r[f"{col}_mean"], t[f"{col}_mean"]
            row[col] = a / b if b and not (math.isnan(a) or math.isnan(b)) else math.nan
        out.append(row)
    return out


def _csv(columns: Sequence[str], rows: Iterable[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({c: _fmt(row.get(c)) for c in columns})
    return buf.getvalue()


def write_tables(result: SweepResult) -> None:
    """Write summary.csv and aggregate.csv of a sweep result."""
    cols = result.plan.setting_columns
    rows = [summary_row(r, cols) for r in result.records]
    atomic_write(result.summary_path, _csv(summary_columns(cols), rows))
    atomic_write(result.aggregate_path, _csv(aggregate_columns(cols), aggregate(rows, cols)))


def read_summary(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Read a summary.csv back: typed rows and the swept-setting columns."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            raw = list(reader)
            header = list(reader.fieldnames or [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"cannot read: {exc}", file=path) from None
    base = set(summary_columns([]))
    missing = [c for c in ("run", "controller", "perturbation", "seed", "status", *METRICS) if c not in header]
    if missing:
        raise InputError(f"not a sweep summary (missing columns: {', '.join(missing)})", file=path)
    settings = [c for c in header if c not in base]
    rows = []
    for i, r in enumerate(raw, start=2):
        row: dict[str, Any] = dict(r)
        try:
            row["seed"] = int(r["seed"])
            for col in (*METRICS, "duration_s", "final_error_norm"):
                row[col] = float(r[col]) if r.get(col) not in (None, "") else None
            row["iterations"] = int(r["iterations"]) if r.get("iterations") not in (None, "") else None
        except ValueError as exc:
            raise InputError(f"line {i}: {exc}", file=path) from None
        rows.append(row)
    return rows, settings

