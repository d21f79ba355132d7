"""The run's MCAP log (DESIGN §8 "Contracts").

One :class:`RunLog` writes one run's ``log.mcap``: JSON messages
(``message_encoding="json"``) described by JSON Schemas
(``schema encoding="jsonschema"``), Foxglove schema names where one fits.

Stable topics written by the typed methods:

==================  ======================  =========================
topic               schema                  method
==================  ======================  =========================
``/cdpr/control``   ``cdprctl.Control``     :meth:`RunLog.control`
``/sim/truth``      ``cdprctl.Truth``       :meth:`RunLog.truth`
``/cdpr/estimate``  ``cdprctl.Estimate``    :meth:`RunLog.estimate`
``/tf``             ``foxglove.FrameTransforms``  :meth:`RunLog.transforms`
``/log``            ``foxglove.Log``        :meth:`RunLog.log`
==================  ======================  =========================

Backends add their own topics (e.g. ``/can/frames``) with
:meth:`RunLog.add_channel` and write to them with :meth:`RunLog.write`.

Timestamps: ``t`` is seconds since the run start; a message's log and publish
time are ``epoch_ns + round(t * 1e9)`` nanoseconds. An unpaced simulation
uses ``epoch_ns=0`` and ``flush_interval_s=None`` (chunks close on size, not
on wall time), so two identical runs produce byte-identical files.

The typed methods run every control step, so they do no validation: channels
and schemas are registered once in the constructor, and each call builds only
the message dict and hands ``orjson.dumps`` output to the MCAP writer. Numpy
arrays may be passed wherever a list of numbers is expected (C-contiguous
arrays are serialised natively by orjson, others go through ``tolist()``).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import orjson
from mcap.reader import make_reader

from cdprctl import __version__
from cdprctl.mcapwriter import McapWriter
from cdprctl.se3 import quaternion_from_rows

__all__ = [
    "CONFIG_ATTACHMENT",
    "CONFIG_METADATA",
    "CONTROL_SCHEMA",
    "ESTIMATE_SCHEMA",
    "FRAME_TRANSFORMS_SCHEMA",
    "LOG_LEVELS",
    "LOG_SCHEMA",
    "RUN_METADATA",
    "TRUTH_SCHEMA",
    "RunLog",
    "read_config",
    "read_messages",
]

#: Name of the attachment holding the run's resolved ``config.yaml``.
CONFIG_ATTACHMENT = "config.yaml"
#: Name of the metadata record holding ``{"config.yaml": <text>}``.
CONFIG_METADATA = "cdprctl.config"
#: Name of the metadata record holding the caller's run metadata.
RUN_METADATA = "cdprctl.run"

#: ``foxglove.LogLevel`` values by level name.
LOG_LEVELS: dict[str, int] = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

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


# ---------------------------------------------------------------- schemas

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}

_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "x coordinate length"},
        "y": {"type": "number", "description": "y coordinate length"},
        "z": {"type": "number", "description": "z coordinate length"},
    },
    "required": ["x", "y", "z"],
}

_QUATERNION = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "x value"},
        "y": {"type": "number", "description": "y value"},
        "z": {"type": "number", "description": "z value"},
        "w": {"type": "number", "description": "w value"},
    },
    "required": ["x", "y", "z", "w"],
}

_POSE = {
    "title": "foxglove.Pose",
    "description": "Platform pose in the base frame (bTp): position in metres, "
    "orientation as a unit quaternion (x, y, z, w), w >= 0",
    "type": "object",
    "properties": {
        "position": {**_VECTOR3, "description": "Platform origin in the base frame (m)"},
        "orientation": {**_QUATERNION, "description": "Platform orientation in the base frame"},
    },
    "required": ["position", "orientation"],
}

_T = {"type": "number", "description": "Seconds since the run start"}


def _numbers(description: str, n: int | None = None) -> dict[str, Any]:
    """JSON Schema of an array of numbers, of length ``n`` if given."""
    s: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": description}
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


#: JSON Schema of ``/cdpr/control`` (``cdprctl.Control``).
CONTROL_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Control",
    "description": "One iteration of the 2.5D visual servoing control law",
    "type": "object",
    "properties": {
        "t": _T,
        "s": _numbers("Current visual feature vector", 6),
        "s_star": _numbers("Desired visual feature vector", 6),
        "error": _numbers("Feature error s - s*", 6),
        "gain": {"type": "number", "description": "Control gain lambda"},
        "camera_velocity_cmd": _numbers("Commanded camera twist (v m/s, omega rad/s)", 6),
        "cable_velocity_cmd": _numbers("Commanded cable velocities, one per cable (m/s)"),
        "tag_center_px": _numbers("Measured tag centre in the image (u, v) px", 2),
        "clipped": {"type": "boolean", "description": "True when the cable velocities were scaled down to the speed limit"},
        "holding": {"type": "boolean", "description": "True when no valid measurement came: zero velocity sent, last features repeated"},
    },
    "required": [
        "t",
        "s",
        "s_star",
        "error",
        "gain",
        "camera_velocity_cmd",
        "cable_velocity_cmd",
        "tag_center_px",
    ],
}

#: JSON Schema of ``/sim/truth`` (``cdprctl.Truth``).
TRUTH_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Truth",
    "description": "Ground truth of the simulated plant at one iteration",
    "type": "object",
    "properties": {
        "t": _T,
        "platform_pose": _POSE,
        "camera_position_base": _numbers("Camera origin in the base frame (m)", 3),
        "tag_center_px": _numbers("True tag centre in the image (u, v) px", 2),
        "cable_lengths": _numbers("Cable lengths, one per cable (m)"),
    },
    "required": ["t", "platform_pose", "camera_position_base", "tag_center_px", "cable_lengths"],
}

#: JSON Schema of ``/cdpr/estimate`` (``cdprctl.Estimate``).
ESTIMATE_SCHEMA: dict[str, Any] = {
    "title": "cdprctl.Estimate",
    "description": "Platform pose as estimated by the controller (eq. 33)",
    "type": "object",
    "properties": {"t": _T, "platform_pose": _POSE},
    "required": ["t", "platform_pose"],
}

#: JSON Schema of ``foxglove.FrameTransforms`` (as published by Foxglove).
FRAME_TRANSFORMS_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "description": "A transform between two reference frames in 3D space",
                "type": "object",
                "properties": {
                    "timestamp": {**_TIME, "description": "Timestamp of transform"},
                    "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
                    "child_frame_id": {"type": "string", "description": "Name of the child frame"},
                    "translation": {
                        **_VECTOR3,
                        "description": "Translation component of the transform",
                    },
                    "rotation": {**_QUATERNION, "description": "Rotation component of the transform"},
                },
                "required": [
                    "timestamp",
                    "parent_frame_id",
                    "child_frame_id",
                    "translation",
                    "rotation",
                ],
            },
            "description": "Array of transforms",
        }
    },
    "required": ["transforms"],
}

#: JSON Schema of ``foxglove.Log`` (as published by Foxglove).
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "DEBUG", "const": 1},
                {"title": "INFO", "const": 2},
                {"title": "WARNING", "const": 3},
                {"title": "ERROR", "const": 4},
                {"title": "FATAL", "const": 5},
            ],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


def _closed(*_args: Any, **_kwargs: Any) -> None:
    """Stands in for the writer's ``add_message`` once the log is closed."""
    raise ValueError("RunLog is closed")


