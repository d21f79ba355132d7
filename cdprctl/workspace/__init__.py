"""Workspaces of paper §V: static feasible (SFW, eq. 30), control stability (CSW, eq. 31) and FC (eq. 32).

SFW — a pose is statically feasible when some tension vector within
``[τ_min, τ_max]`` balances gravity: ``W τ + w_g = 0`` with ``W = −Aᵀ``, i.e.
``Aᵀ τ = w_g``. With m = 8 cables and 6 DOF the solutions are
``τ = τ_p + N λ``, ``λ ∈ R²`` (``τ_p`` the least-norm solution, ``N`` an
orthonormal basis of the null space of ``Aᵀ``), so feasibility is the
non-emptiness of the polygon ``{λ : τ_min ≤ τ_p + Nλ ≤ τ_max}`` (16
half-planes). That polygon is bounded (τ is boxed and N has full rank), so
it is non-empty iff one of the 120 pairwise intersections of its edge lines
satisfies all 16 constraints: :func:`sfw_feasible`, batched over poses.

SFW margin — the *tension slack*: the largest ``s`` such that a balancing
``τ`` exists with ``τ_min + s ≤ τ_i ≤ τ_max − s`` for every cable (N), i.e.
the uniform reserve every cable keeps from both of its limits. ``s ≥ 0`` ⇔
feasible; ``s < 0`` says by how much the bounds would have to widen. It is a
3-variable LP ``max s : G λ + s ≤ h`` whose optimum is a vertex where three
constraints are active: :func:`sfw_slack` evaluates the 560 triples.
Both are checked against ``scipy.optimize.linprog`` (HiGHS) in the tests.

CSW — the pose is in the CSW when the stability margin
(:mod:`cdprctl.workspace.stability`) is positive for every sampled perturbation within
the bounds. FC — in both.

The gravity wrench is expressed in F_p like A: force ``f = m·pRb·(0, 0, −g)``
applied at the centre of mass ``c``: ``w_g = [f, c × f]``.

Orientation sets: a position belongs to a workspace when every orientation of
the set does (the paper's Fig. 5c: "up to ±30° rotation about any axis").
The set is the base orientation plus, for each of ``axes`` Fibonacci-sphere
axes ``u`` and each level ``k = 1…levels``, ``R(u, ±k·θ/levels)·R_base``:
both signs are listed explicitly (a Fibonacci sphere has no antipodal pairs,
so the opposite axes are not in it), ``1 + 2·axes·levels`` rotations.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from ..errors import InputError
from ..geometry import kinematics, se3
from ..settings.config import load_option
from ..settings.profiles import BoundsProfile, GeometryBounds, Magnitudes, OrientationSet, load, shipped_names
from . import pointsets, stability

GRAVITY = 9.81
DEFAULT_GRID = "-0.45:0.45:10,-0.45:0.45:10,0.05:1.05:11"
KINDS = ("sfw", "csw", "fc")
#: Largest grid coordinate accepted (m): beyond it an offset of a few cm is lost to rounding.
MAX_COORD_M = 1e3


# ------------------------------------------------------------------ profile


def shipped_bounds() -> list[str]:
    """Names of the shipped bounds profiles."""
    return shipped_names("bounds")


def load_bounds(name_or_path: str | Path) -> BoundsProfile:
    """A bounds profile by shipped name (``none``, ``fig5b``, ``fig5c``) or path; errors name file and field."""
    return load_option(lambda name: load("bounds", name), name_or_path, "--bounds")


def bounds_from_perturbation(perturbation: Any, criterion: str = "camera") -> BoundsProfile:
    """Bounds with the magnitudes of a perturbation profile, in any direction, at constant orientation."""
    p = perturbation
    return BoundsProfile(
        name=f"from-{p.name}",
        pose_estimate=Magnitudes(translation_m=p.initial_pose.translation_m, rotation_deg=abs(p.initial_pose.rotation_deg)),
        hand_eye=Magnitudes(translation_m=p.hand_eye.translation_m, rotation_deg=abs(p.hand_eye.rotation_deg)),
        geometry=GeometryBounds(exit_point_m=p.geometry.exit_point_m, anchor_point_m=p.geometry.anchor_point_m),
        criterion=criterion,
    )


# --------------------------------------------------------------------- grids


@dataclass(frozen=True)
class Grid:
    """A regular grid of positions: per axis ``(start, stop, count)``, ends included."""

    axes: tuple[tuple[float, float, int], tuple[float, float, int], tuple[float, float, int]]

    def values(self) -> list[np.ndarray]:
        """The coordinates along x, y, z."""
        return [np.linspace(a, b, n) for a, b, n in self.axes]

    def positions(self) -> np.ndarray:
        """All positions (n×3), x slowest, z fastest."""
        g = np.meshgrid(*self.values(), indexing="ij")
        return np.stack([c.ravel() for c in g], axis=1)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Counts along x, y, z."""
        return tuple(n for _, _, n in self.axes)  # type: ignore[return-value]

    @property
    def cell_volume(self) -> float | None:
        """Volume of one grid cell (m³); None when an axis has a single value."""
        steps = [(b - a) / (n - 1) if n > 1 else 0.0 for a, b, n in self.axes]
        return None if 0.0 in steps else math.prod(steps)


