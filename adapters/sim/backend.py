"""The simulated robot: winches with lag and limits, a kinematic plant, a noisy tag detector.

The plant is independent of the controller's estimates: the true platform
twist is ``A⁺ l̇`` at the true pose with the true geometry (eq. 16), the true
pose integrates by the exponential map, the camera sees the tag through the
true hand-eye.
"""

from __future__ import annotations

import math
import time

import numpy as np

from cdprctl import kinematics, se3
from cdprctl.adapter import Backend, Camera, Clock, TagMeasurement, Truth, Winches, WinchState
from cdprctl.config import RunConfig

from .config import SimConfig

_NOISE_BLOCK = 64  # frames of measurement noise drawn at once


def lag_factors(h: float, tau: float) -> tuple[float, float]:
    """``(e^(−h/τ), τ/h·(1 − e^(−h/τ)))``: a first-order lag followed exactly over ``h`` from ``v0`` to a goal.

    End velocity ``goal + (v0 − goal)·first``, mean over the step
    ``goal + (v0 − goal)·second`` (the winches here, the emulated drives).
    """
    decay = math.exp(-h / tau)
    return decay, (tau / h) * (1.0 - decay)


class SimPlant:
    """True state of the simulated CDPR and its time integration."""

    def __init__(self, run: RunConfig, cfg: SimConfig, rng: np.random.Generator):
        robot, task = run.robot, run.task
        self.cables = kinematics.CableGeometry(robot.geometry.exit_points_m, robot.geometry.anchor_points_m)
        self.m = self.cables.m
        self.pTc = se3.pose_to_matrix(robot.camera.hand_eye)
        self.bTo = se3.pose_to_matrix(task.tag_pose_base)
        self.bTp = se3.pose_to_matrix(task.initial_platform_pose)
        k = robot.camera.intrinsics
        self.fx, self.fy, self.cx, self.cy = k.fx, k.fy, k.cx, k.cy
        self.width, self.height = k.width_px, k.height_px
        self._cTo, self._cTo_t = np.eye(4), math.nan
        self._noise: list[list[float]] = []
        self._kin, self._kin_t = (np.empty((0, 6)), np.empty(0)), math.nan
        self.half_size = 0.5 * robot.tag.size_m
        self.tag_id = robot.tag.id
        self.dt = task.dt_s / cfg.substeps
        self.control_dt = task.dt_s
        self.tau = robot.cables.winch_lag_s if cfg.lag else 0.0
        self._lag_h, self._lag = math.nan, (0.0, 0.0)  # step length and its (decay, mean factor)
        self.max_speed = robot.cables.max_speed_m_s
        n = cfg.noise
        self.sigmas = np.array([n.translation_rel] * 3 + [math.radians(n.rotation_deg)] * 3 + [n.center_px] * 2)
        self.noisy = bool(np.any(self.sigmas > 0.0))
        self.rng = rng
        self.reversed_from = next((f.start_s for f in cfg.faults if f.kind == "reversed_winches"), None)
        self.t = 0.0
        self.cmd = np.zeros(self.m)
        self.velocities = np.zeros(self.m)
        self.lengths = self.cables.lengths(self.bTp)

    # -- dynamics
    def advance_to(self, t: float) -> None:
        """Integrate the plant from its current time to ``t`` in equal steps of at most dt."""
        span = t - self.t
        if span <= 1e-12:
            return
        n = max(1, math.ceil(span / self.dt - 1e-9))
        h = span / n
        for _ in range(n):
            self._step(h)
            self.t += h
        self.t = t  # no drift: the plant is exactly at the time asked for

    def _step(self, h: float) -> None:
        v_mean, v_end = self._cable_velocities(h)
        A = self.kinematics()[0]
        twist = kinematics.platform_twist(A, v_mean)
        self.bTp = self.bTp.dot(se3.exp_map(twist, h))  # .dot: half the call cost of @ on 4×4
        self.lengths = self.lengths + v_mean * h
        self.velocities = v_end

    def _cable_velocities(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Mean and end cable velocities over the next ``h`` s: the command, the drives' limit, the winch lag."""
        cmd = self.cmd
        if self.reversed_from is not None and self.t >= self.reversed_from - 1e-9:
            cmd = -cmd
        if max(map(abs, cmd.tolist())) > self.max_speed:  # the drives' own limit
            cmd = np.clip(cmd, -self.max_speed, self.max_speed)
        if self.tau > 0.0:
            # exact first-order response over h: end velocity and mean velocity
            if h != self._lag_h:
                self._lag_h, self._lag = h, lag_factors(h, self.tau)
            decay, mean_factor = self._lag
            lag = self.velocities - cmd
            return cmd + lag * mean_factor, cmd + lag * decay
        return cmd, cmd

    # -- sensing
    def _sense(self) -> None:
        """True bTc, cTo (and its rows) and the tag centre (px), computed once per plant time."""
        if self._cTo_t == self.t:
            return
        self._bTc = self.bTp.dot(self.pTc)
        self._cTo = se3.inverse(self._bTc).dot(self.bTo)
        rows = self._cTo_rows = self._cTo.tolist()
        x, y, z = rows[0][3], rows[1][3], rows[2][3]
        # the pinhole projection, mirrored behind the camera (z < 0), at infinity in its plane (z = 0)
        if z != 0.0:
            self._center = (self.fx * x / z + self.cx, self.fy * y / z + self.cy)
        else:
            self._center = (self.fx * x * math.inf + self.cx, self.fy * y * math.inf + self.cy)
        self._cTo_t = self.t

    def true_cTo(self) -> np.ndarray:
        """True pose of the tag in the camera frame (computed once per plant time, with bTc)."""
        self._sense()
        return self._cTo

    def kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """True ``(A, l)`` at the current pose (computed once per plant time)."""
        if self._kin_t != self.t:
            self._kin = self.cables.jacobian_and_lengths(self.bTp)
            self._kin_t = self.t
        return self._kin

    def in_view(self, cTo_rows: list[list[float]]) -> bool:
        """True when all four tag corners are in front of the camera and inside the image (``cTo.tolist()``)."""
        (r00, r01, _, t0), (r10, r11, _, t1), (r20, r21, _, t2), _ = cTo_rows
        h = self.half_size
        umax, vmax = self.width - 1, self.height - 1
        for a, b in ((-h, h), (h, h), (h, -h), (-h, -h)):
            z = r20 * a + r21 * b + t2
            if z <= 1e-6:
                return False
            u = self.fx * (r00 * a + r01 * b + t0) / z + self.cx
            v = self.fy * (r10 * a + r11 * b + t1) / z + self.cy
            if u < 0.0 or v < 0.0 or u > umax or v > vmax:
                return False
        return True

    def _noise_row(self) -> list[float]:
        """The next frame's 8 noise samples (3 translation, 3 θu, 2 centre), each scaled by its σ.

        Drawn in blocks: a Generator's stream is the same drawn 8 at a time or
        8·k at once, so a seed gives the same noise either way.
        """
        if not self._noise:
            self._noise = (self.rng.standard_normal((_NOISE_BLOCK, 8)) * self.sigmas).tolist()
            self._noise.reverse()
        return self._noise.pop()

    def measure(self) -> TagMeasurement | None:
        """A noisy tag measurement, or None when the tag is not fully in view."""
        self._sense()
        rows = self._cTo_rows
        if not self.in_view(rows):
            return None
        u, v = self._center
        if self.noisy:
            # one draw per frame, always the same count, so runs stay reproducible
            n = self._noise_row()
            x, y, z = rows[0][3], rows[1][3], rows[2][3]
            # meas = N·cTo with N = [Rn, d]: rotation Rn·R, translation Rn·t + d = t + n·z
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = se3.rotation_rows_from_theta_u(n[3], n[4], n[5])
            meas = np.array([
                a00, a01, a02, x + n[0] * z - (a00 * x + a01 * y + a02 * z),
                a10, a11, a12, y + n[1] * z - (a10 * x + a11 * y + a12 * z),
                a20, a21, a22, z + n[2] * z - (a20 * x + a21 * y + a22 * z),
                0.0, 0.0, 0.0, 1.0,
            ]).reshape(4, 4).dot(self._cTo)
            u, v = u + n[6], v + n[7]
        else:
            meas = self._cTo.copy()
        centers = np.array([(u - self.cx) / self.fx, (v - self.cy) / self.fy, u, v]).reshape(2, 2)
        return TagMeasurement(self.t, self.tag_id, meas, centers[0], centers[1])

    def truth(self) -> Truth:
        """Ground truth now."""
        self._sense()
        return Truth(
            bTp=self.bTp,  # replaced, never modified in place, by the plant
            bTc=self._bTc,
            bTo=self.bTo,
            tag_center_px=np.array(self._center),
            cable_lengths=self.kinematics()[1],
        )


class SimWinches(Winches):
    """Winches of the simulated plant."""

    def __init__(self, plant: SimPlant, max_speed_m_s: float):
        super().__init__(max_speed_m_s, plant.m)
        self.plant = plant

    def _enable(self) -> None:
        pass

    def _send(self, cable_velocities: np.ndarray) -> None:
        self.plant.cmd = cable_velocities.copy()

    def _read(self) -> WinchState:
        return WinchState(self.plant.t, self.plant.lengths.copy(), self.plant.velocities.copy())

    def _disable(self) -> None:
        self.plant.cmd = np.zeros(self.plant.m)


class SimCamera(Camera):
    """The simulated tag detector, with the camera faults of the sim config injected."""

    def __init__(self, plant: SimPlant, faults: list | None = None):
        self.plant = plant
        self.faults = [f for f in (faults or []) if f.kind in ("tag_loss", "outlier", "frozen_camera")]
        self._last: TagMeasurement | None = None

    def _measure(self) -> TagMeasurement | None:
        if not self.faults:
            return self.plant.measure()
        t, eps = self.plant.t, 1e-9
        for f in self.faults:
            if f.kind == "tag_loss" and f.start_s - eps <= t < f.start_s + f.duration_s - eps:
                return None
            if f.kind == "frozen_camera" and t >= f.start_s - eps and self._last is not None:
                return self._last
        m = self.plant.measure()
        for f in self.faults:
            if m is not None and f.kind == "outlier" and abs(t - f.at_s) < 0.5 * self.plant.control_dt:
                m.cTo = m.cTo.copy()
                m.cTo[0, 3] += f.translation_m
        self._last = m
        return m


class SimClock(Clock):
    """Simulated time: waiting advances the plant; ``realtime`` also paces it at wall time."""

    def __init__(self, plant: SimPlant, realtime: bool):
        self.plant = plant
        self.realtime = realtime
        self.paced = realtime
        self._wall0 = time.perf_counter()
        if realtime:  # paced like hardware: log times are wall-clock times
            self.epoch_ns = time.time_ns()

    def now(self) -> float:
        return self.plant.t

    def wait_until(self, t: float) -> None:
        self.plant.advance_to(t)
        if self.realtime:
            delay = self._wall0 + t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)


def plant_rng(seed: int) -> np.random.Generator:
    """The measurement-noise stream of a run's plant (every plant backend draws from this one)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])


def create(run: RunConfig, cfg: SimConfig) -> Backend:
    """Build the simulated backend for a run (seeded from ``run.seed``)."""
    plant = SimPlant(run, cfg, plant_rng(run.seed))
    camera: Camera = SimCamera(plant, cfg.faults)
    if cfg.render.enabled:
        from .render_camera import RenderCamera

        image_rng = np.random.default_rng(np.random.SeedSequence(run.seed).spawn(3)[2])
        camera = RenderCamera(plant, cfg.render, run.robot.camera.intrinsics, image_rng, cfg.faults)
    return Backend(
        name="sim",
        winches=SimWinches(plant, run.robot.cables.max_speed_m_s),
        camera=camera,
        clock=SimClock(plant, run.realtime),
        truth=plant.truth,
    )
