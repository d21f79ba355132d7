"""The excitation: poses that make the calibration well conditioned, and the moves that visit them.

How the poses are chosen (docs/identify.md, "Excitation"):

1. candidates: quasi-random poses (Halton) in a box around the tag — lateral
   ±0.3 m, height 0.15–0.65 m above it, tilts up to ±20° about x and y,
   ±30° about z — kept only where the robot profile's workspace box holds
   the platform 6 cm from its faces, the static feasible workspace holds it (tensions within
   the cable bounds balance gravity: :func:`cdprctl.workspace.evaluate`)
   and the camera sees the whole tag with a 40 px margin, all with the
   believed model;
2. each candidate's information on the global parameters (geometry,
   hand-eye, tag, offsets) is the ``JᵀJ`` of its cable and camera rows with
   its own pose eliminated, in prior-scaled coordinates;
3. greedy D-optimal design: starting from the priors, add the candidate
   that most increases ``log det`` of the total information, until the
   asked number of poses;
4. the poses are visited in nearest-neighbour order from the start pose.

Two ways to visit them (:func:`run_excitation`, ``by``):

- ``goto`` (default): one operator move (:mod:`cdprctl.runner.moves`,
  executed by :func:`cdprctl.runner.motion.execute_move`) through every
  pose — a dwell at the start, then per pose a straight-line goto in cable
  lengths under :data:`EXCITE_SPEED_M_S` / :data:`EXCITE_ACCEL_M_S2` and a
  dwell of :data:`DWELL_S` with the lengths held — planned with the
  believed model from the pose the lengths fit, and checked against the
  static feasible workspace and the workspace box at every waypoint before
  anything moves, as ``hw goto`` is. One log, one connection to the robot.
  The platform must start at the task's initial pose (the home), which the
  move records as its known start (``move.json``): the calibration's start
  prior.
- ``servo``: one tracking run per pose: the task's goal is the next pose,
  its desired tag pose the view of the tag from there through the believed
  hand-eye, its start the previous run's final pose estimate. The camera
  servoes to that view, so with a wrong hand-eye the robot ends near, not
  at, the pose: the calibration uses wherever it went.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

from ..geometry import se3
from ..outputs import write_file
from ..runner.moves import MovePlan
from ..settings.config import RunConfig
from ..settings.profiles import PerturbationProfile, RobotProfile, TaskProfile
from .problem import Problem

__all__ = ["ExcitationPlan", "candidate_poses", "excitation_move", "plan_excitation", "run_excitation"]

#: candidate box around the tag: lateral half-width, height range above it (m), tilt and yaw limits (deg)
LATERAL_M, HEIGHT_M, TILT_DEG, YAW_DEG = 0.3, (0.15, 0.65), 20.0, 30.0
IMAGE_MARGIN_PX = 40.0
#: candidates this far inside the workspace box: a servo run with a wrong model overshoots its goal
BOX_MARGIN_M = 0.06
#: a servo move: its planned duration and how long after it the run may go on converging (s)
MOVE_S, SETTLE_S = 3.0, 1.5
#: a goto move: the fastest cable's speed (m/s) and acceleration (m/s²), half the ACROBOT cables' 0.2 m/s
EXCITE_SPEED_M_S, EXCITE_ACCEL_M_S2 = 0.1, 0.2
#: the hold at each pose (s): about 0.5 s for the length feedback (4 /s) to take up the move's tracking error,
#: then still samples, immune to a camera time-stamp error and to motion blur (docs/identify.md: 2 s against
#: 1 s lowers the worst exit point RMS of seeds 0–9 from 0.94 to 0.78 mm, for 24 s more robot time)
DWELL_S = 2.0
#: the goto excitation starts at the task's initial pose, the calibration's known start (prior σ 1 mm, 0.1°):
#: the lengths must fit a pose this close to it (after ``hw set-lengths`` or ``hw goto`` there they fit it exactly)
HOME_TOLERANCE_M, HOME_TOLERANCE_DEG = 0.002, 0.2
#: how the poses are visited
EXCITE_BY = ("goto", "servo")


@dataclass
class ExcitationPlan:
    """The chosen poses (``[x, y, z, rx, ry, rz]`` deg) in visiting order and how they were chosen."""

    poses: list[list[float]]
    candidates: int
    feasible: int
    log_det: list[float]  #: log det of the prior-scaled information after each pose added

    def to_json(self) -> dict[str, Any]:
        return {
            "poses": self.poses,
            "candidates": self.candidates,
            "feasible": self.feasible,
            "log_det_information": self.log_det,
        }


def _sees_tag(robot: RobotProfile, cTo: np.ndarray, margin: float) -> bool:
    k, h = robot.camera.intrinsics, 0.5 * robot.tag.size_m
    for a, b in ((-h, h), (h, h), (h, -h), (-h, -h)):
        p = cTo[:3, :3] @ np.array([a, b, 0.0]) + cTo[:3, 3]
        if p[2] < 0.05:
            return False
        u, v = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        if not (margin <= u <= k.width_px - 1 - margin and margin <= v <= k.height_px - 1 - margin):
            return False
    return True


def candidate_poses(robot: RobotProfile, task: TaskProfile, n: int = 2048, seed: int = 0) -> tuple[np.ndarray, int]:
    """Feasible candidate poses (rows ``[x, y, z, rx, ry, rz]``) and how many were drawn."""
    from ..workspace import RobotModel, evaluate

    tag = np.array(task.tag_pose_base[:3])
    u = qmc.Halton(d=6, seed=seed).random(n)
    lo = np.array([-LATERAL_M, -LATERAL_M, HEIGHT_M[0], -TILT_DEG, -TILT_DEG, -YAW_DEG])
    hi = np.array([LATERAL_M, LATERAL_M, HEIGHT_M[1], TILT_DEG, TILT_DEG, YAW_DEG])
    poses = lo + u * (hi - lo)
    poses[:, :3] += tag
    pTc, bTo = se3.pose_to_matrix(robot.camera.hand_eye), se3.pose_to_matrix(task.tag_pose_base)
    keep = []
    box = robot.workspace
    for i, p in enumerate(poses):
        if box is not None and not all(
            lo_ + BOX_MARGIN_M <= v <= hi_ - BOX_MARGIN_M for v, lo_, hi_ in zip(p[:3], box.min_m, box.max_m)
        ):
            continue
        if _sees_tag(robot, se3.inverse(se3.pose_to_matrix(p) @ pTc) @ bTo, IMAGE_MARGIN_PX):
            keep.append(i)
    poses = poses[keep]
    if len(poses):
        T = np.array([se3.pose_to_matrix(p) for p in poses])
        res = evaluate(RobotModel.from_profiles(robot, task), T[:, :3, 3], T[:, :3, :3], kinds=("sfw",))
        poses = poses[res.sfw]
    return poses, n


def _information(robot: RobotProfile, task: TaskProfile, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose, the prior-scaled information on the global parameters with the pose eliminated; the prior's."""
    a = np.array(robot.geometry.exit_points_m, dtype=float)
    b = np.array(robot.geometry.anchor_points_m, dtype=float)
    pTc, bTo = se3.pose_to_matrix(robot.camera.hand_eye), se3.pose_to_matrix(task.tag_pose_base)
    T = np.array([se3.pose_to_matrix(p) for p in poses])
    cTo = np.linalg.inv(T @ pTc) @ bTo
    lengths = np.linalg.norm(a[None] - T[:, None, :3, 3] - np.einsum("kij,mj->kmi", T[:, :3, :3], b), axis=-1)
    P = Problem(lengths=lengths, cTo=cTo, a_ref=a, b_ref=b, pTc_ref=pTc, bTo_ref=bTo, bTp_ref=T, start=np.array([0]))
    L, N, m = P.layout, P.N, P.m
    J = P.jacobian(np.zeros(L.n)).tocsr()
    ng = L.n_global
    D = P.prior_sigmas
    Jd = J[: N * m + 6 * N].toarray() if N * (m + 6) * L.n < 4e7 else None
    infos = np.zeros((N, ng, ng))
    for k in range(N):
        rows = np.r_[k * m : (k + 1) * m, N * m + 6 * k : N * m + 6 * k + 6]
        block = Jd[rows] if Jd is not None else J[rows].toarray()
        Jg, Jp = block[:, :ng] * D[None], block[:, L.pose(k)]
        H = Jg.T @ Jg - Jg.T @ Jp @ np.linalg.solve(Jp.T @ Jp, Jp.T @ Jg)
        infos[k] = H
    prior = np.eye(ng)  # the priors, prior-scaled
    return infos, prior


