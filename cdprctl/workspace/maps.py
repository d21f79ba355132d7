"""Workspace maps: SFW, CSW (eq. 31) and FC (eq. 32) over a grid × orientation set, and single-pose checks.

CSW — the pose is in the CSW when the stability margin
(:mod:`cdprctl.workspace.stability`) is positive for every sampled perturbation within
the bounds; with refinement (the default) the worst sample of every pose is
refined to a local minimum first. FC — in both. SFW as in :mod:`.sfw`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import kinematics, se3
from ..settings.profiles import BoundsProfile, OrientationSet
from . import sfw, stability
from .bounds import bounds_from_perturbation, perturbation_bounds, perturbations_for
from .budget import BLOCK_POSES
from .grid import Grid, orientation_set

KINDS = ("sfw", "csw", "fc")


@dataclass
class RobotModel:
    """What the maps need from a robot and task profile."""

    exit_points: np.ndarray
    anchor_points: np.ndarray
    pTc: np.ndarray
    L: np.ndarray
    mass: float
    com: np.ndarray
    tension_min: float
    tension_max: float

    @classmethod
    def from_profiles(cls, robot: Any, task: Any, bounds: BoundsProfile | None = None) -> RobotModel:
        """From a robot and a task profile (``L_s`` at the task's goal relation), tension overrides from bounds."""
        tmin, tmax = robot.cables.tension_min_n, robot.cables.tension_max_n
        if bounds is not None:
            tmin = tmin if bounds.tension_min_n is None else bounds.tension_min_n
            tmax = tmax if bounds.tension_max_n is None else bounds.tension_max_n
        if tmax <= tmin:
            raise InputError(f"tension bounds {tmin} N .. {tmax} N are empty (need min < max)", field="tension")
        cdTo = se3.pose_to_matrix(task.desired_tag_pose_camera)
        return cls(
            np.array(robot.geometry.exit_points_m, dtype=float),
            np.array(robot.geometry.anchor_points_m, dtype=float),
            se3.pose_to_matrix(robot.camera.hand_eye),
            stability.goal_interaction_matrix(cdTo, task.desired_center),
            float(robot.platform.mass_kg),
            np.array(robot.platform.center_of_mass_m, dtype=float),
            float(tmin),
            float(tmax),
        )


@dataclass
class PoseResults:
    """Per-pose results (one entry per pose; arrays of length P or None when not computed)."""

    positions: np.ndarray
    rotations: np.ndarray
    sfw: np.ndarray | None = None
    sfw_slack: np.ndarray | None = None
    csw: np.ndarray | None = None
    csw_margin: np.ndarray | None = None
    worst: np.ndarray | None = None

    @property
    def fc(self) -> np.ndarray | None:
        """In both workspaces (None unless both were computed)."""
        return None if self.sfw is None or self.csw is None else self.sfw & self.csw


def evaluate(
    model: RobotModel,
    positions: np.ndarray,
    rotations: np.ndarray,
    *,
    kinds: tuple[str, ...] = KINDS,
    bounds: BoundsProfile | None = None,
    samples: int | None = None,
    refine: bool = True,
) -> PoseResults:
    """SFW and/or CSW at the given poses (positions P×3, rotations bRp P×3×3).

    CSW: the smallest margin over the sampled perturbations; with ``refine``
    (the default) the worst sample of every pose with a positive margin is
    refined to a local minimum (:meth:`cdprctl.workspace.stability.StabilityModel.refine`),
    so a pose is in the CSW only if the refined worst case is positive too.
    A negative sampled margin is reported as sampled (an upper bound).
    """
    out = PoseResults(positions, rotations)
    if "sfw" in kinds or "fc" in kinds:
        A = kinematics.jacobians(model.exit_points, model.anchor_points, rotations, positions)
        wg = sfw.gravity_wrench(rotations, model.mass, model.com)
        out.sfw_slack = sfw.sfw_slack(A, wg, model.tension_min, model.tension_max)
        out.sfw = out.sfw_slack >= -sfw.tolerance(model.tension_max)  # balanced within the bounds ⇔ slack ≥ 0
    if "csw" in kinds or "fc" in kinds:
        b = bounds or BoundsProfile(name="none")
        pb = perturbation_bounds(b, len(model.exit_points))
        d = pb.sample(samples or b.samples)
        sm = stability.StabilityModel(model.exit_points, model.anchor_points, model.pTc, model.L, criterion=b.criterion)
        out.csw_margin, out.worst = sm.worst(rotations, positions, d)
        if refine:  # a negative sampled margin is already out; refining it would not change the map
            inside = np.flatnonzero(out.csw_margin > 0.0)
            out.csw_margin[inside] = sm.refine(
                rotations[inside], positions[inside], pb, d, out.worst[inside], out.csw_margin[inside]
            )[0]
        out.csw = out.csw_margin > 0.0
    return out


@dataclass
class WorkspaceMap:
    """A map over a grid of positions × an orientation set."""

    grid: Grid
    orientations: np.ndarray
    kind: str
    bounds: BoundsProfile
    results: PoseResults
    samples: int
    extra: dict[str, Any] = field(default_factory=dict)
    refined: bool = True

    @property
    def n_orient(self) -> int:
        """Orientations per position."""
        return len(self.orientations)

    def per_position(self, name: str) -> np.ndarray | None:
        """A pose array reduced over the orientation set: all() for flags, min() for margins."""
        v = getattr(self.results, name)
        if v is None:
            return None
        v = v.reshape(-1, self.n_orient)
        return v.all(axis=1) if v.dtype == bool else v.min(axis=1)

    def computed(self, name: str) -> np.ndarray:
        """:meth:`per_position` of a result the map computed (a ValueError for one it did not)."""
        v = self.per_position(name)
        if v is None:
            raise ValueError(f"the {self.kind} map has no {name}")
        return v

    def summary(self) -> dict[str, Any]:
        """Counts, fractions of the grid and volumes of each computed workspace (positions in it for every orientation)."""
        n_pos = len(self.results.positions) // self.n_orient
        cell = self.grid.cell_volume
        out: dict[str, Any] = {
            "kind": self.kind,
            "bounds": self.bounds.name,
            "criterion": self.bounds.criterion,
            "grid": {"x": list(self.grid.axes[0]), "y": list(self.grid.axes[1]), "z": list(self.grid.axes[2])},
            "positions": n_pos,
            "orientations": self.n_orient,
            "perturbation_samples": self.samples,
            "refined": self.refined,
            "cell_volume_m3": cell,
            "workspaces": {},
        }
        for name in ("sfw", "csw", "fc"):
            flags = self.per_position(name)
            if flags is None:
                continue
            pose_flags = getattr(self.results, name)
            count = int(flags.sum())
            out["workspaces"][name] = {
                "positions": count,
                "fraction": count / n_pos,
                "volume_m3": None if cell is None else count * cell,
                "pose_fraction": float(pose_flags.mean()),
            }
        out.update(self.extra)
        return out


def blocks(n: int, size: int) -> list[tuple[int, int]]:
    """``[lo, hi)`` ranges covering ``0…n`` in order, each at most ``size`` long."""
    if size < 1:
        raise InputError("must be at least 1", field="block size")
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]


