"""Topic objects: one per channel, the log's single publishing path.

A :class:`Topic` stamps a message with its log time, gives it the channel's
next sequence number (1, 2, 3…; MCAP reads 0 as "not numbered"), serialises it once with ``orjson`` and hands the bytes
to every attached :class:`Sink` (the MCAP file, and a live view's
:class:`~cdprctl.live.sink.LiveSink`). The typed topics (:class:`ControlTopic`, :class:`TruthTopic`,
:class:`EstimateTopic`, :class:`TransformsTopic`, :class:`LogTopic`) only
build their message dict and call :meth:`Topic.publish_ns`.

They run every control step, so they do no validation: numpy arrays may be
passed wherever a list of numbers is expected (C-contiguous arrays are
serialised natively by orjson, others go through ``tolist()``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import orjson

from ..geometry.se3 import quaternion_from_rows
from .schemas import LOG_LEVELS

__all__ = [
    "ControlTopic",
    "EstimateTopic",
    "LogTopic",
    "Sink",
    "TagTopic",
    "Topic",
    "TransformsTopic",
    "TruthTopic",
    "WinchesTopic",
    "pose",
]

_OPT = orjson.OPT_SERIALIZE_NUMPY
_dumps = orjson.dumps
_NS = 1_000_000_000


def _default(obj: Any) -> Any:
    """orjson fallback: non-contiguous / odd-dtype arrays and numpy scalars."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


class Sink(Protocol):
    """Where topics deliver their messages (:class:`~cdprctl.runlog.writer.McapWriter` is one)."""

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """Register a JSON channel with its JSON Schema (serialised); returns the sink's channel id."""
        ...

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """Deliver one serialised message; times in nanoseconds."""
        ...


@runtime_checkable
class PeriodicSink(Sink, Protocol):
    """A sink that wants to know when a control period ends (a live view publishing in the loop's idle time)."""

    def period_end(self) -> None:
        """Called on the loop thread at the end of every period (:meth:`~cdprctl.runlog.RunLog.tick`)."""
        ...


