"""``cdprctl hw``: hardware helpers for the CAN winches (``canopen`` robot, ``hil`` emulation)."""

from __future__ import annotations

import json
from typing import Annotated, Optional

import typer

from .options import RobotOpt, typer_factory

hw_cli = typer_factory(
    help="Hardware helpers: check the CAN winch drives without moving them.",
    short_help="Check the CAN winch drives (no motion).",
)

HwAdapterOpt = Annotated[
    Optional[str],
    typer.Option("--adapter", "-a", metavar="acrobot|hil|NAME",
                 help="CAN backend of the robot profile to check (kind canopen or hil). Default: acrobot."),
]


@hw_cli.command("check")
def check(
    adapter: HwAdapterOpt = None,
    robot: RobotOpt = None,
    json_: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Connect to every drive, report its state, encoder length and errors; move nothing.

    Configures the drives as a run would (PDO mapping, mode, heartbeat, speed
    limit; every value read back) but never enables them. Exit code 0 when
    every drive is fine, 1 when one reports a fault or error, 2 when the
    profile is wrong or a drive does not answer.
    """
    from ..settings.config import build
    from .options import DEFAULTS

    cfg = build(robot=robot or DEFAULTS["robot"], adapter=adapter or "acrobot")
    from cdprctl_adapters.canopen.backend import check as check_drives

    reports = check_drives(cfg)
    if json_:
        typer.echo(json.dumps([r.as_dict() for r in reports], indent=2))
    else:
        typer.echo(f"{'cable':>5} {'node':>4}  {'NMT':<15} {'CiA 402 state':<22} {'status':>6} {'mode':>4}"
                   f" {'length m':>9} {'vel m/s':>8}  errors")
        for r in reports:
            errors = []
            if r.error_code:
                errors.append(f"error code 0x{r.error_code:04X}")
            if r.error_register:
                errors.append(f"register 0x{r.error_register:02X}")
            errors += [f"EMCY {e}" for e in r.emcy]
            typer.echo(f"{r.cable:>5} {r.node_id:>4}  {r.nmt_state:<15} {r.state:<22} 0x{r.statusword:04X}"
                       f" {r.mode_display:>4} {r.length_m:>9.4f} {r.velocity_m_s:>8.4f}  {', '.join(errors) or '-'}")
        bad = [r for r in reports if not r.ok]
        typer.echo(f"{len(reports)} drives answered; " + (f"{len(bad)} report a fault or error" if bad else "all ok"))
    if any(not r.ok for r in reports):
        raise typer.Exit(1)
