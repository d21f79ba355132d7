"""``cdprctl run``: one experiment, one run folder."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import typer

from .options import (
    DEFAULTS,
    AdapterOpt,
    ConfigOpt,
    ControllerOpt,
    ForceOpt,
    JsonOpt,
    LiveOpt,
    OutOpt,
    PerturbationOpt,
    RealtimeOpt,
    RobotOpt,
    SeedOpt,
    TaskOpt,
    YesOpt,
    fmt_number,
)
from .signals import stop_request
from .status import StatusLine
from .vision import RenderOpt, apply_render

EXIT_CODES = {"converged": 0, "timeout": 1, "aborted": 1}


def run(
    robot: RobotOpt = None,
    task: TaskOpt = None,
    controller: ControllerOpt = None,
    perturbation: PerturbationOpt = None,
    seed: SeedOpt = None,
    adapter: AdapterOpt = None,
    out: OutOpt = None,
    force: ForceOpt = False,
    realtime: RealtimeOpt = False,
    config: ConfigOpt = None,
    yes: YesOpt = False,
    json_: JsonOpt = False,
    render: RenderOpt = False,
    live: LiveOpt = None,
    goto_start: Annotated[
        bool,
        typer.Option(
            "--goto-start",
            help="First move the platform to the task's initial pose, as 'cdprctl hw goto --pose "
            "initial' does (plan shown, checked, confirmed on hardware), then run.",
        ),
    ] = False,
) -> None:
    """Run one experiment; write log.mcap, metrics.json and config.yaml to its run folder.

    Exit code 0 when the run converged, 1 on timeout or safety stop, 2 on bad
    input (nothing is written then), 130 when interrupted (the folder is
    written up to the interruption) by a signal or by the live view's stop
    service. With --config, only --out, --force, --realtime, --yes, --json,
    --live and --goto-start may be given. With --goto-start a move that does
    not reach the initial pose ends the command (exit 1) before the run; the
    move is not logged.
    """
    from ..errors import InputError, ProfileError
    from ..live import check_live, serve_live
    from ..runner.experiment import prepare_out_dir, run_experiment
    from ..settings.config import build, load_run_config
    from ..settings.profiles import resolve_path

    given: dict[str, Any] = {
        "robot": robot,
        "task": task,
        "controller": controller,
        "perturbation": perturbation,
        "seed": seed,
        "adapter": adapter,
    }
    if config is not None:
        clash = [f"--{name}" for name, value in given.items() if value is not None] + (["--render"] if render else [])
        if clash:
            raise InputError(
                f"cannot be given with --config {config} (the run config fixes them)", field=", ".join(clash)
            )
        cfg = load_run_config(config)
        if realtime and not cfg.realtime:
            cfg = cfg.model_copy(update={"realtime": True})
    else:
        values = {name: DEFAULTS[name] if value is None else value for name, value in given.items()}
        cfg = build(**values, realtime=realtime)
    cfg = apply_render(cfg, render)
    check_live(live)
    _check_workspace(cfg, yes)

    # fixed before the run, so an interruption can still say where the folder is
    out_dir = prepare_out_dir(cfg, out, force)
    if goto_start:
        _goto_start(cfg, yes)
    _confirm_motion(cfg, yes)
    status = StatusLine.for_terminal() if not json_ else None
    try:
        with stop_request() as stop, serve_live(live, stop) as view:
            outcome = run_experiment(
                cfg, out_dir, force=force, on_step=status, stop=stop, log_sinks=[view.sink] if view is not None else ()
            )
    except ProfileError as exc:
        if exc.file is not None or exc.field is None:
            raise
        # a backend found its robot's section wrong (the elastic plant cannot hold the platform): name the file
        raise ProfileError(
            exc.detail, file=config or resolve_path("robot", given["robot"] or DEFAULTS["robot"]), field=exc.field
        ) from None
    except KeyboardInterrupt:
        if status is not None:
            status.clear()
        if (out_dir / "config.yaml").exists():
            sys.stderr.write(f"cdprctl: interrupted; the run folder holds the run up to then: {out_dir}\n")
        raise
    if status is not None:
        status.clear()

    if json_:
        typer.echo((outcome.out_dir / "metrics.json").read_text(encoding="utf-8"), nl=False)
    else:
        _summary(outcome.metrics, outcome.out_dir, outcome.log_path, simulated_truth(cfg))
    code = EXIT_CODES.get(str(outcome.metrics.get("status")), 1)
    if code:
        raise typer.Exit(code)


# ---------------------------------------------------------------- output


def _goto_start(cfg: Any, yes: bool) -> None:
    """Move to the task's initial pose (``hw goto --pose initial``); exit 1 if it does not get there."""
    from ..runner.moves import pose_error
    from ..runner.session import prepare_goto, run_move
    from .hw import show_plan

    prep = prepare_goto(cfg, "initial")
    show_plan(cfg, prep, yes)
    status = StatusLine.for_terminal()
    try:
        with stop_request() as stop:
            result = run_move(prep, stop=stop, on_step=status)
    finally:
        if status is not None:
            status.clear()
    if result.interrupted:
        raise KeyboardInterrupt
    if result.status != "done":
        typer.echo(
            f"cdprctl: --goto-start did not reach the initial pose: {result.status} ({result.stop_reason}); "
            "the run is not started",
            err=True,
        )
        raise typer.Exit(1)
    target = prep.plan.target if prep.plan.target is not None else prep.plan.poses[-1]
    seen = (
        f"; the camera sees it {pose_error(result.camera_bTp, target)[0] * 1000:.1f} mm away"
        if result.camera_bTp is not None
        else ""
    )
    typer.echo(f"at the initial pose: {result.stop_reason}{seen}", err=True)


