"""The simulated robot's models that the sim adapter and the batched engine share.

The per-run simulated backend (``cdprctl_adapters.sim``) and the batched
engine (:mod:`cdprctl.batch`) simulate the same robot; what both must compute
the same way is defined here, in the core, so that the engine needs no
adapter module: the winches' first-order lag (:func:`lag_factors`,
:func:`lag_response`), the measurement noise's σs in the order a frame draws
them (:func:`noise_sigmas`), and the settings of an ``adapters.sim`` section
the engine reads (:class:`SimSettings`, which the adapter's ``SimConfig``
satisfies).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np


def lag_response(cmd: np.ndarray, v0: np.ndarray, factors: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and end velocities over a step of a first-order lag from ``v0`` toward ``cmd`` (any shape),
    ``factors`` from :func:`lag_factors`."""
    decay, mean_factor = factors
    lag = v0 - cmd
    return cmd + lag * mean_factor, cmd + lag * decay


def lag_factors(h: float, tau: float) -> tuple[float, float]:
    """``(e^(−h/τ), τ/h·(1 − e^(−h/τ)))``: a first-order lag followed exactly over ``h`` from ``v0`` to a goal.

    End velocity ``goal + (v0 − goal)·first``, mean over the step
    ``goal + (v0 − goal)·second`` (the simulated winches, the emulated drives).
    """
    decay = math.exp(-h / tau)
    return decay, (tau / h) * (1.0 - decay)


def noise_sigmas(noise: NoiseSettings) -> np.ndarray:
    """The 8 σs of one frame's measurement noise, in the order they are drawn: 3 tag position (relative to
    its depth), 3 θu (rad), 2 tag centre (px)."""
    return np.array([noise.translation_rel] * 3 + [math.radians(noise.rotation_deg)] * 3 + [noise.center_px] * 2)


class NoiseSettings(Protocol):
    """The simulated tag detector's noise, 1σ (``adapters.sim.noise``)."""

    @property
    def center_px(self) -> float:
        """Tag centre, per image axis (px)."""

    @property
    def translation_rel(self) -> float:
        """Tag position, per axis, as a fraction of its depth."""

    @property
    def rotation_deg(self) -> float:
        """Tag orientation, per axis (deg)."""


class EncoderSettings(Protocol):
    """What the simulated winches' encoders report (``adapters.sim.encoders``)."""

    @property
    def reads(self) -> str:
        """``paid_out`` (the cable each drum paid out) or ``geometric`` (exit to anchor at the true pose)."""

    @property
    def offset_m(self) -> float | list[float]:
        """Added to every reading (m): one value, or one per cable."""

    @property
    def noise_m(self) -> float:
        """Gaussian noise of each reading, 1σ (m)."""


def plain_encoders(encoders: EncoderSettings) -> bool:
    """Whether the encoders read the paid-out cable exactly (no offset, no noise): the default."""
    offsets = encoders.offset_m if isinstance(encoders.offset_m, list) else [encoders.offset_m]
    return encoders.reads == "paid_out" and encoders.noise_m == 0.0 and all(o == 0.0 for o in offsets)


class RenderSettings(Protocol):
    """Whether images are rendered (``adapters.sim.render``)."""

    @property
    def enabled(self) -> bool:
        """Render images and run the detector instead of the noisy ideal measurement."""


@runtime_checkable
class SimSettings(Protocol):
    """What the batched engine reads of an ``adapters.sim`` section (the adapter's ``SimConfig`` has it all)."""

    @property
    def plant(self) -> str:
        """How the platform moves: ``kinematic``, ``elastic`` or ``dynamic``."""

    @property
    def truth(self) -> str | None:
        """The robot profile the simulated robot is built from (None: the run's own)."""

    @property
    def noise(self) -> NoiseSettings:
        """Measurement noise."""

    @property
    def lag(self) -> bool:
        """Whether the winches follow commands through the robot's first-order lag."""

    @property
    def substeps(self) -> int:
        """Plant integration steps per control period."""

    @property
    def latency_s(self) -> float:
        """Camera latency (s)."""

    @property
    def command_latency_periods(self) -> int:
        """Periods before a command acts (0 or 1)."""

    @property
    def encoders(self) -> EncoderSettings:
        """What the winches' encoders report."""

    @property
    def render(self) -> RenderSettings:
        """Rendered-image simulation."""

    @property
    def faults(self) -> Sequence[object]:
        """Faults to inject."""
