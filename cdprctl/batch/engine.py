"""N closed-loop runs of the simulated robot advanced together: the run loop of :mod:`cdprctl.runner.loop`, batched.

Every period does for all runs still going, as arrays: the true view and
the tag measurement (:mod:`.sensor`), the workspace, hold, outlier and
divergence checks of :class:`~cdprctl.runner.safety.SafetyMonitor`, the
features and ``L_s`` (:mod:`.kernels`), the control law (:mod:`.control`),
``l̇ = Â Â_d v_c`` with the winches' uniform scaling to the speed limit, the
pose estimate of eq. 33 (the ``integrate`` estimator) and the plant
(:mod:`.plant`). A run ends as the per-run loop ends it — converged, timeout
or aborted (a safety stop or a numerical failure) — at the same iteration.

A run is a :class:`RunSpec` (initial pose, perturbation, seed) on a base
:class:`~cdprctl.settings.config.RunConfig`; :func:`run_config` is the config
``cdprctl run --config`` replays it with. What the batch supports is what a
default simulated run uses: the kinematic plant with its lag, substeps and
noise, or the elastic one (:mod:`.elastic`: its pulleys, the tension guard),
latency 0, no faults, no rendering, no separate true robot, the
``integrate`` estimator; :func:`check_supported` says why anything else is
refused. Without latency or faults every frame's time stamp is the plant
time, so the stale-measurement check never fires and is not evaluated.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..geometry import kinematics, se3
from ..servo import controllers, features
from ..settings.config import RunConfig
from ..settings.profiles import PerturbationProfile
from ..simulation import SimSettings, noise_sigmas, plain_encoders
from . import jit, kernels, model
from .control import BatchController
from .plant import BatchPlant, KinematicPlant
from .sensor import TagSensor

#: How a run ended, by code (``BatchResults.status``): the per-run loop's statuses.
STATUSES: tuple[str, ...] = ("converged", "timeout", "aborted")
CONVERGED, TIMEOUT, ABORTED = 0, 1, 2
#: Why an aborted run stopped, by code (``BatchResults.abort``; 0 for runs that were not aborted).
ABORTS: tuple[str, ...] = (
    "", "tag lost", "diverging", "left the workspace", "non-finite command", "singular", "no equilibrium",
    "tension guard",
)  # fmt: skip
TAG_LOST, DIVERGING, WORKSPACE, NON_FINITE, SINGULAR, NO_EQUILIBRIUM, TENSIONS = 1, 2, 3, 4, 5, 6, 7


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: the platform's initial pose ``[x, y, z, rx, ry, rz]`` (m, deg), the perturbation, the seed."""

    initial_pose: tuple[float, float, float, float, float, float]
    perturbation: PerturbationProfile
    seed: int


@dataclass
class BatchResults:
    """Per-run outcomes (arrays of length N, in the order of the specs)."""

    status: np.ndarray  #: index into STATUSES
    abort: np.ndarray  #: index into ABORTS
    iterations: np.ndarray  #: the loop's iteration count (metrics.json ``iterations``)
    final_error_norm: np.ndarray  #: the last ‖s − s*_fin‖ (NaN if the tag was never used)
    image_deviation_px: np.ndarray  #: max distance of the true tag centre to its straight line (metrics.json)
    camera_deviation_m: np.ndarray  #: max distance of the true camera position to its straight line
    seen_at_start: np.ndarray  #: whether the camera saw the whole tag at the first iteration


def run_config(base: RunConfig, spec: RunSpec) -> RunConfig:
    """The run config of ``spec`` on ``base``: what ``cdprctl run --config`` replays."""
    task = base.task.model_copy(update={"initial_platform_pose": [float(v) for v in spec.initial_pose]})
    return base.model_copy(update={"task": task, "perturbation": spec.perturbation, "seed": int(spec.seed)})