def pose(T: np.ndarray | dict[str, Any]) -> dict[str, dict[str, float]]:
    """``{"position": {x,y,z}, "orientation": {x,y,z,w}}`` of a 4×4 transform (a dict passes through).

    The loop converts each pose once and hands the dict to every message
    that carries it (/sim/truth and /tf, /cdpr/estimate and /tf).
    """
    if isinstance(T, dict):
        return T
    rows = T.tolist()
    qx, qy, qz, qw = quaternion_from_rows(rows)
    return {
        "position": {"x": rows[0][3], "y": rows[1][3], "z": rows[2][3]},
        "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


class Topic:
    """One JSON channel: ``name``, its schema, a per-channel sequence counter and the sinks it writes to.

    :param epoch_ns: nanoseconds added to ``t`` (seconds since the run start)
        for a message's log and publish time.
    """

    __slots__ = ("_epoch_ns", "_outputs", "name", "schema", "schema_name", "sequence")

    def __init__(self, name: str, schema_name: str, json_schema: dict[str, Any], *, epoch_ns: int = 0) -> None:
        self.name = name
        self.schema_name = schema_name
        #: The JSON Schema as written to every sink.
        self.schema: bytes = _dumps(json_schema)
        #: Sequence number of the last message published (0: none yet).
        self.sequence = 0
        self._epoch_ns = int(epoch_ns)
        self._outputs: list[tuple[Callable[[int, int, bytes, int, int], None], int]] | None = []

    def attach(self, sink: Sink) -> None:
        """Register this channel in ``sink`` and deliver every later message to it too."""
        if self._outputs is None:
            raise ValueError("RunLog is closed")
        channel_id = sink.add_channel(self.name, self.schema_name, self.schema)
        self._outputs.append((sink.add_message, channel_id))

    def close(self) -> None:
        """Detach every sink; publishing afterwards raises ``ValueError``."""
        self._outputs = None

    def time_ns(self, t: float) -> int:
        """Log time of a message at ``t`` seconds since the run start."""
        return self._epoch_ns + round(t * 1e9)

    def publish(self, t: float, message: Any) -> None:
        """Publish ``message`` (JSON-serialisable, numpy allowed) at ``t`` seconds since the run start."""
        self.publish_ns(self.time_ns(t), message)

    def publish_ns(self, ns: int, message: Any) -> None:
        """Publish ``message`` with log and publish time ``ns``: number, serialise once, write to every sink."""
        outputs = self._outputs
        if outputs is None:
            raise ValueError("RunLog is closed")
        data = _dumps(message, default=_default, option=_OPT)
        self.sequence = sequence = self.sequence + 1
        for add, channel_id in outputs:
            add(channel_id, ns, data, ns, sequence)


class ControlTopic(Topic):
    """``/cdpr/control`` (``cdprctl.Control``): one control iteration."""

    __slots__ = ()

    def __call__(
        self,
        t: float,
        *,
        s: Any,
        s_star: Any,
        error: Any,
        gain: float,
        camera_velocity_cmd: Any,
        cable_velocity_cmd: Any,
        tag_center_px: Any,
        clipped: bool = False,
        holding: bool = False,
    ) -> None:
        """Log one control iteration.

        ``s``, ``s_star``, ``error`` and ``camera_velocity_cmd`` have 6 entries,
        ``cable_velocity_cmd`` one per cable (m/s), ``tag_center_px`` is the
        measured (u, v) in pixels.
        """
        self.publish(
            t,
            {
                "t": t,
                "s": s,
                "s_star": s_star,
                "error": error,
                "gain": gain,
                "camera_velocity_cmd": camera_velocity_cmd,
                "cable_velocity_cmd": cable_velocity_cmd,
                "tag_center_px": tag_center_px,
                "clipped": clipped,
                "holding": holding,
            },
        )


class TruthTopic(Topic):
    """``/sim/truth`` (``cdprctl.Truth``): the simulated ground truth."""

    __slots__ = ()

    def __call__(
        self,
        t: float,
        *,
        bTp: np.ndarray | dict[str, Any],
        camera_position_base: Any,
        tag_center_px: Any,
        cable_lengths: Any,
        tensions: Any = None,
        free_lengths: Any = None,
        twist: Any = None,
    ) -> None:
        """Log the ground truth at ``t``.

        ``bTp`` is the 4×4 platform pose in the base frame (or a :func:`pose`
        dict), logged as ``platform_pose`` (position + xyzw quaternion);
        ``camera_position_base`` has 3 entries (m), ``tag_center_px`` 2 (px),
        ``cable_lengths`` one per cable (m); an elastic plant's ``tensions``
        (N) and ``free_lengths`` (m), one per cable, only when given; the dynamic
        plant's ``twist`` (v, ω in F_p) only when given.
        """
        msg = {
            "t": t,
            "platform_pose": pose(bTp),
            "camera_position_base": camera_position_base,
            "tag_center_px": tag_center_px,
            "cable_lengths": cable_lengths,
        }
        if tensions is not None:
            msg["tensions"] = tensions
            msg["free_lengths"] = free_lengths
        if twist is not None:
            msg["twist"] = twist
        self.publish(t, msg)


class EstimateTopic(Topic):
    """``/cdpr/estimate`` (``cdprctl.Estimate``): the controller's platform pose estimate."""

    __slots__ = ()

    def __call__(self, t: float, *, bTp: np.ndarray | dict[str, Any]) -> None:
        """Log the estimated 4×4 platform pose ``bTp`` (or a :func:`pose` dict) at ``t``."""
        self.publish(t, {"t": t, "platform_pose": pose(bTp)})


class WinchesTopic(Topic):
    """``/cdpr/winches`` (``cdprctl.Winches``): what the winches report."""

    __slots__ = ()

    def __call__(self, t: float, *, stamp: float, lengths: Any, velocities: Any, tensions: Any = None) -> None:
        """Log one winch reading at ``t``: its own time ``stamp``, cable lengths (m), velocities (m/s) and,
        when known, tensions (N)."""
        if tensions is None:
            self.publish(t, {"t": t, "stamp": stamp, "lengths": lengths, "velocities": velocities})
        else:
            self.publish(
                t, {"t": t, "stamp": stamp, "lengths": lengths, "velocities": velocities, "tensions": tensions}
            )


class TagTopic(Topic):
    """``/camera/tag`` (``cdprctl.TagMeasurement``): a tag measurement as the camera delivered it."""

    __slots__ = ()

    def __call__(
        self, t: float, *, stamp: float, tag_id: int, cTo: np.ndarray | dict[str, Any], center_xy: Any, center_px: Any
    ) -> None:
        """Log one measurement at ``t``: exposure time ``stamp``, the tag pose ``cTo`` (4×4 or a :func:`pose`
        dict) and its centre, normalized and in pixels."""
        self.publish(
            t,
            {
                "t": t,
                "stamp": stamp,
                "tag_id": tag_id,
                "tag_pose_camera": pose(cTo),
                "center_xy": center_xy,
                "center_px": center_px,
            },
        )


class TransformsTopic(Topic):
    """``/tf`` (``foxglove.FrameTransforms``)."""

    __slots__ = ()

    def __call__(self, t: float, frames: list[tuple[str, str, np.ndarray | dict[str, Any]]]) -> None:
        """Log ``(parent_frame_id, child_frame_id, parentTchild)`` transforms (4×4 or :func:`pose` dicts).

        Written as one ``foxglove.FrameTransforms`` message, every transform
        stamped with ``t``.
        """
        ns = self.time_ns(t)
        sec, nsec = divmod(ns, _NS)
        stamp = {"sec": sec, "nsec": nsec}
        out: list[dict[str, Any]] = []
        append = out.append
        for parent, child, T in frames:
            p = pose(T)
            append(
                {
                    "timestamp": stamp,
                    "parent_frame_id": parent,
                    "child_frame_id": child,
                    "translation": p["position"],
                    "rotation": p["orientation"],
                }
            )
        self.publish_ns(ns, {"transforms": out})


class LogTopic(Topic):
    """``/log`` (``foxglove.Log``): text messages."""

    __slots__ = ()

    def __call__(self, t: float, level: str, message: str, name: str = "cdprctl") -> None:
        """Log a text ``message`` at ``t``.

        ``level`` is one of ``DEBUG``, ``INFO``, ``WARNING``, ``ERROR``, ``FATAL``
        (case-insensitive); anything else raises ``ValueError``.
        """
        try:
            lvl = LOG_LEVELS[level.upper()]
        except (KeyError, AttributeError):
            raise ValueError(f"log level must be one of {', '.join(LOG_LEVELS)}, got {level!r}") from None
        ns = self.time_ns(t)
        sec, nsec = divmod(ns, _NS)
        self.publish_ns(
            ns,
            {
                "timestamp": {"sec": sec, "nsec": nsec},
                "level": lvl,
                "message": message,
                "name": name,
                "file": "",
                "line": 0,
            },
        )
