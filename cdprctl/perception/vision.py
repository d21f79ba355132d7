"""AprilTag (tag36h11) detection and pose: the controller's only view of the world.

Detectors (:data:`DETECTORS`):

- ``aruco-none``, ``aruco-subpix``, ``aruco-contour``, ``aruco-apriltag``:
  OpenCV's :class:`cv2.aruco.ArucoDetector` with ``DICT_APRILTAG_36h11`` and
  that corner refinement;
- ``pupil``: pupil-apriltags, the native AprilTag 3 library (imported only
  when chosen).

Every detector's corners are brought to one convention before the pose:
OpenCV's pixel-centre convention (pixel ``(u, v)`` covers ``[u±0.5]×[v±0.5]``)
and the ``SOLVEPNP_IPPE_SQUARE`` order (docs/conventions.md: top-left, top-right,
bottom-right, bottom-left of the upright tag: ``(-s/2, s/2), (s/2, s/2),
(s/2, -s/2), (-s/2, -s/2)``). The constant offsets in :data:`CORNER_OFFSET_PX`
are what rendered images with exact corners measure for each detector
(``tests/test_vision.py::test_half_pixel_convention_is_measured_and_corrected``
measures them again).

The pose is ``solvePnP`` with ``SOLVEPNP_IPPE_SQUARE`` on the profile's
intrinsics and distortion. IPPE returns two poses (a planar target is
ambiguous under weak perspective); :class:`TagPoseEstimator` keeps the one
closer to the previous frame's pose unless its reprojection error is clearly
worse, else the one with the lower error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..adapter import TagMeasurement

#: Detector option names, in the order the tables list them.
DETECTORS: tuple[str, ...] = ("aruco-none", "aruco-subpix", "aruco-contour", "aruco-apriltag", "pupil")

#: Recommended default (docs/vision.md): the most accurate and within budget;
#: ``aruco-subpix`` is the best OpenCV-only choice.
DEFAULT_DETECTOR = "pupil"

_REFINE = {
    "aruco-none": cv2.aruco.CORNER_REFINE_NONE,
    "aruco-subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "aruco-contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "aruco-apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}

#: Mean corner offset (detected − true, px, per image axis) of each detector on rendered
#: images, subtracted from its corners. AprilTag's own code puts pixel centres at +0.5.
CORNER_OFFSET_PX: dict[str, tuple[float, float]] = {
    "aruco-none": (0.0, 0.0),
    "aruco-subpix": (0.0, 0.0),
    "aruco-contour": (0.0, 0.0),
    "aruco-apriltag": (0.37, 0.37),
    "pupil": (0.5, 0.5),
}

#: A kept pose older than this (s) no longer disambiguates IPPE's two solutions.
PREVIOUS_POSE_MAX_AGE_S = 0.5


def object_points(size_m: float) -> np.ndarray:
    """Corners of the black square in the tag frame (4×3), in ``SOLVEPNP_IPPE_SQUARE`` order."""
    h = 0.5 * size_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def to_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit grayscale view of a grayscale, BGR or BGRA image."""
    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


#: Quad detection on a 2x decimated image (corners are then refined on the full image).
APRILTAG_QUAD_DECIMATE = 2.0
#: Gaussian σ (px) pupil-apriltags smooths with before finding quads: on noisy images it
#: cuts the time 3x (fewer spurious edge segments) and does not cost accuracy.
PUPIL_QUAD_SIGMA = 0.8

_PUPIL_CACHE: dict[int, Any] = {}


def _pupil_detector(module: Any, threads: int) -> Any:
    """One pupil-apriltags Detector per thread count, kept for the process's life.

    pupil-apriltags 1.0.4 can crash in ``Detector.__del__`` when detectors
    are created and destroyed repeatedly, so they are never destroyed.
    """
    if threads not in _PUPIL_CACHE:
        _PUPIL_CACHE[threads] = module.Detector(
            families="tag36h11",
            nthreads=threads,
            quad_decimate=APRILTAG_QUAD_DECIMATE,
            quad_sigma=PUPIL_QUAD_SIGMA,
            refine_edges=1,
        )
    return _PUPIL_CACHE[threads]


