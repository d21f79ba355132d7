"""What the period bodies (:mod:`.servo_period`, :mod:`.motion`) log of their sensors, record by record."""

from __future__ import annotations

from typing import Any

from ..adapter import TagMeasurement, WinchState
from ..runlog import RunLog

__all__ = ["log_tag", "log_winches"]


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
