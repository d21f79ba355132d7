"""The adapter interface: winches, camera, clock and ground truth, the backend, and :func:`create`.

Safety lives here, in the public methods of the base classes (as python-can's
``BusABC.send`` wraps ``_send``): command checks and clipping, idempotent
stops. A backend implements only the small private methods.

Backends are found by name through :mod:`cdprctl.settings.registry` (its lookup
functions are re-exported here); nothing imports a backend until
:func:`create` asks for it, so ``cdprctl --help`` never loads OpenCV or canopen.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import SafetyStop
from .settings.registry import (
    ENTRY_POINT_GROUP,
    AdapterSpec,
    available,
    config_model,
    resolve_config,
    spec,
    validate_config,
)

if TYPE_CHECKING:
    from .settings.config import RunConfig

__all__ = [
    "WinchState",
    "Winches",
    "TagMeasurement",
    "Camera",
    "Clock",
    "WallClock",
    "Truth",
    "Backend",
    "create",
    # the registry's lookups, for backends and callers that know only this module
    "ENTRY_POINT_GROUP",
    "AdapterSpec",
    "available",
    "spec",
    "config_model",
    "resolve_config",
    "validate_config",
]


# ------------------------------------------------------------------ winches


@dataclass
class WinchState:
    """Cable lengths (m), velocities (m/s) and tensions (N) as the winches report them.

    ``tensions`` is None where they are unknown: rigid simulated cables,
    drives that report no torque.
    """

    t: float
    lengths: np.ndarray
    velocities: np.ndarray
    tensions: np.ndarray | None = None


class Winches(ABC):
    """The cable actuators of a CDPR.

    :meth:`command` rejects non-finite commands and scales a command whose
    fastest cable exceeds its limit down uniformly, so the platform twist keeps
    its direction; it returns what was actually sent.
    """

    def __init__(self, max_speed_m_s: np.ndarray | float, n_cables: int):
        self.n_cables = n_cables
        self.max_speed = np.broadcast_to(np.asarray(max_speed_m_s, dtype=float), (n_cables,)).copy()
        self._inv_max_speed = 1.0 / self.max_speed
        self.enabled = False
        self.last_clipped = False
        self.last_scale = 1.0  # what the last command was multiplied by (1 unless clipped)
        self.clipped_count = 0
        self.fault: str | None = None
        self._enable_tried = False

    def attach_log(self, log: Any) -> None:
        """Called once with the run's :class:`~cdprctl.runlog.RunLog` before the loop starts.

        Backends that log their own traffic (``/can/frames``) register channels here.
        """

    def flag_fault(self, reason: str) -> None:
        """Record a fault seen outside :meth:`command` (a monitor thread, an EMCY).

        The next :meth:`command` raises :class:`SafetyStop` with this reason
        instead of sending; the first reason is kept.
        """
        if self.fault is None:
            self.fault = reason

    def enable(self) -> None:
        """Bring the drives to a state where they follow velocity commands (never with a fault flagged)."""
        if self.fault is not None:
            raise SafetyStop(self.fault)
        self._enable_tried = True
        self._enable()
        self.enabled = True

    def command(self, cable_velocities: np.ndarray) -> np.ndarray:
        """Send cable velocities (m/s); returns the vector actually sent after clipping."""
        if self.fault is not None:
            raise SafetyStop(self.fault)
        if not self.enabled:
            raise SafetyStop("cable velocity commanded while the winches are not enabled")
        v = np.asarray(cable_velocities, dtype=float)
        if v.shape != (self.n_cables,):
            raise SafetyStop(f"cable velocity command of shape {v.shape} for {self.n_cables} cables")
        ratios = (v * self._inv_max_speed).tolist()
        ratio = max(map(abs, ratios))
        if not math.isfinite(ratio + sum(ratios)):  # the sum carries a NaN that max() may skip
            raise SafetyStop("non-finite cable velocity command")
        self.last_clipped = ratio > 1.0
        self.last_scale = 1.0
        if self.last_clipped:
            self.last_scale = 1.0 / ratio
            v = v * self.last_scale
            self.clipped_count += 1
        self._send(v)
        return v

    #: Periods between a command and the period it is sent in: 0 when :meth:`command` applies it at once
    #: (the simulation), 1 when the backend latches it and :meth:`start_period` sends it at the next
    #: period's start (the CAN backends).
    latency_periods: int = 0

    def start_period(self) -> None:
        """The control period's start: a backend that latches commands sends the last one now (the send phase).

        Called by the period driver first thing in every period, before any
        sensing; the default (commands applied at once) does nothing.
        """

    def read(self) -> WinchState:
        """Current cable lengths and velocities."""
        return self._read()

    def stop(self) -> None:
        """Safe stop: zero velocity, then disable. Safe to call in any state, more than once.

        The zero command goes out whenever enabling was attempted, so drives
        left half-enabled by a failed :meth:`enable` get it too; the disable
        runs even if it fails, and the first error is raised.
        """
        error: BaseException | None = None
        if self._enable_tried:
            try:
                self._send(np.zeros(self.n_cables))
            except BaseException as exc:  # noqa: BLE001 - the disable below must still run
                error = exc
        self.enabled = False
        self._enable_tried = False
        try:
            self._disable()
        except BaseException as exc:  # noqa: BLE001
            error = error or exc
        if error is not None:
            raise error

    @abstractmethod
    def _enable(self) -> None: ...

    @abstractmethod
    def _send(self, cable_velocities: np.ndarray) -> None: ...

    @abstractmethod
    def _read(self) -> WinchState: ...

    @abstractmethod
    def _disable(self) -> None: ...


# ------------------------------------------------------------------- camera


@dataclass
class TagMeasurement:
    """One detection of the tag: its pose in the camera frame and its centre.

    ``center_xy`` is normalized (X/Z, Y/Z); ``center_px`` is ``K · center_xy``
    in pixels, OpenCV's pixel-centre convention: the ideal pinhole pixel, which
    with lens distortion is not where the centre lies in the raw image.
    ``image`` is optional (encoded or raw).
    """

    t: float
    tag_id: int
    cTo: np.ndarray
    center_xy: np.ndarray
    center_px: np.ndarray
    image: Any = None


class Camera(ABC):
    """A source of tag measurements."""

    def measure(self) -> TagMeasurement | None:
        """The newest measurement of the servoed tag, or None when it is not seen."""
        m = self._measure()
        # a NaN or inf anywhere makes the sum non-finite: such a detection is no detection
        if m is not None and not math.isfinite(
            sum(map(sum, m.cTo.tolist())) + sum(m.center_xy.tolist()) + sum(m.center_px.tolist())
        ):
            return None
        return m

    def attach_log(self, log: Any) -> None:
        """Called once with the run's :class:`~cdprctl.runlog.RunLog` before the loop starts.

        Cameras that log images (``/camera/image``) register channels here.
        """

    def close(self) -> None:
        """Release the device."""

    @abstractmethod
    def _measure(self) -> TagMeasurement | None: ...


# -------------------------------------------------------------------- clock


class Clock(ABC):
    """Run time in seconds since the run's start.

    On hardware :meth:`wait_until` sleeps; in simulation it advances the
    plant to that time (and, when paced, sleeps too).
    """

    epoch_ns: int = 0
    #: True when the clock follows wall time (hardware, realtime simulation): the log is then
    #: flushed on wall time so that a killed process loses at most half a second of it.
    paced: bool = True

    @abstractmethod
    def now(self) -> float: ...

    @abstractmethod
    def wait_until(self, t: float) -> None: ...

    def lag(self, t: float) -> float:
        """How far (s) the clock is past run time ``t`` now: > 0 when a period due at ``t`` is late.

        Simulated time never runs ahead of the loop (it advances only when
        waited for): negative there. Clocks paced by wall time measure it.
        """
        return self.now() - t


class WallClock(Clock):
    """Run time on the wall clock, for hardware: :meth:`wait_until` sleeps.

    t = 0 is the clock's creation (the backend's); the run loop starts its
    periods at whatever :meth:`now` says after enabling (connecting takes
    time), so every stream of the log shares this one time base.
    """

    def __init__(self) -> None:
        self.epoch_ns = time.time_ns()
        self.origin = time.monotonic()  #: the monotonic time of t = 0 (for devices with their own timestamps)

    def now(self) -> float:
        """Seconds since the clock was made."""
        return time.monotonic() - self.origin

    def wait_until(self, t: float) -> None:
        """Sleep until run time ``t`` (returns at once when ``t`` has passed: see :meth:`Clock.lag`)."""
        delay = self.origin + t - time.monotonic()
        if delay > 0:
            time.sleep(delay)


# -------------------------------------------------------------------- truth


@dataclass
class Truth:
    """What only a simulation knows: the true platform and camera poses and the tag in the image."""

    bTp: np.ndarray
    bTc: np.ndarray
    bTo: np.ndarray
    tag_center_px: np.ndarray
    cable_lengths: np.ndarray
    #: elastic cables only (else None): their tensions (N) and free, paid-out lengths (m)
    tensions: np.ndarray | None = None
    free_lengths: np.ndarray | None = None
    #: the dynamic plant only (else None): the platform's body twist (v, ω), both in F_p
    twist: np.ndarray | None = None


# ------------------------------------------------------------------ backend


@dataclass
class Backend:
    """Everything a run needs from the world, as one adapter provides it.

    A context manager (as python-can's ``BusABC``): leaving the ``with`` block
    closes it. :meth:`close` is idempotent. A composed backend (winches of one
    adapter, the camera of another) lists the backends it took its parts from
    in ``parts``; closing it closes each of them too, every device once.
    """

    name: str
    winches: Winches
    camera: Camera
    clock: Clock
    truth: Callable[[], Truth] | None = None
    #: whether the winches report tensions (and the truth its tensions and free lengths): the log's
    #: /cdpr/winches and /sim/truth then carry them
    tensions: bool = False
    close_hooks: list[Callable[[], None]] = field(default_factory=list)
    #: what else logs a run's topics of its own: objects with ``attach_log(log)`` (the simulated robot's
    #: ``/scene`` drawing), handed the log with the winches and the camera
    log_extras: list[Any] = field(default_factory=list)
    parts: list[Backend] = field(default_factory=list)
    closed: bool = False

    def __enter__(self) -> Backend:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        from .shield import shielded

        with shielded():  # a stop under way completes whatever the next two signals (cdprctl.shield)
            self.close()

    def attach_log(self, log: Any) -> None:
        """Hand the run's log to the winches, the camera and the :attr:`log_extras`."""
        self.winches.attach_log(log)
        self.camera.attach_log(log)
        for extra in self.log_extras:
            extra.attach_log(log)

    def close(self) -> None:
        """Stop the winches and release every device, once; errors do not stop the rest, the first is raised.

        Order: this backend's winches (zero velocity, disable), its camera,
        its close hooks, then every part's. A device taken from a part (the
        composed backend's camera) is the part's to close, once.
        """
        errors: list[BaseException] = []
        for fn in list(self._closers()):
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 - every device must get its close call
                errors.append(exc)
        if errors:
            raise errors[0]

    def _devices(self) -> Iterator[object]:
        yield self.winches
        yield self.camera
        for part in self.parts:
            yield from part._devices()

    def _closers(self) -> Iterator[Callable[[], None]]:
        """The close calls not yet made, marking this backend and its parts closed."""
        if self.closed:
            return
        self.closed = True
        of_parts = {id(d) for part in self.parts for d in part._devices()}
        if id(self.winches) not in of_parts:
            yield self.winches.stop
        if id(self.camera) not in of_parts and id(self.camera) != id(self.winches):  # one object may be both
            yield self.camera.close
        hooks, self.close_hooks = self.close_hooks, []
        yield from hooks
        for part in self.parts:
            yield from part._closers()


# ----------------------------------------------------------------- registry


def create(run: RunConfig, name: str | None = None) -> Backend:
    """Build the backend a run config names (or the one called ``name``, e.g. a camera to pair with winches)."""
    cfg = resolve_config(run.robot.adapters, run.adapter if name is None else name)
    kind: str = cfg.kind  # type: ignore[attr-defined]  # every adapter section model has its kind
    factory = spec(kind).load_factory()
    backend: Backend = factory(run, cfg)
    return backend
