"""``cdprctl workspace``: SFW / CSW / FC maps over a grid (``map``) and the check of one pose (``check``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from .options import RobotOpt, TaskOpt, typer_factory
from .sweep import SchedulerOpt

workspace_cli = typer_factory(help="Workspaces of paper §V: static feasible (SFW), control stability (CSW), FC = both.")

BoundsOpt = Annotated[
    Optional[str],
    typer.Option("--bounds", "-b", metavar="none|fig5b|fig5c|FILE",
                 help="Perturbation bounds profile (and its orientation set and sampling). Default: none."),
]
SamplesOpt = Annotated[
    Optional[int],
    typer.Option("--samples", metavar="N", min=1, help="Perturbation directions to sample (default: the bounds profile's)."),
]
TensionOpt = Annotated[
    Optional[str],
    typer.Option("--tension", metavar="MIN:MAX", help="Cable tension bounds in N (default: the bounds, else the robot profile)."),
]


def _setup(robot: str | None, task: str | None, bounds: str | None, tension: str | None):
    from .. import profiles, workspace
    from ..config import load_option
    from ..errors import InputError

    b = workspace.load_bounds(bounds or "none")
    if tension is not None:
        try:
            lo, hi = (float(v) for v in tension.split(":"))
        except ValueError:
            raise InputError(f"expected MIN:MAX in N, got {tension!r}", field="--tension") from None
        if lo < 0 or hi <= 0:
            raise InputError(f"tension bounds must not be negative, got {tension!r}", field="--tension")
        if hi <= lo:
            raise InputError(f"inverted tension bounds {tension!r} (need MIN < MAX)", field="--tension")
        b = b.model_copy(update={"tension_min_n": lo, "tension_max_n": hi})
    r = load_option(profiles.load_robot, robot or "acrobot", "--robot")
    t = load_option(profiles.load_task, task or "paper", "--task")
    return b, workspace.RobotModel.from_profiles(r, t, b)


@workspace_cli.command("map")
def map_(
    kind: Annotated[str, typer.Option("--kind", "-k", metavar="sfw|csw|fc",
                                      help="Which map; fc computes all three.")] = "fc",
    bounds: BoundsOpt = None,
    grid: Annotated[Optional[str], typer.Option("--grid", "-g", metavar="x0:x1:n,y0:y1:n,z0:z1:n",
                                                help="Positions (m), ends included. Default: -0.45:0.45:10,-0.45:0.45:10,0.05:1.05:11.")] = None,
    orientations: Annotated[Optional[str], typer.Option(
        "--orientations", metavar="const|DEG[:AXES[:LEVELS]]",
        help="Orientation set every position must pass: constant, or rotations up to DEG about AXES "
             "Fibonacci axes at LEVELS angles (default: the bounds profile's).")] = None,
    samples: SamplesOpt = None,
    tension: TensionOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR", help="Folder to write.")] = Path("workspace"),
    scheduler: SchedulerOpt = None,
) -> None:
    """Map a workspace over a grid; write points.csv, summary.json, workspace.ply and figures to DIR."""
    from .. import workspace
    from ..errors import InputError

    if kind not in workspace.KINDS:
        raise InputError(f"unknown workspace kind '{kind}' (one of {', '.join(workspace.KINDS)})", field="--kind")
    g = workspace.parse_grid(grid or workspace.DEFAULT_GRID)
    b, model = _setup(robot, task, bounds, tension)
    o = b.orientations if orientations is None else workspace.parse_orientations(orientations, b.orientations.base_deg)
    b = b.model_copy(update={"orientations": o})
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=out)
    client = evaluator = None
    if scheduler is not None:  # blocks of poses, one Dask task each
        from .. import distributed

        client = distributed.connect(scheduler)
        evaluator = distributed.block_evaluator(client)
    out.mkdir(parents=True, exist_ok=True)
    try:
        wm = workspace.compute_map(model, g, o, b, kind, samples, evaluator=evaluator)
    finally:
        if client is not None:
            client.close()
    workspace.write_csv(wm, out / "points.csv")
    n_ply = workspace.write_ply(wm, out / "workspace.ply")
    figs = workspace.write_figures(wm, out)
    s = wm.summary()
    (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n", encoding="utf-8")
    typer.echo(f"workspace {kind}  bounds {b.name}  criterion {b.criterion}  {s['positions']} positions x "
               f"{s['orientations']} orientations, {s['perturbation_samples']} perturbation samples")
    for name, w in s["workspaces"].items():
        vol = "n/a" if w["volume_m3"] is None else f"{w['volume_m3']:.4f} m^3"
        typer.echo(f"  {name:4s} {w['positions']:6d} positions  {100 * w['fraction']:5.1f} % of the grid  volume {vol}")
    typer.echo(f"wrote {out / 'points.csv'}, {out / 'summary.json'}, {out / 'workspace.ply'} ({n_ply} points), "
               + ", ".join(str(p) for p in figs))


@workspace_cli.command("check")
def check(
    pose: Annotated[str, typer.Option("--pose", metavar="x,y,z,rx,ry,rz", help="Platform pose bTp (m, deg; R = Rx·Ry·Rz).")],
    bounds: BoundsOpt = None,
    samples: SamplesOpt = None,
    tension: TensionOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    json_: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Check one platform pose: in SFW, CSW and FC? With the tension slack, the stability margin and the worst perturbation."""
    import math

    from .. import workspace
    from ..errors import InputError

    try:
        values = [float(v) for v in pose.split(",")]
    except ValueError:
        raise InputError(f"expected six numbers x,y,z,rx,ry,rz, got {pose!r}", field="--pose") from None
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise InputError(f"expected six finite numbers x,y,z,rx,ry,rz, got {pose!r}", field="--pose")
    b, model = _setup(robot, task, bounds, tension)
    r = workspace.check_pose(model, values, b, samples)
    if json_:
        typer.echo(json.dumps(r, indent=2))
        return
    yes = {True: "yes", False: "NO"}
    typer.echo(f"pose {values}  bounds {b.name}  criterion {b.criterion}")
    typer.echo(f"  SFW {yes[r['sfw']]:3s}  tension slack {r['tension_slack_n']:.4g} N "
               f"(bounds {model.tension_min:g}-{model.tension_max:g} N)")
    typer.echo(f"  CSW {yes[r['csw']]:3s}  stability margin {r['stability_margin']:.4g} "
               f"over {r['perturbation_samples']} perturbation samples")
    typer.echo(f"  FC  {yes[r['fc']]}")
