"""The samples a calibration uses, read from the logs of runs and operator moves: encoder lengths at each tag measurement.

A sample pairs one ``/camera/tag`` measurement with the ``/cdpr/winches``
lengths interpolated to its exposure time (``stamp``), so a camera latency
does not pair a frame with the lengths of a later pose. Where the winches
report tensions (an elastic plant, drives reading torque 0x6077), each
sample also gets each cable's tension at that time and the smallest tension
of the two readings around it, which says whether the cable was taut. A log that cannot
calibrate anything is refused with one line naming it (:class:`InputError`,
exit 2): no such topics, no tag seen, one pose only, another robot's log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, validation_error
from ..files import open_regular, read_regular_text
from ..runlog import read_config
from ..settings.config import RunConfig
from ..settings.profiles import RobotProfile

__all__ = ["LogSamples", "load_log", "pose_matrix"]

#: a log whose encoder lengths span less than this (every cable) saw one pose only
MIN_LENGTH_SPAN_M = 0.01


def pose_matrix(p: dict[str, Any]) -> np.ndarray:
    """4×4 transform of a logged ``foxglove.Pose`` (position + xyzw quaternion)."""
    q, t = p["orientation"], p["position"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [t["x"], t["y"], t["z"]]
    return T


@dataclass
class LogSamples:
    """One log's samples and what its run believed."""

    path: Path
    config: RunConfig
    t: np.ndarray  #: exposure times (s), samples
    lengths: np.ndarray  #: encoder lengths at those times, samples × cables (m)
    cTo: np.ndarray  #: measured tag poses, samples × 4 × 4
    bTp_start: np.ndarray | None  #: the pose the run believed it started from, if the tag was seen at the start
    truth: np.ndarray | None = None  #: true platform poses at the samples (simulation only), samples × 4 × 4
    #: tensions at the samples (N), samples × cables, NaN where unknown; None: the winches report none
    tensions: np.ndarray | None = None
    #: the smaller tension of the two winch readings around each sample (N), as ``tensions``
    tensions_low: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.t)

    def thinned(self, max_samples: int | None) -> LogSamples:
        """Every k-th sample so that at most ``max_samples`` remain (the first one always kept)."""
        if max_samples is None or self.n <= max_samples:
            return self
        idx = np.unique(np.linspace(0, self.n - 1, max_samples).round().astype(int))
        return LogSamples(
            self.path,
            self.config,
            self.t[idx],
            self.lengths[idx],
            self.cTo[idx],
            self.bTp_start,
            None if self.truth is None else self.truth[idx],
            None if self.tensions is None else self.tensions[idx],
            None if self.tensions_low is None else self.tensions_low[idx],
        )


def _read_topics(path: Path, topics: tuple[str, ...]) -> dict[str, list[Any]]:
    """The messages of ``topics`` (each present channel gets a list, in log-time order), decoded from JSON."""
    import orjson
    from mcap.reader import make_reader

    out: dict[str, list[Any]] = {}
    with open_regular(path) as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is not None:
            for channel in summary.channels.values():
                if channel.topic in topics:
                    out.setdefault(channel.topic, [])
        stamped: dict[str, list[tuple[int, int, bytes]]] = {}
        for _schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False):
            stamped.setdefault(channel.topic, []).append((message.log_time, message.sequence, message.data))
    for topic, items in stamped.items():
        items.sort(key=lambda m: (m[0], m[1]))
        out[topic] = [orjson.loads(d) for _, _, d in items]
    return out


def _run_config(text: str, path: Path) -> RunConfig:
    """The run config a log stores."""
    import yaml
    from pydantic import ValidationError

    data = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    if not isinstance(data, dict):
        raise InputError("the log's config.yaml is not a run config", file=path)
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, path, prefix=("config.yaml",)) from None


def _known_start(log: Path) -> np.ndarray | None:
    """The start pose an operator move's ``move.json`` (beside its log) states as known, if it does."""
    summary = log.parent / "move.json"
    if not summary.is_file():
        return None
    import json

    try:
        pose = json.loads(read_regular_text(summary)).get("known_start_pose")
    except (OSError, ValueError) as exc:
        raise InputError(f"unreadable move summary ({type(exc).__name__}: {exc})", file=summary) from None
    if pose is None:
        return None
    if not (isinstance(pose, list) and len(pose) == 6 and all(isinstance(v, int | float) for v in pose)):
        raise InputError("known_start_pose is not six numbers", file=summary, field="known_start_pose")
    from ..geometry import se3

    return se3.pose_to_matrix([float(v) for v in pose])


