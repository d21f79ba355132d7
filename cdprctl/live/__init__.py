"""The live view: a run log's topics served to the Foxglove app over its WebSocket protocol while the robot moves.

``cdprctl run --live [HOST:PORT]`` serves every topic of the MCAP log, with
the same schema names, JSON Schemas and message bytes (``/can/frames``
thinned to 100 frames/s), plus a stop service that ends the run as Ctrl-C
does. The Foxglove SDK (``foxglove-sdk``) is an optional extra, ``[live]``.

- :mod:`~cdprctl.live.sink`: :class:`LiveSink`, the log's second sink; a
  bounded, drop-oldest queue emptied by a publisher thread, so the control
  loop never waits for a viewer.
- :mod:`~cdprctl.live.server`: :class:`LiveServer`, the SDK's server, its
  channels and the stop service.

Commands use :func:`serve_live` around their work and hand its
:attr:`LiveServer.sink` to their run log (``run_experiment(log_sinks=…)``,
or :meth:`~cdprctl.runlog.RunLog.attach_sink` directly).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import TYPE_CHECKING, TextIO

from .server import DEFAULT_ADDRESS, LIVE_EXTRA, STOP_REASON, STOP_SERVICE, LiveServer, parse_address, require_sdk
from .sink import LiveSink, LiveStats

if TYPE_CHECKING:  # pragma: no cover - typing only
    from ..runner.loop import StopRequest

__all__ = [
    "DEFAULT_ADDRESS",
    "LIVE_EXTRA",
    "STOP_REASON",
    "STOP_SERVICE",
    "LiveServer",
    "LiveSink",
    "LiveStats",
    "check_live",
    "parse_address",
    "require_sdk",
    "serve_live",
]


def check_live(address: str | None) -> None:
    """Check ``--live`` before anything is written or moved: the SDK is installed and the address parses."""
    if address is not None:
        require_sdk()
        parse_address(address)


@contextlib.contextmanager
def serve_live(
    address: str | None, stop: StopRequest | None, *, name: str = "cdprctl", out: TextIO | None = None
) -> Iterator[LiveServer | None]:
    """Serve a live view on ``address`` for the block (None: no server, the block gets None).

    Says where it listens on ``out`` (default stderr) and, at the end, what
    it served and dropped. ``stop`` is the command's stop request, which the
    stop service sets.
    """
    if address is None:
        yield None
        return
    out = out if out is not None else sys.stderr
    server = LiveServer(address, stop, name=name)
    out.write(
        f"cdprctl: live view on {server.url} from the run's start (Foxglove: Open connection > "
        f"Foxglove WebSocket); stop service {STOP_SERVICE}\n"
    )
    out.flush()
    try:
        yield server
    finally:
        s = server.close()
        out.write(
            f"cdprctl: live view served {s.published} messages, dropped {s.dropped} (queue full), "
            f"thinned {s.throttled} (/can/frames)\n"
        )
        out.flush()
