"""Faults of the simulated robot, injected to test the loop's safety logic (the ``faults`` of a sim section).

Camera faults act on the frames the camera delivers: one may replace a frame
before the sensor is asked (:meth:`CameraFault.replacement`: a lost tag, a
stalled driver repeating its last frame), or corrupt a fresh measurement
(:meth:`CameraFault.corrupt`: an outlier). The winch faults act on the
command the plant's drives follow (reversed winches) or on what a winch does
(a stuck winch stands still).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from cdprctl.adapter import TagMeasurement

from .config import FrozenCamera, Outlier, Push, ReversedWinches, TagLoss, WinchStuck

EPS = 1e-9  # fault times are compared with plant times that are sums of steps


@dataclass(frozen=True)
class Replaced:
    """What the camera delivers instead of a measurement: nothing (``None``) or an old frame."""

    measurement: TagMeasurement | None


class CameraFault:
    """A fault of the camera at plant time ``t``; by default it does nothing."""

    def replacement(self, t: float, last: TagMeasurement | None) -> Replaced | None:
        """The frame delivered instead of measuring at ``t`` (``last``: the previous frame delivered), or None."""
        return None

    def corrupt(self, t: float, m: TagMeasurement) -> None:
        """Change the fresh measurement ``m`` of time ``t`` in place."""


class TagLossFault(CameraFault):
    """No detection from ``start_s`` for ``duration_s``."""

    def __init__(self, spec: TagLoss):
        self.start, self.end = spec.start_s, spec.start_s + spec.duration_s

    def replacement(self, t: float, last: TagMeasurement | None) -> Replaced | None:
        """Nothing while the tag is lost."""
        return Replaced(None) if self.start - EPS <= t < self.end - EPS else None


class FrozenCameraFault(CameraFault):
    """From ``start_s`` on, the last frame delivered again and again."""

    def __init__(self, spec: FrozenCamera):
        self.start = spec.start_s

    def replacement(self, t: float, last: TagMeasurement | None) -> Replaced | None:
        """The previous frame, once the camera is frozen and has delivered one."""
        return Replaced(last) if t >= self.start - EPS and last is not None else None


class OutlierFault(CameraFault):
    """The measurement of the control period at ``at_s`` off by ``translation_m`` along the camera's x."""

    def __init__(self, spec: Outlier, control_dt: float):
        self.at, self.shift, self.half_period = spec.at_s, spec.translation_m, 0.5 * control_dt

    def corrupt(self, t: float, m: TagMeasurement) -> None:
        """Shift the tag position of the measurement of that period."""
        if abs(t - self.at) < self.half_period:
            m.cTo = m.cTo.copy()
            m.cTo[0, 3] += self.shift


class ReversedWinchesFault:
    """From ``start_s`` on, the drives turn the wrong way (a sign error)."""

    def __init__(self, start_s: float):
        self.start = start_s

    def active(self, t: float) -> bool:
        """Whether the commands are reversed at plant time ``t``."""
        return t >= self.start - EPS


def camera_faults(specs: Iterable[object], control_dt: float) -> list[CameraFault]:
    """The camera faults of a sim section's ``faults``, in their order."""
    out: list[CameraFault] = []
    for s in specs:
        if isinstance(s, TagLoss):
            out.append(TagLossFault(s))
        elif isinstance(s, FrozenCamera):
            out.append(FrozenCameraFault(s))
        elif isinstance(s, Outlier):
            out.append(OutlierFault(s, control_dt))
    return out


def reversal(specs: Iterable[object]) -> ReversedWinchesFault | None:
    """The winch reversal of a sim section's ``faults`` (from the earliest ``reversed_winches``), or None."""
    starts = [s.start_s for s in specs if isinstance(s, ReversedWinches)]
    return ReversedWinchesFault(min(starts)) if starts else None


def pushes(specs: Iterable[object]) -> list[Push]:
    """Every ``push`` of a section's ``faults``, earliest first."""
    return sorted((s for s in specs if isinstance(s, Push)), key=lambda p: p.at_s)


def stuck_cables(specs: Iterable[object]) -> list[tuple[int, float]]:
    """``(cable index from 0, start_s)`` of every ``winch_stuck`` of a sim section's ``faults``."""
    return [(s.cable - 1, s.start_s) for s in specs if isinstance(s, WinchStuck)]


__all__ = [
    "CameraFault",
    "FrozenCameraFault",
    "OutlierFault",
    "Replaced",
    "ReversedWinchesFault",
    "TagLossFault",
    "camera_faults",
    "reversal",
    "stuck_cables",
]
