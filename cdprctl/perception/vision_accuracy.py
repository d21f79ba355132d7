"""Accuracy of the tag pipeline against ground truth on rendered frames (tests, benchmark, docs/vision.md).

A *scene* is a list of rendered frames with known poses: distances, tilts
of the optical axis from the tag normal, rolls, off-axis offsets, blur and
noise all drawn from a seeded generator, so every detector sees the same
frames. :func:`evaluate` runs one detector + IPPE pose on them and returns
the error statistics.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from . import render, vision


@dataclass
class Frame:
    """One rendered frame with its true pose and corners."""

    image: np.ndarray
    cTo: np.ndarray
    corners_px: np.ndarray
    distance_m: float


def scene(
    n: int,
    *,
    seed: int = 0,
    distance_m: tuple[float, float] = (0.09, 0.6),
    tilt_max_deg: float = 40.0,
    blur_px: tuple[float, float] = (0.0, 1.2),
    noise: tuple[float, float] = (0.0, 4.0),
    width: int = 640,
    height: int = 480,
    fx: float = 600.0,
    size_m: float = 0.04,
    tag_id: int = 0,
    supersample: int = 4,
) -> list[Frame]:
    """``n`` frames with the tag fully in view, poses and image degradations drawn uniformly."""
    rng = np.random.default_rng(seed)
    r = render.TagRenderer(
        fx=fx,
        fy=fx,
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        width=width,
        height=height,
        tag_id=tag_id,
        size_m=size_m,
        supersample=supersample,
    )
    frames: list[Frame] = []
    while len(frames) < n:
        d = float(rng.uniform(*distance_m))
        # keep the whole tag (and its quiet zone) inside the frame: offset within the visible half-width
        half_fov = 0.5 * min(width, height) / fx * d
        lim = max(0.0, half_fov - 0.9 * size_m)
        T = render.look_at_pose(
            d,
            rng.uniform(0.0, tilt_max_deg),
            rng.uniform(0.0, 360.0),
            rng.uniform(-180.0, 180.0),
            offset_xy=(rng.uniform(-lim, lim) * 0.7, rng.uniform(-lim, lim) * 0.7),
        )
        R = r.render(T, blur_px=float(rng.uniform(*blur_px)), noise=float(rng.uniform(*noise)), rng=rng)
        c = R.corners_px
        if c.min() < 2 or c[:, 0].max() > width - 3 or c[:, 1].max() > height - 3:
            continue
        frames.append(Frame(R.image, R.cTo, c, d))
    return frames


@dataclass
class Stats:
    """Error statistics of one detector on one scene."""

    detector: str
    frames: int
    detected: int
    t_err_mm: np.ndarray  #: per detected frame, |t - t_true|
    r_err_deg: np.ndarray  #: per detected frame, angle of R_trueᵀ·R
    corner_err_px: np.ndarray  #: per detected frame, mean corner distance
    ms_per_frame: float

    def row(self) -> dict[str, float]:
        """Summary numbers: detection rate, median / p95 / max of each error."""

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else math.nan

        return {
            "detected": self.detected / max(1, self.frames),
            "t_med_mm": q(self.t_err_mm, 50),
            "t_p95_mm": q(self.t_err_mm, 95),
            "t_max_mm": q(self.t_err_mm, 100),
            "r_med_deg": q(self.r_err_deg, 50),
            "r_p95_deg": q(self.r_err_deg, 95),
            "r_max_deg": q(self.r_err_deg, 100),
            "corner_med_px": q(self.corner_err_px, 50),
            "ms": self.ms_per_frame,
        }


def evaluate(
    detector: str,
    frames: list[Frame],
    *,
    fx: float = 600.0,
    size_m: float = 0.04,
    tag_id: int = 0,
    correct_offset: bool = True,
) -> Stats:
    """Detection + pose of every frame (each on its own: no previous-frame disambiguation)."""
    if not frames:
        raise ValueError("no frames")
    h, w = frames[0].image.shape[:2]
    K = render.camera_matrix(fx, fx, (w - 1) / 2, (h - 1) / 2)
    est = vision.TagPoseEstimator(
        K, np.zeros(0), size_m, tag_id, vision.TagDetector(detector, correct_offset=correct_offset)
    )
    te, re, ce = [], [], []
    elapsed = 0.0
    for f in frames:
        est.reset()
        t0 = time.perf_counter()
        obs = est.observe(f.image)
        elapsed += time.perf_counter() - t0
        if obs is None:
            continue
        T = obs.measurement.cTo
        te.append(1e3 * float(np.linalg.norm(T[:3, 3] - f.cTo[:3, 3])))
        c = (float(np.trace(f.cTo[:3, :3].T @ T[:3, :3])) - 1.0) * 0.5
        re.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
        ce.append(float(np.linalg.norm(obs.corners_px - f.corners_px, axis=1).mean()))
    return Stats(detector, len(frames), len(te), np.array(te), np.array(re), np.array(ce), 1e3 * elapsed / len(frames))