def pose(T: np.ndarray | dict) -> dict[str, dict[str, float]]:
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


_pose = pose


class RunLog:
    """Writes one run's MCAP file.

    :param path: the ``.mcap`` file to create (its directory must exist).
    :param config_yaml: the run's fully resolved configuration; stored as the
        attachment ``config.yaml`` and as the metadata record
        ``cdprctl.config`` (``{"config.yaml": config_yaml}``).
    :param metadata: optional string key/values, stored as the metadata record
        ``cdprctl.run``.
    :param chunk_size: MCAP chunk size in bytes (chunks are zstd-compressed).
    :param epoch_ns: nanoseconds added to ``t`` for log/publish times; the
        simulation keeps 0 so runs are reproducible bit for bit.
    :param flush_interval_s: :meth:`tick` closes the open chunk and flushes
        the file when this much wall time has passed, so a killed process
        loses at most that much of its log (see ``cdprctl recover``); None:
        on chunk size only (what an unpaced simulation uses).

    Use as a context manager, or call :meth:`close`; after a crash inside a
    ``with`` block the file is still finished and readable.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        config_yaml: str,
        metadata: dict[str, str] | None = None,
        chunk_size: int = 256 * 1024,
        epoch_ns: int = 0,
        flush_interval_s: float | None = 0.5,
    ) -> None:
        if not isinstance(config_yaml, str):
            raise TypeError(f"config_yaml must be str, got {type(config_yaml).__name__}")
        if metadata is not None:
            for k, v in metadata.items():
                if not isinstance(k, str) or not isinstance(v, str):
                    raise TypeError(
                        f"metadata must map str to str, got {k!r}: {type(v).__name__}"
                    )
        self.path = os.fspath(path)
        self._epoch_ns = int(epoch_ns)
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._channels: dict[str, int] = {}
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise type(e)(e.errno, f"cannot create MCAP log ({e.strerror})", self.path) from e
        try:
            w = McapWriter(self._file, chunk_size=chunk_size)
            self._writer: McapWriter | None = w
            w.start(profile="", library=f"cdprctl {__version__}")
            w.add_attachment(
                create_time=self._epoch_ns,
                log_time=self._epoch_ns,
                name=CONFIG_ATTACHMENT,
                media_type="application/yaml",
                data=config_yaml.encode("utf-8"),
            )
            w.add_metadata(CONFIG_METADATA, {CONFIG_ATTACHMENT: config_yaml})
            if metadata is not None:
                w.add_metadata(RUN_METADATA, dict(metadata))
            self._add = w.add_message
            self.add_channel("/cdpr/control", "cdprctl.Control", CONTROL_SCHEMA)
            self.add_channel("/sim/truth", "cdprctl.Truth", TRUTH_SCHEMA)
            self.add_channel("/cdpr/estimate", "cdprctl.Estimate", ESTIMATE_SCHEMA)
            self.add_channel("/tf", "foxglove.FrameTransforms", FRAME_TRANSFORMS_SCHEMA)
            self.add_channel("/log", "foxglove.Log", LOG_SCHEMA)
        except BaseException:
            self._writer = None
            self._file.close()
            raise
        ch = self._channels
        self._ch_control = ch["/cdpr/control"]
        self._ch_truth = ch["/sim/truth"]
        self._ch_estimate = ch["/cdpr/estimate"]
        self._ch_tf = ch["/tf"]
        self._ch_log = ch["/log"]

    # ------------------------------------------------------------ channels

    def add_channel(self, topic: str, schema_name: str, json_schema: dict) -> None:
        """Register a JSON channel ``topic`` with JSON Schema ``json_schema`` named ``schema_name``.

        Backends call this once (e.g. for ``/can/frames``) and then :meth:`write`.
        Raises ``ValueError`` if the topic is already registered.
        """
        if topic in self._channels:
            raise ValueError(f"MCAP channel {topic!r} is already registered")
        w = self._writer
        if w is None:
            raise ValueError("RunLog is closed")
        schema_id = w.register_schema(
            name=schema_name, encoding="jsonschema", data=_dumps(json_schema)
        )
        self._channels[topic] = w.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )

    @property
    def topics(self) -> list[str]:
        """Topics registered so far, in registration order."""
        return list(self._channels)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._writer is None

    # ------------------------------------------------------------ messages

    def write(self, topic: str, t: float, message: dict) -> None:
        """Write ``message`` (JSON-serialisable, numpy allowed) on a registered ``topic`` at ``t`` s.

        The message is written as given: include ``t`` in it if the topic's
        contract names one (``/can/frames`` does).
        """
        try:
            channel_id = self._channels[topic]
        except KeyError:
            raise KeyError(
                f"MCAP topic {topic!r} is not registered (use RunLog.add_channel)"
            ) from None
        ns = self._epoch_ns + round(t * 1e9)
        self._add(channel_id, ns, _dumps(message, default=_default, option=_OPT), ns)

    def control(
        self,
        t: float,
        *,
        s,
        s_star,
        error,
        gain: float,
        camera_velocity_cmd,
        cable_velocity_cmd,
        tag_center_px,
        clipped: bool = False,
        holding: bool = False,
    ) -> None:
        """Log one control iteration on ``/cdpr/control``.

        ``s``, ``s_star``, ``error`` and ``camera_velocity_cmd`` have 6 entries,
        ``cable_velocity_cmd`` one per cable (m/s), ``tag_center_px`` is the
        measured (u, v) in pixels.
        """
        ns = self._epoch_ns + round(t * 1e9)
        data = _dumps(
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
            default=_default,
            option=_OPT,
        )
        self._add(self._ch_control, ns, data, ns)

    def truth(
        self,
        t: float,
        *,
        bTp: np.ndarray,
        camera_position_base,
        tag_center_px,
        cable_lengths,
    ) -> None:
        """Log the simulated ground truth on ``/sim/truth``.

        ``bTp`` is the 4×4 platform pose in the base frame, logged as
        ``platform_pose`` (position + xyzw quaternion); ``camera_position_base``
        has 3 entries (m), ``tag_center_px`` 2 (px), ``cable_lengths`` one per
        cable (m).
        """
        ns = self._epoch_ns + round(t * 1e9)
        data = _dumps(
            {
                "t": t,
                "platform_pose": _pose(bTp),
                "camera_position_base": camera_position_base,
                "tag_center_px": tag_center_px,
                "cable_lengths": cable_lengths,
            },
            default=_default,
            option=_OPT,
        )
        self._add(self._ch_truth, ns, data, ns)

    def estimate(self, t: float, *, bTp: np.ndarray) -> None:
        """Log the controller's estimate of the 4×4 platform pose ``bTp`` on ``/cdpr/estimate``."""
        ns = self._epoch_ns + round(t * 1e9)
        data = _dumps({"t": t, "platform_pose": _pose(bTp)}, option=_OPT)
        self._add(self._ch_estimate, ns, data, ns)

    def transforms(self, t: float, frames: list[tuple[str, str, np.ndarray | dict]]) -> None:
        """Log ``(parent_frame_id, child_frame_id, parentTchild)`` transforms on ``/tf`` (4×4 or :func:`pose` dicts).

        Written as one ``foxglove.FrameTransforms`` message, every transform
        stamped with ``t``.
        """
        ns = self._epoch_ns + round(t * 1e9)
        sec, nsec = divmod(ns, _NS)
        stamp = {"sec": sec, "nsec": nsec}
        out = []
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
        self._add(self._ch_tf, ns, _dumps({"transforms": out}), ns)

    def log(self, t: float, level: str, message: str, name: str = "cdprctl") -> None:
        """Log a text ``message`` on ``/log`` as ``foxglove.Log``.

        ``level`` is one of ``DEBUG``, ``INFO``, ``WARNING``, ``ERROR``, ``FATAL``
        (case-insensitive); anything else raises ``ValueError``.
        """
        try:
            lvl = LOG_LEVELS[level.upper()]
        except (KeyError, AttributeError):
            raise ValueError(
                f"log level must be one of {', '.join(LOG_LEVELS)}, got {level!r}"
            ) from None
        ns = self._epoch_ns + round(t * 1e9)
        sec, nsec = divmod(ns, _NS)
        data = _dumps(
            {
                "timestamp": {"sec": sec, "nsec": nsec},
                "level": lvl,
                "message": message,
                "name": name,
                "file": "",
                "line": 0,
            }
        )
        self._add(self._ch_log, ns, data, ns)

    # ------------------------------------------------------------ lifetime

    def flush(self) -> None:
        """Close the open chunk and flush the file: what was logged survives a crash."""
        if self._writer is not None:
            self._writer.flush_chunk()
            self._last_flush = time.monotonic()

    def tick(self) -> None:
        """Called once per control iteration: flushes when ``flush_interval_s`` of wall time has passed.

        With ``flush_interval_s=None`` (unpaced simulation) chunks close on
        size only, so identical runs write identical files.
        """
        if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer) and close it; idempotent."""
        w = self._writer
        if w is None:
            return
        self._writer = None
        self._add = _closed
        try:
            w.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RunLog:
        """Return the log itself."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the log, also when the block raised."""
        self.close()


# ---------------------------------------------------------------- reading


def read_messages(path: str | os.PathLike) -> dict[str, list[dict]]:
    """All messages of an MCAP file by topic, decoded from JSON, in log-time order.

    Every channel in the file's summary has an entry, possibly empty.
    """
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is not None:
            for channel in summary.channels.values():
                out.setdefault(channel.topic, [])
        loads = orjson.loads
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(loads(message.data))
    return out


def read_config(path: str | os.PathLike) -> str:
    """The config.yaml stored in the log (attachment)."""
    with open(path, "rb") as f:
        for attachment in make_reader(f).iter_attachments():
            if attachment.name == CONFIG_ATTACHMENT:
                return bytes(attachment.data).decode("utf-8")
    raise ValueError(f"{os.fspath(path)}: no {CONFIG_ATTACHMENT} attachment in the MCAP log")
