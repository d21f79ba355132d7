"""The simulated camera that renders the tag from the true pose, so the real detector runs in the loop.

Each :meth:`RenderCamera._measure` renders the tag seen from the plant's true
``cTo`` with the profile's intrinsics (:mod:`cdprctl.render`), adds the
configured blur and noise, and runs :class:`cdprctl.vision.TagPoseEstimator`
on the image — the same code a real camera goes through.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cdprctl import render, vision
from cdprctl.adapter import TagMeasurement
from cdprctl.imagelog import CameraImageLog

from .backend import SimCamera
from .config import RenderConfig


class _RenderedView:
    """The plant as :class:`SimCamera` sees it, with ``measure()`` replaced by render + detect."""

    def __init__(self, plant: Any, camera: RenderCamera):
        self._plant = plant
        self._camera = camera

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    def measure(self) -> TagMeasurement | None:
        return self._camera.render_and_detect()


class RenderCamera(SimCamera):
    """Rendered images of the tag from the true pose, measured by the real detector.

    The sim config's camera faults (tag loss, outliers, frozen camera) apply
    to these measurements as to the ideal ones.
    """

    def __init__(self, plant: Any, cfg: RenderConfig, intrinsics: Any, rng: np.random.Generator,
                 faults: list | None = None):
        super().__init__(_RenderedView(plant, self), faults)
        self.true_plant = plant
        self.cfg = cfg
        self.rng = rng
        self.renderer = render.TagRenderer(fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
                                           width=intrinsics.width_px, height=intrinsics.height_px,
                                           tag_id=plant.tag_id, size_m=2.0 * plant.half_size,
                                           supersample=cfg.supersample)
        # the rendered camera is an ideal pinhole: the estimator must not undistort
        self.estimator = vision.TagPoseEstimator(self.renderer.K, np.zeros(0), 2.0 * plant.half_size, plant.tag_id,
                                                 vision.TagDetector(cfg.detector))
        self.images: CameraImageLog | None = None

    def attach_log(self, log: Any) -> None:
        """Log the rendered images at the configured rate."""
        self.images = CameraImageLog(log, self.cfg.image_log_rate_hz)

    def render_and_detect(self) -> TagMeasurement | None:
        """Render the tag from the true pose now and measure it with the real detector."""
        plant = self.true_plant
        try:
            frame = self.renderer.render(plant.true_cTo(), blur_px=self.cfg.blur_px, noise=self.cfg.noise,
                                         rng=self.rng)
        except ValueError:  # the tag is behind the camera
            return None
        obs = self.estimator.observe(frame.image, plant.t)
        if self.images is not None:
            self.images.write(plant.t, frame.image, [obs] if obs is not None else [])
        return None if obs is None else obs.measurement