def check_supported(base: RunConfig) -> None:
    """Raise ValueError naming the setting when ``base`` uses something the batched engine does not simulate."""
    if base.adapter != "sim":
        raise ValueError(f"the batched engine simulates the 'sim' adapter, not '{base.adapter}'")
    cfg = _sim_config(base)
    checks = [
        (
            cfg.plant not in ("kinematic", "elastic"),
            f"adapters.sim.plant '{cfg.plant}' (a BatchPlant of its own is needed)",
        ),
        (
            cfg.plant == "kinematic" and base.robot.geometry.pulley_radius_m > 0.0,
            "exit pulleys (geometry.pulley_radius_m) on the kinematic plant (they need the elastic one)",
        ),
        (
            cfg.plant == "elastic" and base.robot.cables.axial_stiffness_n is None,
            "the elastic plant without cables.axial_stiffness_n",
        ),
        (
            cfg.plant == "elastic" and not plain_encoders(cfg.encoders),
            "adapters.sim.encoders (the tension guard reads them)",
        ),
        (cfg.command_latency_periods != 0, "adapters.sim.command_latency_periods"),
        (cfg.truth is not None, "adapters.sim.truth (a separate true robot)"),
        (cfg.latency_s != 0.0, "adapters.sim.latency_s"),
        (cfg.command_latency_periods != 0, "adapters.sim.command_latency_periods"),
        (bool(cfg.faults), "adapters.sim.faults"),
        (cfg.render.enabled, "adapters.sim.render"),
        (base.task.estimator != "integrate", f"task estimator '{base.task.estimator}'"),
        (base.realtime, "realtime"),
    ]
    for bad, what in checks:
        if bad:
            raise ValueError(f"the batched engine does not simulate {what}")


def _sim_config(base: RunConfig) -> SimSettings:
    """The run's ``adapters.sim`` settings."""
    cfg = base.adapter_config("sim")
    assert isinstance(cfg, SimSettings)
    return cfg


PlantFactory = Callable[[RunConfig, np.ndarray], BatchPlant]


def kinematic_plant(base: RunConfig, bTp: np.ndarray) -> BatchPlant:
    """The kinematic plant of the base config's robot (lag on or off as its sim section says) at poses ``bTp``."""
    robot = base.robot
    lag = _sim_config(base).lag
    return KinematicPlant(
        np.array(robot.geometry.exit_points_m),
        np.array(robot.geometry.anchor_points_m),
        bTp,
        robot.cables.winch_lag_s if lag else 0.0,
        robot.cables.max_speed_m_s,
    )


def sim_plant(base: RunConfig, bTp: np.ndarray) -> BatchPlant:
    """The plant the base config's ``adapters.sim.plant`` names: :func:`kinematic_plant` or the elastic one."""
    if _sim_config(base).plant == "elastic":
        from .elastic import elastic_plant

        return elastic_plant(base, bTp, _sim_config(base).lag)
    return kinematic_plant(base, bTp)


def simulate(base: RunConfig, specs: Sequence[RunSpec], plant_factory: PlantFactory = sim_plant) -> BatchResults:
    """Run every spec on ``base`` to its end, all together; the results in the order of ``specs``."""
    check_supported(base)
    return _Batch(base, specs, plant_factory).run()