def _confirm_motion(cfg: Any, yes: bool) -> None:
    """Before real motion: show the plan and the limits and ask, unless --yes (no terminal: refuse, exit 2)."""
    from ..errors import InputError

    adapter_cfg = cfg.adapter_config()
    if not getattr(adapter_cfg, "needs_confirmation", False) or yes:
        return
    if not (sys.stdin.isatty() and sys.stderr.isatty()):
        raise InputError(
            "moves real hardware and needs confirmation: run it in a terminal or pass --yes", field="--yes"
        )
    task, cables = cfg.task, cfg.robot.cables
    limits = sorted({d.speed_limit_m_s for d in getattr(adapter_cfg, "drives", [])} | {cables.max_speed_m_s})

    def pose(p: Sequence[float]) -> str:
        return "[" + ", ".join(f"{v:.3f}" for v in p[:3]) + " m, " + ", ".join(f"{v:.1f}" for v in p[3:]) + " deg]"

    typer.echo(
        f"adapter '{cfg.adapter}' moves the robot: {cfg.controller} controller, task '{task.name}', "
        f"perturbation '{cfg.perturbation.name}'",
        err=True,
    )
    typer.echo(f"  initial platform pose  {pose(task.initial_platform_pose)}", err=True)
    typer.echo(f"  goal platform pose     {pose(task.goal_platform_pose)}", err=True)
    typer.echo(
        f"  cable speed limit      {min(limits):g} m/s; timeout {task.stop.timeout_s:g} s; Ctrl-C stops safely",
        err=True,
    )
    if not typer.confirm("Start the motion?", default=False, err=True):
        typer.echo("not started: nothing moved, nothing written", err=True)
        raise typer.Exit(1)


def _check_workspace(cfg: Any, yes: bool) -> None:
    """Warn when the start or goal pose is outside the FC workspace for the run's perturbation (paper §V).

    On a backend that moves real hardware, refuse unless --yes.
    """
    from ..errors import InputError
    from ..workspace import check_run_poses

    warnings = check_run_poses(cfg)
    for w in warnings:
        typer.echo(f"cdprctl: warning: {w}", err=True)
    if warnings and not yes and getattr(cfg.adapter_config(), "needs_confirmation", False):
        raise InputError(
            "start or goal pose outside the FC workspace on real hardware; pass --yes to run anyway", field="--yes"
        )


def simulated_truth(cfg: Any) -> str | None:
    """What a simulated robot is built from (None on hardware): the profile ``adapters.<adapter>.truth`` names, or,
    when that is unset, the run's own robot profile: its model is then its own truth."""
    section = cfg.adapter_config()
    if getattr(section, "kind", None) not in ("sim", "hil"):
        return None
    truth = getattr(section, "truth", None)
    if truth is None:
        return f"its own model '{cfg.robot.name}' (adapters.{cfg.adapter}.truth unset)"
    return f"'{truth}'"


def _summary(m: dict[str, Any], out_dir: Path, log_path: Path, truth: str | None = None) -> None:
    status = str(m.get("status"))
    color = typer.colors.GREEN if status == "converged" else typer.colors.RED
    img, cam = m.get("image_deviation_px", {}), m.get("camera_deviation_m", {})
    typer.echo(f"run              {out_dir}")
    typer.echo(
        f"                 {m.get('controller')} controller, perturbation {m.get('perturbation')}, "
        f"seed {m.get('seed')}, adapter {m.get('adapter')}"
    )
    if truth is not None:
        typer.echo(f"truth            the simulated robot is {truth}")
    typer.echo("status           " + typer.style(status, fg=color, bold=True) + f" ({m.get('stop_reason')})")
    # a log without a start time counts from 0 on a simulated (lock-stepped) clock; else the wall clock's
    clock = "run time" if m.get("start_time_unix_ns") else "simulated time"
    typer.echo(f"iterations       {m.get('iterations')} in {fmt_number(m.get('duration_s'), '.2f')} s of {clock}")
    typer.echo(
        f"image deviation  max {fmt_number(img.get('max'), '.3g')} px   mean {fmt_number(img.get('mean'), '.3g')} px"
        f"   ({m.get('metric_source')})"
    )
    typer.echo(f"camera deviation max {_mm(cam.get('max'))} mm   mean {_mm(cam.get('mean'))} mm")
    typer.echo(f"log              {log_path}")
    typer.echo(f"metrics          {out_dir / 'metrics.json'}")


def _mm(v_m: Any) -> str:
    """A 3D deviation (m in metrics.json) in mm, three significant digits."""
    return fmt_number(None if v_m is None else float(v_m) * 1000.0, ".3g")
