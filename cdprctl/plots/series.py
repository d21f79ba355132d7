"""A run's time series as its log holds them: what the per-run figures and the comparisons draw.

Everything here is read from ``log.mcap`` (:func:`cdprctl.runlog.read_messages`)
and, for the straight segments the metrics measure against, from the run's
``config.yaml``. Arrays keep the log's SI units (m, s, rad, m/s, N); the
figures convert to mm where a person reads them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = ["RunSeries", "load_series"]


def _array(msgs: list[dict[str, Any]], key: str) -> np.ndarray:
    return np.array([m[key] for m in msgs], dtype=float)


def _array_if_all(msgs: list[dict[str, Any]], key: str) -> np.ndarray | None:
    """The field as an array when every message carries it (an optional field), else ``None``."""
    return _array(msgs, key) if all(key in m for m in msgs) else None


@dataclass
class RunSeries:
    """One run's (or one move's) logged series; ``None`` where the log has no such topic or field."""

    name: str
    kind: str  #: ``run`` (a servo run) or ``move`` (an operator move, ``hw goto --out``)
    image_size: tuple[int, int]  #: width, height (px)
    # /cdpr/control (runs)
    t_control: np.ndarray | None = None
    features: np.ndarray | None = None  #: (n, 6) s
    error: np.ndarray | None = None  #: (n, 6) feature error s − s* (s*(t) for tracking)
    gain: np.ndarray | None = None
    camera_twist: np.ndarray | None = None  #: (n, 6) commanded (v m/s, ω rad/s) in the camera frame
    cable_velocity_cmd: np.ndarray | None = None  #: (n, m) m/s
    tag_px_measured: np.ndarray | None = None  #: (n, 2)
    # /cdpr/winches
    t_winches: np.ndarray | None = None
    cable_velocity: np.ndarray | None = None  #: (n, m) m/s, as the drives report
    cable_lengths: np.ndarray | None = None  #: (n, m) m, as the encoders report
    tensions: np.ndarray | None = None  #: (n, m) N, when /cdpr/winches carries them
    # /sim/truth
    t_truth: np.ndarray | None = None
    tag_px_truth: np.ndarray | None = None  #: (n, 2)
    camera_position: np.ndarray | None = None  #: (n, 3) m in F_b
    truth_tensions: np.ndarray | None = None  #: (n, m) N, when /sim/truth carries them
    # /cdpr/motion (moves)
    t_motion: np.ndarray | None = None
    tracking_error: np.ndarray | None = None  #: (n,) m, largest over the cables
    planned_lengths: np.ndarray | None = None  #: (n, m) m
    # the straight segments' ends (from config.yaml)
    desired_px: np.ndarray | None = None  #: (2,)
    s_star_final: np.ndarray | None = None  #: (6,) s*_fin = [0, 0, 0, x_o*, y_o*, 0]
    goal: np.ndarray | None = None  #: (3,) camera goal position in F_b

    @property
    def error_norm(self) -> np.ndarray | None:
        """‖s − s*‖₂ per control iteration."""
        return None if self.error is None else np.linalg.norm(self.error, axis=1)

    @property
    def goal_error_norm(self) -> np.ndarray | None:
        """‖s − s*_fin‖₂ per control iteration: the distance to the goal the stop criterion measures."""
        if self.features is None or self.s_star_final is None:
            return None
        return np.linalg.norm(self.features - self.s_star_final, axis=1)

    @property
    def tag_px(self) -> tuple[np.ndarray, np.ndarray, str] | None:
        """(t, tag centre (n, 2) px, source): the true centre where the log has it, else the measured one."""
        if self.tag_px_truth is not None and self.t_truth is not None and len(self.tag_px_truth):
            return self.t_truth, self.tag_px_truth, "truth"
        if self.tag_px_measured is not None and self.t_control is not None and len(self.tag_px_measured):
            return self.t_control, self.tag_px_measured, "measured"
        return None


def load_series(run_dir: Path) -> RunSeries:
    """Read the series of the run or move in ``run_dir``; InputError naming the file when it cannot be read."""
    from ..geometry import se3
    from ..runlog import read_messages
    from ..settings.config import load_run_config

    cfg = load_run_config(run_dir / "config.yaml")
    log = run_dir / "log.mcap"
    try:
        msgs = read_messages(log)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a damaged file
        raise InputError(f"is damaged ({type(exc).__name__}: {' '.join(str(exc).split())})", file=log) from None
    k = cfg.robot.camera.intrinsics
    kind = "move" if (run_dir / "move.json").is_file() else "run"
    s = RunSeries(run_dir.name, kind, (k.width_px, k.height_px))
    x, y = cfg.task.desired_center
    if kind == "run":
        s.desired_px = np.array([k.fx * x + k.cx, k.fy * y + k.cy])
        s.s_star_final = np.array([0.0, 0.0, 0.0, x, y, 0.0])
        s.goal = (
            se3.pose_to_matrix(cfg.task.tag_pose_base)
            @ se3.inverse(se3.pose_to_matrix(cfg.task.desired_tag_pose_camera))
        )[:3, 3]
    ctl = msgs.get("/cdpr/control") or []
    if ctl:
        s.t_control = _array(ctl, "t")
        s.features = _array(ctl, "s")
        s.error = _array(ctl, "error")
        s.gain = _array(ctl, "gain")
        s.camera_twist = _array(ctl, "camera_velocity_cmd")
        s.cable_velocity_cmd = _array(ctl, "cable_velocity_cmd")
        s.tag_px_measured = _array(ctl, "tag_center_px")
    win = msgs.get("/cdpr/winches") or []
    if win:
        s.t_winches = _array(win, "t")
        s.cable_velocity = _array(win, "velocities")
        s.cable_lengths = _array(win, "lengths")
        s.tensions = _array_if_all(win, "tensions")
    truth = msgs.get("/sim/truth") or []
    if truth:
        s.t_truth = _array(truth, "t")
        s.tag_px_truth = _array(truth, "tag_center_px")
        s.camera_position = _array(truth, "camera_position_base")
        s.truth_tensions = _array_if_all(truth, "tensions")
    motion = msgs.get("/cdpr/motion") or []
    if motion:
        s.t_motion = _array(motion, "t")
        s.tracking_error = _array(motion, "tracking_error_m")
        s.planned_lengths = _array(motion, "planned_lengths")
        if s.cable_velocity_cmd is None:
            s.cable_velocity_cmd = _array(motion, "cable_velocity_cmd")
            s.t_control = s.t_motion
    if kind == "move" and s.camera_position is not None and len(s.camera_position):
        s.goal = None  # a move's goal is a platform pose; its camera path is drawn without a segment
    if s.t_control is None and s.t_truth is None and s.t_winches is None:
        raise InputError("holds no samples", file=log)
    return s
