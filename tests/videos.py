"""Test videos: the tag rendered at given poses, written as a 640×480 MJPG .avi with cv2.VideoWriter."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from cdprctl.perception import render


def write_tag_video(path: Path, poses: Iterable[np.ndarray], fps: float = 20.0) -> Path:
    """Render tag 0 (4 cm, f = 600 px) at each camera-to-tag pose and write the frames to ``path``."""
    r = render.TagRenderer(fx=600, fy=600, cx=319.5, cy=239.5, width=640, height=480, tag_id=0, size_m=0.04)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (640, 480))
    assert w.isOpened()
    for cTo in poses:
        w.write(cv2.cvtColor(r.render(cTo).image, cv2.COLOR_GRAY2BGR))
    w.release()
    return path
