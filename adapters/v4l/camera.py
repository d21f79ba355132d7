"""The V4L camera: capture with a newest-frame reader thread, tag detection and pose on a thread of their own.

``cv2.VideoCapture`` with ``CAP_V4L2`` opens ``/dev/videoN`` and
``/dev/v4l/by-id/…``; any other path goes to OpenCV's default backends
(video files, ``img_%04d.png`` sequences), for offline runs and tests.

A background thread reads frames as they come and keeps only the newest,
with its arrival time (``time.monotonic``) and a sequence number. A second
one (:class:`Measurer`) runs the detector on the newest frame whenever it is
free, encodes the logged images (JPEG, at the configured rate), and keeps
the latest measurement. :meth:`V4LCamera._measure` (the control-loop thread)
only takes that measurement, refuses it when its frame is older than
``stale_after_s``, and writes the image messages built since its last call:
the detection (up to about 11 ms) and the encoding (up to 5 ms) no longer
take the loop's period.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cdprctl.adapter import Camera, TagMeasurement, WallClock
from cdprctl.errors import AdapterError
from cdprctl.perception import vision
from cdprctl.runlog.imagelog import CameraImageLog

from .config import V4LConfig

#: ``open_capture`` calls this to build the capture object (tests swap in a fake driver).
CaptureFactory = Callable[[Any, int], Any]


def _default_factory(source: Any, api: int) -> Any:
    return cv2.VideoCapture(source, api)


capture_factory: CaptureFactory = _default_factory


def is_device(source: str) -> bool:
    """True for a V4L2 device: an index, ``/dev/video*`` or ``/dev/v4l/…``."""
    return source.isdigit() or source.startswith("/dev/")


def fourcc_str(code: float) -> str:
    """The four characters of a ``CAP_PROP_FOURCC`` value."""
    c = int(code)
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4))


def open_capture(
    source: str,
    *,
    fourcc: str | None = None,
    width: int | None = None,
    height: int | None = None,
    fps: float | None = None,
) -> tuple[Any, bool]:
    """Open ``source`` and apply the requested format; returns ``(capture, is_device)``.

    Raises :class:`AdapterError` for a missing device or file, a source
    OpenCV cannot open or read, and a driver that does not deliver the
    requested FOURCC, size or frame rate (read back after setting).
    """
    device = is_device(source)
    # an index N opens /dev/videoN through V4L2: name that node in the messages
    node = f"/dev/video{source}" if source.isdigit() and sys.platform.startswith("linux") else source
    if device:
        if node.startswith("/dev/") and not os.path.exists(node):
            name = source if node == source else f"{source} ({node})"
            raise AdapterError(
                f"camera device {name} does not exist (is the camera plugged in? see 'v4l2-ctl --list-devices')"
            )
        cap = capture_factory(int(source) if source.isdigit() else source, cv2.CAP_V4L2)
    else:
        if "%" not in source and not Path(source).is_file():
            raise AdapterError(f"{source}: no such file")
        cap = capture_factory(source, cv2.CAP_ANY)
    if not cap.isOpened():
        cap.release()
        if not device:
            why = "not a video OpenCV can decode"
        elif node.startswith("/dev/") and not os.access(node, os.R_OK | os.W_OK):
            why = f"no read/write permission on {node}: is your user in its group, e.g. 'video'?"
        else:
            why = "the device exists but does not open: in use by another program, or not a capture device"
        raise AdapterError(f"{source}: cannot be opened as a camera or video ({why})")
    if device:
        # FOURCC first: the sizes a driver accepts depend on the format
        if fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if fps:
            cap.set(cv2.CAP_PROP_FPS, fps)
    problems = []
    if device and fourcc and fourcc_str(cap.get(cv2.CAP_PROP_FOURCC)) != fourcc:
        problems.append(f"format {fourcc_str(cap.get(cv2.CAP_PROP_FOURCC))!r} instead of {fourcc!r}")
    got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if (width and got_w != width) or (height and got_h != height):
        problems.append(f"size {got_w}x{got_h} instead of {width or got_w}x{height or got_h}")
    got_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    if device and fps and abs(got_fps - fps) > 0.01 * fps:
        problems.append(f"{got_fps:g} fps instead of {fps:g}")
    if problems:
        cap.release()
        raise AdapterError(f"{source}: the driver does not deliver what was requested: " + "; ".join(problems))
    return cap, device


@dataclass
class Frame:
    """A captured frame: image, arrival time (``time.monotonic`` s) and sequence number (1, 2, …)."""

    image: np.ndarray
    t: float
    seq: int


class FrameReader:
    """Background thread that reads ``capture`` and keeps only the newest frame.

    Files are paced at ``pace_fps`` (0: as fast as they decode). ``error``
    holds why reading stopped (end of file, read failures).
    """

    MAX_FAILURES = 20

    def __init__(self, capture: Any, *, pace_fps: float = 0.0, name: str = "camera"):
        self.capture = capture
        self.pace = 1.0 / pace_fps if pace_fps > 0 else 0.0
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._frame: Frame | None = None
        self._stop = threading.Event()
        self.error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"cdprctl-{name}-reader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        failures, seq = 0, 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            ok, img = self.capture.read()
            now = time.monotonic()
            if not ok or img is None:
                failures += 1
                if self.pace or failures >= self.MAX_FAILURES:
                    with self._cond:
                        self.error = "end of stream" if self.pace else f"{failures} consecutive read failures"
                        self._cond.notify_all()
                    return
                time.sleep(0.005)
                continue
            failures = 0
            seq += 1
            with self._cond:
                self._frame = Frame(img, now, seq)
                self._cond.notify_all()
            if self.pace:
                next_t = max(next_t + self.pace, now - self.pace)
                self._stop.wait(max(0.0, next_t - time.monotonic()))

    def newest(self) -> Frame | None:
        """The newest frame, or None before the first."""
        with self._lock:
            return self._frame

    def wait_newer(self, seq: int, timeout: float) -> Frame | None:
        """The newest frame if newer than ``seq``, waiting up to ``timeout`` s for one; else None."""
        with self._cond:
            self._cond.wait_for(lambda: (self._frame is not None and self._frame.seq > seq) or self.error, timeout)
            frame = self._frame
        return frame if frame is not None and frame.seq > seq else None

    def wait_first(self, timeout: float) -> Frame | None:
        """Wait up to ``timeout`` s for the first frame."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None or self.error is not None, timeout)
            return self._frame

    def close(self) -> None:
        """Stop the thread (the capture is released by its owner)."""
        self._stop.set()
        self._thread.join(timeout=2.0)


