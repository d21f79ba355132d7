"""``cdprctl report``: report.md and figures for a run, move, sweep or runs folder; ``--compare`` for several runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

PathArg = Annotated[
    list[Path],
    typer.Argument(
        metavar="PATH...",
        help="A run folder, a move folder (move.json), a sweep folder or a folder of runs; "
        "two or more run folders with --compare.",
    ),
]
ReportOutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        metavar="DIR",
        help="Write report.md (compare.md) and the PNGs here. Default: PATH; with --compare, "
        "compare-A-vs-B beside the first run.",
    ),
]
CompareOpt = Annotated[
    bool,
    typer.Option(
        "--compare",
        help="Compare the run folders given: metrics side by side with ratios to the first run, trajectories "
        "overlaid, and the config.yaml keys that differ (compare.md, compare_trajectories.png).",
    ),
]
PerRunOpt = Annotated[
    bool,
    typer.Option(
        "--per-run",
        help="Sweep or folder of runs: also draw every run's own figures and report.md, in OUT/RUN/.",
    ),
]

NoFiguresOpt = Annotated[
    bool,
    typer.Option(
        "--no-figures",
        help="Tables only: report.md without drawing a PNG (seconds for a large sweep); the tables are the same.",
    ),
]


def report(
    path: PathArg,
    out: ReportOutOpt = None,
    compare: CompareOpt = False,
    per_run: PerRunOpt = False,
    no_figures: NoFiguresOpt = False,
) -> None:
    """Write report.md and PNG figures drawn from the runs' logs and metrics.

    A run folder gets its own figures from log.mcap (feature error, gain,
    camera twist, cable velocities, tensions when logged, the tag centre in
    the image and the camera path in 3D against their straight segments) and
    a Fig. 6-like one. A sweep or a folder of runs gets tables by group
    (controller × perturbation × adapter × plant × whatever else differs in
    config.yaml), Fig. 6- and Fig. 7-like figures; aborted and failed runs are
    listed apart and never averaged in. A move folder (hw goto --out) is
    reported as a move. Image deviations are in px, 3D deviations in mm.

    Runs whose log or metrics are damaged or missing are listed under
    'Problems' (and on stderr); the others are still reported. Exit code 0
    when the report is written, 2 when PATH holds no runs.
    """
    from ..errors import InputError

    if compare:
        from ..plots.compare import compare_runs

        if per_run or no_figures:
            raise InputError("cannot be given with --compare", field="--per-run" if per_run else "--no-figures")
        cmp = compare_runs(path, out)
        for name, problem in cmp.problems.items():
            typer.echo(f"cdprctl: warning: {name}: {problem}", err=True)
        typer.echo(
            f"compare          {cmp.report_path}  ({len(cmp.names)} runs, {len(cmp.changed)} config keys differ)"
        )
        if cmp.figure is not None:
            typer.echo(f"figure           {cmp.figure.path}")
        return
    if len(path) != 1:
        raise InputError("give one PATH, or several run folders with --compare", field="PATH")
    from ..report import write_report

    rep = write_report(path[0], out, per_run=per_run, figures=not no_figures)
    for name, problem in rep.problems.items():
        typer.echo(f"cdprctl: warning: {name}: {problem}", err=True)
    runs = rep.runs - rep.moves
    moves = f"{rep.moves} move{'s' if rep.moves != 1 else ''}, " if rep.moves else ""
    typer.echo(
        f"report           {rep.report_path}  ({runs} run{'s' if runs != 1 else ''}, {moves}"
        f"{len(rep.problems)} with problems)"
    )
    for fig in rep.figures:
        typer.echo(f"figure           {fig}")
    if rep.pages:
        where = rep.report_path.parent
        typer.echo(f"run pages        {len(rep.pages)} (report.md and figures of each run in {where}/RUN/)")
