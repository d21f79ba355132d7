"""Camera images in the run log: ``/camera/image`` (``foxglove.CompressedImage``, JPEG) and
``/camera/annotations`` (``foxglove.ImageAnnotations``: tag outline, centre and id).

:class:`CameraImageLog` is written from a camera's ``_measure()``, i.e. from the
control-loop thread (:class:`~cdprctl.runlog.RunLog` is not thread-safe).
Images are throttled to ``rate_hz``; annotations go with every logged image.
A camera that detects on a thread of its own builds the messages there
(:meth:`CameraImageLog.prepare`: the JPEG encoding) and the loop only writes
them (:meth:`CameraImageLog.write_prepared`).
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from .schemas import COMPRESSED_IMAGE_SCHEMA, IMAGE_ANNOTATIONS_SCHEMA

__all__ = [
    "ANNOTATIONS_TOPIC",
    "COMPRESSED_IMAGE_SCHEMA",
    "FRAME_ID",
    "IMAGE_ANNOTATIONS_SCHEMA",
    "IMAGE_TOPIC",
    "CameraImageLog",
    "encode_jpeg",
]

IMAGE_TOPIC = "/camera/image"
ANNOTATIONS_TOPIC = "/camera/annotations"
FRAME_ID = "camera"

_LINE_LOOP, _POINTS = 2, 1
_GREEN = {"r": 0.0, "g": 1.0, "b": 0.0, "a": 1.0}
_RED = {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}
_CLEAR = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}


def encode_jpeg(image: np.ndarray, quality: int = 80) -> bytes:
    """JPEG bytes of a grayscale or BGR image."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


class CameraImageLog:
    """Registers the two camera topics on a run log and writes throttled images with their annotations.

    ``rate_hz`` 0 disables image logging (nothing is registered).
    """

    def __init__(self, log: Any, rate_hz: float, quality: int = 80):
        self.log = log
        self.rate_hz = float(rate_hz)
        self.quality = int(quality)
        self._next_t = -math.inf
        self._epoch_ns = int(getattr(log, "epoch_ns", 0))
        self.enabled = self.rate_hz > 0 and log is not None
        if self.enabled:
            log.add_channel(IMAGE_TOPIC, "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA)
            log.add_channel(ANNOTATIONS_TOPIC, "foxglove.ImageAnnotations", IMAGE_ANNOTATIONS_SCHEMA)

    def due(self, t: float) -> bool:
        """True when an image at ``t`` should be logged."""
        return self.enabled and t >= self._next_t - 1e-9

    def write(self, t: float, image: np.ndarray, observations: Sequence[Any]) -> None:
        """Log ``image`` and the outlines/centres of ``observations`` (:class:`~cdprctl.perception.vision.Observation`) if due."""
        self.write_prepared(self.prepare(t, image, observations))

    def write_prepared(self, messages: Sequence[tuple[str, float, dict[str, Any]]]) -> None:
        """Write what :meth:`prepare` built (the log's thread)."""
        for topic, t, msg in messages:
            self.log.write(topic, t, msg)

    def prepare(
        self, t: float, image: np.ndarray, observations: Sequence[Any]
    ) -> list[tuple[str, float, dict[str, Any]]]:
        """The image and annotation messages ``(topic, t, message)`` at ``t`` if an image is due, else none.

        Encodes the JPEG; touches no log (any thread, one at a time).
        """
        if not self.due(t):
            return []
        self._next_t = t + 1.0 / self.rate_hz
        ns = self._epoch_ns + round(t * 1e9)
        stamp = {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}
        out: list[tuple[str, float, dict[str, Any]]] = []
        out.append(
            (
                IMAGE_TOPIC,
                t,
                {
                    "timestamp": stamp,
                    "frame_id": FRAME_ID,
                    "format": "jpeg",
                    "data": base64.b64encode(encode_jpeg(image, self.quality)).decode("ascii"),
                },
            )
        )
        points, texts = [], []
        for o in observations:
            c = o.corners_px
            points.append(
                {
                    "timestamp": stamp,
                    "type": _LINE_LOOP,
                    "thickness": 2.0,
                    "points": [{"x": float(x), "y": float(y)} for x, y in c],
                    "outline_color": _GREEN,
                    "outline_colors": [],
                    "fill_color": _CLEAR,
                }
            )
            u, v = (float(a) for a in o.measurement.center_px)
            points.append(
                {
                    "timestamp": stamp,
                    "type": _POINTS,
                    "thickness": 6.0,
                    "points": [{"x": u, "y": v}],
                    "outline_color": _RED,
                    "outline_colors": [],
                    "fill_color": _RED,
                }
            )
            texts.append(
                {
                    "timestamp": stamp,
                    "position": {"x": u + 6.0, "y": v - 6.0},
                    "text": f"id {o.measurement.tag_id}  reproj {o.reprojection_error_px:.2f} px",
                    "font_size": 12.0,
                    "text_color": _GREEN,
                    "background_color": _CLEAR,
                }
            )
        out.append((ANNOTATIONS_TOPIC, t, {"circles": [], "points": points, "texts": texts}))
        return out
