"""The Foxglove WebSocket server of a live view (``foxglove-sdk``, the optional extra ``[live]``).

:class:`LiveServer` starts the SDK's server on its own
:class:`foxglove.Context` (nothing else of the process reaches it), turns
each channel the run log registers into a Foxglove channel with the same
topic, schema name and JSON Schema, and serves the messages a
:class:`~cdprctl.live.sink.LiveSink` queues. The SDK keeps a bounded backlog
per viewer and drops its oldest messages when a viewer does not read, so a
stalled viewer costs the publisher thread nothing either.

The stop service (:data:`STOP_SERVICE`) sets the command's
:class:`~cdprctl.runner.loop.StopRequest`, as SIGINT does: the run ends at
its next period with a safe stop, status ``aborted``, the log finalised, and
the CLI exits with 130.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import orjson

from ..errors import InputError
from .proxy import SubprotocolRelay
from .sink import DEFAULT_QUEUE_SIZE, LiveSink, LiveStats

if TYPE_CHECKING:  # pragma: no cover - typing only
    from ..runner.loop import StopRequest

__all__ = ["DEFAULT_ADDRESS", "LIVE_EXTRA", "STOP_SERVICE", "LiveServer", "parse_address", "require_sdk"]

#: Where ``--live`` without a value listens (this machine only; give 0.0.0.0:PORT to serve the lab network).
DEFAULT_ADDRESS = "127.0.0.1:8765"
#: Name of the stop service in Foxglove's Service Call panel.
STOP_SERVICE = "/cdprctl/stop"
#: How the optional dependency is installed.
LIVE_EXTRA = 'pip install -e ".[live]" (foxglove-sdk)'
#: The longest :meth:`LiveServer.close` takes (s).
CLOSE_TIMEOUT_S = 2.0
#: The stop reason a run records when the stop service ended it ("interrupted by …").
STOP_REASON = f"the live view's stop service {STOP_SERVICE}"

_STOP_REQUEST_SCHEMA = {
    "title": "cdprctl.StopRequest",
    "description": "Ends the run as Ctrl-C does (safe stop, status aborted, exit 130). No fields needed: send {}.",
    "type": "object",
    "properties": {},
}
_STOP_RESPONSE_SCHEMA = {
    "title": "cdprctl.StopResponse",
    "type": "object",
    "properties": {
        "stopping": {"type": "boolean", "description": "true: the run ends at its next control period"},
        "reason": {"type": "string", "description": "the stop reason the run records"},
    },
    "required": ["stopping", "reason"],
}


def _warn(text: str) -> None:
    sys.stderr.write(f"cdprctl: live view: {text}\n")
    sys.stderr.flush()


def require_sdk() -> Any:
    """The ``foxglove`` module; an :class:`~cdprctl.errors.InputError` naming the extra when it is not installed."""
    try:
        import foxglove
        from foxglove.websocket import Capability  # noqa: F401 - the server part, absent on some platforms
    except ImportError:
        raise InputError(f"the live view needs the optional extra [live]: {LIVE_EXTRA}", field="--live") from None
    return foxglove


def parse_address(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT``, ``[IPv6]:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1).

    Port 0 asks for a free one (:class:`LiveServer` chooses it).
    """
    text = text.strip()
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise InputError(f"expected HOST:PORT (e.g. {DEFAULT_ADDRESS}), got {text!r}", field="--live") from None
    if not 0 <= port <= 65535:
        raise InputError(f"port must be 0–65535, got {port}", field="--live")
    if not host.replace("-", "").replace(".", "").isalnum():
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise InputError(f"not a host name or IP address: {host!r}", field="--live") from None
    return host, port


def _bound_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``port`` on ``host`` (for 0, a port the system chooses), not yet listening: the port is
    the run's from now on, and a viewer trying it before the server starts is refused. InputError otherwise."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is no conflict
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise InputError(f"cannot serve the live view on {host}:{port}: {exc.strerror}", field="--live") from None
    return sock