def plan_excitation(
    robot: RobotProfile, task: TaskProfile, n_poses: int = 20, seed: int = 0, n_candidates: int = 1024
) -> ExcitationPlan:
    """Choose ``n_poses`` poses by greedy D-optimal design over the feasible candidates (module docstring)."""
    cands, drawn = candidate_poses(robot, task, n_candidates, seed)
    if len(cands) < n_poses:
        from ..errors import InputError

        raise InputError(
            f"only {len(cands)} of {drawn} candidate poses are feasible and see the tag; {n_poses} asked",
            field="--poses",
        )
    infos, total = _information(robot, task, cands)
    chosen: list[int] = []
    log_det = []
    for _ in range(n_poses):
        best, best_val = -1, -math.inf
        for k in range(len(cands)):
            if k in chosen:
                continue
            val = np.linalg.slogdet(total + infos[k])[1]
            if val > best_val:
                best, best_val = k, val
        chosen.append(best)
        total = total + infos[best]
        log_det.append(float(best_val))
    # nearest-neighbour order from the start pose (distance: position, plus 0.3 m per rad of tilt)
    start = np.array(task.initial_platform_pose)
    left, order, here = list(chosen), [], start
    while left:
        d = [
            np.linalg.norm(cands[k][:3] - here[:3]) + 0.3 * np.radians(np.linalg.norm(cands[k][3:] - here[3:]))
            for k in left
        ]
        k = left.pop(int(np.argmin(d)))
        order.append(k)
        here = cands[k]
    feasible = len(cands)
    return ExcitationPlan([[float(v) for v in cands[k]] for k in order], drawn, feasible, log_det)