class _Batch:
    """The state of the runs of one :func:`simulate` call; rows are the runs still going."""

    def __init__(self, base: RunConfig, specs: Sequence[RunSpec], plant_factory: PlantFactory):
        robot, task = base.robot, base.task
        n = self.n = len(specs)
        sim = _sim_config(base)
        self.dt = task.dt_s
        self.substep = task.dt_s / sim.substeps
        self.threshold, self.timeout = task.stop.threshold, task.stop.timeout_s
        self.safety = task.safety
        self.box = robot.workspace
        if self.box is not None:
            self.box_min, self.box_max = (
                np.asarray(self.box.min_m, dtype=float),
                np.asarray(self.box.max_m, dtype=float),
            )
        self.max_speed = robot.cables.max_speed_m_s
        self.cdTo = se3.pose_to_matrix(task.desired_tag_pose_camera)
        self.s_fin = features.final_features(task.desired_center)
        k_int = robot.camera.intrinsics
        self.desired_px = np.array([k_int.fx * self.s_fin[3] + k_int.cx, k_int.fy * self.s_fin[4] + k_int.cy])
        bTo = se3.pose_to_matrix(task.tag_pose_base)
        self.goal_cam = (bTo @ se3.inverse(self.cdTo))[:3, 3]
        sigmas = noise_sigmas(sim.noise)
        self.sensor = TagSensor(
            se3.pose_to_matrix(robot.camera.hand_eye),
            bTo,
            (k_int.fx, k_int.fy, k_int.cx, k_int.cy, k_int.width_px, k_int.height_px),
            0.5 * robot.tag.size_m,
            sigmas,
            [s.seed for s in specs],
        )
        # the controller's model of each run (its estimates), as the run loop builds it
        poses = np.array([s.initial_pose for s in specs], dtype=float).reshape(n, 6)
        self.a_hat, self.b_hat, pTc_hat, self.bTp_hat = model.controller_models(
            robot, poses, [s.perturbation for s in specs], [s.seed for s in specs]
        )
        self.Ad_hat = se3.twist_transforms(pTc_hat[:, :3, :3], pTc_hat[:, :3, 3])
        bTp = model.poses_to_matrices(poses)
        self.plant = plant_factory(base, bTp)
        self.ctrl = BatchController(controllers.build(base.controller, task, self.s_fin), n)
        # per-run loop state: SafetyMonitor, PlanClock, the metrics' running maxima
        self.rows = np.arange(n)  # the spec index of each run still going
        self.lost_since = np.full(n, math.nan)
        self.last_s = np.full((n, 6), math.nan)
        self.best = np.full(n, math.inf)
        self.above_since = np.full(n, math.nan)
        self.t_start = np.full(n, math.nan)
        self.held = np.zeros(n)
        self.err = np.full(n, math.nan)
        self.seg_img = self.seg_cam = _Segments(np.zeros((n, 2)), np.zeros(2))  # set at the first period
        self.dev_img, self.dev_cam = np.zeros(n), np.zeros(n)
        self.out = BatchResults(
            np.full(n, -1),
            np.zeros(n, dtype=int),
            np.zeros(n, dtype=int),
            np.full(n, math.nan),
            np.zeros(n),
            np.zeros(n),
            np.zeros(n, dtype=bool),
        )

    # ------------------------------------------------------------ the loop
    def run(self) -> BatchResults:
        """Advance every run to its end."""
        k = 0
        if self.plant.failed.any():  # initial poses the plant cannot start from: no iteration
            self._plant_failure(-1)
        while len(self.rows):
            self._period(k)
            k += 1
        return self.out

    def _period(self, k: int) -> None:
        t = k * self.dt
        n = len(self.rows)
        ends = np.full(n, -1)  # the status each run ends with this period (-1: goes on)
        aborts = np.zeros(n, dtype=int)
        # 1. the true view (the truth the metrics use) and the measurement
        cTo, center, cam, seen = self.sensor.views_seen(self.plant.bTp)
        if k == 0:
            self.seg_img = _Segments(center, self.desired_px)
            self.seg_cam = _Segments(cam, self.goal_cam)
        else:
            np.maximum(self.dev_img, self.seg_img.distances(center), out=self.dev_img)
            np.maximum(self.dev_cam, self.seg_cam.distances(cam), out=self.dev_cam)
        if k == 0:
            self.out.seen_at_start[self.rows] = seen
        meas_cTo, xy = self.sensor.measure(cTo, center, seen)
        # 2. the estimate in the workspace box (SafetyMonitor.check_workspace)
        if self.box is not None:
            p = self.bTp_hat[:, :3, 3]
            inside = np.all((self.box_min <= p) & (p <= self.box_max), axis=1)
            if not inside.all():
                _end(ends, aborts, ~inside, ABORTED, WORKSPACE)
        # 3. the features of the measured runs, the outlier test
        all_seen = bool(seen.all())
        if all_seen:
            s_all, L_all = _features(meas_cTo, self.cdTo, xy)
        else:
            vi = np.flatnonzero(seen)
            s_all = np.full((n, 6), math.nan)
            L_all = np.zeros((n, 6, 6))
            if len(vi):
                s_all[vi], L_all[vi] = _features(meas_cTo, self.cdTo, xy)
        jump = np.abs(s_all - self.last_s).max(axis=1)  # NaN where no accepted features yet: not a jump
        valid = seen & (ends < 0) & ~(jump > self.safety.max_feature_jump)
        # 4. hold: no valid measurement (SafetyMonitor.hold, then the timeout)
        if not valid.all():
            going = ends < 0
            hold = going & ~valid
            self.lost_since = np.where(hold & np.isnan(self.lost_since), t, self.lost_since)
            _end(ends, aborts, hold & (t - self.lost_since >= self.safety.tag_loss_timeout_s), ABORTED, TAG_LOST)
            if t >= self.timeout:
                _end(ends, aborts, hold & (ends < 0), TIMEOUT, 0)
            self.held = np.where(hold & (ends < 0) & ~np.isnan(self.t_start), self.held + self.dt, self.held)
        cmd = np.zeros((n, self.plant_cables))
        # 5. control the runs with valid features
        if valid.all():
            self._control(t, slice(None), s_all, L_all, ends, aborts, cmd)
        else:
            vi = np.flatnonzero(valid)
            if len(vi):
                self._control(t, vi, s_all[vi], L_all[vi], ends, aborts, cmd)
        _end(ends, aborts, self.plant.stops(ends < 0), ABORTED, TENSIONS)  # the run loop's log phase
        # 6. what ended, the command of the others and the plant's period
        done = ends >= 0
        if done.any():
            idx = self.rows[done]
            self.out.status[idx], self.out.abort[idx] = ends[done], aborts[done]
            self.out.iterations[idx] = k
            self._finish(done)
            keep = np.flatnonzero(~done)
            self._keep(keep)
            cmd = cmd[keep]
        if not len(self.rows):
            return
        self.plant.command(cmd)
        span = (k + 1) * self.dt - t  # SimPlant.advance_to: equal steps of at most dt / substeps
        steps = max(1, math.ceil(span / self.substep - 1e-9))
        self.plant.advance(span / steps, steps)
        if self.plant.failed.any():
            self._plant_failure(k)

    @property
    def plant_cables(self) -> int:
        """Cables of the robot."""
        return self.a_hat.shape[1]

    def _control(
        self,
        t: float,
        vi: np.ndarray | slice,
        s: np.ndarray,
        L: np.ndarray,
        ends: np.ndarray,
        aborts: np.ndarray,
        cmd: np.ndarray,
    ) -> None:
        """Steps 2–4 of the loop for the runs ``vi`` (indices, or every run as ``slice(None)``) with valid
        features ``s``, ``L``: stop tests, law, command."""
        n = len(ends)
        idx = np.arange(n) if isinstance(vi, slice) else vi
        self.lost_since[vi] = math.nan
        self.last_s[vi] = s
        t_start = self.t_start[vi]
        fresh = np.isnan(t_start)
        if fresh.any():
            new = idx[fresh]
            self.ctrl.start(new, s[fresh])
            self.t_start[new] = t
            t_start = self.t_start[vi]
        t_plan = t - t_start - self.held[vi]
        d = s - self.s_fin
        err = np.sqrt((d * d).sum(axis=1))
        self.err[vi] = err
        conv = self.ctrl.finished(vi, t_plan, err, self.threshold)
        if conv.any():
            _end(ends, aborts, _mask(n, idx[conv]), CONVERGED, 0)
        if t >= self.timeout:
            _end(ends, aborts, _mask(n, idx[~conv]), TIMEOUT, 0)
        go = ends[vi] < 0
        # SafetyMonitor.check_progress
        best, above_since = self.best[vi], self.above_since[vi]
        better = err < best
        above = ~better & (err > best + self.safety.divergence_margin)
        since = np.where(above & np.isnan(above_since), t, above_since)
        since[better | ~above] = math.nan
        diverged = go & above & (t - since >= self.safety.divergence_time_s)
        self.best[vi] = np.where(go & better, err, best)
        self.above_since[vi] = np.where(go, since, above_since)
        if diverged.any():
            _end(ends, aborts, _mask(n, idx[diverged]), ABORTED, DIVERGING)
            go &= ~diverged
        if go.all():
            ci: np.ndarray | slice = vi
            sc, Lc, tc = s, L, t_plan
        else:
            ci = idx[go]
            if not len(ci):
                return
            sc, Lc, tc = s[go], L[go], t_plan[go]
        v_c, _, bad = self.ctrl.step(ci, tc, sc, Lc)
        if bad.any():
            ci = idx[go] if isinstance(ci, slice) else ci
            _end(ends, aborts, _mask(n, ci[bad]), ABORTED, SINGULAR)
            ci, v_c = ci[~bad], v_c[~bad]
            if not len(ci):
                return
        bTp_hat = self.bTp_hat[ci]
        if jit.ENABLED:
            v, twist = jit.cable_rates(self.a_hat[ci], self.b_hat[ci], bTp_hat, self.Ad_hat[ci], v_c)
        else:
            A_hat = kinematics.jacobians(self.a_hat[ci], self.b_hat[ci], bTp_hat[:, :3, :3], bTp_hat[:, :3, 3])
            twist = (self.Ad_hat[ci] @ v_c[:, :, None])[:, :, 0]
            v = (A_hat @ twist[:, :, None])[:, :, 0]
        # Winches.command: non-finite refused, a too fast command scaled down uniformly
        ratio = np.abs(v).max(axis=1) * (1.0 / self.max_speed)
        finite = np.isfinite(ratio + v.sum(axis=1))
        clipped = ratio > 1.0
        if clipped.any():
            scale = np.where(clipped, 1.0 / np.where(clipped, ratio, 1.0), 1.0)
            v = np.where(clipped[:, None], v * scale[:, None], v)
            twist = np.where(clipped[:, None], twist * scale[:, None], twist)  # eq. 33 with the twist actually sent
        if finite.all():
            cmd[ci] = v
            self.bTp_hat[ci] = _move(bTp_hat, twist, self.dt)
            return
        ci = np.arange(n)[ci] if isinstance(ci, slice) else ci
        _end(ends, aborts, _mask(n, ci[~finite]), ABORTED, NON_FINITE)
        ok = ci[finite]
        cmd[ok] = v[finite]
        self.bTp_hat[ok] = _move(bTp_hat[finite], twist[finite], self.dt)

    def _finish(self, done: np.ndarray) -> None:
        """Record the metrics of the runs ending now."""
        idx = self.rows[done]
        self.out.final_error_norm[idx] = self.err[done]
        samples_ok = self.out.iterations[idx] >= 1  # one sample deviates from nothing
        self.out.image_deviation_px[idx] = np.where(samples_ok, self.dev_img[done], math.nan)
        self.out.camera_deviation_m[idx] = np.where(samples_ok, self.dev_cam[done], math.nan)

    def _plant_failure(self, k: int) -> None:
        """Runs the plant could not advance (a singular true cable Jacobian, no equilibrium) abort; the loop had
        counted the period already (``k = −1``: runs the plant could not start)."""
        bad = self.plant.failed
        idx = self.rows[bad]
        self.out.status[idx], self.out.abort[idx] = ABORTED, ABORTS.index(self.plant.failure)
        self.out.iterations[idx] = k + 1
        self._finish(bad)
        self._keep(np.flatnonzero(~bad))

    def _keep(self, keep: np.ndarray) -> None:
        """Drop the runs not in ``keep`` from every array."""
        self.rows = self.rows[keep]
        for name in (
            "a_hat", "b_hat", "Ad_hat", "bTp_hat", "lost_since", "last_s", "best", "above_since", "t_start",
            "held", "err", "dev_img", "dev_cam",
        ):  # fmt: skip
            setattr(self, name, getattr(self, name)[keep])
        self.seg_img.keep(keep)
        self.seg_cam.keep(keep)
        self.plant.keep(keep)
        self.sensor.keep(keep)
        self.ctrl.keep(keep)


