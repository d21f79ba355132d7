"""``cdprctl workspace map --kind convergence``: closed-loop runs from every pose of a map, beside the CSW.

Everything is checked before the first run (bad input: one line, exit 2,
nothing written); the map is written into a staging folder and renamed
into place (the other maps' folder rules, :mod:`.workspace`).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from ..settings.profiles import BoundsProfile
    from ..workspace.convergence import BlockRunner, ConvergenceMap

#: Default of --max-runs: refuse maps of more closed-loop runs than this.
MAX_RUNS = 10**7
#: Default of --runs-per-pose.
RUNS_PER_POSE = 32
#: Replay configs written for the runs that failed at a pose the CSW calls stable (all are counted).
MAX_REPLAYS = 100
#: Of those runs, how many summary.json lists (diverged ones first); the count is of all.
MAX_LISTED = 1000


def parse_scales(text: str | None) -> list[float]:
    """``F[,F...]`` factors on D: finite and > 0."""
    from ..errors import InputError

    if text is None:
        return [1.0]
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"expected numbers F[,F...], got {text!r}", field="--scale") from None
    for v in values:
        if not (math.isfinite(v) and v > 0.0):
            raise InputError(f"every factor must be a finite number > 0, got {text!r}", field="--scale")
    return values


def convergence_map(
    *,
    bounds_name: str | None,
    grid_text: str | None,
    orientations: str | None,
    samples: int | None,
    tension: str | None,
    robot: str | None,
    task: str | None,
    out: Path | None,
    force: bool,
    scheduler: str | None,
    controller: str | None,
    runs_per_pose: int | None,
    scale: str | None,
    seed: int | None,
    jobs: int | None,
    max_runs: int | None,
    max_checks: int,
) -> None:
    """The convergence map (see ``cdprctl workspace map --help``)."""
    from .. import workspace
    from ..batch import check_supported
    from ..errors import InputError
    from ..servo import controllers
    from ..settings.config import build
    from ..workspace import convergence
    from .signals import stop_request
    from .workspace import TenthsProgress, _map_folder, _PoseProgress, _setup, _staging

    runs = RUNS_PER_POSE if runs_per_pose is None else runs_per_pose
    if runs < 1:
        raise InputError(f"must be at least 1, got {runs}", field="--runs-per-pose")
    name = controller or "classic"
    if name not in controllers.names():
        raise InputError(f"unknown controller '{name}' (one of {', '.join(controllers.names())})", field="--controller")
    if seed is not None and seed < 0:
        raise InputError(f"must be a non-negative integer, got {seed}", field="--seed")
    if jobs is not None and jobs < 1:
        raise InputError(f"must be at least 1, got {jobs}", field="--jobs")
    limit = MAX_RUNS if max_runs is None else max_runs
    scales = parse_scales(scale)
    curve = len(scales) > 1
    if curve and (grid_text is not None or orientations is not None):
        raise InputError(
            "several factors give the curve at the task's initial pose; --grid / --orientations do not apply",
            field="--scale",
        )
    b, model = _setup(robot, task, bounds_name, tension)
    for f in scales:  # each scaled box must be valid and non-empty
        convergence.check_box(convergence.scaled_bounds(b, f))
    base = build(robot=robot or "acrobot", task=task or "paper", controller=name, perturbation="none")
    try:
        check_supported(base)
    except ValueError as exc:
        raise InputError(str(exc), field="--robot/--task") from None
    if curve:
        p0 = base.task.initial_platform_pose
        o = workspace.OrientationSet(max_rotation_deg=0.0, base_deg=list(p0[3:]))
        g = workspace.parse_grid(f"{p0[0]!r}:{p0[0]!r}:1,{p0[1]!r}:{p0[1]!r}:1,{p0[2]!r}:{p0[2]!r}:1")
    else:
        g = workspace.parse_grid(grid_text or workspace.DEFAULT_GRID)
        o = (
            b.orientations
            if orientations is None
            else workspace.parse_orientations(orientations, b.orientations.base_deg)
        )
    n_poses = math.prod(g.shape) * len(workspace.orientation_set(o))
    total = n_poses * runs * len(scales)
    if total > limit:
        raise InputError(
            f"{math.prod(g.shape)} positions x {len(workspace.orientation_set(o))} orientations x {runs} runs"
            + (f" x {len(scales)} scales" if curve else "")
            + f" = {total:.3g} runs, more than the limit {limit:.3g}; raise it with --max-runs N",
            field="--max-runs",
        )
    # the CSW verdict beside the runs: the same size rules as a CSW map
    workspace.check_budget(workspace.map_budget(g, o, samples or b.samples), max_checks)
    out = _map_folder(out, "convergence", b.name, force)
    client = None
    bar: contextlib.AbstractContextManager[object] = contextlib.nullcontext()
    report = None
    if scheduler is None and not curve and _tty():
        progress = _PoseProgress(n_poses)
        bar, report = progress, progress.update
    elif scheduler is None and not curve:  # not a terminal: a line on stderr per tenth of the poses
        report = TenthsProgress().update
    if scheduler is not None:
        from .. import distributed

        client = distributed.connect(scheduler)
    stop: Any = None
    with _staging(out) as tmp:
        try:
            # while the blocks run a signal only sets the stop request; the runner sees it before the next
            # block (or while waiting for one) and raises KeyboardInterrupt: exit 130, the staging folder
            # removed, nothing written (a signal while the files are written interrupts at once, as before)
            with bar, stop_request() as stop:
                runner: BlockRunner
                if client is not None:
                    runner = distributed.convergence_runner(client, stop=stop)
                elif (jobs or 1) > 1:
                    runner = convergence.process_runner(jobs or 1, report, stop)
                else:
                    runner = convergence.serial_runner(report, stop)
                maps = [
                    convergence.compute(
                        base, model, g, o, b, runs, seed=seed or 0, scale=f, samples=samples, runner=runner
                    )
                    for f in scales
                ]
        except KeyboardInterrupt:
            sys.stderr.write(f"cdprctl: convergence map interrupted{_by(stop)}; nothing written\n")
            raise
        finally:
            if client is not None:
                client.close()
        if curve:
            s = _write_curve(maps, tmp)
        else:
            s = _write_map(maps[0], base, b, tmp, out)
        (tmp / "summary.json").write_text(json.dumps(s, indent=2) + "\n", encoding="utf-8")
    _echo(s, out, curve)


def _tty() -> bool:
    return sys.stderr.isatty()


def _by(stop: Any) -> str:
    """`` by SIGTERM`` when a signal's stop request ended the map."""
    return f" by {stop.reason}" if stop else ""