def _config(
    robot: RobotProfile,
    task: TaskProfile,
    adapter: str,
    seed: int,
    robot_changes: Callable[[RunConfig], RunConfig] | None,
) -> RunConfig:
    """The configuration of an excitation move: the tracking controller, no perturbation, the caller's changes."""
    cfg = RunConfig(
        controller="tracking",
        seed=seed,
        adapter=adapter,
        robot=robot,
        task=task,
        perturbation=PerturbationProfile(name="none"),
    )
    return cfg if robot_changes is None else robot_changes(cfg)


def move_task(task: TaskProfile, robot: RobotProfile, start: list[float], goal: list[float], k: int) -> TaskProfile:
    """The servo run from ``start`` (the believed pose) to the view of the tag from ``goal``."""
    pTc, bTo = se3.pose_to_matrix(robot.camera.hand_eye), se3.pose_to_matrix(task.tag_pose_base)
    cdTo = se3.inverse(se3.pose_to_matrix(goal) @ pTc) @ bTo
    data = task.model_dump(mode="json")
    data.update(
        name=f"excite-{k:02d}",
        description=f"excitation move {k}: to the tag's view from {goal}",
        initial_platform_pose=[float(v) for v in start],
        goal_platform_pose=[float(v) for v in goal],
        desired_tag_pose_camera=[float(v) for v in se3.matrix_to_pose(cdTo)],
        desired_tag_center=None,
    )
    data["tracking"] = {"gain": task.tracking.gain, "t_full_s": MOVE_S, "average_velocity": None}
    data["stop"] = {"threshold": 0.005, "timeout_s": MOVE_S + SETTLE_S}
    return TaskProfile.model_validate(data)


