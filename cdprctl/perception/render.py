"""Synthetic camera images of a tag36h11 AprilTag seen from a known pose, with exact ground truth.

The tag is drawn by :func:`cv2.aruco.generateImageMarker` (``DICT_APRILTAG_36h11``)
and warped into the frame by the plane homography ``K·[r1 r2 t]`` of the
camera pose ``cTo``. Conventions (docs/conventions.md):

- tag frame: ViSP/OpenCV, z out of the tag toward the camera, x to the right
  of the upright tag image, y up; the black square spans ``[-s/2, s/2]²``
  and its corners, in the order ``SOLVEPNP_IPPE_SQUARE`` needs, are
  ``(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)`` (top-left,
  top-right, bottom-right, bottom-left of the upright tag);
- pixels: OpenCV's pixel-centre convention — pixel ``(u, v)`` covers
  ``[u-0.5, u+0.5] × [v-0.5, v+0.5]``, so :func:`project` of a corner is
  exactly where an unbiased detector must find it.

Each pixel is the area average of a supersampled rendering (box filter), so
edges are anti-aliased the way a real sensor integrates light. Only the
tag's bounding box is supersampled, so a small tag in a large frame is cheap.
Distortion is not rendered (the images are of an ideal pinhole camera).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

#: cells of the 36h11 black square: 6×6 data bits plus a 1-cell black border on each side.
TAG_CELLS = 8


def corner_points(size_m: float) -> np.ndarray:
    """The tag's four corners in the tag frame (4×3), in ``SOLVEPNP_IPPE_SQUARE`` order."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3×3 pinhole matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(K: np.ndarray, cTo: np.ndarray, points_o: np.ndarray) -> np.ndarray:
    """Pixel coordinates (n×2, pixel-centre convention) of tag-frame points seen from ``cTo``."""
    p = points_o @ cTo[:3, :3].T + cTo[:3, 3]
    uv = p @ K.T
    return uv[:, :2] / uv[:, 2:3]


@dataclass
class Rendered:
    """One rendered frame and its ground truth."""

    image: np.ndarray  #: uint8 grayscale, height × width
    cTo: np.ndarray  #: true pose of the tag in the camera frame
    corners_px: np.ndarray  #: true corners (4×2) in IPPE_SQUARE order
    center_px: np.ndarray  #: true projection of the tag centre


class TagRenderer:
    """Renders one tag (id, side ``size_m``) into frames of a pinhole camera.

    ``quiet_cells`` is the white border around the black square, in tag cells
    (detectors need at least one); ``background`` the grey level of the floor
    outside it; ``supersample`` the number of sub-pixels per pixel and axis.
    """

    def __init__(
        self,
        *,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        tag_id: int = 0,
        size_m: float = 0.04,
        quiet_cells: float = 2.0,
        background: int = 128,
        supersample: int = 4,
        cell_px: int = 16,
    ):
        if not 0 <= tag_id < 587:
            raise ValueError(f"tag36h11 has ids 0..586, not {tag_id}")
        self.K = camera_matrix(fx, fy, cx, cy)
        self.width, self.height = int(width), int(height)
        self.tag_id, self.size_m = int(tag_id), float(size_m)
        self.background = int(background)
        self.ss = max(1, int(supersample))
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        n = TAG_CELLS * cell_px
        marker = cv2.aruco.generateImageMarker(dictionary, self.tag_id, n, borderBits=1)
        q = int(round(quiet_cells * cell_px))
        self.canvas = cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
        # canvas pixel (i, j) centre ↔ tag-frame point; the black square's outer edges are at
        # canvas coordinates q - 0.5 and q + n - 0.5
        m_per_px = self.size_m / n
        self._canvas_to_tag = np.array(
            [
                [m_per_px, 0.0, (0.5 - q) * m_per_px - 0.5 * self.size_m],
                [0.0, -m_per_px, 0.5 * self.size_m - (0.5 - q) * m_per_px],
                [0.0, 0.0, 1.0],
            ]
        )
        self._canvas_size = self.canvas.shape[1]

    @classmethod
    def for_robot(cls, robot: Any, supersample: int = 4) -> TagRenderer:
        """The renderer of a robot profile's camera (its intrinsics, ideal pinhole) looking at its tag."""
        k, tag = robot.camera.intrinsics, robot.tag
        return cls(
            fx=k.fx,
            fy=k.fy,
            cx=k.cx,
            cy=k.cy,
            width=k.width_px,
            height=k.height_px,
            tag_id=tag.id,
            size_m=tag.size_m,
            supersample=supersample,
        )

    def homography(self, cTo: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        """Homography from canvas pixels to image pixels for the pose ``cTo``."""
        K = self.K if K is None else K
        P = np.column_stack([cTo[:3, 0], cTo[:3, 1], cTo[:3, 3]])
        return K @ P @ self._canvas_to_tag

    def render(
        self, cTo: np.ndarray, *, blur_px: float = 0.0, noise: float = 0.0, rng: np.random.Generator | None = None
    ) -> Rendered:
        """The frame seen from ``cTo``: warped tag, then Gaussian blur (σ px) and noise (σ grey levels).

        Raises ValueError when a corner of the canvas is behind the camera.
        """
        cTo = np.asarray(cTo, dtype=float)
        img: np.ndarray = np.full((self.height, self.width), self.background, np.uint8)
        H = self.homography(cTo)
        c = self._canvas_size - 0.5
        quad = np.array([[-0.5, -0.5, 1.0], [c, -0.5, 1.0], [c, c, 1.0], [-0.5, c, 1.0]]) @ H.T
        if np.any(quad[:, 2] <= 1e-9):
            raise ValueError("the tag is (partly) behind the camera")
        quad = quad[:, :2] / quad[:, 2:3]
        x0 = max(0, int(math.floor(quad[:, 0].min())) - 1)
        y0 = max(0, int(math.floor(quad[:, 1].min())) - 1)
        x1 = min(self.width, int(math.ceil(quad[:, 0].max())) + 2)
        y1 = min(self.height, int(math.ceil(quad[:, 1].max())) + 2)
        if x1 > x0 and y1 > y0:
            s = self.ss
            # sub-pixel (a, b) of the ROI has centre (x0 + (a + 0.5)/s - 0.5, …) in image pixels
            S = np.array([[s, 0.0, s * (0.5 - x0) - 0.5], [0.0, s, s * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]])
            roi = cv2.warpPerspective(
                self.canvas,
                S @ H,
                ((x1 - x0) * s, (y1 - y0) * s),
                flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=self.background,
            )
            if s > 1:
                roi = cv2.resize(roi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
            img[y0:y1, x0:x1] = roi
        if blur_px > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), blur_px)
        if noise > 0.0:
            rng = np.random.default_rng() if rng is None else rng
            noisy = img.astype(np.float32) + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
            img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        corners = project(self.K, cTo, corner_points(self.size_m))
        center = project(self.K, cTo, np.zeros((1, 3)))[0]
        return Rendered(img, cTo.copy(), corners, center)


