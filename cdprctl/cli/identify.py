"""``cdprctl identify``: calibrate the robot's geometry and hand-eye from its logs (docs/identify.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .options import AdapterOpt, RobotOpt, SeedOpt, TaskOpt, YesOpt

#: Accepted range of every --sigma-* (in its unit: m, deg or relative).
SIGMA_RANGE = (1e-9, 1e9)

LogsArg = Annotated[
    list[Path] | None,
    typer.Argument(metavar="LOG...", show_default=False, help="Run logs (log.mcap or run folders) to calibrate from."),
]
IdentifyOutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        "-o",
        metavar="FILE|DIR",
        help="The identified robot profile to write (identify.md and identify.json go beside it); with "
        "--excite, the folder for the excitation runs.",
    ),
]


def _sigma(name: str, default: float, help: str) -> object:
    return typer.Option(
        f"--sigma-{name}", metavar="SIGMA", help=f"{help} Default: {default:g}.", min=0.0, show_default=False
    )


def identify(
    logs: LogsArg = None,
    robot: RobotOpt = None,
    out: IdentifyOutOpt = None,
    force: Annotated[
        bool, typer.Option("--force", "-f", help="Replace outputs cdprctl wrote earlier (never a file of yours).")
    ] = False,
    excite: Annotated[
        bool,
        typer.Option("--excite", help="Run the excitation (the poses visited) into --out instead of calibrating."),
    ] = False,
    poses: Annotated[
        int, typer.Option("--poses", metavar="2..200", min=2, max=200, help="--excite: number of poses to visit.")
    ] = 24,
    excite_by: Annotated[
        str,
        typer.Option(
            "--excite-by",
            metavar="goto|servo",
            help="--excite: one operator move through the poses (goto moves with a dwell at each, from the "
            "home) or one tracking run per pose (servo).",
        ),
    ] = "goto",
    dwell: Annotated[
        float,
        typer.Option("--dwell", metavar="S", min=0.05, max=10.0, help="--excite-by goto: the hold at each pose (s)."),
    ] = 2.0,
    excite_speed: Annotated[
        float,
        typer.Option(
            "--excite-speed",
            metavar="M/S",
            min=0.001,
            help="--excite-by goto: the fastest cable's speed (its acceleration: twice this per second); "
            "at most the profile's cables.max_speed_m_s.",
        ),
    ] = 0.1,
    yes: YesOpt = False,
    task: TaskOpt = None,
    adapter: AdapterOpt = None,
    seed: SeedOpt = None,
    offsets: Annotated[
        bool, typer.Option("--offsets/--no-offsets", help="Estimate one length offset per cable (encoders not homed).")
    ] = True,
    start_prior: Annotated[
        str,
        typer.Option(
            "--start-prior",
            metavar="first|all|none",
            help="Logs whose start pose (the run's initial estimate) is known: "
            "the first (the robot's home), all, or none.",
        ),
    ] = "first",
    max_samples: Annotated[
        int | None,
        typer.Option("--max-samples", min=10, metavar="N", help="Use at most N samples per log (evenly spread)."),
    ] = None,
    sigma_length: Annotated[
        float, _sigma("length-m", 2e-4, "Encoder reading noise (m), a reading taken as a rigid cable's.")
    ] = 2e-4,
    sigma_taut: Annotated[
        float,
        _sigma(
            "taut-length-m",
            5e-5,
            "Encoder reading noise (m) of a taut cable whose stretch its measured tension gives (logs with tensions).",
        ),
    ] = 5e-5,
    sigma_tag_rel: Annotated[float, _sigma("tag-rel", 1e-3, "Tag position noise, fraction of its depth.")] = 1e-3,
    sigma_tag_rot: Annotated[float, _sigma("tag-deg", 0.03, "Tag orientation noise (deg).")] = 0.03,
    sigma_exit: Annotated[float, _sigma("exit-m", 0.01, "Prior: believed exit points, per axis (m).")] = 0.01,
    sigma_anchor: Annotated[float, _sigma("anchor-m", 0.01, "Prior: believed anchor points, per axis (m).")] = 0.01,
    sigma_he_m: Annotated[float, _sigma("hand-eye-m", 0.1, "Prior: believed hand-eye position (m).")] = 0.1,
    sigma_he_deg: Annotated[float, _sigma("hand-eye-deg", 20.0, "Prior: believed hand-eye rotation (deg).")] = 20.0,
    sigma_tp_m: Annotated[float, _sigma("tag-pose-m", 1e-3, "Prior: the task's tag base pose, position (m).")] = 1e-3,
    sigma_tp_deg: Annotated[float, _sigma("tag-pose-deg", 0.1, "Prior: the task's tag base pose (deg).")] = 0.1,
    sigma_offset: Annotated[float, _sigma("offset-m", 0.05, "Prior: encoder offsets around 0 (m).")] = 0.05,
    sigma_start_m: Annotated[float, _sigma("start-m", 1e-3, "Prior: a known start pose, position (m).")] = 1e-3,
    sigma_start_deg: Annotated[float, _sigma("start-deg", 0.1, "Prior: a known start pose (deg).")] = 0.1,
    taut_above: Annotated[
        float | None,
        typer.Option(
            "--taut-above",
            metavar="N",
            min=0.0,
            help="Where the logs report tensions: drop the cable readings at or below this tension (N), slack "
            "cables. Default: the profile's cables.tension_min_n.",
            show_default=False,
        ),
    ] = None,
    truth: Annotated[
        str | None,
        typer.Option(
            "--truth",
            metavar="NAME|FILE",
            help="A robot profile known to be the truth (simulation): the report compares against it.",
        ),
    ] = None,
) -> None:
    """Calibrate exit points, anchor points and hand-eye from run logs; write the identified robot profile.

    Nonlinear least squares over the exit and anchor points, the hand-eye, the
    tag's base pose, one length offset per cable and every sample's platform
    pose, from the encoder lengths (/cdpr/winches) and the tag measurements
    (/camera/tag), with the believed profile (--robot) as a prior. Writes
    --out (a full robot profile) and identify.md / identify.json beside it.
    With --excite, runs the excitation moves instead (docs/identify.md).
    Exit code 0 when written, 2 on bad input or a log that cannot calibrate.
    """
    from ..errors import InputError
    from ..settings.config import load_option
    from ..settings.profiles import load_robot, load_task
    from .options import DEFAULTS

    if out is None:
        raise InputError("required", field="--out")
    if start_prior not in ("first", "all", "none"):
        raise InputError(f"'{start_prior}' is not one of first, all, none", field="--start-prior")
    believed = load_option(load_robot, robot or DEFAULTS["robot"], "--robot")
    if excite:
        if logs:
            raise InputError("no logs with --excite (it makes them)", field="LOG")
        if excite_by not in ("goto", "servo"):
            raise InputError(f"'{excite_by}' is not one of goto, servo", field="--excite-by")
        if excite_speed > believed.cables.max_speed_m_s:
            raise InputError(
                f"{excite_speed:g} m/s is above the profile's cables.max_speed_m_s {believed.cables.max_speed_m_s:g}",
                field="--excite-speed",
            )
        _excite(
            believed,
            load_option(load_task, task or DEFAULTS["task"], "--task"),
            out,
            poses,
            adapter or DEFAULTS["adapter"],
            seed if seed is not None else 0,
            force,
            robot or DEFAULTS["robot"],
            excite_by,
            dwell,
            excite_speed,
            yes,
        )
        return
    if not logs:
        raise InputError("give at least one log (or --excite)", field="LOG")
    if out.suffix not in (".yaml", ".yml"):
        raise InputError("the identified profile is a .yaml file", file=out, field="--out")
    from ..identify.output import output_paths
    from ..outputs import check_file_target

    for target in output_paths(out):  # before the calibration: a path refused after it would waste it
        check_file_target(target, force=force)
    true_robot = load_option(load_robot, truth, "--truth") if truth else None

    from ..identify.logdata import load_log
    from ..identify.output import identified_profile, report_data, today, write_outputs
    from ..identify.problem import Weights
    from ..identify.solve import identify as run_identify

    weights = Weights(
        length_m=sigma_length,
        taut_length_m=sigma_taut,
        tag_rel=sigma_tag_rel,
        tag_deg=sigma_tag_rot,
        exit_m=sigma_exit,
        anchor_m=sigma_anchor,
        hand_eye_m=sigma_he_m,
        hand_eye_deg=sigma_he_deg,
        tag_pose_m=sigma_tp_m,
        tag_pose_deg=sigma_tp_deg,
        offset_m=sigma_offset,
        start_m=sigma_start_m,
        start_deg=sigma_start_deg,
    )
    for name, value in weights.__dict__.items():
        # each weight is 1/sigma^2: beyond these the normal equations overflow or lose every other measurement
        if not SIGMA_RANGE[0] <= value <= SIGMA_RANGE[1]:
            raise InputError(
                f"must be a finite number in [{SIGMA_RANGE[0]:g}, {SIGMA_RANGE[1]:g}], got {value:g}",
                field=f"--sigma-{name.replace('_', '-')}",
            )
    samples = [load_log(p, believed).thinned(max_samples) for p in logs]
    for g in samples:
        section = g.config.adapter_config()
        enc = getattr(section, "encoders", None)
        if g.config.adapter == "sim" and enc is not None and enc.reads != "geometric" and g.tensions is None:
            typer.echo(
                f"cdprctl: warning: {g.path}: the simulated encoders read the paid-out cable, which drifts "
                "from the geometric length (set adapters.sim.encoders.reads: geometric)",
                err=True,
            )
            break
        if getattr(section, "kind", None) == "hil" and g.tensions is None:
            typer.echo(
                f"cdprctl: warning: {g.path}: the hil robot's emulated drives count the cable their drums paid "
                "out, and the log has no tensions to tell the slack cables, whose paid-out length is longer than "
                "the geometric one",
                err=True,
            )
            break
    res = run_identify(samples, believed, weights, offsets=offsets, start_prior=start_prior, taut_above_n=taut_above)
    names = [str(p) for p in logs]
    date = today()
    source = robot or DEFAULTS["robot"]
    if Path(source).suffix in (".yaml", ".yml") and Path(source).is_file():
        source = str(Path(source).resolve())  # the identified profile may be used from another folder
    adapters = {g.config.adapter for g in samples}
    encoders = adapters.pop() if len(adapters) == 1 else None  # one robot's encoders: their offsets identified
    profile = identified_profile(believed, res, names, date, source, encoders)
    data = report_data(res, believed, names, date, true_robot)
    written = write_outputs(out, profile, data, force)
    r0, r1 = data["residuals"]["before"], data["residuals"]["after"]
    typer.echo(f"samples          {res.problem.N} from {len(logs)} log(s)")
    typer.echo(f"cable residual   {r0['cable_rms_mm']:.3g} mm -> {r1['cable_rms_mm']:.3g} mm RMS")
    typer.echo(
        f"tag residual     {r0['camera_translation_rms_mm']:.3g} mm, {r0['camera_rotation_rms_deg']:.3g} deg -> "
        f"{r1['camera_translation_rms_mm']:.3g} mm, {r1['camera_rotation_rms_deg']:.3g} deg RMS"
    )
    typer.echo(f"weak directions  {len(data['weak_directions'])} (of which the 12 of the gauge; identify.md)")
    cables = data["cables"]
    if cables["tensions_known"]:
        lost = ", ".join(f"{i + 1}: {k}" for i, k in enumerate(cables["slack_samples"]))
        typer.echo(f"slack dropped    readings per cable (tension <= {cables['taut_above_n']:g} N) {lost}")
    if res.held:
        worst = max(res.held, key=lambda h: abs(h["largest_free_change"]["value"]))["largest_free_change"]
        typer.echo(
            f"cdprctl: warning: the data does not determine {len(res.held)} direction(s) of the parameters: held "
            f"at the believed values (the free fit would have changed {worst['parameter']} by "
            f"{worst['value'] * 1e3:+.1f} mm and moved a point {data['largest_point_move_free_mm']:.1f} mm, now "
            f"{data['largest_point_move_mm']:.1f} mm; identify.md, 'Held at the believed values')",
            err=True,
        )
    if "truth" in data:
        t = data["truth"]
        typer.echo(
            f"vs truth         exit {t['exit_rms_mm_after']:.3g} mm, "
            f"anchor {t['anchor_rms_mm_after']:.3g} mm RMS, "
            f"hand-eye {t['hand_eye_mm_after']:.3g} mm {t['hand_eye_deg_after']:.3g} deg"
        )
    for path in written:
        typer.echo(f"wrote            {path}")


def _excite(
    believed: Any,
    task: Any,
    out: Path,
    n_poses: int,
    adapter: str,
    seed: int,
    force: bool,
    robot_arg: str,
    by: str,
    dwell: float,
    speed: float,
    yes: bool,
) -> None:
    from ..identify.excite import run_excitation
    from ..outputs import check_folder_target

    # the runs' own folders are checked as each is claimed; here the folder and its excitation.json
    check_folder_target(out, force=force, what="excitation folder", names=("excitation.json",), subfolders=True)
    if adapter not in believed.adapters:
        from ..settings.registry import resolve_config

        resolve_config(believed.adapters, adapter)  # an unknown backend: its error, before anything moves

    def shown(k: int, outcome: Any) -> None:
        m = outcome.metrics
        typer.echo(f"move {k + 1:2d}/{n_poses}  {m['status']:<9} {m['duration_s']:5.2f} s  {outcome.out_dir}")

    if by == "servo":
        folders = run_excitation(believed, task, n_poses, out, by="servo", adapter=adapter, seed=seed, on_move=shown)
        typer.echo(f"excitation       {len(folders)} runs in {out} (excitation.json)")
        typer.echo(f"next             cdprctl identify {out}/excite-* --robot {robot_arg} --out identified.yaml")
        return
    import json

    from .hw import show_plan
    from .signals import stop_request
    from .status import StatusLine

    status = StatusLine.for_terminal()
    try:
        with stop_request() as stop:
            folders = run_excitation(
                believed,
                task,
                n_poses,
                out,
                by="goto",
                adapter=adapter,
                seed=seed,
                on_step=status,
                dwell_s=dwell,
                speed_m_s=speed,
                stop=stop,
                before_move=lambda prepared: show_plan(prepared.cfg, prepared, yes),
            )
    finally:
        if status is not None:
            status.clear()
    from ..files import read_regular_text

    summary = json.loads(read_regular_text(out / "excitation.json"))
    move = summary["runs"][0]
    typer.echo(
        f"excitation       {move['status']} ({move['stop_reason']}): {len(summary['poses'])} poses, "
        f"{summary['robot_time_s']:.1f} s of robot time in {folders[0]} (excitation.json)"
    )
    if move["status"] != "done":
        raise typer.Exit(1)
    typer.echo(f"next             cdprctl identify {folders[0]} --robot {robot_arg} --out identified.yaml")
