"""The simulated camera: a sensor's frames, with the camera faults of the sim config injected."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

from cdprctl.adapter import Camera, TagMeasurement

from .faults import CameraFault


class Sensor(Protocol):
    """What the simulated camera measures with (:class:`.sensor.TagSensor`, :class:`.render_camera.RenderedSensor`)."""

    @property
    def t(self) -> float:
        """Plant time."""
        ...

    def measure(self) -> TagMeasurement | None:
        """The frame delivered now, or None when the tag is not seen."""
        ...

    def attach_log(self, log: Any) -> None:
        """Register what the sensor logs."""
        ...


class SimCamera(Camera):
    """The simulated camera: ``sensor``'s measurements, through ``faults`` (:mod:`.faults`)."""

    def __init__(self, sensor: Sensor, faults: Sequence[CameraFault] = ()):
        self.sensor = sensor
        self.faults = list(faults)
        self._last: TagMeasurement | None = None

    def attach_log(self, log: Any) -> None:
        """Let the sensor log (the rendered images)."""
        self.sensor.attach_log(log)

    def _measure(self) -> TagMeasurement | None:
        if not self.faults:
            return self.sensor.measure()
        t = self.sensor.t
        for f in self.faults:
            r = f.replacement(t, self._last)
            if r is not None:
                return r.measurement
        m = self.sensor.measure()
        if m is not None:
            for f in self.faults:
                f.corrupt(t, m)
        self._last = m
        return m