def look_at_pose(
    distance: float,
    tilt_deg: float = 0.0,
    azimuth_deg: float = 0.0,
    roll_deg: float = 0.0,
    offset_xy: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """A camera pose ``cTo`` at ``distance`` from the tag centre, the optical axis tilted by ``tilt_deg``
    from the tag normal toward ``azimuth_deg``, rotated ``roll_deg`` about the optical axis, and the tag
    centre shifted by ``offset_xy`` (m, camera frame) off the optical axis.
    """
    from scipy.spatial.transform import Rotation

    # camera looking straight down the tag normal, tag upright in the image: cRo = Rx(180°)
    cRo = np.diag([1.0, -1.0, -1.0])
    tilt = Rotation.from_rotvec(
        math.radians(tilt_deg)
        * np.array([math.cos(math.radians(azimuth_deg)), math.sin(math.radians(azimuth_deg)), 0.0])
    )
    roll = Rotation.from_rotvec([0.0, 0.0, math.radians(roll_deg)])
    R = roll.as_matrix() @ tilt.as_matrix() @ cRo
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [offset_xy[0], offset_xy[1], distance]
    return T


def render_chessboard(
    K: np.ndarray,
    cTb: np.ndarray,
    cols: int,
    rows: int,
    square_m: float,
    width: int,
    height: int,
    dist: np.ndarray | None = None,
    supersample: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """A chessboard of ``cols × rows`` inner corners seen from ``cTb``: (image, true inner corners n×2).

    Board frame: origin at the first inner corner, x along a row, z out of
    the board. With ``dist`` the image is distorted by OpenCV's model (by
    remapping an ideal render), and the returned corners are distorted too.
    """
    cell = 32
    nx, ny = cols + 1, rows + 1
    board = np.kron((np.indices((ny, nx)).sum(0) % 2 == 0).astype(np.uint8) * 255, np.ones((cell, cell), np.uint8))
    # black/white so that the first square is black, as OpenCV's pattern
    board = 255 - board
    margin = cell
    board = cv2.copyMakeBorder(board, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    m = square_m / cell
    # board canvas pixel centre (i, j) -> board frame (X, Y): inner corner (0,0) at canvas margin+cell-0.5
    A = np.array([[m, 0.0, (0.5 - margin - cell) * m], [0.0, m, (0.5 - margin - cell) * m], [0.0, 0.0, 1.0]])
    H = K @ np.column_stack([cTb[:3, 0], cTb[:3, 1], cTb[:3, 3]]) @ A
    s = supersample
    S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    big = cv2.warpPerspective(
        board, S @ H, (width * s, height * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=180
    )
    img = cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)
    obj = np.array([[i * square_m, j * square_m, 0.0] for j in range(rows) for i in range(cols)])
    rvec, _ = cv2.Rodrigues(cTb[:3, :3])
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    pts, _ = cv2.projectPoints(obj, rvec, cTb[:3, 3], K, d)
    if dist is not None and np.any(d != 0):
        # distorted pixel p_d shows the ideal pixel at undistort(p_d)
        u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        pd = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        und = cv2.undistortPoints(
            pd, K, d, R=np.eye(3), P=K, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6)
        )
        mx, my = und.reshape(height, width, 2)[..., 0], und.reshape(height, width, 2)[..., 1]
        img = cv2.remap(
            img,
            mx.astype(np.float32),
            my.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=180,
        )
    return img, pts.reshape(-1, 2)