@dataclass
class Measured:
    """The measurement of one frame: its sequence number and arrival time, and the tag (None: not seen)."""

    seq: int
    t: float
    measurement: TagMeasurement | None


class Measurer:
    """Background thread that detects the tag in the reader's newest frame and keeps the latest result.

    :param observe: ``observe(image, t)`` → an observation with ``.measurement`` or None (the detector).
    :param t0: the ``time.monotonic`` value of run time 0.

    :meth:`log_images` starts preparing the logged images; results from before it are dropped (the newest
    frame is measured again), so that every result returned afterwards has its image.

    A failure of the detector ends the thread; :meth:`latest` raises it on the caller's thread.
    """

    def __init__(self, reader: FrameReader, observe: Callable[[np.ndarray, float], Any], t0: float) -> None:
        self.reader = reader
        self._observe = observe
        self.t0 = t0
        self.images: CameraImageLog | None = None
        self._generation = 0  # bumped by log_images: a result of an older one is dropped
        self._latest: Measured | None = None
        self._log: collections.deque[tuple[str, float, dict[str, Any]]] = collections.deque()
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cdprctl-camera-detector", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        reader, last, generation = self.reader, 0, 0
        try:
            while not self._stop.is_set():
                if generation != self._generation:
                    generation, last = self._generation, 0
                frame = reader.wait_newer(last, 0.1)
                if frame is None:
                    if reader.error is not None:
                        return  # no frame will come: the latest result ages into staleness
                    continue
                last = frame.seq
                t = frame.t - self.t0
                obs = self._observe(frame.image, t)
                images = self.images
                if images is not None:  # before the result: the loop writes an image no later than its measurement
                    self._log.extend(images.prepare(max(0.0, t), frame.image, [obs] if obs is not None else []))
                if generation == self._generation:
                    self._latest = Measured(frame.seq, frame.t, None if obs is None else obs.measurement)
        except BaseException as exc:  # handed to the loop by latest()
            self._error = exc

    def log_images(self, images: CameraImageLog) -> None:
        """Prepare the logged images in ``images`` from now on (the results so far are dropped)."""
        self.images = images
        self._generation += 1
        self._latest = None

    def latest(self) -> Measured | None:
        """The latest result (None before the first); raises the detector's failure if it had one."""
        if self._error is not None:
            raise self._error
        return self._latest

    def take_log(self) -> list[tuple[str, float, dict[str, Any]]]:
        """The image messages prepared since the last call, oldest first (for the log's thread to write)."""
        out, pop = [], self._log.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def close(self) -> None:
        """Stop the thread."""
        self._stop.set()
        self._thread.join(timeout=2.0)