def concat_results(parts: Sequence[PoseResults], positions: np.ndarray, rotations: np.ndarray) -> PoseResults:
    """The blocks' results joined in order into the results for all ``positions`` and ``rotations``."""
    out = PoseResults(positions, rotations)
    for name in ("sfw", "sfw_slack", "csw", "csw_margin", "worst"):
        values = [getattr(p, name) for p in parts]
        if values and all(v is not None for v in values):
            setattr(out, name, np.concatenate(values))
    return out


def progress_evaluator(report: Callable[[int, int], None], block_poses: int = 1024) -> Callable[..., PoseResults]:
    """An ``evaluator`` for :func:`compute_map` that evaluates blocks of poses in turn, calling
    ``report(done, total)`` after each: the same results as :func:`evaluate` at once, with progress."""
    blocks(1, block_poses)  # checks the size

    def evaluator(
        model: RobotModel,
        positions: np.ndarray,
        rotations: np.ndarray,
        *,
        kinds: tuple[str, ...],
        bounds: BoundsProfile | None = None,
        samples: int | None = None,
        refine: bool = True,
    ) -> PoseResults:
        """Evaluate ``positions`` × ``rotations`` block by block."""
        n = len(positions)
        parts = []
        for lo, hi in blocks(n, block_poses) or [(0, 0)]:
            parts.append(
                evaluate(
                    model,
                    positions[lo:hi],
                    rotations[lo:hi],
                    kinds=kinds,
                    bounds=bounds,
                    samples=samples,
                    refine=refine,
                )
            )
            report(hi, n)
        return concat_results(parts, positions, rotations)

    return evaluator