def excitation_move(
    robot: RobotProfile,
    dt: float,
    start: np.ndarray,
    poses: list[list[float]],
    *,
    dwell_s: float = DWELL_S,
    speed_m_s: float = EXCITE_SPEED_M_S,
    accel_m_s2: float = EXCITE_ACCEL_M_S2,
) -> MovePlan:
    """One move through ``poses`` from ``start`` (4×4): a dwell, then a goto and a dwell per pose.

    Each goto is :func:`~cdprctl.runner.moves.plan_goto` under ``speed_m_s``
    and ``accel_m_s2`` (instead of the profile's cautious operator limits);
    a dwell holds the lengths of the pose for ``dwell_s``. The move ends
    after the last dwell (no settling: the dwell is it).
    """
    from ..runner import moves

    fast = robot.model_copy(
        update={"motion": robot.motion.model_copy(update={"goto_speed_m_s": speed_m_s, "goto_accel_m_s2": accel_m_s2})}
    )
    hold = max(1, round(dwell_s / dt))
    cables = moves.cable_geometry(robot)
    here = np.asarray(start, dtype=float)
    lengths = [np.repeat(cables.lengths(here)[None], hold + 1, axis=0)]
    path = [np.repeat(here[None], hold + 1, axis=0)]
    for goal in poses:
        target = se3.pose_to_matrix(goal)
        seg = moves.plan_goto(fast, dt, here, target)
        lengths += [seg.lengths[1:], np.repeat(seg.lengths[-1:], hold, axis=0)]
        path += [seg.poses[1:], np.repeat(seg.poses[-1:], hold, axis=0)]
        here = target
    return MovePlan(
        "excitation", dt, np.concatenate(lengths), np.concatenate(path), False, speed_m_s, accel_m_s2, target=None
    )


def run_excitation(
    robot: RobotProfile,
    task: TaskProfile,
    n_poses: int,
    out: Path,
    *,
    by: str = "goto",
    adapter: str = "sim",
    seed: int = 0,
    robot_changes: Callable[[RunConfig], RunConfig] | None = None,
    on_move: Callable[[int, Any], None] | None = None,
    on_step: Callable[[Any], None] | None = None,
    dwell_s: float = DWELL_S,
    speed_m_s: float = EXCITE_SPEED_M_S,
    stop: Any = None,
    before_move: Callable[[Any], None] | None = None,
) -> list[Path]:
    """Choose ``n_poses`` poses (:func:`plan_excitation`) and visit them (module docstring); returns the log folders.

    ``by="goto"``: one move into ``out/excite`` (``on_step`` gets its
    periods' progress, ``stop`` may end it, ``before_move`` gets the
    checked :class:`~cdprctl.runner.session.Prepared` move before it starts:
    to show and confirm it), the poses chosen once the camera has seen the
    tag from the home; ``by="servo"``: one tracking run
    per pose into ``out/excite-NN`` (``on_move`` gets each outcome), the
    poses chosen with the believed hand-eye. ``out/excitation.json``
    records the plan, every log's status and the robot time.
    """
    if by == "goto":
        return _run_goto(
            robot,
            task,
            n_poses,
            out,
            adapter,
            seed,
            robot_changes,
            on_step,
            dwell_s,
            speed_m_s,
            2.0 * speed_m_s,
            stop,
            before_move,
        )
    if by != "servo":
        raise ValueError(f"unknown way to visit the poses {by!r} (one of {', '.join(EXCITE_BY)})")
    plan = plan_excitation(robot, task, n_poses, seed=seed)
    return _run_servo(robot, task, plan, out, adapter=adapter, seed=seed, robot_changes=robot_changes, on_move=on_move)


def _hand_eye_seen(robot: RobotProfile, home: np.ndarray, camera_start: np.ndarray | None) -> np.ndarray | None:
    """The hand-eye the camera's view from the home implies: ``home⁻¹ · bTc`` (None when the tag is not seen)."""
    if camera_start is None:
        return None
    return se3.inverse(home) @ camera_start @ se3.pose_to_matrix(robot.camera.hand_eye)


