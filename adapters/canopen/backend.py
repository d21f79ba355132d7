"""The CAN backends' factories and ``hw check``: the one module that imports both the winches and the hil robot.

:func:`create` builds the ``canopen`` backend (the real winches plus a
camera adapter); the ``hil`` backend is built by :func:`.hil.create`;
:func:`check` connects to either, reports every drive and moves nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from cdprctl.adapter import Backend, Clock, WallClock, WinchState
from cdprctl.errors import AdapterError, ProfileError

from . import hil
from .bus import LoggedNetwork
from .config import CanopenConfig
from .drives import DriveReport
from .winches import CanopenWinches, check_cable_count, check_period, quiet_stop


def open_network(cfg: CanopenConfig, clock: Clock) -> LoggedNetwork:
    """Open the configured python-can bus; AdapterError (exit 2) when it cannot be opened."""
    net = LoggedNetwork(time_fn=clock.now)
    try:
        net.connect(interface=cfg.interface, channel=cfg.channel, bitrate=cfg.bitrate)
    except Exception as exc:  # noqa: BLE001 - python-can raises many types for a missing interface
        raise AdapterError(
            f"cannot open CAN interface '{cfg.interface}' channel '{cfg.channel}' at "
            f"{cfg.bitrate} bit/s: {type(exc).__name__}: {exc}"
        ) from None
    return net


def connect_winches(run: Any, cfg: CanopenConfig) -> CanopenWinches:
    """Open the bus and connect the winches (no camera): what ``hw check`` and :func:`create` use."""
    check_cable_count(run, cfg)
    check_period(run, cfg)
    clock = WallClock()
    net = open_network(cfg, clock)
    winches = CanopenWinches(cfg, net, clock, run.task.dt_s, run.robot.cables.max_speed_m_s)
    try:
        winches.connect()
    except BaseException:
        quiet_stop(winches)
        raise
    return winches


def create(run: Any, cfg: CanopenConfig) -> Backend:
    """The ``canopen`` backend: these winches plus the camera of the adapter ``cfg.camera``."""
    from cdprctl import adapter

    check_period(run, cfg)  # before the camera is opened too
    if cfg.camera is None:
        raise ProfileError(
            "the canopen winches have no camera: name the camera adapter here", field=f"adapters.{run.adapter}.camera"
        )
    cam_backend = adapter.create(run, cfg.camera)
    try:
        winches = connect_winches(run, cfg)
    except BaseException:
        cam_backend.close()
        raise
    use_origin = getattr(cam_backend.camera, "use_time_origin", None)
    if use_origin is not None:  # one time base for the whole log: the winches' clock
        use_origin(winches.clock.origin)
    return Backend(
        name=run.adapter,
        winches=winches,
        camera=cam_backend.camera,
        clock=winches.clock,
        truth=None,
        parts=[cam_backend],
    )


def check(run: Any) -> list[DriveReport]:
    """``cdprctl hw check``: connect to the run's adapter (canopen or hil), report every drive, move nothing."""
    return check_state(run)[0]


def check_state(run: Any) -> tuple[list[DriveReport], WinchState]:
    """:func:`check`'s reports and the winches' reading (lengths, tensions where the drives report them)."""
    from cdprctl import adapter

    cfg = adapter.resolve_config(run.robot.adapters, run.adapter)
    kind = getattr(cfg, "kind", None)
    if kind == "hil":
        backend = hil.create(run, cfg)
        winches = backend.winches
        closer: Callable[[], None] = backend.close
    elif kind == "canopen":
        winches = connect_winches(run, cfg)
        closer = winches.stop
    else:
        raise ProfileError(
            f"adapter '{run.adapter}' is of kind '{kind}', not a CAN backend (canopen or hil)", field="--adapter"
        )
    try:
        assert isinstance(winches, CanopenWinches)
        return winches.check(), winches.read()
    finally:
        closer()
