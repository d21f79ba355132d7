"""``cdprctl sweep``: a matrix of simulated experiments into a sweep folder."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from .options import DEFAULTS, RobotOpt, TaskOpt, fmt_number

ControllersOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--controller",
        metavar="classic|tracking|smooth",
        help="Control law to sweep; repeat for several. Default: classic and tracking.",
    ),
]
PerturbationsOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--perturbation",
        "-p",
        metavar="NAME|FILE",
        help="Perturbation set (shipped name or YAML file); repeat for several. Default: none, V1, V2.",
    ),
]
RepeatOpt = Annotated[
    int | None,
    typer.Option("--repeat", "-n", metavar="N", min=1, help="Seeds 0..N-1 for every group. Default: 15."),
]
SeedsOpt = Annotated[
    str | None,
    typer.Option("--seeds", metavar="LIST", help="Explicit seeds instead of --repeat, e.g. 0,1,2 or 0-14 or 3,7-9."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="task.KEY=V1,V2,...",
        help="Sweep a task or robot setting over values, e.g. --set task.tracking.t_full_s=6,9,15 "
        "or --set robot.cables.winch_lag_s=0.05,0.2 (values read as YAML; repeat for a "
        "product of axes). Checked before any run.",
    ),
]
JobsOpt = Annotated[
    int | None,
    typer.Option(
        "--jobs",
        "-j",
        metavar="N",
        min=1,
        help="Worker processes (at most the cores and the runs to do), or with --scheduler the runs "
        "on the cluster at once. Default: the number of cores.",
    ),
]
MaxRunsOpt = Annotated[
    int | None,
    typer.Option(
        "--max-runs",
        metavar="N",
        min=1,
        help="Refuse a matrix of more runs than this (checked before anything runs). Default: 10000.",
    ),
]
SweepOutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        metavar="DIR",
        help="Sweep folder. Default: runs/sweep-<time>. An earlier sweep's folder is resumed: "
        "runs whose three files are whole and whose config.yaml is unchanged are skipped.",
    ),
]
SchedulerOpt = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help='Send the work to this Dask scheduler (needs the extra: pip install -e ".[dask]"; workers: docs/distributed.md). '
        "Default: local processes.",
    ),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar, only the final summary.")]
ReportOpt = Annotated[bool, typer.Option("--report", help="Write report.md and figures into the sweep folder.")]


def sweep(
    controller: ControllersOpt = None,
    perturbation: PerturbationsOpt = None,
    repeat: RepeatOpt = None,
    seeds: SeedsOpt = None,
    set_: SetOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    jobs: JobsOpt = None,
    out: SweepOutOpt = None,
    scheduler: SchedulerOpt = None,
    quiet: QuietOpt = False,
    report: ReportOpt = False,
    max_runs: MaxRunsOpt = None,
) -> None:
    """Run a matrix of simulated experiments: controllers x perturbations x settings x seeds.

    Default: the paper's matrix (classic and tracking x none, V1, V2 x 15
    seeds = 90 runs). Writes a run folder per run, summary.csv (a row per
    run) and aggregate.csv (mean, std, max over seeds per group). Everything
    is checked before the first run: bad input exits 2 and runs nothing. A
    run that raises is recorded as 'failed' and the sweep goes on. Exit code
    0 when every run converged, 1 when some did not or failed, 130 when
    interrupted (run again with the same --out to resume).
    """
    from .. import sweep as lib
    from ..errors import InputError
    from .signals import stop_request

    limit = max_runs or lib.MAX_RUNS
    if repeat is not None and seeds is not None:
        raise InputError("give --repeat or --seeds, not both", field="--repeat, --seeds")
    seed_list = lib.parse_seeds(seeds, limit) if seeds is not None else range(repeat or lib.DEFAULT_REPEAT)
    plan = lib.plan_sweep(
        controllers=controller or list(lib.DEFAULT_CONTROLLERS),
        perturbations=perturbation or list(lib.DEFAULT_PERTURBATIONS),
        seeds=seed_list,
        sets=set_ or [],
        robot=robot or DEFAULTS["robot"],
        task=task or DEFAULTS["task"],
        max_runs=limit,
    )
    out_dir = out if out is not None else Path("runs") / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}"
    lib.prepare_sweep_dir(out_dir)
    executor = client = None
    if scheduler is not None:  # --jobs: at most that many runs on the cluster at once
        from .. import distributed
        from ..sweep.dask_executor import DaskExecutor

        client = distributed.connect(scheduler)
        executor = DaskExecutor(client, max_in_flight=jobs)

    progress = _Progress(enabled=not quiet and sys.stderr.isatty())
    try:
        with progress, stop_request() as stop:
            result = lib.run_sweep(
                plan,
                out_dir,
                jobs=jobs,
                on_start=progress.start,
                on_result=progress.advance,
                executor=executor,
                stop=stop,
            )
    except KeyboardInterrupt:
        sys.stderr.write(
            f"cdprctl: sweep interrupted; summary.csv lists what finished. "
            f"Resume with: cdprctl sweep ... --out {out_dir}\n"
        )
        raise
    finally:
        if client is not None:
            client.close()
    _summary(result, lib)
    if report:
        from ..report import write_report

        rep = write_report(out_dir)
        typer.echo(f"report           {rep.report_path}")
    bad = len(result.records) - result.count("converged")
    if bad:
        raise typer.Exit(1)


class _Progress:
    """A rich progress bar with ETA on stderr, or nothing."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._bar: Any = None
        self._task: Any = None
        self._failed = 0

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def start(self, total: int, to_run: int) -> None:
        """Show the bar (called once the workers are up)."""
        if not self.enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("sweep"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("runs"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[note]}"),
            console=Console(stderr=True),
            transient=True,
        )
        self._task = self._bar.add_task("sweep", total=total, note="")
        self._bar.start()

    def advance(self, record: Any) -> None:
        """Count one finished (or resumed) run."""
        if self._bar is None:
            return
        self._failed += record.status == "failed"
        self._bar.update(self._task, advance=1, note=f"{self._failed} failed" if self._failed else "")