def _run_goto(
    robot: RobotProfile,
    task: TaskProfile,
    n_poses: int,
    out: Path,
    adapter: str,
    seed: int,
    robot_changes: Callable[[RunConfig], RunConfig] | None,
    on_step: Callable[[Any], None] | None,
    dwell_s: float,
    speed_m_s: float,
    accel_m_s2: float,
    stop: Any,
    before_move: Callable[[Any], None] | None,
) -> list[Path]:
    from ..errors import InputError
    from ..runner import moves, session

    cfg = _config(robot, task, adapter, seed, robot_changes)
    home = se3.pose_to_matrix(task.initial_platform_pose)
    chosen: dict[str, Any] = {}

    def planner(start: np.ndarray, camera_start: np.ndarray | None) -> MovePlan:
        d, a = moves.pose_error(start, home)
        if not (d <= HOME_TOLERANCE_M and a <= HOME_TOLERANCE_DEG):
            raise InputError(
                f"the cable lengths put the platform {d * 1000:.1f} mm and {a:.2f} deg from the task's initial "
                f"pose (at most {HOME_TOLERANCE_M * 1000:g} mm, {HOME_TOLERANCE_DEG:g} deg): the excitation "
                "starts at the home pose ('cdprctl hw goto --pose initial' first)",
                field="--task",
            )
        # the poses must show the tag to the real camera: with the hand-eye its view from the home implies
        # (a believed hand-eye 12.5 deg off would put many of them out of view)
        pTc = _hand_eye_seen(cfg.robot, home, camera_start)
        planning = cfg.robot
        if pTc is not None:
            camera = cfg.robot.camera.model_copy(update={"hand_eye": [float(v) for v in se3.matrix_to_pose(pTc)]})
            planning = cfg.robot.model_copy(update={"camera": camera})
        chosen["plan"] = plan_excitation(planning, task, n_poses, seed=seed)
        chosen["hand_eye"] = "the camera's view from the home" if pTc is not None else "the believed profile's"
        return excitation_move(
            cfg.robot,
            task.dt_s,
            start,
            chosen["plan"].poses,
            dwell_s=dwell_s,
            speed_m_s=speed_m_s,
            accel_m_s2=accel_m_s2,
        )

    prepared = session.prepare_plan(cfg, planner, f"{n_poses} excitation poses", "--poses")
    prepared.known_start = home
    if before_move is not None:
        before_move(prepared)
    out.mkdir(parents=True, exist_ok=True)
    folder = out / "excite"
    # force: only cdprctl's own files of an earlier excitation are replaced (cdprctl.outputs)
    result = session.run_move(prepared, out=folder, stop=stop, on_step=on_step, force=True)
    summary = {
        **chosen["plan"].to_json(),
        "by": "goto",
        "visibility_hand_eye": chosen["hand_eye"],
        "dwell_s": dwell_s,
        "speed_m_s": speed_m_s,
        "accel_m_s2": accel_m_s2,
        "runs": [
            {
                "folder": folder.name,
                "status": result.status,
                "stop_reason": result.stop_reason,
                "duration_s": result.duration_s,
                "planned_duration_s": prepared.plan.duration_s,
            }
        ],
        "robot_time_s": result.duration_s,
    }
    write_file(out / "excitation.json", json.dumps(summary, indent=2) + "\n", force=True)
    if result.interrupted:
        raise KeyboardInterrupt
    return [folder]


def _run_servo(
    robot: RobotProfile,
    task: TaskProfile,
    plan: ExcitationPlan,
    out: Path,
    *,
    adapter: str = "sim",
    seed: int = 0,
    robot_changes: Callable[[RunConfig], RunConfig] | None = None,
    on_move: Callable[[int, Any], None] | None = None,
) -> list[Path]:
    """Visit the plan's poses, one tracking run per move, into ``out/excite-NN``; returns the run folders.

    Each run starts from the previous run's final pose estimate (the first
    from the task's initial pose); a run that ends in a safety stop ends the
    excitation (its log is kept). ``out/excitation.json`` records the plan
    and every run's status and robot time.
    """
    from ..runlog import read_messages
    from ..runner.experiment import run_experiment
    from .logdata import pose_matrix

    out.mkdir(parents=True, exist_ok=True)
    start = [float(v) for v in task.initial_platform_pose]
    folders, runs = [], []
    for k, goal in enumerate(plan.poses):
        t = move_task(task, robot, start, goal, k)
        cfg = _config(robot, t, adapter, seed, robot_changes)
        folder = out / f"excite-{k:02d}"
        outcome = run_experiment(cfg, folder, force=True)
        folders.append(folder)
        runs.append(
            {
                "folder": folder.name,
                "status": outcome.metrics["status"],
                "duration_s": outcome.metrics["duration_s"],
                "goal": goal,
            }
        )
        if on_move is not None:
            on_move(k, outcome)
        if outcome.metrics["status"] == "aborted":  # a safety stop ends the excitation: the robot needs a look
            break
        est = read_messages(outcome.log_path)["/cdpr/estimate"]
        start = [float(v) for v in se3.matrix_to_pose(pose_matrix(est[-1]["platform_pose"]))]
    summary = {**plan.to_json(), "by": "servo", "runs": runs, "robot_time_s": float(sum(r["duration_s"] for r in runs))}
    write_file(out / "excitation.json", json.dumps(summary, indent=2) + "\n", force=True)
    return folders
