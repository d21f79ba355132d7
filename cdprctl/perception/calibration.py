"""Camera calibration from chessboard or ChArUco images: intrinsics, distortion, reprojection error.

Board specs: ``chessboard:COLSxROWS:SQUARE`` (inner corners, square side
in m), ``charuco:COLSxROWS:SQUARE:MARKER[:DICT]`` (squares, square and marker
sides in m, an OpenCV ArUco dictionary name, default ``DICT_4X4_50``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass(frozen=True)
class Board:
    """A calibration target."""

    kind: str  #: "chessboard" or "charuco"
    cols: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_4X4_50"

    def object_points(self) -> np.ndarray:
        """Chessboard inner corners in the board frame (row by row), z = 0."""
        return np.array(
            [[i * self.square_m, j * self.square_m, 0.0] for j in range(self.rows) for i in range(self.cols)],
            np.float32,
        )

    def charuco(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV ChArUco board."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, d)


def parse_board(spec: str) -> Board:
    """Parse a board spec (see the module doc); ValueError says what is wrong."""
    parts = spec.split(":")
    kind = parts[0].lower()

    def size(text: str) -> tuple[int, int]:
        m = re.fullmatch(r"(\d+)[xX](\d+)", text)
        if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
            raise ValueError(f"'{text}' is not COLSxROWS (e.g. 9x6)")
        return int(m.group(1)), int(m.group(2))

    def length(text: str, what: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"{what} '{text}' is not a number") from None
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{what} must be positive")
        return v

    if kind == "chessboard" and len(parts) == 3:
        c, r = size(parts[1])
        return Board("chessboard", c, r, length(parts[2], "square size"))
    if kind == "charuco" and len(parts) in (4, 5):
        c, r = size(parts[1])
        sq, mk = length(parts[2], "square size"), length(parts[3], "marker size")
        if mk >= sq:
            raise ValueError("the marker must be smaller than the square")
        dictionary = parts[4] if len(parts) == 5 else "DICT_4X4_50"
        if not hasattr(cv2.aruco, dictionary):
            raise ValueError(f"unknown ArUco dictionary '{dictionary}'")
        return Board("charuco", c, r, sq, mk, dictionary)
    raise ValueError("expected chessboard:COLSxROWS:SQUARE or charuco:COLSxROWS:SQUARE:MARKER[:DICT]")


@dataclass
class Calibration:
    """The result: image size, camera matrix, distortion (k1 k2 p1 p2 k3), RMS reprojection error (px)."""

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    used: list[str] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    per_view_px: list[float] = field(default_factory=list)

    def profile_section(self) -> dict[str, Any]:
        """The ``camera.intrinsics`` section of a robot profile."""
        return {
            "camera": {
                "intrinsics": {
                    "width_px": self.width,
                    "height_px": self.height,
                    "fx": float(self.K[0, 0]),
                    "fy": float(self.K[1, 1]),
                    "cx": float(self.K[0, 2]),
                    "cy": float(self.K[1, 2]),
                    "distortion": [float(v) for v in self.dist.ravel()[:5]],
                }
            }
        }


def expand_images(paths: Sequence[str | Path]) -> list[Path]:
    """Files as given, folders as their image files (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        else:
            out.append(p)
    return out


def find_points(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    """Board points seen in one image: (object points n×3, image points n×2), or None."""
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCorners(
            gray, (board.cols, board.rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            return None
        corners = cv2.cornerSubPix(
            gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        )
        return board.object_points(), corners.reshape(-1, 2)
    detector = cv2.aruco.CharucoDetector(board.charuco())
    ch_corners, ch_ids, _, _ = detector.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    obj, img = board.charuco().matchImagePoints(ch_corners, ch_ids)  # type: ignore[call-overload]
    return obj.reshape(-1, 3), img.reshape(-1, 2)


def calibrate(paths: Sequence[str | Path], board: Board) -> Calibration:
    """Calibrate from image files; ValueError when files do not load or too few views show the board."""
    obj_pts, img_pts, used, rejected = [], [], [], []
    size: tuple[int, int] | None = None
    for p in expand_images(paths):
        gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise ValueError(f"{p}: not an image file OpenCV can read")
        if size is None:
            size = (gray.shape[1], gray.shape[0])
        elif size != (gray.shape[1], gray.shape[0]):
            raise ValueError(f"{p}: {gray.shape[1]}x{gray.shape[0]} while the first image is {size[0]}x{size[1]}")
        found = find_points(gray, board)
        if found is None:
            rejected.append(str(p))
            continue
        obj_pts.append(found[0].astype(np.float32))
        img_pts.append(found[1].astype(np.float32))
        used.append(str(p))
    if size is None:
        raise ValueError("no images given")
    if len(used) < 3:
        raise ValueError(f"the board was found in {len(used)} of {len(used) + len(rejected)} images; need at least 3")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    per_view = []
    for o, i, r, t in zip(obj_pts, img_pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1)))))
    return Calibration(size[0], size[1], K, dist.ravel(), float(rms), used, rejected, per_view)