def parse_grid(text: str, option: str = "--grid") -> Grid:
    """``x0:x1:n,y0:y1:n,z0:z1:n`` (m); empty or inverted ranges are InputErrors naming the option and axis."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise InputError(f"expected x0:x1:n,y0:y1:n,z0:z1:n (three ranges), got {text!r}", field=option)
    axes = []
    for name, part in zip("xyz", parts):
        bits = part.split(":")
        try:
            if len(bits) != 3:
                raise ValueError
            a, b, n = float(bits[0]), float(bits[1]), int(bits[2])
        except ValueError:
            raise InputError(f"{name}: expected start:stop:count, got {part!r}", field=option) from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"{name}: bounds must be finite numbers, got {part!r}", field=option)
        if max(abs(a), abs(b)) > MAX_COORD_M:
            raise InputError(f"{name}: bounds must be within ±{MAX_COORD_M:g} m, got {part!r}", field=option)
        if n < 1:
            raise InputError(f"{name}: empty range {part!r} (count must be at least 1)", field=option)
        if n > 1 and b < a:
            raise InputError(f"{name}: inverted range {part!r} (need start < stop)", field=option)
        if n > 1 and b == a:
            raise InputError(f"{name}: empty range {part!r} (start = stop with {n} points; use count 1)", field=option)
        axes.append((a, b, n))
    return Grid(tuple(axes))  # type: ignore[arg-type]


def parse_orientations(text: str, base: list[float] | None = None, option: str = "--orientations") -> OrientationSet:
    """``const`` or ``THETA_DEG[:AXES[:LEVELS]]`` as an :class:`OrientationSet`."""
    base = [0.0, 0.0, 0.0] if base is None else base
    if text.strip().lower() in ("const", "constant", "0"):
        return OrientationSet(max_rotation_deg=0.0, base_deg=base)
    bits = text.split(":")
    try:
        if not 1 <= len(bits) <= 3:
            raise ValueError
        theta = float(bits[0])
        axes = int(bits[1]) if len(bits) > 1 else 20
        levels = int(bits[2]) if len(bits) > 2 else 1
    except ValueError:
        raise InputError(f"expected 'const' or THETA_DEG[:AXES[:LEVELS]], got {text!r}", field=option) from None
    try:
        return OrientationSet(max_rotation_deg=theta, axes=axes, levels=levels, base_deg=base)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        raise InputError(f"{err['loc'][0]}: {err['msg']}", field=option) from None


def orientation_set(o: OrientationSet) -> np.ndarray:
    """The rotations of an orientation set (k×3×3), the base orientation first; ``R(u, −θ)`` is in it with ``R(u, θ)``."""
    R0 = se3.rotation_xyz(*(math.radians(v) for v in o.base_deg))
    out = [R0[None]]
    if o.max_rotation_deg > 0.0:
        axes = pointsets.fibonacci_sphere(o.axes)
        for k in range(1, o.levels + 1):
            angle = math.radians(o.max_rotation_deg) * k / o.levels
            out.append(pointsets.signed_axis_rotations(axes, angle) @ R0)
    return np.concatenate(out)


# ----------------------------------------------------------------------- SFW


def gravity_wrench(R: np.ndarray, mass: float, com: np.ndarray) -> np.ndarray:
    """``w_g`` in F_p (…×6) at platform orientations ``R = bRp`` (…×3×3)."""
    f = mass * GRAVITY * -R[..., 2, :]  # pRb (0, 0, −g) = −g · (third row of bRp)
    return np.concatenate([f, np.cross(com, f)], axis=-1)


def tension_polygon(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> tuple[np.ndarray, np.ndarray]:
    """``(G, h)`` with the balancing tensions ``{τ_p + Nλ}`` inside the bounds ⇔ ``G λ ≤ h`` (2m half-planes)."""
    At = np.swapaxes(A, -1, -2)                                    # P×6×m
    _, _, Vh = np.linalg.svd(At)                                   # rows 6… of Vh span null(Aᵀ)
    N = np.swapaxes(Vh[..., 6:, :], -1, -2)                        # P×m×(m−6)
    tp = np.einsum("pmi,pi->pm", A, np.linalg.solve(At @ A, wg[..., None])[..., 0])  # least-norm A(AᵀA)⁻¹ w_g
    G = np.concatenate([-N, N], axis=-2)
    h = np.concatenate([tp - tmin, tmax - tp], axis=-1)
    return G, h


_PAIRS = np.array(list(itertools.combinations(range(16), 2)))
_TRIPLES = np.array(list(itertools.combinations(range(16), 3)))


def _tolerance(tmax: float) -> float:
    return 1e-9 * max(1.0, tmax)


def sfw_feasible(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float, chunk: int = 4096) -> np.ndarray:
    """Fast SFW test (P,) by polygon vertex enumeration; needs m = 8 (a 2-D null space)."""
    _require_eight(A)
    out = np.empty(len(A), dtype=bool)
    tol = _tolerance(tmax)
    for lo in range(0, len(A), chunk):
        G, h = tension_polygon(A[lo:lo + chunk], wg[lo:lo + chunk], tmin, tmax)
        g1, g2 = G[:, _PAIRS[:, 0]], G[:, _PAIRS[:, 1]]          # P×120×2
        h1, h2 = h[:, _PAIRS[:, 0]], h[:, _PAIRS[:, 1]]
        det = g1[..., 0] * g2[..., 1] - g1[..., 1] * g2[..., 0]
        ok = np.abs(det) > 1e-12
        det = np.where(ok, det, 1.0)
        lam = np.stack([(h1 * g2[..., 1] - h2 * g1[..., 1]) / det, (g1[..., 0] * h2 - g2[..., 0] * h1) / det], -1)
        viol = lam @ np.swapaxes(G, -1, -2) - h[:, None, :]             # P×120×16
        out[lo:lo + chunk] = np.any(ok & np.all(viol <= tol, axis=-1), axis=-1)
    return out


def sfw_slack(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float, chunk: int = 512) -> np.ndarray:
    """Tension slack (N) per pose (P,): max s with a balancing τ in [τ_min + s, τ_max − s] (module doc)."""
    _require_eight(A)
    out = np.empty(len(A))
    tol = _tolerance(tmax)
    T = _TRIPLES
    for lo in range(0, len(A), chunk):
        G, h = tension_polygon(A[lo:lo + chunk], wg[lo:lo + chunk], tmin, tmax)
        Gs = np.concatenate([G, np.ones(G.shape[:-1] + (1,))], axis=-1)   # rows [g_j, 1]·(λ, s) ≤ h_j
        M = Gs[:, T]                                                     # P×560×3×3
        rhs = h[:, T]                                                    # P×560×3
        det = np.linalg.det(M)
        ok = np.abs(det) > 1e-12
        M = np.where(ok[..., None, None], M, np.eye(3))
        x = np.linalg.solve(M, rhs[..., None])[..., 0]                   # (λ1, λ2, s)
        viol = x @ np.swapaxes(Gs, -1, -2) - h[:, None, :]
        valid = ok & np.all(viol <= tol, axis=-1)
        out[lo:lo + chunk] = np.max(np.where(valid, x[..., 2], -np.inf), axis=-1)
    return out


def _require_eight(A: np.ndarray) -> None:
    if A.shape[-2] != 8:
        raise InputError(f"the fast static-feasibility test needs 8 cables, the robot has {A.shape[-2]}",
                         field="geometry")


def sfw_lp(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> bool:
    """Reference SFW test for one pose: ``linprog`` (HiGHS) feasibility of ``Aᵀτ = w_g``, τ in bounds."""
    from scipy.optimize import linprog

    res = linprog(np.zeros(A.shape[0]), A_eq=A.T, b_eq=wg, bounds=[(tmin, tmax)] * A.shape[0], method="highs")
    return res.status == 0


def sfw_slack_lp(A: np.ndarray, wg: np.ndarray, tmin: float, tmax: float) -> float:
    """Reference tension slack for one pose by ``linprog`` (HiGHS): max s, τ_min + s ≤ τ ≤ τ_max − s."""
    from scipy.optimize import linprog

    m = A.shape[0]
    c = np.zeros(m + 1)
    c[-1] = -1.0
    eye = np.eye(m)
    A_ub = np.block([[-eye, np.ones((m, 1))], [eye, np.ones((m, 1))]])
    b_ub = np.concatenate([-np.full(m, tmin), np.full(m, tmax)])
    A_eq = np.hstack([A.T, np.zeros((6, 1))])
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=wg, bounds=[(None, None)] * (m + 1), method="highs")
    if res.status != 0:
        raise RuntimeError(f"slack LP failed: {res.message}")
    return float(res.x[-1])


# ----------------------------------------------------------------- the maps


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
        return cls(np.array(robot.geometry.exit_points_m, dtype=float), np.array(robot.geometry.anchor_points_m, dtype=float),
                   se3.pose_to_matrix(robot.camera.hand_eye), stability.goal_interaction_matrix(cdTo, task.desired_center),
                   float(robot.platform.mass_kg), np.array(robot.platform.center_of_mass_m, dtype=float),
                   float(tmin), float(tmax))


def perturbation_bounds(bounds: BoundsProfile, m: int) -> stability.PerturbationBounds:
    """The perturbation bounds D of a bounds profile (magnitudes in m and rad)."""
    return stability.PerturbationBounds(
        (bounds.pose_estimate.translation_m, math.radians(bounds.pose_estimate.rotation_deg),
         bounds.hand_eye.translation_m, math.radians(bounds.hand_eye.rotation_deg)),
        exit_point_m=bounds.geometry.exit_point_m, anchor_point_m=bounds.geometry.anchor_point_m, m=m, seed=bounds.seed)


def perturbations_for(bounds: BoundsProfile, m: int, samples: int | None = None) -> stability.Perturbations:
    """The sampled perturbation set of a bounds profile."""
    return perturbation_bounds(bounds, m).sample(samples or bounds.samples)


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


def evaluate(model: RobotModel, positions: np.ndarray, rotations: np.ndarray, *, kinds: tuple[str, ...] = KINDS,
             bounds: BoundsProfile | None = None, samples: int | None = None, refine: bool = True) -> PoseResults:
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
        wg = gravity_wrench(rotations, model.mass, model.com)
        out.sfw_slack = sfw_slack(A, wg, model.tension_min, model.tension_max)
        out.sfw = out.sfw_slack >= -_tolerance(model.tension_max)  # balanced within the bounds ⇔ slack ≥ 0
    if "csw" in kinds or "fc" in kinds:
        b = bounds or BoundsProfile(name="none")
        pb = perturbation_bounds(b, len(model.exit_points))
        d = pb.sample(samples or b.samples)
        sm = stability.StabilityModel(model.exit_points, model.anchor_points, model.pTc, model.L, criterion=b.criterion)
        out.csw_margin, out.worst = sm.worst(rotations, positions, d)
        if refine:  # a negative sampled margin is already out; refining it would not change the map
            inside = np.flatnonzero(out.csw_margin > 0.0)
            out.csw_margin[inside] = sm.refine(rotations[inside], positions[inside], pb, d, out.worst[inside],
                                               out.csw_margin[inside])[0]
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

    def summary(self) -> dict[str, Any]:
        """Counts, fractions of the grid and volumes of each computed workspace (positions in it for every orientation)."""
        n_pos = len(self.results.positions) // self.n_orient
        cell = self.grid.cell_volume
        out: dict[str, Any] = {
            "kind": self.kind, "bounds": self.bounds.name, "criterion": self.bounds.criterion,
            "grid": {"x": list(self.grid.axes[0]), "y": list(self.grid.axes[1]), "z": list(self.grid.axes[2])},
            "positions": n_pos, "orientations": self.n_orient, "perturbation_samples": self.samples,
            "refined": self.refined, "cell_volume_m3": cell, "workspaces": {},
        }
        for name in ("sfw", "csw", "fc"):
            flags = self.per_position(name)
            if flags is None:
                continue
            pose_flags = getattr(self.results, name)
            count = int(flags.sum())
            out["workspaces"][name] = {
                "positions": count, "fraction": count / n_pos,
                "volume_m3": None if cell is None else count * cell,
                "pose_fraction": float(pose_flags.mean()),
            }
        out.update(self.extra)
        return out


def compute_map(model: RobotModel, grid: Grid, orientations: OrientationSet, bounds: BoundsProfile, kind: str,
                samples: int | None = None, evaluator: Any = None, refine: bool = True) -> WorkspaceMap:
    """The map of ``kind`` (sfw, csw or fc — fc computes all three) over a grid × orientation set.

    ``evaluator`` (default :func:`evaluate`, same signature) computes the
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
    res = (evaluator or evaluate)(model, P, R, kinds=kinds, bounds=bounds, samples=samples, refine=refine)
    n = perturbations_for(bounds, len(model.exit_points), samples).n if kind != "sfw" else 0
    # the map records the orientation set it was computed with (figures and summary read it from there)
    return WorkspaceMap(grid, Rs, kind, bounds.model_copy(update={"orientations": orientations}), res, n,
                        refined=refine and kind != "sfw")


