"""A TCP relay in front of the SDK's WebSocket server: both names of the Foxglove protocol, and an end that
never waits for a viewer.

foxglove-sdk 0.30 accepts only the subprotocol ``foxglove.sdk.v1``; older
Foxglove apps and the open-source Lichtblick offer only the protocol's
first name, ``foxglove.websocket.v1`` (the same protocol, ws-protocol
spec/v1). :class:`SubprotocolRelay` listens where the viewers connect,
reads each connection's HTTP upgrade request, and

- passes it on unchanged when it offers ``foxglove.sdk.v1``;
- offers ``foxglove.sdk.v1`` instead when it offers only
  ``foxglove.websocket.v1``, and names ``foxglove.websocket.v1`` again in
  the server's answer (the WebSocket accept key does not depend on the
  subprotocol, so nothing else changes);
- refuses anything else with ``400 Bad Request`` naming the accepted names,
  and reports the refusal once per client host and offer (a client retrying
  ten times a second is one line).

After the handshake it relays bytes both ways without looking at them. A
viewer that stops reading stops the relay reading the server's side of its
connection (asyncio's write-buffer back-pressure), so the SDK sees a slow
client and drops its oldest messages for it, as without the relay.
:meth:`SubprotocolRelay.close` aborts every connection (no closing
handshake to wait for), so the SDK's server then stops at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Callable

__all__ = ["ACCEPTED_SUBPROTOCOLS", "SDK_SUBPROTOCOL", "SubprotocolRelay", "offered_subprotocols"]

#: What the SDK's server accepts.
SDK_SUBPROTOCOL = "foxglove.sdk.v1"
#: The protocol's first name, which older Foxglove apps and Lichtblick offer.
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
#: What the relay accepts, in order of preference.
ACCEPTED_SUBPROTOCOLS = (SDK_SUBPROTOCOL, LEGACY_SUBPROTOCOL)

_HEAD_LIMIT = 64 * 1024  # an upgrade request or answer longer than this is refused
_CHUNK = 64 * 1024
_PROTOCOL_HEADER = b"sec-websocket-protocol"


def offered_subprotocols(head: bytes) -> list[str]:
    """The subprotocols an HTTP request (or answer) head names in its ``Sec-WebSocket-Protocol`` headers."""
    out: list[str] = []
    for line in head.split(b"\r\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == _PROTOCOL_HEADER:
            out += [p.strip() for p in value.decode("latin-1").split(",") if p.strip()]
    return out


def _with_subprotocol(head: bytes, protocol: str) -> bytes:
    """``head`` with its ``Sec-WebSocket-Protocol`` headers replaced by one naming ``protocol``."""
    lines = head.split(b"\r\n")
    kept = [lines[0]]
    kept += [ln for ln in lines[1:] if ln.partition(b":")[0].strip().lower() != _PROTOCOL_HEADER and ln]
    kept.append(b"Sec-WebSocket-Protocol: " + protocol.encode("latin-1"))
    return b"\r\n".join(kept) + b"\r\n\r\n"


def _refusal(offered: list[str]) -> bytes:
    text = (
        f"cdprctl live view: WebSocket subprotocol {' or '.join(ACCEPTED_SUBPROTOCOLS)} required; "
        f"offered: {', '.join(offered) or 'none'}\n"
    ).encode()
    return (
        b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\nConnection: close\r\n"
        + f"Content-Length: {len(text)}\r\n\r\n".encode()
        + text
    )


class SubprotocolRelay:
    """Relays viewers' connections from a listening socket to the SDK's server at ``upstream`` (host, port).

    :param sock: a bound TCP socket (not yet listening): :meth:`start` listens on it.
    :param upstream: where the SDK's server listens.
    :param on_refused: called once per (client host, offered subprotocols) refused, with a one-line text.
    """

    def __init__(
        self, sock: socket.socket, upstream: tuple[str, int], on_refused: Callable[[str], None] | None = None
    ) -> None:
        self._sock = sock
        self._upstream = upstream
        self._on_refused = on_refused
        self._refused: set[tuple[str, tuple[str, ...]]] = set()
        #: Connections refused (every one, also those not reported again).
        self.refused = 0
        #: Connections relayed.
        self.relayed = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.AbstractServer | None = None
        self._transports: set[asyncio.WriteTransport] = set()  # both sides of every connection: aborted at close
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None

    def start(self) -> None:
        """Listen and relay, on a thread of its own; raises what prevented listening."""
        self._thread = threading.Thread(target=self._run, name="cdprctl-live-relay", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._start_error is not None:
            raise self._start_error

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            try:
                self._sock.listen(64)
                self._server = loop.run_until_complete(asyncio.start_server(self._handle, sock=self._sock))
            except BaseException as exc:  # noqa: BLE001 - handed to start()
                self._start_error = exc
                return
            finally:
                self._ready.set()
            loop.run_forever()
        finally:
            with contextlib.suppress(Exception):
                loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._transports.add(writer.transport)
        up_writer: asyncio.StreamWriter | None = None
        try:
            try:
                head = await reader.readuntil(b"\r\n\r\n")
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError):
                return
            offered = offered_subprotocols(head)
            rewrite = False
            if SDK_SUBPROTOCOL not in offered:
                if LEGACY_SUBPROTOCOL not in offered:
                    self._refuse(writer, offered)
                    return
                head, rewrite = _with_subprotocol(head, SDK_SUBPROTOCOL), True
            up_reader, up_writer = await asyncio.open_connection(*self._upstream, limit=_HEAD_LIMIT)
            self._transports.add(up_writer.transport)
            up_writer.write(head)
            answer = await up_reader.readuntil(b"\r\n\r\n")
            if rewrite and SDK_SUBPROTOCOL in offered_subprotocols(answer):
                answer = _with_subprotocol(answer, LEGACY_SUBPROTOCOL)
            writer.write(answer)
            self.relayed += 1
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            pass  # a connection that went away (or the SDK's server, stopping)
        finally:
            for w in (writer, up_writer):
                if w is not None:
                    self._transports.discard(w.transport)
                    w.transport.abort()

    def _refuse(self, writer: asyncio.StreamWriter, offered: list[str]) -> None:
        self.refused += 1
        peer = writer.get_extra_info("peername")
        host = str(peer[0]) if peer else "?"
        writer.write(_refusal(offered))
        key = (host, tuple(offered))
        if key not in self._refused:
            self._refused.add(key)
            if self._on_refused is not None:
                self._on_refused(
                    f"refused a viewer at {host}: it offers the WebSocket subprotocols "
                    f"{', '.join(offered) or '(none)'}, not {' or '.join(ACCEPTED_SUBPROTOCOLS)} "
                    "(reported once)"
                )

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop listening and abort every connection (viewers and the SDK's side); idempotent, bounded."""
        loop, thread = self._loop, self._thread
        self._thread = None
        if loop is None or thread is None:
            self._sock.close()
            return

        def shutdown() -> None:
            if self._server is not None:
                self._server.close()
            for transport in list(self._transports):
                transport.abort()
            loop.call_later(0.05, loop.stop)  # the aborted connections' handlers end first

        with contextlib.suppress(RuntimeError):  # the loop already ended
            loop.call_soon_threadsafe(shutdown)
        thread.join(timeout_s)
        self._sock.close()


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Copy until end of stream; waits while the other side's write buffer is full (back-pressure)."""
    try:
        while data := await reader.read(_CHUNK):
            writer.write(data)
            await writer.drain()
    finally:
        writer.transport.abort()
