"""What the period bodies (:mod:`.servo_period`, :mod:`.motion`) log of their sensors, record by record."""

from __future__ import annotations

from typing import Any

from ..adapter import TagMeasurement, WinchState
from ..runlog import RunLog, pose

__all__ = ["log_tag", "log_truth", "log_winches"]


def log_tag(log: RunLog, tl: float, meas: TagMeasurement) -> None:
    """Log a tag measurement (``/camera/tag``) at log time ``tl``."""
    log.tag(
        tl,
        stamp=meas.t,
        tag_id=meas.tag_id,
        cTo=meas.cTo,
        center_xy=meas.center_xy,
        center_px=meas.center_px,
    )


def log_winches(log: RunLog, tl: float, winches: Any, reading: WinchState | None = None) -> WinchState:
    """Log the period's winch reading (``/cdpr/winches``): ``reading`` when given, else one taken now."""
    reading = winches.read() if reading is None else reading
    log.winches(tl, stamp=reading.t, lengths=reading.lengths, velocities=reading.velocities, tensions=reading.tensions)
    return reading


def log_truth(log: RunLog, tl: float, truth: Any) -> tuple[dict[str, Any], Any]:
    """Log the backend's truth (``/sim/truth``) at log time ``tl``; returns the true pose as logged and the
    camera's position (a contiguous copy, the caller may keep it)."""
    true_pose = pose(truth.bTp)
    cam_pos = truth.bTc[:3, 3].copy()
    log.truth(
        tl,
        bTp=true_pose,
        camera_position_base=cam_pos,
        tag_center_px=truth.tag_center_px,
        cable_lengths=truth.cable_lengths,
        tensions=truth.tensions,
        free_lengths=truth.free_lengths,
        twist=truth.twist,
    )
    return true_pose, cam_pos