@dataclass
class Detection:
    """One tag in one image: its id and four corners (px, pixel-centre convention, IPPE order)."""

    tag_id: int
    corners: np.ndarray


class TagDetector:
    """Finds tag36h11 tags with one of :data:`DETECTORS`, corners in the common convention.

    ``correct_offset=False`` returns the detector's raw corners (used to
    measure :data:`CORNER_OFFSET_PX`).
    """

    def __init__(self, method: str = DEFAULT_DETECTOR, *, correct_offset: bool = True, threads: int = 1):
        if method not in DETECTORS:
            raise ValueError(f"unknown detector '{method}' (one of {', '.join(DETECTORS)})")
        self.method = method
        self.offset = np.array(CORNER_OFFSET_PX[method] if correct_offset else (0.0, 0.0))
        if method == "pupil":
            try:
                import pupil_apriltags
            except ImportError:
                raise ImportError("detector 'pupil' needs pupil-apriltags: pip install pupil-apriltags") from None
            self._pupil = _pupil_detector(pupil_apriltags, threads)
        else:
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = _REFINE[method]
            if method == "aruco-apriltag":
                # OpenCV's default (no decimation) costs 60 ms a frame on noisy 640x480 images
                params.aprilTagQuadDecimate = APRILTAG_QUAD_DECIMATE
            dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
            self._aruco = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(self, image: np.ndarray) -> list[Detection]:
        """Every tag in ``image`` (grayscale or BGR), sorted by id."""
        gray = to_gray(image)
        out: list[Detection] = []
        if self.method == "pupil":
            for d in self._pupil.detect(gray):
                # pupil-apriltags: top-right, top-left, bottom-left, bottom-right of the upright tag (measured)
                c = np.asarray(d.corners, float)[[1, 0, 3, 2]]
                out.append(Detection(int(d.tag_id), c - self.offset))
        else:
            corners, ids, _ = self._aruco.detectMarkers(gray)
            if ids is not None:
                for c, i in zip(corners, ids.ravel()):
                    out.append(Detection(int(i), np.asarray(c, float).reshape(4, 2) - self.offset))
        out.sort(key=lambda d: d.tag_id)
        return out


@dataclass
class Observation:
    """A tag measurement with what produced it: corners, reprojection error, the other solution's error."""

    measurement: TagMeasurement
    corners_px: np.ndarray
    reprojection_error_px: float
    alternative_error_px: float = math.nan


@dataclass
class _Previous:
    t: float
    R: np.ndarray


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (float(np.trace(Ra.T @ Rb)) - 1.0) * 0.5
    return math.acos(max(-1.0, min(1.0, c)))


