"""The simulated tag detector: what the camera delivers of the plant's true view, with noise and latency.

A frame is the true tag pose seen through the true hand-eye, exposed
``latency_s`` before it is delivered (:class:`Exposure`), measured only when
the whole tag is in the image, with Gaussian noise on the pose and the
centre (:class:`TagSensor`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cdprctl.adapter import TagMeasurement
from cdprctl.geometry import se3
from cdprctl.simulation import noise_sigmas

from .config import NoiseConfig
from .plant import SimPlant, TrueView

_NOISE_BLOCK = 64  # frames of measurement noise drawn at once


class Exposure:
    """The true view of the frame a camera with ``latency_s`` delivers at the plant's current time.

    The frame delivered at ``t`` was exposed at ``t − latency_s``: the view of
    the true pose then, labelled with that time. Between two plant steps the
    pose follows the step's own screw motion (the plant moves with a constant
    twist over a step), so any latency works, not only multiples of the
    step. Before the run the platform stood still at its initial pose, so the
    first frames (``t < latency_s``) show that pose, with their (negative)
    exposure times. Latency 0 is the plant's current view.
    """

    def __init__(self, plant: SimPlant, latency_s: float = 0.0):
        self.plant = plant
        self.latency = latency_s
        self.history = plant.keep_history(latency_s) if latency_s > 0.0 else None
        self._view: TrueView | None = None
        self._at = math.nan  # plant time of the cached delayed view

    def view(self) -> TrueView:
        """The true view exposed for the frame delivered now (computed once per plant time)."""
        plant = self.plant
        if self.history is None:
            return plant.view()
        if self._at != plant.t:
            t = plant.t - self.latency
            self._view, self._at = plant.view_of(self.history.pose_at(t), t), plant.t
        return self._view  # type: ignore[return-value]


class TagSensor:
    """The ideal tag detector with Gaussian noise: one measurement per frame in which the whole tag is seen.

    ``rng`` is the measurement-noise stream
    (:attr:`cdprctl.seeds.RunStream.MEASUREMENT_NOISE`); one draw of 8
    numbers per measured frame, always the same count, so runs are
    reproducible.
    """

    def __init__(
        self, plant: SimPlant, robot: Any, noise: NoiseConfig, rng: np.random.Generator, latency_s: float = 0.0
    ):
        self.plant = plant
        self.exposure = Exposure(plant, latency_s)
        self.pinhole = plant.pinhole
        self.half_size = 0.5 * robot.tag.size_m
        self.tag_id = robot.tag.id
        n = noise
        self.sigmas = noise_sigmas(n)
        self.noisy = bool(np.any(self.sigmas > 0.0))
        self.rng = rng
        self._noise: list[list[float]] = []

    @property
    def t(self) -> float:
        """Plant time (when the frame is delivered)."""
        return self.plant.t

    def attach_log(self, log: Any) -> None:
        """Nothing to log (the ideal detector has no images)."""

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
        """A noisy measurement of the frame delivered now (time stamp: its exposure), or None when the
        tag is not fully in view."""
        view = self.exposure.view()
        rows = view.rows
        if not self.pinhole.sees_square(rows, self.half_size):
            return None
        u, v = view.center
        if self.noisy:
            n = self._noise_row()
            x, y, z = rows[0][3], rows[1][3], rows[2][3]
            # meas = N·cTo with N = [Rn, d]: rotation Rn·R, translation Rn·t + d = t + n·z
            (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = se3.rotation_rows_from_theta_u(n[3], n[4], n[5])
            meas = (
                np.array(
                    [
                        a00,
                        a01,
                        a02,
                        x + n[0] * z - (a00 * x + a01 * y + a02 * z),
                        a10,
                        a11,
                        a12,
                        y + n[1] * z - (a10 * x + a11 * y + a12 * z),
                        a20,
                        a21,
                        a22,
                        z + n[2] * z - (a20 * x + a21 * y + a22 * z),
                        0.0,
                        0.0,
                        0.0,
                        1.0,
                    ]
                )
                .reshape(4, 4)
                .dot(view.cTo)
            )
            u, v = u + n[6], v + n[7]
        else:
            meas = view.cTo.copy()
        p = self.pinhole
        centers = np.array([(u - p.cx) / p.fx, (v - p.cy) / p.fy, u, v]).reshape(2, 2)
        return TagMeasurement(view.t, self.tag_id, meas, centers[0], centers[1])