def load_log(path: str | Path, robot: RobotProfile) -> LogSamples:
    """Read one log (a ``log.mcap``, or a run's or operator move's folder holding one) as samples for ``robot``.

    A run's start pose is its first pose estimate; an operator move's
    (``hw goto --out``, the excitation) the ``known_start_pose`` of the
    ``move.json`` beside its log when it states one, else the pose its
    cable lengths fitted at the start.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "log.mcap"
    if not path.is_file():
        raise InputError("no such log", file=path)
    try:
        messages = _read_topics(path, ("/cdpr/winches", "/camera/tag", "/cdpr/estimate", "/sim/truth"))
        config = _run_config(read_config(path), path)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one line of bad input
        raise InputError(f"not a readable cdprctl run log ({type(exc).__name__}: {exc})", file=path) from None
    winches, tags = messages.get("/cdpr/winches"), messages.get("/camera/tag")
    if winches is None or tags is None:
        raise InputError("the log has no /cdpr/winches or /camera/tag topic (written by an older cdprctl)", file=path)
    if not winches:
        raise InputError("no winch reading in the log", file=path)
    m = len(robot.geometry.exit_points_m)
    winches = [w for w in winches if all(v is not None and math.isfinite(v) for v in w["lengths"])]
    if not winches:  # a CAN reading before the drives' first TPDO is NaN (logged as null)
        raise InputError("no complete winch reading in the log", file=path)
    wt = np.array([w["stamp"] for w in winches])
    wl = np.array([w["lengths"] for w in winches], dtype=float)
    if wl.ndim != 2 or wl.shape[1] != m:
        raise InputError(
            f"the log's winches report {wl.shape[-1] if wl.ndim == 2 else '?'} cables, the robot "
            f"profile has {m}: a log of another robot",
            file=path,
        )
    tags = [g for g in tags if g["tag_id"] == robot.tag.id]
    if not tags:
        raise InputError(f"the tag (id {robot.tag.id}) is never seen in the log", file=path)
    t = np.array([g["stamp"] for g in tags])
    lengths = np.stack([np.interp(t, wt, wl[:, i]) for i in range(m)], axis=1)
    tensions, tensions_low = _tensions_at(t, wt, winches, m)
    cTo = np.array([pose_matrix(g["tag_pose_camera"]) for g in tags])
    estimates = messages.get("/cdpr/estimate") or []
    bTp_start = None
    known = _known_start(path)
    if known is not None and abs(t[0] - wt[0]) <= config.task.dt_s + 1e-9:
        bTp_start = known  # a move that states where it started, the tag seen in its first period
    elif estimates and abs(t[0] - wt[0]) < 1e-9:  # the tag seen at the start: its pose is the run's start estimate
        bTp_start = pose_matrix(estimates[0]["platform_pose"])
    truth = None
    if messages.get("/sim/truth"):
        tt = np.array([s["t"] for s in messages["/sim/truth"]])
        poses = {round(float(s["t"]), 9): s["platform_pose"] for s in messages["/sim/truth"]}
        if np.allclose(t, np.interp(t, tt, tt)) and all(round(float(x), 9) in poses for x in t):
            truth = np.array([pose_matrix(poses[round(float(x), 9)]) for x in t])
    return LogSamples(path, config, t, lengths, cTo, bTp_start, truth, tensions, tensions_low)


def _tensions_at(
    t: np.ndarray, wt: np.ndarray, winches: list[Any], m: int
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Each cable's tension interpolated to the times ``t``, and the smaller of the two readings around each
    (N, NaN where a reading does not know it); (None, None) when no reading reports tensions."""
    if not any("tensions" in w for w in winches):
        return None, None
    raw = np.full((len(winches), m), np.nan)
    for k, w in enumerate(winches):
        values = w.get("tensions")
        if isinstance(values, list) and len(values) == m:
            raw[k] = [math.nan if v is None else float(v) for v in values]
    after = np.clip(np.searchsorted(wt, t), 0, len(wt) - 1)
    before = np.clip(after - 1, 0, len(wt) - 1)
    before = np.where(np.abs(wt[after] - t) <= 1e-12, after, before)  # a reading exactly at t: that one alone
    low = np.fmin(raw[before], raw[after])
    low[np.isnan(raw[before]) | np.isnan(raw[after])] = np.nan
    known = ~np.isnan(raw)
    interp = np.full((len(t), m), np.nan)
    for i in range(m):
        if known[:, i].any():
            interp[:, i] = np.interp(t, wt[known[:, i]], raw[known[:, i], i])
    interp[np.isnan(low)] = np.nan
    return interp, low
