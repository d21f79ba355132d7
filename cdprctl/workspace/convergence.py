"""Convergence maps: where the closed loop really converges, beside the CSW criterion (eq. 31).

For every pose of a grid × orientation set, ``runs`` closed-loop runs of a
controller start at that pose (the true initial platform pose) and servo to
the task's goal, each with its own perturbation drawn from the bounds' box D
(:func:`draw_perturbation`) and its own seed; the batched engine
(:mod:`cdprctl.batch`) runs them. Run ``j`` of pose ``i`` has the seed
``seed + i·runs + j``: its perturbation, the controller's geometry errors
and the measurement noise all come from it, so every run can be replayed
alone with ``cdprctl run --config`` (:func:`replay_config`).

Poses are evaluated in blocks of a fixed size (whatever runs them: one
process, ``--jobs`` processes or a Dask cluster), so a map is the same
byte for byte however it was computed.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import seeds
from ..batch import engine
from ..errors import InputError
from ..geometry import se3
from ..settings.config import RunConfig
from ..settings.profiles import BoundsProfile, OrientationSet, PerturbationProfile
from .grid import Grid, orientation_set
from .maps import RobotModel, evaluate

if TYPE_CHECKING:
    from ..runner.loop import StopRequest

#: Runs simulated together in one block (poses per block = this // runs per pose, at least 1).
BLOCK_RUNS = 2048


def d_box(bounds: BoundsProfile) -> tuple[float, float, float, float, float, float]:
    """The bounds' magnitudes: pose-estimate m, deg; hand-eye m, deg; exit and anchor points m."""
    b = bounds
    return (
        b.pose_estimate.translation_m,
        b.pose_estimate.rotation_deg,
        b.hand_eye.translation_m,
        b.hand_eye.rotation_deg,
        b.geometry.exit_point_m,
        b.geometry.anchor_point_m,
    )


def scaled_bounds(bounds: BoundsProfile, scale: float, option: str = "--scale") -> BoundsProfile:
    """``bounds`` with every magnitude of D multiplied by ``scale`` (finite, > 0; rotations stay ≤ 180°)."""
    if not (math.isfinite(scale) and scale > 0.0):
        raise InputError(f"must be a finite number > 0, got {scale!r}", field=option)
    box = d_box(bounds)
    if max(box[1], box[3]) * scale > 180.0:
        raise InputError(
            f"scale {scale:g} makes a rotation bound {max(box[1], box[3]) * scale:g} deg, more than 180", field=option
        )
    data = bounds.model_dump()
    for section, key in (("pose_estimate", "translation_m"), ("pose_estimate", "rotation_deg"),
                         ("hand_eye", "translation_m"), ("hand_eye", "rotation_deg"),
                         ("geometry", "exit_point_m"), ("geometry", "anchor_point_m")):  # fmt: skip
        data[section][key] *= scale
    return BoundsProfile.model_validate(data)


def check_box(bounds: BoundsProfile) -> None:
    """An InputError when the bounds' D box is empty (every magnitude 0: there is nothing to draw)."""
    if not any(v > 0.0 for v in d_box(bounds)):
        raise InputError(
            f"bounds '{bounds.name}' have an empty D box (every magnitude is 0): a convergence map draws its "
            "perturbations from it",
            field="--bounds",
        )


def _axis(rng: np.random.Generator) -> list[float]:
    """A direction uniform on the unit sphere (a normalised Gaussian draw)."""
    v = rng.normal(size=3)
    return (v / np.linalg.norm(v)).tolist()


def draw_perturbation(bounds: BoundsProfile, seed: int) -> PerturbationProfile:
    """The perturbation of run ``seed``: every magnitude uniform in [0, its bound], every axis uniform on the sphere.

    Drawn from the seed's :attr:`~cdprctl.seeds.RunStream.PERTURBATION_DRAW`
    stream; the geometry offsets' directions are drawn later by the run
    itself (:func:`cdprctl.servo.model.controller_model`) from its own stream.
    """
    rng = seeds.generator(seed, seeds.RunStream.PERTURBATION_DRAW)
    pt, pr, ht, hr, ge, ga = d_box(bounds)
    u = rng.random(6)
    axes = [_axis(rng) for _ in range(4)]
    return PerturbationProfile(
        name=f"{bounds.name}-draw-{seed}",
        description=f"drawn from the D box of bounds '{bounds.name}' (seed {seed})",
        initial_pose={
            "translation_m": pt * float(u[0]),
            "translation_axis": axes[0],
            "rotation_deg": pr * float(u[1]),
            "rotation_axis": axes[1],
        },
        hand_eye={
            "translation_m": ht * float(u[2]),
            "translation_axis": axes[2],
            "rotation_deg": hr * float(u[3]),
            "rotation_axis": axes[3],
        },
        geometry={"exit_point_m": ge * float(u[4]), "anchor_point_m": ga * float(u[5])},
    )


