"""The simulated sensor that renders the tag from the true pose, so the real detector runs in the loop.

Each :meth:`RenderedSensor.measure` renders the tag seen from the true
``cTo`` of the frame's exposure (:class:`~.sensor.Exposure`) with the
profile's intrinsics (:mod:`cdprctl.perception.render`), adds the configured blur and
noise, and runs :class:`cdprctl.perception.vision.TagPoseEstimator` on the image — the
same code a real camera goes through. The sim config's camera faults apply
to these measurements as to the ideal ones (:class:`~.camera.SimCamera`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cdprctl.adapter import TagMeasurement
from cdprctl.perception import render, vision
from cdprctl.runlog.imagelog import CameraImageLog

from .config import RenderConfig
from .plant import SimPlant
from .sensor import Exposure


class RenderedSensor:
    """Rendered images of the tag from the true pose, measured by the real detector.

    ``rng`` is the image-noise stream (:attr:`cdprctl.seeds.RunStream.IMAGE_NOISE`).
    """

    def __init__(
        self, plant: SimPlant, cfg: RenderConfig, robot: Any, rng: np.random.Generator, latency_s: float = 0.0
    ):
        self.plant = plant
        self.exposure = Exposure(plant, latency_s)
        self.cfg = cfg
        self.rng = rng
        tag = robot.tag
        self.renderer = render.TagRenderer.for_robot(robot, supersample=cfg.supersample)
        # the rendered camera is an ideal pinhole: the estimator must not undistort
        self.estimator = vision.TagPoseEstimator(
            self.renderer.K, np.zeros(0), tag.size_m, tag.id, vision.TagDetector(cfg.detector)
        )
        self.images: CameraImageLog | None = None

    @property
    def t(self) -> float:
        """Plant time (when the frame is delivered)."""
        return self.plant.t

    def attach_log(self, log: Any) -> None:
        """Log the rendered images at the configured rate (at the times they are delivered)."""
        self.images = CameraImageLog(log, self.cfg.image_log_rate_hz)

    def measure(self) -> TagMeasurement | None:
        """Render the frame delivered now and measure it with the real detector (time stamp: its exposure)."""
        view = self.exposure.view()
        try:
            frame = self.renderer.render(view.cTo, blur_px=self.cfg.blur_px, noise=self.cfg.noise, rng=self.rng)
        except ValueError:  # the tag is behind the camera
            return None
        obs = self.estimator.observe(frame.image, view.t)
        if self.images is not None:
            self.images.write(self.plant.t, frame.image, [obs] if obs is not None else [])
        return None if obs is None else obs.measurement
