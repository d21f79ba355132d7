"""The adapter interface: winches, camera, clock and ground truth, and the backend registry.

Safety lives here, in the public methods of the base classes (as python-can's
``BusABC.send`` wraps ``_send``): command checks and clipping, idempotent
stops. A backend implements only the small private methods.

Backends are found by name: the built-in table below plus the entry-point
group ``cdprctl.adapters`` (each entry point loads an :class:`AdapterSpec`).
Nothing here imports a backend until it is asked for, so ``cdprctl --help``
never loads OpenCV or canopen.
"""

from __future__ import annotations

import importlib
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .errors import AdapterError, ProfileError, SafetyStop

if TYPE_CHECKING:
    from pydantic import BaseModel

    from .config import RunConfig

ENTRY_POINT_GROUP = "cdprctl.adapters"


# ------------------------------------------------------------------ winches


@dataclass
class WinchState:
    """Cable lengths (m) and velocities (m/s) as the winches report them."""

    t: float
    lengths: np.ndarray
    velocities: np.ndarray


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
        """Called once with the run's :class:`~cdprctl.mcaplog.RunLog` before the loop starts.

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
                sum(map(sum, m.cTo.tolist())) + sum(m.center_xy.tolist()) + sum(m.center_px.tolist())):
            return None
        return m

    def attach_log(self, log: Any) -> None:
        """Called once with the run's :class:`~cdprctl.mcaplog.RunLog` before the loop starts.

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
        """Sleep until run time ``t``."""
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


# ------------------------------------------------------------------ backend


@dataclass
class Backend:
    """Everything a run needs from the world, as one adapter provides it."""

    name: str
    winches: Winches
    camera: Camera
    clock: Clock
    truth: Callable[[], Truth] | None = None
    close_hooks: list[Callable[[], None]] = field(default_factory=list)
    closed: bool = False

    def attach_log(self, log: Any) -> None:
        """Hand the run's log to the winches and the camera."""
        self.winches.attach_log(log)
        self.camera.attach_log(log)

    def close(self) -> None:
        """Stop the winches and release every device, once (errors do not stop the rest)."""
        if self.closed:
            return
        self.closed = True
        errors: list[BaseException] = []
        for fn in [self.winches.stop, self.camera.close, *self.close_hooks]:
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 - every device must get its close call
                errors.append(exc)
        self.close_hooks = []
        if errors:
            raise errors[0]


# ----------------------------------------------------------------- registry


@dataclass(frozen=True)
class AdapterSpec:
    """How to find a backend: its config model and its factory, as ``module:attribute`` strings.

    The factory is called as ``factory(run_config, adapter_config)`` and
    returns a :class:`Backend`.
    """

    kind: str
    config: str
    factory: str
    description: str = ""


BUILTIN: dict[str, AdapterSpec] = {
    "sim": AdapterSpec(
        "sim",
        config="cdprctl_adapters.sim.config:SimConfig",
        factory="cdprctl_adapters.sim.backend:create",
        description="simulated robot: kinematic plant, winch lag and limits, noisy tag measurements",
    ),
    "canopen": AdapterSpec(
        "canopen",
        config="cdprctl_adapters.canopen.config:CanopenConfig",
        factory="cdprctl_adapters.canopen.backend:create",
        description="CiA 402 winch drives over CANopen on a python-can bus (real motion)",
    ),
    "hil": AdapterSpec(
        "hil",
        config="cdprctl_adapters.canopen.config:HilConfig",
        factory="cdprctl_adapters.canopen.hil:create",
        description="simulated robot whose winches are emulated CiA 402 drives on a virtual CAN bus",
    ),
    "v4l": AdapterSpec(
        "v4l",
        config="cdprctl_adapters.v4l.config:V4LConfig",
        factory="cdprctl_adapters.v4l.camera:create",
        description="V4L2 camera or video file with AprilTag detection; simulated winches (camera on the bench)",
    ),
}


def _load(ref: str) -> Any:
    module, _, attr = ref.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise AdapterError(f"cannot load {ref}: {exc}") from None


_plugins: tuple[Any, dict[str, AdapterSpec]] | None = None  # (the entry_points used, what it found)


def available() -> dict[str, AdapterSpec]:
    """All known backend kinds: built-in ones and those of installed packages.

    The entry points are scanned once per process (a scan costs milliseconds
    and a run asks several times).
    """
    global _plugins
    if _plugins is None or _plugins[0] is not entry_points:
        found: dict[str, AdapterSpec] = {}
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if ep.name in BUILTIN or ep.name in found:
                continue
            try:
                spec = ep.load()
            except Exception as exc:  # noqa: BLE001 - reported as what it is
                raise AdapterError(f"adapter plugin '{ep.name}' ({ep.value}) does not load: {exc}") from None
            if not isinstance(spec, AdapterSpec):
                raise AdapterError(f"adapter plugin '{ep.name}' ({ep.value}) is not an AdapterSpec")
            found[ep.name] = spec
        _plugins = (entry_points, found)
    return {**BUILTIN, **_plugins[1]}


def spec(kind: str) -> AdapterSpec:
    """The spec of a backend kind, or an error listing the known ones."""
    specs = available()
    if kind not in specs:
        raise ProfileError(f"unknown adapter '{kind}' (known: {', '.join(sorted(specs))})")
    return specs[kind]


def config_model(kind: str) -> type[BaseModel]:
    """The pydantic model of a backend kind's configuration."""
    return _load(spec(kind).config)


def validate_config(name: str, data: Any, file: Any = None) -> BaseModel:
    """Validate one ``adapters.NAME`` entry of a robot profile (its ``kind`` defaults to NAME)."""
    from pydantic import ValidationError

    from .profiles import validation_error

    if not isinstance(data, dict):
        raise ProfileError("expected a mapping", file=file, field=f"adapters.{name}")
    kind = data.get("kind", name)
    if not isinstance(kind, str):
        raise ProfileError(f"must be a backend name, got {type(kind).__name__}", file=file, field=f"adapters.{name}.kind")
    try:
        model = config_model(kind)
    except ProfileError as exc:
        raise ProfileError(exc.detail, file=file, field=f"adapters.{name}.kind") from None
    try:
        return model.model_validate({**data, "kind": kind})
    except ValidationError as exc:
        raise validation_error(exc, file, prefix=("adapters", name)) from None


def resolve_config(robot_adapters: dict[str, dict[str, Any]], name: str) -> BaseModel:
    """The configuration the robot profile gives backend ``name``, or that kind's defaults."""
    if name in robot_adapters:
        return validate_config(name, robot_adapters[name])
    if name in available():
        return config_model(name).model_validate({"kind": name})
    known = sorted(set(robot_adapters) | set(available()))
    raise ProfileError(f"unknown adapter '{name}' (known: {', '.join(known)})", field="--adapter")


def create(run: RunConfig, name: str | None = None) -> Backend:
    """Build the backend a run config names (or the one called ``name``, e.g. a camera to pair with winches)."""
    cfg = resolve_config(run.robot.adapters, run.adapter if name is None else name)
    factory = _load(spec(getattr(cfg, "kind")).factory)
    return factory(run, cfg)