def _write_map(cm: ConvergenceMap, base: Any, bounds: BoundsProfile, tmp: Path, out: Path) -> dict[str, Any]:
    """points.csv, the replay configs of the CSW-stable failures, the figures; returns the summary."""
    from ..batch import engine
    from ..workspace import convergence

    table = cm.pose_table()
    _write_points(cm, table, tmp / "points.csv")
    failures = []
    fails = cm.failures()
    if fails:
        (tmp / "replay").mkdir()
    for n, (i, j, run_seed) in enumerate(fails[:MAX_LISTED]):
        entry: dict[str, Any] = {
            "pose": i,
            "run": j,
            "seed": run_seed,
            "initial_pose": [float(v) for v in cm.poses[i]],
            "status": engine.STATUSES[int(cm.results.status[i, j])],
            "reason": engine.ABORTS[int(cm.results.abort[i, j])],
            "diverged": bool(cm.diverged[i, j]),
            "iterations": int(cm.results.iterations[i, j]),
        }
        if n < MAX_REPLAYS:
            cfg = convergence.replay_config(base, cm.bounds, cm.poses[i], run_seed)
            name = f"pose{i}-run{j}.yaml"
            (tmp / "replay" / name).write_text(cfg.to_yaml(), encoding="utf-8")
            entry["replay"] = f"cdprctl run --config {out / 'replay' / name}"
        failures.append(entry)
    s = cm.summary()
    s["csw_stable_failed_runs"] = len(fails)
    s["csw_stable_failures"] = failures
    s["figures"] = [p.name for p in _figures(cm, table, tmp)]
    return s