class LiveServer:
    """A Foxglove WebSocket server serving a run log's topics, with the stop service.

    :param address: ``HOST:PORT`` (see :func:`parse_address`).
    :param stop: the command's stop request, set by the stop service; None
        serves no stop service.
    :param name: the server name Foxglove shows.
    :param queue_size: the :class:`~cdprctl.live.sink.LiveSink` queue length.
    :param backlog: messages the SDK buffers per viewer before it drops the oldest.

    The address is bound (a free port chosen for port 0) at once; the
    server starts with the first message the sink receives (:meth:`start`).
    Attach :attr:`sink` to a :class:`~cdprctl.runlog.RunLog`
    (:meth:`~cdprctl.runlog.RunLog.attach_sink`); call :meth:`close` at the end.

    Viewers connect to a :class:`~cdprctl.live.proxy.SubprotocolRelay` at the
    address, which accepts both names of the protocol and relays to the SDK's
    server on a loopback port of its own; :meth:`close` aborts the viewers'
    connections, so it ends within :data:`CLOSE_TIMEOUT_S` whatever they do.
    """

    def __init__(
        self,
        address: str,
        stop: StopRequest | None,
        *,
        name: str = "cdprctl",
        queue_size: int = DEFAULT_QUEUE_SIZE,
        backlog: int = 256,
    ) -> None:
        self._fg = require_sdk()
        # the SDK logs an error for each viewer whose connection ends without a closing handshake (every one
        # at close(), which aborts them); a viewer going away is no error of the run
        logging.getLogger("foxglove.websocket.connected_client").setLevel(logging.CRITICAL)
        self.host, port = parse_address(address)
        self._sock = _bound_socket(self.host, port)
        #: The port it listens on (a free one chosen now when the address gave 0).
        self.port: int = int(self._sock.getsockname()[1])
        self._relay: SubprotocolRelay | None = None
        self._name, self._backlog = name, backlog
        self._stop = stop
        self._context = self._fg.Context()
        self._channels: list[Any] = []
        self._index_by_topic: dict[str, int] = {}
        self._server: Any = None  # the SDK's server; False when it failed to start
        #: Stop-service calls answered.
        self.stop_calls = 0
        self.sink = LiveSink(
            self._publish, on_channel=self._add_channel, on_first_message=self.start, queue_size=queue_size
        )

    def start(self) -> None:
        """Start serving (idempotent); the sink calls it with the run's first message.

        By then the log has registered its channels, and a viewer that
        connects gets them all in its first advertisement: foxglove-sdk 0.30
        answers "Unknown channel ID" to a subscription that reaches it while
        it is still advertising a channel just created, which a viewer that
        subscribes at once (a saved layout) would hit.
        """
        if self._server is not None:
            return
        from foxglove.websocket import Capability

        services = [self._stop_service()] if self._stop is not None else []
        try:
            self._server = self._fg.start_server(
                name=self._name,
                host="127.0.0.1",  # the relay's side only; viewers connect to the relay
                port=0,
                context=self._context,
                capabilities=[Capability.Services] if services else [],
                supported_encodings=["json"],
                services=services,
                server_listener=self._listener(),
                message_backlog_size=self._backlog,
            )
            self._relay = SubprotocolRelay(self._sock, ("127.0.0.1", int(self._server.port)), _warn)
            self._relay.start()
        except Exception as exc:  # noqa: BLE001 - the SDK's RuntimeError, or an OSError listening
            # the run is under way (this is its first message): it goes on, with Ctrl-C as its stop
            sys.stderr.write(
                f"cdprctl: warning: the live view could not start on {self.host}:{self.port} ({exc}); "
                "the run goes on without it\n"
            )
            sys.stderr.flush()
            if self._server:
                threading.Thread(target=self._server.stop, daemon=True).start()
            self._server = False

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``, what Foxglove's "Open connection" asks for."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def serving(self) -> bool:
        """Whether the server has started (at the run's first message) and not yet stopped."""
        return bool(self._server)

    # ------------------------------------------------------------ channels and messages

    def _add_channel(self, index: int, topic: str, schema_name: str, schema: bytes) -> None:
        self._index_by_topic[topic] = index  # before the channel exists: a subscription can come at once
        fg = self._fg
        self._channels.append(
            fg.Channel(
                topic,
                schema=fg.Schema(name=schema_name, encoding="jsonschema", data=schema),
                message_encoding="json",
                context=self._context,
            )
        )

    def _publish(self, index: int, log_time: int, data: bytes) -> None:
        self._channels[index].base.log(data, log_time)

    def _listener(self) -> Any:
        from foxglove.websocket import ServerListener

        sink, by_topic = self.sink, self._index_by_topic

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                index = by_topic.get(channel.topic)
                if index is not None:
                    sink.subscribe(index)

            def on_unsubscribe(self, client: Any, channel: Any) -> None:
                index = by_topic.get(channel.topic)
                if index is not None:
                    sink.unsubscribe(index)

        return Listener()

    # ------------------------------------------------------------ the stop service

    def _stop_service(self) -> Any:
        fg = self._fg

        def schema(doc: dict[str, Any]) -> Any:
            return fg.MessageSchema(
                encoding="json", schema=fg.Schema(name=doc["title"], encoding="jsonschema", data=orjson.dumps(doc))
            )

        return fg.Service(
            name=STOP_SERVICE,
            handler=self._on_stop,
            schema=fg.ServiceSchema(
                name="cdprctl.Stop", request=schema(_STOP_REQUEST_SCHEMA), response=schema(_STOP_RESPONSE_SCHEMA)
            ),
        )

    def _on_stop(self, request: Any) -> bytes:
        """Set the stop request as SIGINT does (a signal that came first keeps its reason)."""
        stop = self._stop
        assert stop is not None
        self.stop_calls += 1
        first = stop.reason is None
        stop.reason = stop.reason or STOP_REASON
        if first:
            sys.stderr.write(f"cdprctl: stop requested from the live view (client {request.client_id})\n")
            sys.stderr.flush()
        return orjson.dumps({"stopping": True, "reason": f"interrupted by {stop.reason}"})

    # ------------------------------------------------------------ lifetime

    def close(self) -> LiveStats:
        """Publish what is queued, stop the server and return the sink's counters; idempotent.

        Bounded by :data:`CLOSE_TIMEOUT_S` whatever the viewers do (one that
        stopped reading included): the relay aborts their connections, and
        the SDK's stop is waited for only until then (its thread is left to
        end by itself; it holds nothing of the run).
        """
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        stats = self.sink.close(timeout_s=0.5)
        relay, server = self._relay, self._server
        self._relay, self._server = None, False
        if relay is not None:
            relay.close(timeout_s=0.5)
        else:
            self._sock.close()
        if server:
            stopping = threading.Thread(target=server.stop, name="cdprctl-live-stop", daemon=True)
            stopping.start()
            stopping.join(max(0.0, deadline - time.monotonic()))
        return stats