def initial_poses(positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (m, deg) of each pose (P×3, P×3×3): what a task's ``initial_platform_pose`` holds."""
    out = np.empty((len(positions), 6))
    T = np.eye(4)
    for i, (p, R) in enumerate(zip(positions, rotations)):
        T[:3, :3], T[:3, 3] = R, p
        out[i] = se3.matrix_to_pose(T)
    return out


def run_spec(bounds: BoundsProfile, pose: Sequence[float], seed: int) -> engine.RunSpec:
    """The run of seed ``seed`` from ``pose``."""
    return engine.RunSpec(tuple(float(v) for v in pose), draw_perturbation(bounds, seed), seed)  # type: ignore[arg-type]


def replay_config(base: RunConfig, bounds: BoundsProfile, pose: Sequence[float], seed: int) -> RunConfig:
    """The run config that replays run ``seed`` from ``pose`` with ``cdprctl run --config``."""
    return engine.run_config(base, run_spec(bounds, pose, seed))


@dataclass
class ConvergenceResults:
    """Per-run outcomes of a block of poses (arrays P×R) and the poses' CSW margins (P)."""

    status: np.ndarray
    abort: np.ndarray
    iterations: np.ndarray
    image_deviation_px: np.ndarray
    camera_deviation_m: np.ndarray
    seen_at_start: np.ndarray
    csw_margin: np.ndarray


def evaluate_block(
    base: RunConfig,
    model: RobotModel,
    bounds: BoundsProfile,
    positions: np.ndarray,
    rotations: np.ndarray,
    first_pose: int,
    runs: int,
    seed: int,
    samples: int | None,
) -> ConvergenceResults:
    """Runs and CSW margins of the poses ``first_pose…`` (positions P×3, rotations P×3×3)."""
    poses = initial_poses(positions, rotations)
    specs = [
        run_spec(bounds, poses[i], seed + (first_pose + i) * runs + j) for i in range(len(poses)) for j in range(runs)
    ]
    r = engine.simulate(base, specs)
    csw = evaluate(model, positions, rotations, kinds=("csw",), bounds=bounds, samples=samples, refine=True)
    assert csw.csw_margin is not None
    shape = (len(poses), runs)
    return ConvergenceResults(
        r.status.reshape(shape).astype(np.int8),
        r.abort.reshape(shape).astype(np.int8),
        r.iterations.reshape(shape).astype(np.int32),
        r.image_deviation_px.reshape(shape),
        r.camera_deviation_m.reshape(shape),
        r.seen_at_start.reshape(shape),
        csw.csw_margin,
    )


def concat(parts: Sequence[ConvergenceResults]) -> ConvergenceResults:
    """Blocks' results joined in order."""
    names = ConvergenceResults.__dataclass_fields__
    return ConvergenceResults(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


#: Runs a list of blocks, each ``(lo, hi)`` a range of poses, and returns their results in order.
BlockRunner = Callable[[Callable[..., ConvergenceResults], list[tuple[Any, ...]]], list[ConvergenceResults]]


def serial_runner(report: Callable[[int, int], None] | None = None, stop: StopRequest | None = None) -> BlockRunner:
    """Blocks one after the other in this process, ``report(done, total)`` poses after each.

    Once ``stop`` is set (a signal, :func:`cdprctl.cli.signals.stop_request`) it raises KeyboardInterrupt
    before the next block: the map ends within one block, with nothing of it kept.
    """

    def run(fn: Callable[..., ConvergenceResults], args: list[tuple[Any, ...]]) -> list[ConvergenceResults]:
        out, total, done = [], sum(len(a[3]) for a in args), 0
        for a in args:
            _check_stop(stop)
            out.append(fn(*a))
            done += len(a[3])
            if report is not None:
                report(done, total)
        _check_stop(stop)
        return out

    return run


def process_runner(
    jobs: int, report: Callable[[int, int], None] | None = None, stop: StopRequest | None = None
) -> BlockRunner:
    """Blocks on ``jobs`` worker processes, results in block order (the same map as :func:`serial_runner`).

    The workers ignore SIGINT (a terminal's Ctrl-C reaches the whole process group: the parent decides)
    and die of SIGTERM. Once ``stop`` is set, the blocks not started are cancelled, the ones running
    finish (within one block) and KeyboardInterrupt is raised.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    def run(fn: Callable[..., ConvergenceResults], args: list[tuple[Any, ...]]) -> list[ConvergenceResults]:
        total, done = sum(len(a[3]) for a in args), 0
        out = []
        pool = ProcessPoolExecutor(max_workers=jobs, initializer=_worker_signals)
        try:
            futures = [pool.submit(fn, *a) for a in args]
            for a, f in zip(args, futures):  # in order: memory holds the finished blocks only
                while not f.done():
                    _check_stop(stop)
                    wait([f], timeout=STOP_POLL_S, return_when=FIRST_COMPLETED)
                _check_stop(stop)
                out.append(f.result())
                done += len(a[3])
                if report is not None:
                    report(done, total)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return out

    return run


#: How often a runner waiting for blocks looks at its stop request (s).
STOP_POLL_S = 0.05


def _check_stop(stop: StopRequest | None) -> None:
    """KeyboardInterrupt once ``stop`` is set: the CLI ends the command with 130, its staging folder removed."""
    if stop:
        raise KeyboardInterrupt(stop.reason)


def _worker_signals() -> None:
    """A block worker's signal dispositions (a forked worker inherits the CLI's handlers otherwise)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


@dataclass
class ConvergenceMap:
    """A convergence map: the poses, the runs' outcomes and what they were computed with."""

    grid: Grid
    orientations: np.ndarray
    bounds: BoundsProfile
    controller: str
    runs: int
    seed: int
    scale: float
    positions: np.ndarray
    rotations: np.ndarray
    poses: np.ndarray
    results: ConvergenceResults
    in_box: np.ndarray  #: per pose: the true start inside the robot's workspace box (the runs' safety limit)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def converged(self) -> np.ndarray:
        """Per pose: runs that converged."""
        return (self.results.status == engine.CONVERGED).sum(axis=1)

    @property
    def in_view(self) -> np.ndarray:
        """Per pose: the camera sees the whole tag at the start (the same for every run: the true pose is the pose)."""
        return np.asarray(self.results.seen_at_start.all(axis=1))

    @property
    def csw(self) -> np.ndarray:
        """Per pose: the CSW verdict (refined worst-case margin > 0)."""
        return np.asarray(self.results.csw_margin > 0.0)

    def pose_table(self) -> dict[str, np.ndarray]:
        """The per-pose columns of points.csv."""
        r = self.results
        conv = r.status == engine.CONVERGED
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the median of no converged run
            med = np.array([np.median(it[c]) if c.any() else math.nan for it, c in zip(r.iterations, conv)])
            img = np.where(conv, r.image_deviation_px, -np.inf).max(axis=1)
            cam = np.where(conv, r.camera_deviation_m, -np.inf).max(axis=1)
        return {
            "converged_fraction": self.converged / self.runs,
            "median_iterations": med,
            "worst_image_deviation_px": np.where(np.isinf(img), math.nan, img),
            "worst_camera_deviation_m": np.where(np.isinf(cam), math.nan, cam),
            "timeout": (r.status == engine.TIMEOUT).sum(axis=1),
            "aborted": (r.status == engine.ABORTED).sum(axis=1),
            "diverged": self.diverged.sum(axis=1),
            "in_view": self.in_view.astype(int),
            "in_box": self.in_box.astype(int),
            "csw": self.csw.astype(int),
            "stability_margin": r.csw_margin,
        }

    @property
    def eligible(self) -> np.ndarray:
        """Per pose: compared with the CSW — the start sees the tag and lies inside the workspace box (the
        criterion knows neither the camera's field of view nor the safety box)."""
        return self.in_view & self.in_box

    @property
    def diverged(self) -> np.ndarray:
        """Per run: a failure of the control law itself — no convergence within the timeout, the loop's
        divergence stop, a singular ``L̂_s`` or a non-finite command (not a tag loss or the workspace box)."""
        r = self.results
        law = np.isin(r.abort, (engine.DIVERGING, engine.NON_FINITE, engine.SINGULAR))
        return np.asarray((r.status == engine.TIMEOUT) | ((r.status == engine.ABORTED) & law))

    def failures(self) -> list[tuple[int, int, int]]:
        """``(pose, run, seed)`` of every run that did not converge at a compared pose in the CSW, the
        diverged ones (:attr:`diverged`) first."""
        bad = (self.results.status != engine.CONVERGED) & (self.csw & self.eligible)[:, None]
        cells = sorted(zip(*np.nonzero(bad)), key=lambda c: (not self.diverged[c], int(c[0]), int(c[1])))
        return [(int(i), int(j), self.seed + int(i) * self.runs + int(j)) for i, j in cells]

    def summary(self) -> dict[str, Any]:
        """Counts: runs by status and abort reason, poses by CSW verdict × all converged (the confusion counts)."""
        r = self.results
        view, csw = self.eligible, self.csw
        all_conv = self.converged == self.runs
        some_div = self.diverged.any(axis=1)
        aborts = {
            engine.ABORTS[c]: int((r.abort == c).sum()) for c in range(1, len(engine.ABORTS)) if (r.abort == c).any()
        }

        def count(mask: np.ndarray) -> int:
            return int(mask.sum())

        return {
            "kind": "convergence",
            "bounds": self.bounds.name,
            "criterion": self.bounds.criterion,
            "controller": self.controller,
            "scale": self.scale,
            "seed": self.seed,
            "grid": {"x": list(self.grid.axes[0]), "y": list(self.grid.axes[1]), "z": list(self.grid.axes[2])},
            "positions": len(self.positions) // len(self.orientations),
            "orientations": len(self.orientations),
            "poses": len(self.positions),
            "runs_per_pose": self.runs,
            "runs": int(r.status.size),
            "runs_by_status": {s: int((r.status == c).sum()) for c, s in enumerate(engine.STATUSES)},
            "aborted_by_reason": aborts,
            "poses_in_view": count(self.in_view),
            "poses_in_box": count(self.in_box),
            "poses_compared": count(view),
            "poses_all_converged": count(all_conv),
            # over the poses compared: in view at the start and inside the workspace box
            # some diverged: a failure of the law (:attr:`diverged`) — at a CSW-stable pose, a violation of the
            # criterion's claim; some stopped: only safety stops (tag lost, workspace box, tensions), no divergence
            "confusion": {
                "csw_stable_all_converged": count(view & csw & all_conv),
                "csw_stable_some_diverged": count(view & csw & some_div),
                "csw_stable_some_stopped": count(view & csw & ~all_conv & ~some_div),
                "csw_unstable_all_converged": count(view & ~csw & all_conv),
                "csw_unstable_some_diverged": count(view & ~csw & some_div),
                "csw_unstable_some_stopped": count(view & ~csw & ~all_conv & ~some_div),
            },
            "csw_stable_failed_by_reason": self._failed_by_reason(view & csw),
            **self.extra,
        }

    def _failed_by_reason(self, poses: np.ndarray) -> dict[str, int]:
        """Runs that did not converge at ``poses``, by why: timeout, or the abort's reason."""
        r = self.results
        failed = (r.status != engine.CONVERGED) & poses[:, None]
        out = {"timeout": int((failed & (r.status == engine.TIMEOUT)).sum())}
        for code in range(1, len(engine.ABORTS)):
            out[engine.ABORTS[code]] = int((failed & (r.abort == code)).sum())
        return {k: v for k, v in out.items() if v}


def compute(
    base: RunConfig,
    model: RobotModel,
    grid: Grid,
    orientations: OrientationSet,
    bounds: BoundsProfile,
    runs: int,
    *,
    seed: int = 0,
    scale: float = 1.0,
    samples: int | None = None,
    runner: BlockRunner | None = None,
    positions: np.ndarray | None = None,
) -> ConvergenceMap:
    """The convergence map of ``base``'s controller over ``grid`` × ``orientations`` (or the given ``positions``,
    each at every orientation), with D scaled by ``scale``."""
    engine.check_supported(base)
    b = scaled_bounds(bounds, scale) if scale != 1.0 else bounds
    check_box(b)
    Rs = orientation_set(orientations)
    pos = grid.positions() if positions is None else positions
    P, R = np.repeat(pos, len(Rs), axis=0), np.tile(Rs, (len(pos), 1, 1))
    per_block = max(1, BLOCK_RUNS // runs)
    args = [
        (base, model, b, P[lo:hi], R[lo:hi], lo, runs, seed, samples)
        for lo, hi in ((lo, min(lo + per_block, len(P))) for lo in range(0, len(P), per_block))
    ]
    parts = (runner or serial_runner())(evaluate_block, args)
    box = base.robot.workspace
    in_box = (
        np.ones(len(P), dtype=bool)
        if box is None
        else np.all((np.asarray(box.min_m) <= P) & (P <= np.asarray(box.max_m)), axis=1)
    )
    return ConvergenceMap(
        grid, Rs, b.model_copy(update={"orientations": orientations}), base.controller, runs, seed, scale,
        P, R, initial_poses(P, R), concat(parts), in_box,
    )  # fmt: skip
