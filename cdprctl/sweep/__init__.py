"""Experiment matrices: controllers × perturbations × swept settings × seeds, run in parallel.

A sweep folder holds one run folder per run, ``sweep.json`` (the plan),
``summary.csv`` (a row per run) and ``aggregate.csv`` (mean, std and max over
seeds per group). Everything is validated by :func:`plan_sweep` before any
run starts; :func:`run_sweep` then executes the plan on an executor (local
worker processes by default). A run that raises, or whose worker dies, is
recorded with status ``failed`` and its error message and the sweep goes on.
Running the same plan again on the same folder resumes it: a run folder whose
files are whole and agree (:func:`cdprctl.runner.runcheck.check_run`) with the
planned ``config.yaml`` is not run again.

Modules: :mod:`.paper` (the paper's matrix and figures), :mod:`.plan`
(axes, seeds, the matrix), :mod:`.execute` (results, executors, resume),
:mod:`.tables` (summary, aggregate, ratios), :mod:`.dask_executor` (Dask,
imported on demand).
"""

from __future__ import annotations

from .execute import (
    MANIFEST,
    Executor,
    LocalExecutor,
    RunRecord,
    RunResult,
    SweepResult,
    default_jobs,
    error_text,
    execute_run,
    finished_metrics,
    prepare_sweep_dir,
    run_sweep,
)
from .paper import AGGREGATED, DEFAULT_CONTROLLERS, DEFAULT_PERTURBATIONS, DEFAULT_REPEAT, METRICS, PAPER_GROUPS
from .plan import MAX_RUNS, Axis, PlannedRun, SweepPlan, parse_axis, parse_seeds, plan_sweep
from .status import FAILED, PENDING
from .tables import AGGREGATE, SUMMARY, aggregate, aggregate_columns, ratios, read_summary, summary_columns, summary_row

__all__ = [
    "AGGREGATE",
    "AGGREGATED",
    "Axis",
    "DEFAULT_CONTROLLERS",
    "DEFAULT_PERTURBATIONS",
    "DEFAULT_REPEAT",
    "Executor",
    "FAILED",
    "LocalExecutor",
    "MANIFEST",
    "MAX_RUNS",
    "METRICS",
    "PAPER_GROUPS",
    "PENDING",
    "PlannedRun",
    "RunRecord",
    "RunResult",
    "SUMMARY",
    "SweepPlan",
    "SweepResult",
    "aggregate",
    "aggregate_columns",
    "default_jobs",
    "error_text",
    "execute_run",
    "finished_metrics",
    "parse_axis",
    "parse_seeds",
    "plan_sweep",
    "prepare_sweep_dir",
    "ratios",
    "read_summary",
    "run_sweep",
    "summary_columns",
    "summary_row",
]
