"""The operator's commands on a backend: set the cable lengths, go to a pose, jog (``cdprctl hw …``, ``run --goto-start``).

Each function takes a :class:`~cdprctl.settings.config.RunConfig` (robot,
task, adapter) and checks everything it can before anything moves: poses
against the static feasible workspace and the workspace box
(:func:`~cdprctl.runner.moves.check_plan`), the cable lengths against the
robot's geometry (they must fit a pose: set them first). A move connects
once to read the lengths, is planned and checked with nothing connected
(:func:`prepare_goto`, :func:`prepare_jog`), and connects again to run
(:func:`run_move`), refusing to start if the lengths changed meanwhile. Bad
input is an :class:`~cdprctl.errors.InputError` (exit code 2, nothing moved,
nothing written).
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import adapter
from ..errors import AdapterError, InputError
from ..geometry import kinematics, se3
from ..geometry.posetext import parse_pose_values
from ..outputs import check_folder_target, claim_folder
from ..settings.config import RunConfig
from ..shield import shielded
from . import lengths as cable_lengths
from . import moves
from .experiment import start_time_fields, start_time_json
from .heap import frozen_heap
from .loop import StopRequest, close_backend
from .motion import MoveResult, camera_pose, execute_move
from .progress import Progress

if TYPE_CHECKING:  # typing only
    from ..runlog.topics import Sink

#: The cable lengths must fit a pose this well (m, largest cable) before a move is planned from them.
MAX_FIT_RESIDUAL_M = 0.002
#: The cable lengths may change by this much (m) between the plan and the move's start.
MAX_START_CHANGE_M = 0.001
#: What ``--pose`` takes besides six numbers.
NAMED_POSES = ("initial", "goal")


def parse_pose(text: str, cfg: RunConfig, option: str = "--pose") -> tuple[str, np.ndarray]:
    """``initial``, ``goal`` (the task's platform poses) or ``X,Y,Z,RX,RY,RZ`` (m, deg) → (label, bTp)."""
    name = text.strip().lower()
    if name == "initial":
        return f"the task's initial pose ({cfg.task.name})", se3.pose_to_matrix(cfg.task.initial_platform_pose)
    if name == "goal":
        return f"the task's goal pose ({cfg.task.name})", se3.pose_to_matrix(cfg.task.goal_platform_pose)
    try:
        values = parse_pose_values(text, option)
    except InputError as exc:
        raise InputError(f"not a pose: {exc.detail}; or one of {', '.join(NAMED_POSES)}", field=option) from None
    return "pose " + ",".join(f"{v:g}" for v in values), se3.pose_to_matrix(values)


def cable_geometry(cfg: RunConfig) -> kinematics.CableGeometry:
    """The robot profile's cable geometry (the operator's model of the robot)."""
    return moves.cable_geometry(cfg.robot)


def _frames(cfg: RunConfig) -> tuple[np.ndarray, np.ndarray]:
    return se3.pose_to_matrix(cfg.task.tag_pose_base), se3.pose_to_matrix(cfg.robot.camera.hand_eye)


def drive_offsets(cfg: RunConfig) -> np.ndarray:
    """The length offsets of the run's adapter: every drive's ``length_offset_m`` (CAN winches), or the
    simulated encoders' ``encoders.offset_m`` per cable (``sim``); InputError when it has neither."""
    section = cfg.adapter_config()
    drives = getattr(section, "drives", None)
    if isinstance(drives, list):
        return np.array([d.length_offset_m for d in drives])
    encoders = getattr(section, "encoders", None)
    if encoders is not None and hasattr(encoders, "offset_m"):
        m = len(cfg.robot.geometry.exit_points_m)
        offset = np.asarray(encoders.offset_m, dtype=float)
        if offset.ndim == 1 and offset.shape != (m,):
            raise InputError(
                f"{offset.size} offsets for {m} cables", field=f"robot.adapters.{cfg.adapter}.encoders.offset_m"
            )
        return np.broadcast_to(offset, (m,)).copy()
    raise InputError(
        f"adapter '{cfg.adapter}' (kind {getattr(section, 'kind', '?')}) has no drives or encoders whose "
        "lengths could be set: use a CAN backend (canopen or hil) or the simulated robot (sim)",
        field="--adapter",
    )


# ------------------------------------------------------------------ set-lengths


@dataclass
class SetLengths:
    """What ``hw set-lengths`` found and wrote."""

    pose_label: str
    read_lengths: np.ndarray
    pose_lengths: np.ndarray
    old_offsets: np.ndarray
    new_offsets: np.ndarray
    written: Path
    camera_error: tuple[float, float] | None  #: (m, deg) between the pose given and the pose the camera sees

    @property
    def moved(self) -> np.ndarray:
        """How far each offset moved (m)."""
        return self.new_offsets - self.old_offsets


def set_lengths(cfg: RunConfig, pose_text: str, write: Path, force: bool) -> SetLengths:
    """Read the drives at a known pose, compute each cable's length there, write the offsets to a new profile."""
    label, bTp = parse_pose(pose_text, cfg)
    old = drive_offsets(cfg)
    cable_lengths.check_profile_target(write, force)
    moves.check_waypoints(cfg.robot, bTp[None], "--pose")
    pose_l = cable_geometry(cfg).lengths(bTp)
    bTo, pTc = _frames(cfg)
    with frozen_heap(), adapter.create(cfg) as backend:  # connect and run without full collections
        read = backend.winches.read().lengths.copy()
        seen = camera_pose(backend, bTo, pTc)
    new = cable_lengths.length_offsets(old, read, pose_l)
    header = (
        f"Robot profile '{cfg.robot.name}' with the cable length offsets of adapters.{cfg.adapter} set by\n"
        f"'cdprctl hw set-lengths' at {label}: {moves.pose_text(bTp)}."
    )
    cable_lengths.write_profile_with_offsets(write, cfg.robot, cfg.adapter, new, header, force)
    cam_err = moves.pose_error(seen, bTp) if seen is not None else None
    return SetLengths(label, read, pose_l, old, new, write, cam_err)


# ------------------------------------------------------------------------ moves


@dataclass
class Prepared:
    """A checked plan and what it was planned from, before any motion (no backend is connected meanwhile)."""

    cfg: RunConfig
    plan: moves.MovePlan
    start: np.ndarray  #: the pose the cable lengths fit
    fit_residual_m: float
    camera_start: np.ndarray | None
    read_lengths: np.ndarray  #: the lengths the drives read when planning
    label: str = ""
    #: the pose the platform is known to start at (a surveyed home), stated by the caller; in move.json
    known_start: np.ndarray | None = None
    #: elastic cables: the slack cables the plan takes up first (empty: none), as the operator is told
    take_up: str = ""


def _start_pose(
    cfg: RunConfig, backend: adapter.Backend
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray | None, cable_lengths.Location]:
    """(pose the lengths fit, residual, the lengths read, the camera's pose or None, where the lengths put the
    platform); InputError when they fit no pose.

    With elastic cables whose tensions the drives report, lengths that fit no pose because some cables are slack
    (:func:`~.lengths.locate`) start from the pose the taut ones fit: the plan then takes up the slack first.
    """
    bTo, pTc = _frames(cfg)
    reading = backend.winches.read()
    read = reading.lengths.copy()
    seen = camera_pose(backend, bTo, pTc)
    guess = seen if seen is not None else se3.pose_to_matrix(cfg.task.initial_platform_pose)
    where = cable_lengths.locate(cable_geometry(cfg), read, reading.tensions, guess, cfg.task.safety.taut_above_n)
    if where.fits(MAX_FIT_RESIDUAL_M):
        return where.fit.bTp, where.fit.residual_m, read, seen, where
    if where.taut_fit is not None and where.taut_fits(MAX_FIT_RESIDUAL_M):
        return where.taut_fit.bTp, where.taut_fit.residual_m, read, seen, where
    raise InputError(not_located(where), field="--robot")


def not_located(where: cable_lengths.Location) -> str:
    """Why lengths fit no pose, with the one command that fixes it."""
    text = (
        f"the cable lengths the drives read fit no pose of the robot (largest residual "
        f"{where.fit.residual_m * 1000:.3g} mm > {MAX_FIT_RESIDUAL_M * 1000:g} mm)"
    )
    if where.slack:
        return text + f" and {where.slack_text()} are slack: set them with 'cdprctl hw set-lengths' at a known pose"
    return text + ": set them first with 'cdprctl hw set-lengths'"


def _read_start(
    cfg: RunConfig,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray | None, cable_lengths.Location]:
    """Connect, read the lengths and the camera, disconnect (nothing enabled): :func:`_start_pose`'s values.

    Planning and checking happen afterwards, with no drive connected: their
    numerical work would otherwise compete with the CAN threads that keep
    the heartbeats, and the operator may take any time over the plan.
    """
    with frozen_heap(), adapter.create(cfg) as backend:  # connect and run without full collections
        return _start_pose(cfg, backend)


def prepare_goto(cfg: RunConfig, target_text: str) -> Prepared:
    """Find the start pose from the cable lengths, plan the goto and check it (module doc)."""
    label, target = parse_pose(target_text, cfg)
    moves.check_waypoints(cfg.robot, target[None], "--pose")  # before connecting: a pose out of reach
    return prepare_plan(
        cfg, lambda start, _seen: moves.plan_goto(cfg.robot, cfg.task.dt_s, start, target), label, "--pose"
    )


def prepare_plan(
    cfg: RunConfig,
    planner: Callable[[np.ndarray, np.ndarray | None], moves.MovePlan],
    label: str,
    field_name: str,
) -> Prepared:
    """Find the start pose from the cable lengths, plan with ``planner(start, camera_start)`` and check the plan.

    What :func:`prepare_goto` does, for any plan of goto segments (the
    excitation's): ``camera_start`` is the platform pose the camera sees
    through the profile's hand-eye, None when the tag is not seen. Refused
    plans are InputErrors naming ``field_name``.
    """
    start, residual, read, seen, where = _read_start(cfg)
    plan = planner(start, seen)
    take_up = ""
    if not where.fits(MAX_FIT_RESIDUAL_M):  # slack cables: reeled in to the plan's first lengths first
        plan = moves.with_take_up(plan, read, cfg.robot)
        take_up = where.slack_text()
    moves.check_plan(cfg.robot, plan, field_name)
    return Prepared(cfg, plan, start, residual, seen, read, label, take_up=take_up)


def prepare_jog(
    cfg: RunConfig, *, cable: int | None, axis: str | None, velocity: float, frame: str, duration: float
) -> Prepared:
    """Check and plan a jog of one cable or along one axis."""
    limits = cfg.robot.motion
    m = len(cfg.robot.geometry.exit_points_m)
    if (cable is None) == (axis is None):
        raise InputError("give exactly one of --cable N and --axis x|y|z|rx|ry|rz", field="--cable/--axis")
    if cable is not None and not 1 <= cable <= m:
        raise InputError(f"cable {cable} does not exist (1..{m})", field="--cable")
    if axis is not None and axis not in moves.AXES:
        raise InputError(f"unknown axis '{axis}' (one of {', '.join(moves.AXES)})", field="--axis")
    if frame not in ("camera", "base"):
        raise InputError(f"unknown frame '{frame}' (camera or base)", field="--frame")
    if not (0.0 < duration <= limits.jog_max_duration_s):
        raise InputError(
            f"{duration:g} s is not in (0, {limits.jog_max_duration_s:g}] s (motion.jog_max_duration_s)",
            field="--duration",
        )
    if not np.isfinite(velocity) or velocity == 0.0:
        raise InputError("must be a non-zero number", field="--velocity")
    if cable is not None and abs(velocity) > limits.jog_speed_m_s:
        raise InputError(
            f"{abs(velocity):g} m/s is above motion.jog_speed_m_s {limits.jog_speed_m_s:g} m/s", field="--velocity"
        )
    start, residual, read, seen, where = _read_start(cfg)
    if not where.fits(MAX_FIT_RESIDUAL_M):
        raise InputError(
            f"{where.slack_text()} slack (the lengths fit no pose, {where.fit.residual_m * 1000:.3g} mm off): "
            "'cdprctl hw goto --pose initial' takes up the slack first",
            field="--robot",
        )
    dt = cfg.task.dt_s
    if cable is not None:
        plan = moves.plan_jog_cable(cfg.robot, dt, start, read, cable, velocity, duration)
    else:
        assert axis is not None  # one of the two, checked above
        v = np.radians(velocity) if axis in ("rx", "ry", "rz") else velocity
        plan = moves.plan_jog_axis(cfg.robot, dt, start, axis, v, frame, duration)
    moves.check_plan(cfg.robot, plan, "--velocity")
    return Prepared(cfg, plan, start, residual, seen, read, plan.kind)


def run_move(
    prepared: Prepared,
    *,
    out: Path | None = None,
    stop: StopRequest | None = None,
    on_step: Callable[[Progress], None] | None = None,
    log_sinks: Sequence[Sink] = (),
    force: bool = False,
) -> MoveResult:
    """Connect, check that the cables are where they were planned from, execute; with ``out``, log the move.

    ``out`` gets ``log.mcap``, ``config.yaml`` and ``move.json``. ``log_sinks``
    (a live view) receive every message of the move's log; without ``out``
    that log goes to a temporary folder removed at the end. Lengths that
    changed by more than :data:`MAX_START_CHANGE_M` since the plan are an
    :class:`~cdprctl.errors.AdapterError` (exit 2, nothing moved).
    """
    # the folder is claimed before connecting: a second move into it is refused with nothing moved
    claim: AbstractContextManager[object] = (
        claim_folder(out, force=force, what="move folder", names=MOVE_FILES) if out is not None else nullcontext()
    )
    with claim, frozen_heap(), adapter.create(prepared.cfg) as backend:  # connect and move without full collections
        change = float(np.abs(backend.winches.read().lengths - prepared.read_lengths).max())
        if not change <= MAX_START_CHANGE_M:
            raise AdapterError(
                f"the cable lengths changed by {change * 1000:.3g} mm since the move was planned "
                f"(limit {MAX_START_CHANGE_M * 1000:g} mm): nothing moved, plan it again"
            )
        if out is None and log_sinks:
            with tempfile.TemporaryDirectory(prefix="cdprctl-move-") as tmp:
                result = _execute(prepared, backend, Path(tmp), stop, on_step, log_sinks)
        else:
            result = _execute(prepared, backend, out, stop, on_step, log_sinks)
    result.epoch_ns = backend.clock.epoch_ns
    return result


def _execute(
    prepared: Prepared,
    backend: adapter.Backend,
    out: Path | None,
    stop: StopRequest | None,
    on_step: Callable[[Progress], None] | None,
    log_sinks: Sequence[Sink] = (),
) -> MoveResult:
    cfg, plan = prepared.cfg, prepared.plan
    bTo, pTc = _frames(cfg)
    if out is None:
        return execute_move(backend, plan, cfg.robot.motion, stop=stop, on_step=on_step, bTo=bTo, pTc=pTc)
    from ..runlog import RunLog
    from .experiment import atomic_write, log_is_durable

    clock = backend.clock
    config_yaml = cfg.model_copy(update={"start_time_unix_ns": clock.epoch_ns or None}).to_yaml()
    atomic_write(out / "config.yaml", config_yaml)
    with (
        contextlib.ExitStack() as finishing,
        RunLog(
            out / "log.mcap",
            config_yaml=config_yaml,
            epoch_ns=clock.epoch_ns,
            flush_interval_s=0.5 if clock.paced else None,
            durable=log_is_durable(cfg),
            writer_thread=clock.paced,
            tensions=backend.tensions,
            metadata={"command": plan.kind, "adapter": cfg.adapter, **start_time_fields(clock.epoch_ns)},
        ) as log,
    ):
        for sink in log_sinks:
            log.attach_sink(sink)
        backend.attach_log(log)
        try:
            result = execute_move(
                backend, plan, cfg.robot.motion, log=log, stop=stop, on_step=on_step, bTo=bTo, pTc=pTc
            )
        except BaseException:  # a signal before the move's own stop began: the stop first, while the log is open
            close_backend(backend, log, 0.0)
            raise
        # the log's end and move.json complete whatever the next two signals (cdprctl.shield)
        finishing.enter_context(shielded())
        log.close()
        atomic_write(out / "move.json", json.dumps(move_summary(prepared, result, clock.epoch_ns), indent=2) + "\n")
    return result


#: What a move writes in its ``--out`` folder.
MOVE_FILES = ("config.yaml", "log.mcap", "move.json")


def check_move_folder(out: Path, force: bool = False) -> None:
    """Refuse a ``--out`` folder that cannot be made or is not empty (without ``force``, a move's log never
    replaces anything; with it, only cdprctl's own files are replaced: :func:`cdprctl.outputs.check_folder_target`)."""
    check_folder_target(out, force=force, what="move folder", names=MOVE_FILES)


def move_summary(prepared: Prepared, result: MoveResult, epoch_ns: int = 0) -> dict[str, Any]:
    """The move's plan and outcome as a JSON document (move.json, ``--json``)."""
    plan = prepared.plan
    doc: dict[str, Any] = {
        "command": plan.kind,
        "target": prepared.label,
        "status": result.status,
        "stop_reason": result.stop_reason,
        "start_pose_from_lengths": se3.matrix_to_pose(prepared.start).tolist(),
        "planned_duration_s": plan.duration_s,
        "duration_s": result.duration_s,
        "iterations": result.iterations,
        "planned_peak_speed_m_s": plan.peak_speed_m_s,
        "speed_limit_m_s": plan.limit_speed_m_s,
        "max_command_m_s": result.max_command_m_s,
        "max_tracking_error_m": result.max_tracking_error_m,
        "final_tracking_error_m": result.final_tracking_error_m,
        "clipped_commands": result.clipped_commands,
        **result.overruns,
        "min_sfw_slack_n": float(plan.sfw_slack_n.min()) if plan.sfw_slack_n.size else None,
        **start_time_json(epoch_ns),
    }
    if prepared.known_start is not None:
        doc["known_start_pose"] = se3.matrix_to_pose(prepared.known_start).tolist()
    goal = plan.target if plan.target is not None else plan.poses[-1]
    doc["goal_pose"] = se3.matrix_to_pose(goal).tolist()
    for name, T in (("camera", result.camera_bTp), ("truth", result.truth_bTp)):
        if T is not None:
            d, a = moves.pose_error(T, goal)
            doc[f"pose_error_{name}"] = {"position_m": d, "rotation_deg": a, "pose": se3.matrix_to_pose(T).tolist()}
    return {k: v for k, v in doc.items() if v is not None}