def _write_points(cm: ConvergenceMap, table: dict[str, Any], path: Path) -> None:
    """points.csv: the pose (m, deg), then the per-pose columns (counts as integers, the rest 6 digits)."""
    header = ["x", "y", "z", "rx_deg", "ry_deg", "rz_deg", *table]
    ints = {"timeout", "aborted", "diverged", "in_view", "in_box", "csw"}
    with path.open("w", encoding="utf-8") as f:
        f.write(",".join(header) + "\n")
        for i, pose in enumerate(cm.poses):
            cells = [f"{v:.6g}" for v in pose]
            for k, col in table.items():
                v = col[i]
                cells.append("" if not math.isfinite(v) else str(int(v)) if k in ints else f"{v:.6g}")
            f.write(",".join(cells) + "\n")


def _figures(cm: ConvergenceMap, table: dict[str, Any], out: Path) -> list[Path]:
    """slices_converged_fraction.png (z slices, min over orientations) and csw_vs_convergence.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    n_o = len(cm.orientations)
    frac = table["converged_fraction"].reshape(-1, n_o).min(axis=1)
    view = (table["in_view"] & table["in_box"]).reshape(-1, n_o).min(axis=1).astype(bool)
    csw = table["csw"].reshape(-1, n_o).min(axis=1).astype(bool)
    nx, ny, nz = cm.grid.shape
    (x0, x1, _), (y0, y1, _), _ = cm.grid.axes
    zv = cm.grid.values()[2]
    vol = np.where(view, frac, np.nan).reshape(nx, ny, nz)
    cvol = csw.reshape(nx, ny, nz)
    fig, axes = plt.subplots(1, nz, figsize=(3.0 * nz + 1.4, 3.6), squeeze=False, layout="constrained")
    xs, ys = cm.grid.values()[:2]
    for k, ax in enumerate(axes[0]):
        im = ax.imshow(
            vol[:, :, k].T, origin="lower", extent=(x0, x1, y0, y1), cmap="RdYlGn", vmin=0, vmax=1,
            aspect="equal", interpolation="nearest",
        )  # fmt: skip
        for a in range(nx):
            for c in range(ny):
                if cvol[a, c, k]:
                    ax.plot(xs[a], ys[c], "k.", ms=3)
        ax.set_title(f"z = {zv[k]:.2f} m", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.colorbar(
        im,
        ax=axes[0].tolist(),
        label="converged fraction\n(blank: tag not in view or\nstart outside the box; dot: in the CSW)",
    )
    fig.suptitle(
        f"{cm.controller}: converged fraction of {cm.runs} runs per pose — bounds '{cm.bounds.name}'"
        f"{'' if cm.scale == 1.0 else f' x {cm.scale:g}'} (min over orientations)",
        fontsize=11,
    )
    p1 = out / "slices_converged_fraction.png"
    fig.savefig(p1, dpi=90)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5.5, 4.2), layout="constrained")
    m = (table["in_view"] & table["in_box"]).astype(bool)
    ax.scatter(table["stability_margin"][m], table["converged_fraction"][m], s=12)
    ax.axvline(0.0, color="k", lw=1)
    ax.set(xlabel="CSW stability margin (refined worst case)", ylabel="converged fraction")
    ax.set_title(f"{cm.controller}, bounds '{cm.bounds.name}': poses compared", fontsize=11)
    p2 = out / "csw_vs_convergence.png"
    fig.savefig(p2, dpi=90)
    plt.close(fig)
    return [p1, p2]


def _write_curve(maps: list[ConvergenceMap], tmp: Path) -> dict[str, Any]:
    """scales.csv and scale_curve.png: converged fraction against the factor on D at the task's initial pose."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..batch import engine

    rows = []
    for cm in maps:
        t = cm.pose_table()
        rows.append(
            {
                "scale": cm.scale,
                "converged_fraction": float(t["converged_fraction"][0]),
                "median_iterations": float(t["median_iterations"][0]),
                "worst_image_deviation_px": float(t["worst_image_deviation_px"][0]),
                "worst_camera_deviation_m": float(t["worst_camera_deviation_m"][0]),
                "timeout": int(t["timeout"][0]),
                "aborted": int(t["aborted"][0]),
                "diverged": int(t["diverged"][0]),
                **{
                    f"aborted_{reason.replace(' ', '_')}": int((cm.results.abort == code).sum())
                    for code, reason in enumerate(engine.ABORTS)
                    if code
                },
                "csw": int(t["csw"][0]),
                "stability_margin": float(t["stability_margin"][0]),
            }
        )
    with (tmp / "scales.csv").open("w", encoding="utf-8") as f:
        f.write(",".join(rows[0]) + "\n")
        for r in rows:
            f.write(",".join("" if isinstance(v, float) and not math.isfinite(v) else f"{v:.6g}" for v in r.values()))
            f.write("\n")
    cm0 = maps[0]
    fig, ax = plt.subplots(figsize=(5.5, 4.0), layout="constrained")
    ax.plot([r["scale"] for r in rows], [r["converged_fraction"] for r in rows], "o-")
    ax.set(xlabel=f"factor on the D box of '{cm0.bounds.name}'", ylabel="converged fraction", ylim=(-0.02, 1.02))
    ax.set_title(f"{cm0.controller} from the task's initial pose, {cm0.runs} runs per factor", fontsize=10)
    fig.savefig(tmp / "scale_curve.png", dpi=90)
    plt.close(fig)
    s = maps[0].summary()
    for key in (
        "scale", "confusion", "poses_in_view", "poses_in_box", "poses_compared", "poses_all_converged",
        "runs", "runs_by_status", "aborted_by_reason",
    ):  # fmt: skip
        s.pop(key, None)
    s["curve"] = rows
    s["figures"] = ["scale_curve.png"]
    return s