def check_pose(model: RobotModel, pose: list[float], bounds: BoundsProfile, samples: int | None = None) -> dict[str, Any]:
    """SFW / CSW / FC at one pose ``[x, y, z, rx_deg, ry_deg, rz_deg]``, with margins and the refined worst perturbation."""
    T = se3.pose_to_matrix(pose)
    R, t = T[None, :3, :3], T[None, :3, 3]
    res = evaluate(model, t, R, bounds=bounds, samples=samples, refine=False)
    pb = perturbation_bounds(bounds, len(model.exit_points))
    d = pb.sample(samples or bounds.samples)
    sm = stability.StabilityModel(model.exit_points, model.anchor_points, model.pTc, model.L, criterion=bounds.criterion)
    sampled = float(res.csw_margin[0])
    refined, worst = sm.refine(R, t, pb, d, res.worst, res.csw_margin)
    csw = bool(refined[0] > 0.0)
    return {
        "pose": [float(v) for v in pose], "bounds": bounds.name, "criterion": bounds.criterion,
        "sfw": bool(res.sfw[0]), "tension_slack_n": float(res.sfw_slack[0]),
        "csw": csw, "stability_margin": float(refined[0]), "sampled_stability_margin": sampled,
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
            warnings.append(f"{where} is outside the static feasible workspace "
                            f"(tension slack {r['tension_slack_n']:.3g} N for {model.tension_min:g}-{model.tension_max:g} N)")
        if not r["csw"]:
            warnings.append(f"{where} is outside the control stability workspace for perturbation "
                            f"'{cfg.perturbation.name}' (stability margin {r['stability_margin']:.3g} < 0)")
    return warnings


# ------------------------------------------------------------------ outputs


def points_table(wm: WorkspaceMap) -> tuple[list[str], np.ndarray]:
    """Header and rows of points.csv: x, y, z, rx_deg, ry_deg, rz_deg, sfw, csw, fc (0/1; empty when not computed), margins."""
    r = wm.results
    eul = np.array([se3.matrix_to_pose(_T(R))[3:] for R in wm.orientations])
    eul = np.tile(eul, (len(r.positions) // wm.n_orient, 1))
    nan = np.full(len(r.positions), np.nan)
    cols = [r.positions[:, 0], r.positions[:, 1], r.positions[:, 2], eul[:, 0], eul[:, 1], eul[:, 2],
            nan if r.sfw is None else r.sfw.astype(float), nan if r.csw is None else r.csw.astype(float),
            nan if r.fc is None else r.fc.astype(float),
            nan if r.sfw_slack is None else r.sfw_slack, nan if r.csw_margin is None else r.csw_margin]
    return (["x", "y", "z", "rx_deg", "ry_deg", "rz_deg", "sfw", "csw", "fc", "tension_slack_n", "stability_margin"],
            np.stack(cols, axis=1))


def _T(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def write_csv(wm: WorkspaceMap, path: Path) -> None:
    """points.csv (flags as 0/1, margins with 6 significant digits, empty where not computed)."""
    header, rows = points_table(wm)
    with path.open("w", encoding="utf-8") as f:
        f.write(",".join(header) + "\n")
        for row in rows:
            cells = []
            for j, v in enumerate(row):
                if math.isnan(v):
                    cells.append("")
                elif 6 <= j <= 8:
                    cells.append(str(int(v)))
                else:
                    cells.append(f"{v:.6g}")
            f.write(",".join(cells) + "\n")


def write_ply(wm: WorkspaceMap, path: Path) -> int:
    """ASCII PLY of the positions in the map's workspace (every orientation), coloured by margin; returns the count."""
    name = wm.kind
    flags = wm.per_position(name)
    margin_name = "sfw_slack" if name == "sfw" else "csw_margin"
    margins = wm.per_position(margin_name)
    pos = wm.results.positions[::wm.n_orient][flags]
    mv = margins[flags]
    lo, hi = (float(mv.min()), float(mv.max())) if len(mv) else (0.0, 1.0)
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    cols = (np.asarray(cmap((mv - lo) / (hi - lo) if hi > lo else np.zeros_like(mv)))[:, :3] * 255).astype(int)
    with path.open("w", encoding="ascii") as f:
        f.write("ply\nformat ascii 1.0\n")
        f.write(f"comment cdprctl workspace {name} bounds {wm.bounds.name}; margin = {margin_name}\n")
        f.write(f"element vertex {len(pos)}\nproperty float x\nproperty float y\nproperty float z\n"
                "property float margin\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
        for p, m_, c in zip(pos, mv, cols):
            f.write(f"{p[0]:.6g} {p[1]:.6g} {p[2]:.6g} {m_:.6g} {c[0]} {c[1]} {c[2]}\n")
    return len(pos)


def write_figures(wm: WorkspaceMap, out: Path) -> list[Path]:
    """workspace_3d.png (point clouds, as Fig. 5) and slices_<margin>.png (z slices coloured by margin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("sfw", "csw", "fc") if wm.per_position(n) is not None]
    titles = {"sfw": "SFW (static feasible)", "csw": "CSW (control stability)", "fc": "FC = SFW ∩ CSW"}
    pos = wm.results.positions[::wm.n_orient]
    (x0, x1, _), (y0, y1, _), (z0, z1, _) = wm.grid.axes
    paths = []
    fig = plt.figure(figsize=(5.2 * len(names), 5.4))
    for i, name in enumerate(names):
        ax = fig.add_subplot(1, len(names), i + 1, projection="3d")
        f = wm.per_position(name)
        p = pos[f]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=p[:, 2], cmap="viridis", s=14, depthshade=True, vmin=z0, vmax=z1)
        ax.set(xlim=(x0, x1), ylim=(y0, y1), zlim=(z0, z1), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
        ax.set_title(f"{titles[name]}\n{int(f.sum())}/{len(f)} positions ({100 * f.mean():.1f} %)", fontsize=11)
        ax.view_init(elev=22, azim=-55)
    orient = "constant orientation" if wm.n_orient == 1 else f"{wm.n_orient} orientations (up to {wm.bounds.orientations.max_rotation_deg:g}°)"
    fig.suptitle(f"ACROBOT workspaces — bounds '{wm.bounds.name}', {orient} (colour: height)", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    p3 = out / "workspace_3d.png"
    fig.savefig(p3, dpi=110)
    plt.close(fig)
    paths.append(p3)

    nx, ny, nz = wm.grid.shape
    zs = sorted(set(np.linspace(0, nz - 1, min(nz, 4)).round().astype(int)))
    for mname, label in (("sfw_slack", "tension slack (N)"), ("csw_margin", "stability margin (min eig)")):
        mv = wm.per_position(mname)
        if mv is None:
            continue
        vol = mv.reshape(nx, ny, nz)
        # colour limits at the 95th percentile of |margin|: a few extreme cells must not wash out the rest
        lim = float(np.percentile(np.abs(vol[np.isfinite(vol)]), 95)) if np.isfinite(vol).any() else 1.0
        lim = lim if lim > 0 else 1.0
        fig, axes = plt.subplots(1, len(zs), figsize=(3.6 * len(zs) + 1.4, 3.9), squeeze=False, layout="constrained")
        zv = wm.grid.values()[2]
        for ax, k in zip(axes[0], zs):
            im = ax.imshow(np.clip(vol[:, :, k].T, -lim, lim), origin="lower", extent=(x0, x1, y0, y1), cmap="RdYlGn",
                           vmin=-lim, vmax=lim, aspect="equal", interpolation="nearest")
            if nx > 1 and ny > 1 and np.nanmin(vol[:, :, k]) < 0 < np.nanmax(vol[:, :, k]):
                xs, ys = wm.grid.values()[:2]
                ax.contour(xs, ys, vol[:, :, k].T, levels=[0.0], colors="k", linewidths=1.5)
            ax.set_title(f"z = {zv[k]:.2f} m", fontsize=11)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
        fig.colorbar(im, ax=axes[0].tolist(), label=f"{label}\nblack line: 0", shrink=0.9)
        fig.suptitle(f"{label} — bounds '{wm.bounds.name}' (min over orientations; > 0 inside)", fontsize=12)
        path = out / f"slices_{mname}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
