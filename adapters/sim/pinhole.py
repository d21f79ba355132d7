"""The ideal pinhole camera of the simulated robot: projection of the tag centre and visibility of its corners."""

from __future__ import annotations

import math


class Pinhole:
    """Intrinsics ``fx, fy, cx, cy`` and the image size of an undistorted camera (OpenCV pixel-centre convention)."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int):
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy
        self.width, self.height = width, height

    @classmethod
    def of(cls, intrinsics: object) -> Pinhole:
        """From a robot profile's ``camera.intrinsics``."""
        k = intrinsics
        return cls(k.fx, k.fy, k.cx, k.cy, k.width_px, k.height_px)  # type: ignore[attr-defined]

    def project(self, x: float, y: float, z: float) -> tuple[float, float]:
        """Pixel of the camera-frame point ``(x, y, z)``: mirrored behind the camera (z < 0), at infinity at z = 0."""
        if z != 0.0:
            return self.fx * x / z + self.cx, self.fy * y / z + self.cy
        return self.fx * x * math.inf + self.cx, self.fy * y * math.inf + self.cy

    def sees_square(self, cTo_rows: list[list[float]], half_size: float) -> bool:
        """True when all four corners ``(±h, ±h, 0)`` of the tag at ``cTo`` (as ``cTo.tolist()``) are
        in front of the camera and inside the image."""
        (r00, r01, _, t0), (r10, r11, _, t1), (r20, r21, _, t2), _ = cTo_rows
        h = half_size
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