@dataclass
class TagPoseEstimator:
    """Tag pose in the camera frame from images: detection, IPPE_SQUARE pose, ambiguity resolution.

    ``K`` is the 3×3 camera matrix, ``dist`` OpenCV's distortion coefficients
    (empty for none), ``size_m`` the black square's side. ``tag_id`` None
    means any tag (the lowest id seen).
    """

    K: np.ndarray
    dist: np.ndarray
    size_m: float
    tag_id: int | None = None
    detector: TagDetector = field(default_factory=TagDetector)
    _previous: dict[int, _Previous] = field(default_factory=dict, repr=False)

    @classmethod
    def from_intrinsics(
        cls, intrinsics: Any, size_m: float, tag_id: int | None = None, detector: str | TagDetector = DEFAULT_DETECTOR
    ) -> TagPoseEstimator:
        """Build from a profile's ``camera.intrinsics`` (fx fy cx cy distortion)."""
        K = np.array([[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]])
        det = detector if isinstance(detector, TagDetector) else TagDetector(detector)
        return cls(K, np.asarray(intrinsics.distortion or [], float), float(size_m), tag_id, det)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, float)
        self.dist = np.asarray(self.dist, float).ravel()
        self._has_dist = bool(self.dist.size and np.any(self.dist != 0.0))
        self._obj = object_points(self.size_m)

    def reset(self) -> None:
        """Forget the previous poses (a new sequence starts)."""
        self._previous.clear()

    def observe_all(self, image: np.ndarray, t: float = 0.0) -> list[Observation]:
        """An observation of every tag in the image (of ``tag_id`` only when it is set), sorted by id."""
        out = []
        for det in self.detector.detect(image):
            if self.tag_id is not None and det.tag_id != self.tag_id:
                continue
            obs = self.pose(det, t)
            if obs is not None:
                out.append(obs)
        return out

    def observe(self, image: np.ndarray, t: float = 0.0) -> Observation | None:
        """The observation of the servoed tag (``tag_id``, else the lowest id seen), or None."""
        for det in self.detector.detect(image):
            if self.tag_id is None or det.tag_id == self.tag_id:
                return self.pose(det, t)
        return None

    def pose(self, det: Detection, t: float = 0.0) -> Observation | None:
        """Pose of one detection; keeps it as the previous pose of its id."""
        img_pts = det.corners.reshape(4, 1, 2)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            self._obj, img_pts, self.K, self.dist if self._has_dist else None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if n == 0:
            return None
        sols = []
        for r, tv, e in zip(rvecs, tvecs, np.asarray(errs).ravel()):
            R, _ = cv2.Rodrigues(r)
            sols.append((R, np.asarray(tv, float).ravel(), float(e)))
        order = sorted(range(len(sols)), key=lambda i: sols[i][2])
        best = order[0]
        prev = self._previous.get(det.tag_id)
        if prev is not None and len(sols) > 1 and t - prev.t <= PREVIOUS_POSE_MAX_AGE_S:
            closest = min(range(len(sols)), key=lambda i: _angle(sols[i][0], prev.R))
            e_best, e_c = sols[best][2], sols[closest][2]
            # continuity wins while both explain the corners about equally well
            if closest != best and e_c <= max(3.0 * e_best, e_best + 0.5):
                best = closest
        R, tvec, err = sols[best]
        alt = [s[2] for i, s in enumerate(sols) if i != best]
        self._previous[det.tag_id] = _Previous(t, R)
        cTo = np.eye(4)
        cTo[:3, :3], cTo[:3, 3] = R, tvec
        center_xy = self._center_normalized(det.corners)
        center_px = np.array([self.K[0, 0] * center_xy[0] + self.K[0, 2], self.K[1, 1] * center_xy[1] + self.K[1, 2]])
        m = TagMeasurement(t=t, tag_id=det.tag_id, cTo=cTo, center_xy=center_xy, center_px=center_px)
        return Observation(m, det.corners, err, alt[0] if alt else math.nan)

    def _center_normalized(self, corners: np.ndarray) -> np.ndarray:
        """Tag centre as the intersection of the diagonals of the undistorted corners (normalized)."""
        if self._has_dist:
            p = cv2.undistortPoints(corners.reshape(4, 1, 2), self.K, self.dist).reshape(4, 2)
        else:
            p = (corners - self.K[[0, 1], [2, 2]]) / self.K[[0, 1], [0, 1]]
        h = np.hstack([p, np.ones((4, 1))])
        c = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
        return c[:2] / c[2]


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """``"fx,fy,cx,cy"`` → four floats; ValueError with the reason otherwise."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4:
        raise ValueError(f"expected fx,fy,cx,cy (4 numbers), got {len(parts)}")
    vals = tuple(float(p) for p in parts)
    if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise ValueError("fx and fy must be positive and all values finite")
    return vals  # type: ignore[return-value]
