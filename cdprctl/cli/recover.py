"""``cdprctl recover``: rebuild a finished MCAP from a killed run's log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def recover(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="The MCAP file a killed run left.")],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", metavar="FILE", help="Where to write (default: LOG's stem + .recovered.mcap)."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Replace an output cdprctl wrote earlier (never a file of yours).")
    ] = False,
) -> None:
    """Copy every complete chunk of LOG into a readable, indexed MCAP file.

    An existing output is refused unless --force, and never replaced when it
    is not a regular file.
    """
    from ..runlog.recover import recover as recover_log

    r = recover_log(log, out, force=force)
    span = (r.last_time_ns - r.first_time_ns) / 1e9 if r.messages else 0.0
    typer.echo(f"recovered        {r.output}")
    typer.echo(f"messages         {r.messages} on {r.channels} channels, {span:.2f} s of log time")
    typer.echo(f"attachments      {r.attachments}, metadata records {r.metadata}")
    typer.echo(
        f"source           {'complete' if r.complete else 'truncated'} ({r.stopped_at if not r.complete else 'footer read'})"
    )
