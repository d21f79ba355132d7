"""A minimal client of the Foxglove WebSocket protocol, written from its specification (ws-protocol, spec/v1).

It stands in for the Foxglove app in the live-view tests, independent of the
SDK that serves: the handshake offers the subprotocol ``foxglove.sdk.v1``
(the only name foxglove-sdk 0.30 servers accept) and the original name of the same
protocol, ``foxglove.websocket.v1``.

Text frames are JSON with an ``op``: the server sends ``serverInfo``,
``advertise``, ``unadvertise``, ``advertiseServices``, ``status``,
``serviceCallFailure``; the client sends ``subscribe`` and ``unsubscribe``.
Binary frames start with an opcode byte, all integers little-endian:

- server 0x01 message data: uint32 subscription id, uint64 log time (ns), payload;
- server 0x02 time: uint64 timestamp (ns);
- server 0x03 service call response: uint32 service id, uint32 call id,
  uint32 encoding length, encoding, payload;
- client 0x02 service call request: the same layout as the response.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import time
from typing import Any
from urllib.parse import urlparse

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]

_MESSAGE_DATA, _TIME, _SERVICE_RESPONSE = 0x01, 0x02, 0x03
_SERVICE_REQUEST = 0x02


class FoxgloveClient:
    """One connection: what the server advertised, the messages of each subscription, service responses.

    :param url: ``ws://HOST:PORT``.
    :param timeout: how long to keep trying to connect, and the socket timeout.
    :param recv_buffer: if given, the socket's SO_RCVBUF (a viewer that
        stops reading fills a small buffer at once).
    :param subprotocols: what the handshake offers (older Foxglove apps and
        Lichtblick offer only ``foxglove.websocket.v1``).
    """

    def __init__(
        self,
        url: str,
        *,
        timeout: float = 10.0,
        recv_buffer: int | None = None,
        subprotocols: list[str] = SUBPROTOCOLS,
    ) -> None:
        u = urlparse(url)
        deadline = time.monotonic() + timeout
        while True:  # the server may not be up yet (a run starts serving with its first message)
            sock = socket.socket(socket.AF_INET6 if ":" in (u.hostname or "") else socket.AF_INET)
            if recv_buffer is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
            sock.settimeout(timeout)
            try:
                sock.connect((u.hostname, u.port))
                break
            except ConnectionRefusedError:
                sock.close()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(
            connect(url, sock=sock, subprotocols=subprotocols, max_size=None, open_timeout=timeout, ping_interval=None)
        )
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.services: dict[str, dict[str, Any]] = {}  # name -> advertised service
        self.messages: dict[int, list[tuple[int, bytes]]] = {}  # subscription id -> (log time, payload)
        self.responses: dict[int, tuple[str, bytes]] = {}  # call id -> (encoding, payload)
        self.failures: dict[int, str] = {}  # call id -> message
        self.statuses: list[dict[str, Any]] = []
        self._next_sub = 1
        self._next_call = 1

    def close(self) -> None:
        """Close the connection."""
        self._stack.close()

    # ------------------------------------------------------------ receiving

    def pump(self, timeout: float) -> bool:
        """Handle one frame from the server; False if none came within ``timeout`` seconds or the server closed."""
        try:
            frame = self.ws.recv(timeout=timeout)
        except (TimeoutError, ConnectionClosed):
            return False
        if isinstance(frame, str):
            self._on_text(json.loads(frame))
        else:
            self._on_binary(frame)
        return True

    def _on_text(self, msg: dict[str, Any]) -> None:
        op = msg["op"]
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
        elif op == "unadvertise":
            gone = set(msg["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif op == "advertiseServices":
            for s in msg["services"]:
                self.services[s["name"]] = s
        elif op == "serviceCallFailure":
            self.failures[msg["callId"]] = msg["message"]
        elif op == "status":
            self.statuses.append(msg)

    def _on_binary(self, data: bytes) -> None:
        opcode = data[0]
        if opcode == _MESSAGE_DATA:
            sub_id, log_time = struct.unpack_from("<IQ", data, 1)
            self.messages.setdefault(sub_id, []).append((log_time, bytes(data[13:])))
        elif opcode == _SERVICE_RESPONSE:
            _service_id, call_id, n = struct.unpack_from("<III", data, 1)
            encoding = bytes(data[13 : 13 + n]).decode("ascii")
            self.responses[call_id] = (encoding, bytes(data[13 + n :]))
        # _TIME and anything newer: not needed here

    def wait_for(self, condition: Any, timeout: float, what: str) -> None:
        """Handle frames until ``condition()`` holds; AssertionError naming ``what`` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while not condition():
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out waiting for {what}")
            self.pump(min(left, 0.5))

    # ------------------------------------------------------------ requests

    def subscribe(self, topic: str, timeout: float = 10.0) -> int:
        """Subscribe to ``topic`` once it is advertised; returns the subscription id."""
        self.wait_for(lambda: topic in self.channels, timeout, f"the channel {topic}")
        sub_id, self._next_sub = self._next_sub, self._next_sub + 1
        self.messages[sub_id] = []
        self.ws.send(
            json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": self.channels[topic]["id"]}]})
        )
        return sub_id

    def call(self, service: str, request: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
        """Call ``service`` with a JSON ``request``; returns the decoded JSON response."""
        self.wait_for(lambda: service in self.services, timeout, f"the service {service}")
        call_id, self._next_call = self._next_call, self._next_call + 1
        encoding = b"json"
        head = struct.pack("<BIII", _SERVICE_REQUEST, self.services[service]["id"], call_id, len(encoding))
        self.ws.send(head + encoding + json.dumps(request).encode())
        self.wait_for(
            lambda: call_id in self.responses or call_id in self.failures, timeout, f"the response of {service}"
        )
        if call_id in self.failures:
            raise AssertionError(f"{service} failed: {self.failures[call_id]}")
        encoding_got, payload = self.responses[call_id]
        assert encoding_got == "json"
        return json.loads(payload)