def _features(cTo: np.ndarray, cdTo: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`.kernels.servo_features`, compiled when :data:`.jit.ENABLED` (θu near π by the numpy kernel)."""
    if not jit.ENABLED:
        return kernels.servo_features(cTo, cdTo, xy)
    s, L, near_pi = jit.servo_features(cTo, cdTo, xy)
    if near_pi.any():
        s[near_pi], L[near_pi] = kernels.servo_features(cTo[near_pi], cdTo, xy[near_pi])
    return s, L


def _move(T: np.ndarray, twists: np.ndarray, dt: float) -> np.ndarray:
    """``T_i · exp_map(twist_i, dt)`` for N poses (eq. 33), compiled when :data:`.jit.ENABLED`."""
    if jit.ENABLED:
        return jit.move(T, twists, dt)
    return T @ kernels.exp_maps(twists, dt)


def _end(ends: np.ndarray, aborts: np.ndarray, mask: np.ndarray, status: int, abort: int) -> None:
    """Runs in ``mask`` still going end now with ``status`` (and ``abort``)."""
    m = mask & (ends < 0)
    ends[m] = status
    aborts[m] = abort


def _mask(n: int, rows: np.ndarray) -> np.ndarray:
    out = np.zeros(n, dtype=bool)
    out[rows] = True
    return out


class _Segments:
    """Each run's straight line ``[p0_i, p1]`` (N×k starts, one end): the distance of a point per run to its own
    (:func:`cdprctl.runner.metrics.distance_to_segment`)."""

    def __init__(self, p0: np.ndarray, p1: np.ndarray):
        self.p0 = p0.copy()
        self.d = p1 - p0
        dd = (self.d * self.d).sum(axis=1)
        self.zero = dd == 0.0
        self.dd = np.where(self.zero, 1.0, dd)

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Distance of ``points`` (N×k) to the segments."""
        q = points - self.p0
        s = np.clip((q * self.d).sum(axis=1) / self.dd, 0.0, 1.0)
        s[self.zero] = 0.0
        r = q - s[:, None] * self.d
        return np.sqrt((r * r).sum(axis=1))

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the runs ``rows``."""
        self.p0, self.d, self.zero, self.dd = self.p0[rows], self.d[rows], self.zero[rows], self.dd[rows]
