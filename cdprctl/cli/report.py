"""``cdprctl report``: report.md and figures for a run folder or a sweep folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

PathArg = Annotated[Path, typer.Argument(metavar="PATH", help="A run folder or a sweep folder.")]
ReportOutOpt = Annotated[
    Path | None,
    typer.Option("--out", "-o", metavar="DIR", help="Write report.md and the PNGs here. Default: PATH."),
]


def report(path: PathArg, out: ReportOutOpt = None) -> None:
    """Write report.md with tables and PNG figures (Fig. 6- and Fig. 7-like) for a run or a sweep.

    Runs whose log or metrics are damaged or missing, and failed runs, are
    listed under 'Problems' (and on stderr); the others are still reported.
    Exit code 0 when the report is written, 2 when PATH holds no runs.
    """
    from ..report import write_report

    rep = write_report(path, out)
    for name, problem in rep.problems.items():
        typer.echo(f"cdprctl: warning: {name}: {problem}", err=True)
    typer.echo(
        f"report           {rep.report_path}  ({rep.runs} run{'s' if rep.runs != 1 else ''}, "
        f"{len(rep.problems)} with problems)"
    )
    for fig in rep.figures:
        typer.echo(f"figure           {fig}")