def _echo(s: dict[str, Any], out: Path, curve: bool) -> None:
    """The command's report."""
    if curve:
        typer.echo(
            f"convergence vs scale  controller {s['controller']}  bounds {s['bounds']}  {s['runs_per_pose']} runs"
        )
        for r in s["curve"]:
            typer.echo(
                f"  x{r['scale']:<6g} converged {100 * r['converged_fraction']:5.1f} %  "
                f"CSW {'yes' if r['csw'] else 'no'} (margin {r['stability_margin']:.3g})"
            )
        typer.echo(f"wrote {out / 'scales.csv'}, {out / 'summary.json'}, {out / 'scale_curve.png'}")
        return
    c = s["confusion"]
    typer.echo(
        f"workspace convergence  controller {s['controller']}  bounds {s['bounds']}  {s['positions']} positions x "
        f"{s['orientations']} orientations x {s['runs_per_pose']} runs = {s['runs']} runs"
    )
    st = s["runs_by_status"]
    typer.echo(
        f"  runs: {st['converged']} converged, {st['timeout']} timeout, {st['aborted']} aborted {s['aborted_by_reason']}"
    )
    typer.echo(
        f"  poses: {s['poses_in_view']} of {s['poses']} see the tag at the start, {s['poses_in_box']} inside the "
        f"workspace box; {s['poses_compared']} both, compared with the CSW:"
    )
    for side in ("stable", "unstable"):
        typer.echo(
            f"    CSW {side:8s}: {c[f'csw_{side}_all_converged']:5d} all converged, {c[f'csw_{side}_some_diverged']:5d} "
            f"some diverged, {c[f'csw_{side}_some_stopped']:5d} only safety stops (tag lost, workspace box, tensions)"
        )
    typer.echo(f"wrote {out / 'points.csv'}, {out / 'summary.json'}, " + ", ".join(str(out / f) for f in s["figures"]))
