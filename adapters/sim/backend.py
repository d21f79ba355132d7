"""The simulated robot: the plant (:mod:`.plant`), its camera (:mod:`.sensor`, :mod:`.camera`) and faults
(:mod:`.faults`), put together as a backend; the winches and the clock of the plant.
"""

from __future__ import annotations

import time

import numpy as np

from cdprctl.adapter import Backend, Camera, Clock, Winches, WinchState
from cdprctl.errors import ProfileError
from cdprctl.seeds import RunStream, generator
from cdprctl.settings.config import RunConfig
from cdprctl.settings.profiles import load_robot
from cdprctl.simulation import lag_factors

from .camera import SimCamera
from .config import SimConfig
from .encoders import Encoders
from .faults import camera_faults
from .plant import SimPlant
from .scene import ScenePublisher
from .sensor import TagSensor

__all__ = ["SimCamera", "SimClock", "SimPlant", "SimWinches", "create", "lag_factors", "true_run"]


class SimWinches(Winches):
    """Winches of the simulated plant; :meth:`read` gives the encoders' lengths (the paid-out cable, exactly,
    without ``encoders``; the geometric lengths at the true pose with ``reads: geometric``) and, on the
    elastic plant, the cables' tensions."""

    def __init__(
        self,
        plant: SimPlant,
        max_speed_m_s: float,
        encoders: Encoders | None = None,
        latency_periods: int = 0,
    ):
        super().__init__(max_speed_m_s, plant.m)
        self.plant = plant
        self.encoders = encoders
        self.latency_periods = latency_periods
        self._latched: np.ndarray | None = None  # with a latency: the command start_period applies

    def _enable(self) -> None:
        pass

    def _send(self, cable_velocities: np.ndarray) -> None:
        if self.latency_periods and self.enabled:
            self._latched = cable_velocities.copy()
            return
        self.plant.cmd = cable_velocities.copy()

    def start_period(self) -> None:
        """With ``command_latency_periods: 1``, the previous period's command acts from now (as on the CAN robot)."""
        if self._latched is not None:
            self.plant.cmd, self._latched = self._latched, None

    def _read(self) -> WinchState:
        p = self.plant
        enc = self.encoders
        taus = p.platform.tensions
        tensions = None if taus is None else taus.copy()
        if enc is None:
            return WinchState(p.t, p.lengths.copy(), p.velocities.copy(), tensions)
        lengths = enc.read(p.kinematics()[1] if enc.geometric else p.lengths)
        return WinchState(p.t, lengths, p.velocities.copy(), tensions)

    def _disable(self) -> None:
        self._latched = None
        self.plant.cmd = np.zeros(self.plant.m)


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

    def lag(self, t: float) -> float:
        """Paced: how far the wall clock is past ``t``; else negative (simulated time waits for the loop)."""
        if self.realtime:
            return time.perf_counter() - self._wall0 - t
        return self.plant.t - t

    def wait_until(self, t: float) -> None:
        self.plant.advance_to(t)
        if self.realtime:
            delay = self._wall0 + t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)


def true_run(
    run: RunConfig, cfg: SimConfig | None, *, truth_name: str | None = None, section: str = "sim"
) -> RunConfig:
    """The run as the simulated robot sees it: with ``cfg.truth`` set, its robot is that profile.

    The true robot's geometry, cables, camera and tag then differ from the
    model the controller is given (``run.robot``); the task, the noise and
    everything else of ``cfg`` stay the run's. Without ``truth`` it is ``run``.
    ``truth_name`` and ``section`` instead of ``cfg``: another simulated robot's
    ``adapters.<section>.truth`` (the hil robot's).
    """
    name = cfg.truth if cfg is not None else truth_name
    if name is None:
        return run
    field = f"adapters.{section}.truth"
    try:
        truth = load_robot(name)
    except ProfileError as exc:
        if exc.file is None and exc.field is None:  # an unknown name: say which field gave it
            raise ProfileError(exc.detail, field=field) from None
        raise
    if len(truth.geometry.exit_points_m) != len(run.robot.geometry.exit_points_m):
        raise ProfileError(
            f"the true robot '{name}' has {len(truth.geometry.exit_points_m)} cables, the "
            f"model {len(run.robot.geometry.exit_points_m)}",
            field=field,
        )
    return run.model_copy(update={"robot": truth})


def create(run: RunConfig, cfg: SimConfig) -> Backend:
    """Build the simulated backend for a run (its random streams from ``run.seed``; the robot ``cfg.truth``)."""
    run = true_run(run, cfg)
    plant = SimPlant(run, cfg)
    faults = camera_faults(cfg.faults, run.task.dt_s)
    encoders = Encoders(cfg.encoders, plant.m, generator(run.seed, RunStream.ENCODER_NOISE))
    camera: Camera
    if cfg.render.enabled:
        from .render_camera import RenderedSensor  # OpenCV and the detectors only when rendering

        camera = SimCamera(
            RenderedSensor(plant, cfg.render, run.robot, generator(run.seed, RunStream.IMAGE_NOISE), cfg.latency_s),
            faults,
        )
    else:
        camera = SimCamera(
            TagSensor(plant, run.robot, cfg.noise, generator(run.seed, RunStream.MEASUREMENT_NOISE), cfg.latency_s),
            faults,
        )
    return Backend(
        name="sim",
        winches=SimWinches(plant, run.robot.cables.max_speed_m_s, encoders, cfg.command_latency_periods),
        camera=camera,
        clock=SimClock(plant, run.realtime),
        truth=plant.truth,
        tensions=plant.elastic,
        log_extras=[ScenePublisher(plant, run.robot.cables.tension_max_n)],
    )
