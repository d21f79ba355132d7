"""``cdprctl workspace``: SFW / CSW / FC maps over a grid (``map``) and the check of one pose (``check``)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from .options import RobotOpt, TaskOpt, typer_factory
from .sweep import SchedulerOpt

if TYPE_CHECKING:  # typing only: the command imports the workspace maths when it runs
    from ..settings.profiles import BoundsProfile
    from ..workspace import RobotModel

workspace_cli = typer_factory(help="Workspaces of paper §V: static feasible (SFW), control stability (CSW), FC = both.")

BoundsOpt = Annotated[
    str | None,
    typer.Option(
        "--bounds",
        "-b",
        metavar="none|fig5b|fig5c|FILE",
        help="Perturbation bounds profile (and its orientation set and sampling). Default: none.",
    ),
]
SamplesOpt = Annotated[
    int | None,
    typer.Option(
        "--samples", metavar="N", min=1, help="Perturbation directions to sample (default: the bounds profile's)."
    ),
]
MaxChecksOpt = Annotated[
    int,
    typer.Option(
        "--max-checks",
        metavar="N",
        min=1,
        help="Refuse more pose x perturbation checks than this (memory and time grow with it).",
    ),
]
ConvergenceControllerOpt = Annotated[
    str | None,
    typer.Option(
        "--controller",
        metavar="classic|tracking|smooth",
        help="Convergence map: the control law run. Default: classic.",
    ),
]
RunsPerPoseOpt = Annotated[
    int | None,
    typer.Option("--runs-per-pose", metavar="R", help="Convergence map: closed-loop runs per pose. Default: 32."),
]
ScaleOpt = Annotated[
    str | None,
    typer.Option(
        "--scale",
        metavar="F[,F...]",
        help="Convergence map: factor on the bounds' D box (default 1); several factors give the converged "
        "fraction against the factor at the task's initial pose instead of a map.",
    ),
]
MapSeedOpt = Annotated[
    int | None,
    typer.Option("--seed", metavar="S", help="Convergence map: run j of pose i has seed S + i*R + j. Default: 0."),
]
MapJobsOpt = Annotated[
    int | None, typer.Option("--jobs", "-j", metavar="N", help="Convergence map: worker processes. Default: 1.")
]
MaxRunsOpt = Annotated[
    int | None,
    typer.Option(
        "--max-runs", metavar="N", help="Convergence map: refuse more closed-loop runs than this. Default: 10^7."
    ),
]
#: Default of --max-checks: about an hour of checks on 2 cores, a few GB at most.
MAX_CHECKS = 10**9
TensionOpt = Annotated[
    str | None,
    typer.Option(
        "--tension", metavar="MIN:MAX", help="Cable tension bounds in N (default: the bounds, else the robot profile)."
    ),
]


def _setup(
    robot: str | None, task: str | None, bounds: str | None, tension: str | None
) -> tuple[BoundsProfile, RobotModel]:
    from pydantic import ValidationError

    from .. import workspace
    from ..errors import InputError, validation_error
    from ..settings import profiles
    from ..settings.config import load_option

    b = workspace.load_bounds(bounds or "none")
    if tension is not None:
        try:
            lo, hi = (float(v) for v in tension.split(":"))
        except ValueError:
            raise InputError(f"expected MIN:MAX in N, got {tension!r}", field="--tension") from None
        if lo < 0 or hi <= 0:
            raise InputError(f"tension bounds must not be negative, got {tension!r}", field="--tension")
        try:  # the bounds profile's own rules (finite, within range, MIN < MAX)
            b = type(b).model_validate({**b.model_dump(), "tension_min_n": lo, "tension_max_n": hi})
        except ValidationError as exc:
            err = validation_error(exc, None)
            raise InputError(f"{err.field}: {err.detail} (got {tension!r})", field="--tension") from None
    r = load_option(profiles.load_robot, robot or "acrobot", "--robot")
    t = load_option(profiles.load_task, task or "paper", "--task")
    return b, workspace.RobotModel.from_profiles(r, t, b)


@workspace_cli.command("map")
def map_(
    kind: Annotated[
        str,
        typer.Option(
            "--kind",
            "-k",
            metavar="sfw|csw|fc|convergence",
            help="Which map; fc computes all three; convergence runs the closed loop from every pose (docs/convergence.md).",
        ),
    ] = "fc",
    bounds: BoundsOpt = None,
    grid: Annotated[
        str | None,
        typer.Option(
            "--grid",
            "-g",
            metavar="x0:x1:n,y0:y1:n,z0:z1:n",
            help="Positions (m), ends included. Default: -0.45:0.45:10,-0.45:0.45:10,0.05:1.05:11.",
        ),
    ] = None,
    orientations: Annotated[
        str | None,
        typer.Option(
            "--orientations",
            metavar="const|DEG[:AXES[:LEVELS]]",
            help="Orientation set every position must pass: constant, or rotations up to DEG about AXES "
            "Fibonacci axes at LEVELS angles (default: the bounds profile's).",
        ),
    ] = None,
    samples: SamplesOpt = None,
    tension: TensionOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", metavar="DIR", help="Folder to write (default: runs/workspace-KIND-BOUNDS)."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", "-f", help="Replace an earlier map in DIR (only the files cdprctl wrote there).")
    ] = False,
    max_checks: MaxChecksOpt = MAX_CHECKS,
    scheduler: SchedulerOpt = None,
    refine: Annotated[
        bool, typer.Option("--refine/--no-refine", help="Refine each pose's worst sample to a local worst case.")
    ] = True,
    controller: ConvergenceControllerOpt = None,
    runs_per_pose: RunsPerPoseOpt = None,
    scale: ScaleOpt = None,
    seed: MapSeedOpt = None,
    jobs: MapJobsOpt = None,
    max_runs: MaxRunsOpt = None,
) -> None:
    """Map a workspace over a grid; write points.csv, summary.json, workspace.ply and figures to DIR."""
    from .. import workspace
    from ..errors import InputError

    convergence_only = {
        "--controller": controller,
        "--runs-per-pose": runs_per_pose,
        "--scale": scale,
        "--seed": seed,
        "--jobs": jobs,
        "--max-runs": max_runs,
    }
    if kind == "convergence":
        from .convergence import convergence_map

        convergence_map(
            bounds_name=bounds, grid_text=grid, orientations=orientations, samples=samples, tension=tension,
            robot=robot, task=task, out=out, force=force, scheduler=scheduler, controller=controller,
            runs_per_pose=runs_per_pose, scale=scale, seed=seed, jobs=jobs, max_runs=max_runs, max_checks=max_checks,
        )  # fmt: skip
        return
    given = [name for name, value in convergence_only.items() if value is not None]
    if given:
        raise InputError("only with --kind convergence", field=", ".join(given))

    if kind not in workspace.KINDS:
        raise InputError(f"unknown workspace kind '{kind}' (one of {', '.join(workspace.KINDS)})", field="--kind")
    g = workspace.parse_grid(grid or workspace.DEFAULT_GRID)
    b, model = _setup(robot, task, bounds, tension)
    o = b.orientations if orientations is None else workspace.parse_orientations(orientations, b.orientations.base_deg)
    b = b.model_copy(update={"orientations": o})
    n_samples = samples or b.samples
    if kind != "sfw":
        _check_samples(n_samples, max_checks)
    # counted from the parameters, refused before anything is allocated (memory and checks)
    budget = workspace.map_budget(g, o, 0 if kind == "sfw" else n_samples)
    workspace.check_budget(budget, max_checks)
    n_poses = budget.poses
    out = _map_folder(out, kind, b.name, force)
    if scheduler is None and n_poses > workspace.BLOCK_POSES:
        _say_estimate(model, g, o, b, kind, n_samples, refine, budget)
    client = evaluator = None
    bar: contextlib.AbstractContextManager[object] = contextlib.nullcontext()
    if scheduler is not None:  # blocks of poses, one Dask task each
        from .. import distributed

        client = distributed.connect(scheduler)
        evaluator = distributed.block_evaluator(client)
    elif sys.stderr.isatty():  # blocks of poses in turn, with a progress bar (the same map)
        progress = _PoseProgress(n_poses)
        bar, evaluator = progress, workspace.progress_evaluator(progress.update)
    else:  # not a terminal (piped, logged): a line on stderr per tenth of the poses, the same blocks
        evaluator = workspace.progress_evaluator(TenthsProgress().update)
    with _staging(out) as tmp:
        try:
            with bar:
                wm = workspace.compute_map(model, g, o, b, kind, samples, evaluator=evaluator, refine=refine)
        finally:
            if client is not None:
                client.close()
        workspace.write_csv(wm, tmp / "points.csv")
        n_ply = workspace.write_ply(wm, tmp / "workspace.ply")
        figs = [out / p.name for p in workspace.write_figures(wm, tmp)]
        s = wm.summary()
        (tmp / "summary.json").write_text(json.dumps(s, indent=2) + "\n", encoding="utf-8")
    typer.echo(
        f"workspace {kind}  bounds {b.name}  criterion {b.criterion}  {s['positions']} positions x "
        f"{s['orientations']} orientations, {s['perturbation_samples']} perturbation samples"
        + (", worst cases refined" if s["refined"] else "")
    )
    for name, w in s["workspaces"].items():
        vol = "n/a" if w["volume_m3"] is None else f"{w['volume_m3']:.4f} m^3"
        typer.echo(f"  {name:4s} {w['positions']:6d} positions  {100 * w['fraction']:5.1f} % of the grid  volume {vol}")
    typer.echo(
        f"wrote {out / 'points.csv'}, {out / 'summary.json'}, {out / 'workspace.ply'} ({n_ply} points), "
        + ", ".join(str(p) for p in figs)
    )


class TenthsProgress:
    """Progress for a log or a pipe: one line on stderr each time another tenth of the poses is done."""

    def __init__(self) -> None:
        import time

        self._clock = time.monotonic
        self._start = self._clock()
        self._shown = 0

    def update(self, done: int, total: int) -> None:
        """``done`` of ``total`` poses evaluated: print each 10 % step reached since the last call."""
        tenths = 10 * done // total if total else 10
        if tenths > self._shown:
            self._shown = tenths
            elapsed = self._clock() - self._start
            sys.stderr.write(f"workspace map: {10 * tenths:3d} % ({done} of {total} poses, {elapsed:.0f} s)\n")
            sys.stderr.flush()


class _PoseProgress:
    """A rich progress bar of the poses evaluated, with ETA, on stderr (shown only while the map is computed)."""

    def __init__(self, total: int):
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
            TextColumn("workspace map"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("poses"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=True,
        )
        self._task = self._bar.add_task("map", total=total)

    def __enter__(self) -> _PoseProgress:
        self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.stop()

    def update(self, done: int, total: int) -> None:
        """``done`` of ``total`` poses evaluated."""
        self._bar.update(self._task, completed=done, total=total)


@workspace_cli.command("check")
def check(
    pose: Annotated[
        str, typer.Option("--pose", metavar="x,y,z,rx,ry,rz", help="Platform pose bTp (m, deg; R = Rx·Ry·Rz).")
    ],
    bounds: BoundsOpt = None,
    samples: SamplesOpt = None,
    tension: TensionOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    json_: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    max_checks: MaxChecksOpt = MAX_CHECKS,
) -> None:
    """Check one platform pose: in SFW, CSW and FC? With the tension slack, the stability margin and the worst perturbation.

    The worst perturbation is the one within --bounds that gives the smallest
    stability margin (refined from the worst sample): the platform pose
    estimate's and the hand-eye's translation (mm) and rotation (θu, deg).
    """
    from .. import workspace
    from ..geometry.posetext import parse_pose_values

    values = parse_pose_values(pose)  # the one pose reader: hw goto and set-lengths refuse what it refuses
    b, model = _setup(robot, task, bounds, tension)
    _check_samples(samples or b.samples, max_checks)
    r = workspace.check_pose(model, values, b, samples)
    if json_:
        typer.echo(json.dumps(r, indent=2))
        return
    yes = {True: "yes", False: "NO"}
    typer.echo(f"pose {values}  bounds {b.name}  criterion {b.criterion}")
    typer.echo(
        f"  SFW {yes[r['sfw']]:3s}  tension slack {r['tension_slack_n']:.4g} N "
        f"(bounds {model.tension_min:g}-{model.tension_max:g} N)"
    )
    typer.echo(
        f"  CSW {yes[r['csw']]:3s}  stability margin {r['stability_margin']:.4g} (refined worst case; "
        f"{r['sampled_stability_margin']:.4g} over {r['perturbation_samples']} perturbation samples)"
    )
    typer.echo(f"  FC  {yes[r['fc']]}")
    w = r["worst_perturbation"]

    def vec(v: list[float], scale: float, digits: int) -> str:
        return "[" + ", ".join(f"{x * scale:.{digits}f}" for x in v) + "]"

    typer.echo("  worst perturbation (the refined worst case of the stability margin):")
    typer.echo(
        f"    platform pose estimate  {vec(w['pose_translation_m'], 1000, 1)} mm, "
        f"θu {vec(w['pose_rotation_theta_u_deg'], 1, 2)} deg"
    )
    typer.echo(
        f"    hand-eye                {vec(w['hand_eye_translation_m'], 1000, 1)} mm, "
        f"θu {vec(w['hand_eye_rotation_theta_u_deg'], 1, 2)} deg"
    )


def _say_estimate(model: Any, g: Any, o: Any, b: Any, kind: str, samples: int, refine: bool, budget: Any) -> None:
    """Print the map's estimated time on stderr, from a probe of its first poses on this machine."""
    import numpy as np

    from .. import workspace

    Rs = workspace.orientation_set(o)
    kinds = workspace.KINDS if kind == "fc" else (kind,)

    def probe(n: int) -> None:
        pos = g.positions()[: -(-n // len(Rs))]
        P, R = np.repeat(pos, len(Rs), axis=0)[:n], np.tile(Rs, (len(pos), 1, 1))[:n]
        workspace.evaluate(model, P, R, kinds=kinds, bounds=b, samples=samples, refine=refine)

    seconds = workspace.estimate_seconds(probe, budget)
    typer.echo(
        f"cdprctl: {budget.describe()}: the checks should take about {seconds:.3g} s on this machine "
        f"(about {budget.memory_bytes / (1 << 20):.0f} MiB)",
        err=True,
    )


def _check_samples(samples: int, limit: int) -> None:
    """Refuse more perturbation samples than ``limit / 1000``: each is held in memory (~1 kB with its work arrays)."""
    _check_size(samples * 1000, limit, f"{samples} perturbation samples (x 1000, their memory)")


def _check_size(checks: int, limit: int, what: str) -> None:
    """Refuse a computation of more than ``limit`` checks before anything is allocated."""
    from ..errors import InputError

    if checks > limit:
        raise InputError(
            f"{what} = {checks:.3g} checks, more than the limit {limit:.3g}; raise it with --max-checks N",
            field="--max-checks",
        )


def _map_folder(out: Path | None, kind: str, bounds: str, force: bool) -> Path:
    """The folder a map goes to (default under runs/), checked before anything is computed."""
    from ..outputs import check_folder_target
    from ..runner.experiment import DEFAULT_RUNS_DIR

    if out is None:
        base = DEFAULT_RUNS_DIR / f"workspace-{kind}-{Path(bounds).stem}"
        out, n = base, 1
        while out.exists():
            n += 1
            out = base.with_name(f"{base.name}-{n}")
    # a map folder is replaced whole: only when every file in it is one cdprctl wrote (cdprctl.outputs)
    check_folder_target(out, force=force, what="workspace map folder")
    return out


class _staging:
    """A hidden sibling folder the map is written into, renamed to ``out`` on success, removed otherwise.

    Parent folders it had to create are removed again on failure, so a
    failed map leaves nothing behind; errors name the path.
    """

    def __init__(self, out: Path):
        self.out = out
        self.created: list[Path] = []
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        from ..errors import InputError

        missing = [p for p in [self.out.parent, *self.out.parent.parents] if not p.exists()]
        try:
            for p in reversed(missing):
                p.mkdir()
                self.created.append(p)
            self.tmp = Path(tempfile.mkdtemp(dir=self.out.parent, prefix=f".{self.out.name}.", suffix=".tmp"))
        except OSError as exc:
            self._clean()
            raise InputError(f"cannot write here ({exc.strerror or exc})", file=self.out, field="--out") from None
        return self.tmp

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:

        from ..durable import write_error

        if exc_type is None:
            from ..outputs import check_folder_target, record

            try:
                record(p for p in self.tmp.iterdir())  # type: ignore[union-attr]
                if self.out.is_dir():
                    check_folder_target(self.out, force=True)  # again: nothing but cdprctl's files goes
                    shutil.rmtree(self.out)
                os.replace(self.tmp, self.out)  # type: ignore[arg-type]
                return
            except OSError as err:
                self._clean()
                raise write_error(self.out, err) from None
            except BaseException:
                self._clean()
                raise
        self._clean()
        if isinstance(exc, OSError):  # the path was checked before the work: a failure now is the storage's (exit 1)
            raise write_error(self.out, exc) from None

    def _clean(self) -> None:
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
        for p in reversed(self.created):
            try:
                p.rmdir()
            except OSError:
                pass