def compute_map(
    model: RobotModel,
    grid: Grid,
    orientations: OrientationSet,
    bounds: BoundsProfile,
    kind: str,
    samples: int | None = None,
    evaluator: Any = None,
    refine: bool = True,
) -> WorkspaceMap:
    """The map of ``kind`` (sfw, csw or fc — fc computes all three) over a grid × orientation set.

    ``evaluator`` (default :func:`evaluate` block by block, same signature) computes the
    poses, e.g. in blocks on a Dask cluster (:func:`cdprctl.distributed.block_evaluator`);
    ``refine`` as in :func:`evaluate`.
    """
    if kind not in KINDS:
        raise InputError(f"unknown workspace kind '{kind}' (one of {', '.join(KINDS)})", field="--kind")
    Rs = orientation_set(orientations)
    pos = grid.positions()
    P = np.repeat(pos, len(Rs), axis=0)
    R = np.tile(Rs, (len(pos), 1, 1))
    kinds = KINDS if kind == "fc" else (kind,)
    # block by block by default: the working memory is one block's, whatever the map's size (budget.py)
    evaluator = evaluator or progress_evaluator(lambda done, total: None, BLOCK_POSES)
    res = evaluator(model, P, R, kinds=kinds, bounds=bounds, samples=samples, refine=refine)
    n = perturbations_for(bounds, len(model.exit_points), samples).n if kind != "sfw" else 0
    # the map records the orientation set it was computed with (figures and summary read it from there)
    return WorkspaceMap(
        grid,
        Rs,
        kind,
        bounds.model_copy(update={"orientations": orientations}),
        res,
        n,
        refined=refine and kind != "sfw",
    )


def check_pose(
    model: RobotModel, pose: list[float], bounds: BoundsProfile, samples: int | None = None
) -> dict[str, Any]:
    """SFW / CSW / FC at one pose ``[x, y, z, rx_deg, ry_deg, rz_deg]``, with margins and the refined worst perturbation."""
    T = se3.pose_to_matrix(pose)
    R, t = T[None, :3, :3], T[None, :3, 3]
    res = evaluate(model, t, R, bounds=bounds, samples=samples, refine=False)
    if res.sfw is None or res.sfw_slack is None or res.csw_margin is None or res.worst is None:
        raise ValueError("evaluate left a workspace out")  # every kind was asked for
    pb = perturbation_bounds(bounds, len(model.exit_points))
    d = pb.sample(samples or bounds.samples)
    sm = stability.StabilityModel(
        model.exit_points, model.anchor_points, model.pTc, model.L, criterion=bounds.criterion
    )
    sampled = float(res.csw_margin[0])
    refined, worst = sm.refine(R, t, pb, d, res.worst, res.csw_margin)
    csw = bool(refined[0] > 0.0)
    return {
        "pose": [float(v) for v in pose],
        "bounds": bounds.name,
        "criterion": bounds.criterion,
        "sfw": bool(res.sfw[0]),
        "tension_slack_n": float(res.sfw_slack[0]),
        "csw": csw,
        "stability_margin": float(refined[0]),
        "sampled_stability_margin": sampled,
        "fc": bool(res.sfw[0]) and csw,
        "perturbation_samples": d.n,
        "worst_perturbation": {
            "pose_translation_m": worst.pose_t[0].tolist(),
            "pose_rotation_theta_u_deg": np.degrees(se3.theta_u(worst.pose_R[0])).tolist(),
            "hand_eye_translation_m": worst.hand_eye_t[0].tolist(),
            "hand_eye_rotation_theta_u_deg": np.degrees(se3.theta_u(worst.hand_eye_R[0])).tolist(),
        },
    }


def check_run_poses(cfg: Any, samples: int = 256) -> list[str]:
    """Warnings for a RunConfig whose task start or goal pose is outside FC.

    Bounds: the magnitudes of the run's perturbation profile in any direction
    (:func:`bounds_from_perturbation`), each pose at its own orientation,
    tension bounds from the robot. Uses the ``camera`` criterion: the literal
    ``sym(Π)`` test fails for pose-estimate rotations of a few degrees at
    every pose of ACROBOT (docs/workspace.md), which would warn on every run
    with V1 or V2. An empty list means both poses are in FC.
    """
    model = RobotModel.from_profiles(cfg.robot, cfg.task)
    bounds = bounds_from_perturbation(cfg.perturbation)
    warnings = []
    for label, pose in (("initial", cfg.task.initial_platform_pose), ("goal", cfg.task.goal_platform_pose)):
        r = check_pose(model, pose, bounds, samples)
        where = f"{label} platform pose {list(pose)}"
        if not r["sfw"]:
            warnings.append(
                f"{where} is outside the static feasible workspace "
                f"(tension slack {r['tension_slack_n']:.3g} N for {model.tension_min:g}-{model.tension_max:g} N)"
            )
        if not r["csw"]:
            warnings.append(
                f"{where} is outside the control stability workspace for perturbation "
                f"'{cfg.perturbation.name}' (stability margin {r['stability_margin']:.3g} < 0)"
            )
    return warnings