def _summary(result: Any, lib: Any) -> None:
    """Counts, per-group means and the files written."""
    from ..runner.loop import STATUSES
    from ..sweep.status import FAILED

    n = len(result.records)
    counts = ", ".join(f"{result.count(s)} {s}" for s in (*STATUSES, FAILED) if result.count(s))
    typer.echo(f"sweep            {result.out_dir}")
    typer.echo(
        f"runs             {n} ({counts}); {result.executed} run now, {result.skipped} already done; "
        f"{result.wall_s:.1f} s on {result.jobs} jobs"
    )
    cols = result.plan.setting_columns
    rows = [lib.summary_row(r, cols) for r in result.records]
    head = f"  {'group':<5} {'controller':<10} {'perturbation':<12}" + "".join(f" {c.split('.')[-1]:>10}" for c in cols)
    typer.echo("mean over seeds  image max / mean px   3D max / mean mm")
    typer.echo(head)
    for a in lib.aggregate(rows, cols):
        line = f"  {a['group']:<5} {a['controller']:<10} {a['perturbation']:<12}" + "".join(
            f" {a[c]:>10}" for c in cols
        )
        line += (
            f"   {fmt_number(a['image_dev_max_px_mean'], '7.2f')} / {fmt_number(a['image_dev_mean_px_mean'], '6.2f')}"
            f"   {fmt_number(a['camera_dev_max_m_mean'] * 1e3, '6.2f')} / {fmt_number(a['camera_dev_mean_m_mean'] * 1e3, '6.2f')}"
        )
        typer.echo(line)
    for r in result.records:
        if r.status == "failed":
            typer.echo(f"failed           {r.run.name}: {r.error}", err=True)
    typer.echo(f"summary          {result.summary_path}")
    typer.echo(f"aggregate        {result.aggregate_path}")