class V4LCamera(Camera):
    """Tag measurements from a V4L2 camera or a video, the detector running on the newest frame.

    ``intrinsics`` is a profile's ``camera.intrinsics``; ``tag`` its ``tag``
    (id and size). Counters: ``stale`` (measurements refused because the
    newest frame was too old), ``repeated`` (no new frame since the last
    measurement: the last result is returned again).
    """

    def __init__(self, cfg: V4LConfig, intrinsics: Any, tag: Any):
        self.cfg = cfg
        width = cfg.width or intrinsics.width_px
        height = cfg.height or intrinsics.height_px
        self.capture, self.is_device = open_capture(
            cfg.device, fourcc=cfg.fourcc, width=width, height=height, fps=cfg.fps
        )
        pace = 0.0
        if not self.is_device:
            pace = float(cfg.fps or self.capture.get(cv2.CAP_PROP_FPS) or 30.0)
        self.reader = FrameReader(self.capture, pace_fps=pace)
        first = self.reader.wait_first(cfg.first_frame_timeout_s)
        if first is None:
            self.close()
            raise AdapterError(
                f"{cfg.device}: no frame within {cfg.first_frame_timeout_s:g} s"
                + (f" ({self.reader.error})" if self.reader.error else "")
            )
        h, w = first.image.shape[:2]
        if (w, h) != (intrinsics.width_px, intrinsics.height_px):  # K is only valid at its own image size
            self.close()
            raise AdapterError(
                f"{cfg.device}: frames are {w}x{h}, the profile's intrinsics are for "
                f"{intrinsics.width_px}x{intrinsics.height_px}"
            )
        try:
            self.estimator = vision.TagPoseEstimator.from_intrinsics(intrinsics, tag.size_m, tag.id, cfg.detector)
        except ImportError as exc:
            self.close()
            raise AdapterError(f"adapters.v4l.detector: {exc} (or choose aruco-subpix)") from None
        self._last_seq = 0
        self._last: TagMeasurement | None = None
        self.stale = 0
        self.repeated = 0
        self.images: CameraImageLog | None = None
        self.measurer = Measurer(self.reader, self.estimator.observe, time.monotonic())

    def use_time_origin(self, origin: float) -> None:
        """Count measurement and image times from ``origin`` (a ``time.monotonic()`` value): the run clock's t = 0."""
        self.measurer.t0 = origin

    def attach_log(self, log: Any) -> None:
        """Log images and annotations at ``image_log_rate_hz`` (encoded by the detector's thread, written from
        :meth:`_measure`)."""
        self.images = CameraImageLog(log, self.cfg.image_log_rate_hz, self.cfg.jpeg_quality)
        self.measurer.log_images(self.images)

    def _measure(self) -> TagMeasurement | None:
        images, result = self.images, self.measurer.latest()
        if images is not None:
            images.write_prepared(self.measurer.take_log())
        if result is None or time.monotonic() - result.t > self.cfg.stale_after_s:
            self.stale += 1
            return None
        if result.seq == self._last_seq:
            self.repeated += 1
            return self._last
        self._last_seq = result.seq
        self._last = result.measurement
        return self._last

    def close(self) -> None:
        """Stop the detector and the reader and release the device."""
        measurer = getattr(self, "measurer", None)
        if measurer is not None:
            measurer.close()
        self.reader.close()
        self.capture.release()


def create(run: Any, cfg: V4LConfig) -> Any:
    """A camera-in-the-loop backend: the real camera measures, simulated winches move a virtual robot.

    The camera's view does not follow the simulated platform, so this backend
    is for checking the vision path and the loop timing on the bench; there
    is no ground truth (metrics come from measurements).
    """
    from cdprctl.adapter import Backend, Clock
    from cdprctl_adapters.sim.backend import SimPlant, SimWinches
    from cdprctl_adapters.sim.config import SimConfig

    camera = V4LCamera(cfg, run.robot.camera.intrinsics, run.robot.tag)
    plant = SimPlant(run, SimConfig(lag=False))
    wall = WallClock()
    camera.use_time_origin(wall.origin)

    class _Clock(Clock):
        epoch_ns = wall.epoch_ns

        def now(self) -> float:
            return wall.now()

        def wait_until(self, t: float) -> None:
            wall.wait_until(t)
            plant.advance_to(t)

    return Backend(
        name="v4l", winches=SimWinches(plant, run.robot.cables.max_speed_m_s), camera=camera, clock=_Clock(), truth=None
    )


__all__ = [
    "V4LCamera",
    "FrameReader",
    "Frame",
    "Measured",
    "Measurer",
    "open_capture",
    "create",
    "is_device",
    "fourcc_str",
]
