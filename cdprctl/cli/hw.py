"""``cdprctl hw``: the operator's session on the CAN winches (``canopen`` robot, ``hil`` emulation).

``check`` reports the drives without moving them; ``set-lengths`` sets the
cable length offsets from a known pose; ``goto`` moves the platform to a pose
along a straight line; ``jog`` moves one cable or one axis for a moment. The
commands' work is in :mod:`cdprctl.runner.session`; this module holds their
options and output. Options shared by the moving commands (``goto``, ``jog``)
are the ``Move*Opt`` aliases below, where options of a live view belong too.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from .options import DEFAULTS, LiveOpt, RobotOpt, TaskOpt, YesOpt, typer_factory

hw_cli = typer_factory(
    help="The operator's session on the winches: check the drives, set the cable lengths, go to a pose, jog. "
    "These commands default to --adapter acrobot, the real robot (cdprctl run defaults to sim); every motion "
    "on real hardware is shown and confirmed first.",
    short_help="Check drives, set cable lengths, go to a pose, jog.",
)

HwAdapterOpt = Annotated[
    str | None,
    typer.Option(
        "--adapter",
        "-a",
        metavar="acrobot|hil|sim|NAME",
        help="Backend of the robot profile. Default: acrobot, the REAL robot's CAN winches ('cdprctl run' uses "
        "sim unless told); hil: emulated drives on a virtual CAN bus; sim (set-lengths only): the simulated "
        "robot's encoders. Motion on real hardware is shown and asks for confirmation first (--yes skips).",
    ),
]
PoseOpt = Annotated[
    str,
    typer.Option(
        "--pose",
        metavar="X,Y,Z,RX,RY,RZ|initial|goal",
        help="Platform pose in the base frame (m, deg; R = Rx·Ry·Rz), or the task's initial or goal pose.",
    ),
]
MoveOutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        metavar="DIR",
        help="Log the move to DIR (log.mcap, config.yaml, move.json); DIR must not exist or be empty. Default: no log.",
    ),
]
WallClockOpt = Annotated[
    bool,
    typer.Option("--wall-clock", help="hil: stamp the log with the wall clock (Unix epoch), as on the robot."),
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
    from cdprctl_adapters.canopen.backend import check_state

    reports, reading = check_state(cfg)
    where = platform_text(cfg, reading)
    if json_:
        typer.echo(json.dumps([r.as_dict() for r in reports], indent=2))
    else:
        typer.echo(
            f"{'cable':>5} {'node':>4}  {'NMT':<15} {'CiA 402 state':<22} {'status':>6} {'mode':>4}"
            f" {'length m':>9} {'vel m/s':>8}  errors"
        )
        for r in reports:
            errors = []
            if r.error_code:
                errors.append(f"error code 0x{r.error_code:04X}")
            if r.error_register:
                errors.append(f"register 0x{r.error_register:02X}")
            errors += [f"EMCY {e}" for e in r.emcy]
            typer.echo(
                f"{r.cable:>5} {r.node_id:>4}  {r.nmt_state:<15} {r.state:<22} 0x{r.statusword:04X}"
                f" {r.mode_display:>4} {r.length_m:>9.4f} {r.velocity_m_s:>8.4f}  {', '.join(errors) or '-'}"
            )
        bad = [r for r in reports if not r.ok]
        typer.echo(f"{len(reports)} drives answered; " + (f"{len(bad)} report a fault or error" if bad else "all ok"))
        typer.echo(where)
    if any(not r.ok for r in reports):
        raise typer.Exit(1)


def platform_text(cfg: Any, reading: Any) -> str:
    """Where the drives' lengths put the platform (``hw check``): the pose they fit, or why they fit none
    (slack cables named, with their tensions and slack) and the command that fixes it."""
    from ..geometry import se3
    from ..runner import lengths as cable_lengths
    from ..runner.moves import pose_text
    from ..runner.session import MAX_FIT_RESIDUAL_M, cable_geometry, not_located

    guess = se3.pose_to_matrix(cfg.task.initial_platform_pose)
    where = cable_lengths.locate(
        cable_geometry(cfg), reading.lengths, reading.tensions, guess, cfg.task.safety.taut_above_n
    )
    if where.fits(MAX_FIT_RESIDUAL_M):
        note = f"; {where.slack_text()} slack" if where.slack else ""
        return f"platform: the lengths fit {pose_text(where.fit.bTp)} within {where.fit.residual_m * 1000:.3f} mm{note}"
    if where.taut_fit is not None and where.taut_fits(MAX_FIT_RESIDUAL_M):
        return (
            f"platform: the lengths fit no rigid pose ({where.fit.residual_m * 1000:.3g} mm off): {where.slack_text()} "
            f"slack; the taut cables put it at {pose_text(where.taut_fit.bTp)} (within "
            f"{where.taut_fit.residual_m * 1000:.3f} mm). 'cdprctl hw goto --pose initial' reels the slack in on its way"
        )
    return "platform: " + not_located(where)


# ------------------------------------------------------------------ set-lengths


@hw_cli.command("set-lengths")
def set_lengths(
    pose: PoseOpt,
    write: Annotated[
        Path,
        typer.Option(
            "--write",
            "-w",
            metavar="FILE",
            help="Robot profile file to write (a full profile with the new offsets); never a shipped profile.",
        ),
    ],
    adapter: HwAdapterOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    force: Annotated[
        bool, typer.Option("--force", "-f", help="Replace FILE if cdprctl wrote it (never a file of yours).")
    ] = False,
    json_: Annotated[
        bool,
        typer.Option(
            "--json",
            help="Print what was read and written as JSON (pose, written, read_lengths_m, pose_lengths_m, "
            "old_offsets_m, new_offsets_m) instead of the table.",
        ),
    ] = False,
) -> None:
    """Set the cable length offsets with the platform at a known pose; moves nothing.

    Reads every drive's position, computes each cable's length at --pose from
    the robot profile's geometry, and writes the robot profile with the new
    length_offset_m of adapters.ADAPTER.drives to FILE. With --adapter sim the
    simulated robot's encoders are read and their adapters.sim.encoders.offset_m
    set, as homing sets the drives' offsets on the robot. Use FILE as --robot
    from then on. A pose outside the static feasible workspace is refused
    (exit 2).
    """
    from ..runner.session import set_lengths as run_set_lengths

    cfg = _config(robot, task, adapter)
    r = run_set_lengths(cfg, pose, write, force)
    if json_:
        typer.echo(
            json.dumps(
                {
                    "pose": r.pose_label,
                    "written": str(r.written),
                    "read_lengths_m": r.read_lengths.tolist(),
                    "pose_lengths_m": r.pose_lengths.tolist(),
                    "old_offsets_m": r.old_offsets.tolist(),
                    "new_offsets_m": r.new_offsets.tolist(),
                },
                indent=2,
            )
        )
        return
    typer.echo(f"cable lengths at {r.pose_label}")
    typer.echo(f"{'cable':>5} {'read m':>10} {'at pose m':>10} {'old offset':>11} {'new offset':>11} {'moved mm':>9}")
    for i in range(len(r.new_offsets)):
        typer.echo(
            f"{i + 1:>5} {r.read_lengths[i]:>10.5f} {r.pose_lengths[i]:>10.5f} {r.old_offsets[i]:>11.5f} "
            f"{r.new_offsets[i]:>11.5f} {r.moved[i] * 1000:>9.3f}"
        )
    if r.camera_error is not None:
        typer.echo(
            f"the camera sees the platform {r.camera_error[0] * 1000:.1f} mm and {r.camera_error[1]:.2f} deg "
            "from that pose"
        )
    else:
        typer.echo("the camera does not see the tag: the pose is not checked against it")
    typer.echo(f"wrote {r.written}: use --robot {r.written} from now on")


# --------------------------------------------------------------------- goto/jog


@hw_cli.command("goto")
def goto(
    pose: PoseOpt,
    adapter: HwAdapterOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    out: MoveOutOpt = None,
    wall_clock: WallClockOpt = False,
    yes: YesOpt = False,
    json_: Annotated[bool, typer.Option("--json", help="Print the move's summary (move.json) as JSON.")] = False,
    live: LiveOpt = None,
) -> None:
    """Move the platform to --pose along a straight line (position linear, rotation geodesic).

    The start is the pose the cable lengths fit. The move is planned in cable
    lengths with a trapezoidal velocity profile under the robot profile's
    motion.goto_speed_m_s and goto_accel_m_s2; every waypoint is checked
    against the static feasible workspace and the workspace box before
    anything moves, the plan is shown, and on real hardware confirmed (--yes
    skips). Ctrl-C and any fault stop it safely. Exit code 0 when it reached
    the pose, 1 on timeout or safety stop, 2 on bad input or a refused plan
    (nothing moved), 130 when interrupted.
    """
    from ..runner.session import prepare_goto

    cfg = _config(robot, task, adapter, wall_clock)
    _check_out(out)
    check_live(live)
    prep = prepare_goto(cfg, pose)
    show_plan(cfg, prep, yes)
    run_and_report(cfg, prep, out, json_, live)


@hw_cli.command("jog")
def jog(
    velocity: Annotated[
        float, typer.Option("--velocity", "-v", metavar="V", help="m/s for a cable or x|y|z, deg/s for rx|ry|rz.")
    ],
    cable: Annotated[int | None, typer.Option("--cable", metavar="N", help="Jog cable N (1-based).")] = None,
    axis: Annotated[
        str | None, typer.Option("--axis", metavar="x|y|z|rx|ry|rz", help="Jog the platform along or about this axis.")
    ] = None,
    frame: Annotated[
        str | None, typer.Option("--frame", metavar="camera|base", help="Frame of --axis. Default: camera.")
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option(
            "--duration",
            "-d",
            metavar="S",
            help="Seconds, at most the profile's motion.jog_max_duration_s (2 s at most). Default: 0.5.",
        ),
    ] = None,
    adapter: HwAdapterOpt = None,
    robot: RobotOpt = None,
    task: TaskOpt = None,
    out: MoveOutOpt = None,
    wall_clock: WallClockOpt = False,
    yes: YesOpt = False,
    json_: Annotated[bool, typer.Option("--json", help="Print the move's summary as JSON.")] = False,
    live: LiveOpt = None,
) -> None:
    """Move one cable, or the platform along one axis, for a moment (at most 2 s), ramped up and down.

    The fastest cable stays under the profile's motion.jog_speed_m_s (a
    faster --velocity is refused); the poses it passes are checked against
    the static feasible workspace and the workspace box before it moves.
    Ctrl-C and any fault stop it safely. Exit codes as for goto.
    """
    from ..runner.session import prepare_jog

    cfg = _config(robot, task, adapter, wall_clock)
    _check_out(out)
    check_live(live)
    prep = prepare_jog(
        cfg,
        cable=cable,
        axis=axis,
        velocity=velocity,
        frame=frame or "camera",
        duration=0.5 if duration is None else duration,
    )
    show_plan(cfg, prep, yes)
    run_and_report(cfg, prep, out, json_, live)


# ------------------------------------------------------------------- helpers


def _config(robot: str | None, task: str | None, adapter: str | None, wall_clock: bool = False) -> Any:
    from ..errors import InputError
    from ..settings.config import build

    cfg = build(robot=robot or DEFAULTS["robot"], task=task or DEFAULTS["task"], adapter=adapter or "acrobot")
    if wall_clock:
        if getattr(cfg.adapter_config(), "kind", None) != "hil":
            raise InputError("only for a hil backend (the robot's log always has the wall clock)", field="--wall-clock")
        cfg = cfg.with_adapter_settings(cfg.adapter, {"wall_clock": True})
    return cfg


def check_live(live: str | None) -> None:
    """``--live`` checked before anything is planned or moved (the extra installed, the address valid)."""
    from ..live import check_live as check

    check(live)


def _check_out(out: Path | None) -> None:
    if out is not None:
        from ..runner.session import check_move_folder

        check_move_folder(out)


def show_plan(cfg: Any, prep: Any, yes: bool) -> None:
    """Print a move's plan on stderr and, on hardware that asks, confirm it (``--yes`` skips)."""
    from ..errors import InputError
    from ..runner.moves import pose_error, pose_text

    plan = prep.plan

    def echo(text: str) -> None:
        typer.echo(text, err=True)

    echo(f"{plan.kind}: {prep.label}" if plan.kind == "goto" else plan.kind)
    if getattr(prep, "take_up", ""):
        echo(
            f"  start (taut cables)    {pose_text(prep.start)}  (fit within {prep.fit_residual_m * 1000:.3f} mm); "
            f"{prep.take_up} slack: reeled in first"
        )
    else:
        echo(f"  start (cable lengths)  {pose_text(prep.start)}  (fit within {prep.fit_residual_m * 1000:.3f} mm)")
    if prep.camera_start is not None:
        d, a = pose_error(prep.camera_start, prep.start)
        echo(f"  start (camera)         {pose_text(prep.camera_start)}  ({d * 1000:.1f} mm, {a:.2f} deg off)")
    end = plan.target if plan.target is not None else plan.poses[-1]
    d, a = pose_error(end, prep.start)
    echo(f"  end                    {pose_text(end)}  ({d * 1000:.1f} mm, {a:.2f} deg away)")
    echo(
        f"  {plan.duration_s:.2f} s, fastest cable {plan.peak_speed_m_s:.4f} m/s (limit {plan.limit_speed_m_s:g}), "
        f"acceleration {plan.peak_accel_m_s2:.4f} m/s^2 (limit {plan.limit_accel_m_s2:g}); "
        f"{len(plan.lengths)} waypoints in the static feasible workspace (least tension slack "
        f"{plan.sfw_slack_n.min():.3g} N) and the workspace box"
    )
    if not getattr(cfg.adapter_config(), "needs_confirmation", False) or yes:
        return
    if not (sys.stdin.isatty() and sys.stderr.isatty()):
        raise InputError(
            "moves real hardware and needs confirmation: run it in a terminal or pass --yes", field="--yes"
        )
    if not typer.confirm("Start the motion?", default=False, err=True):
        echo("not started: nothing moved")
        raise typer.Exit(1)


def run_and_report(cfg: Any, prep: Any, out: Path | None, json_: bool, live: str | None = None) -> None:
    """Run a prepared move with the signals' stop request, a status line and the live view (``--live``, whose
    stop service ends it as Ctrl-C does); print the outcome, exit 0/1/130."""
    from ..live import serve_live
    from ..runner.moves import pose_text
    from ..runner.session import move_summary, run_move
    from .signals import stop_request
    from .status import StatusLine

    status = StatusLine.for_terminal()
    try:
        with stop_request() as stop, serve_live(live, stop) as view:
            result = run_move(prep, out=out, stop=stop, on_step=status, log_sinks=[view.sink] if view else ())
    finally:
        if status is not None:
            status.clear()
    summary = move_summary(prep, result, result.epoch_ns)
    if json_:
        typer.echo(json.dumps(summary, indent=2))
    else:
        color = typer.colors.GREEN if result.status == "done" else typer.colors.RED
        typer.echo("status        " + typer.style(result.status, fg=color, bold=True) + f" ({result.stop_reason})")
        typer.echo(
            f"duration      {result.duration_s:.2f} s ({result.iterations} periods); fastest command "
            f"{result.max_command_m_s:.4f} m/s; largest length error {result.max_tracking_error_m * 1000:.3f} mm"
        )
        for name in ("camera", "truth"):
            e = summary.get(f"pose_error_{name}")
            if e is not None:
                typer.echo(
                    f"pose ({name:<6})  {pose_text(_matrix(e['pose']))}: {e['position_m'] * 1000:.2f} mm, "
                    f"{e['rotation_deg']:.3f} deg from the goal"
                )
        if "pose_error_camera" not in summary:
            typer.echo("pose (camera)  tag not seen: no measured pose error")
        if out is not None:
            typer.echo(f"log           {out / 'log.mcap'}")
    if result.interrupted:
        raise KeyboardInterrupt
    if result.status != "done":
        raise typer.Exit(1)


def _matrix(p: list[float]) -> Any:
    from ..geometry import se3

    return se3.pose_to_matrix(p)
