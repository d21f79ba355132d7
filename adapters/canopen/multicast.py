"""A CAN bus between the processes of one machine: python-can's ``udp_multicast`` interface, with its own frames told apart.

python-can's ``udp_multicast`` bus sends each frame as one UDP datagram to
an IP multicast group. On Linux the kernel loops every datagram back to each
socket of the group on the machine, the sender's own included, and python-can
4.6 hands those back as frames received from another node (and refuses
``receive_own_messages``). :class:`ProcessBus` marks every frame it sends with
a token of its own (the packed frame's ``channel`` field) and, on receipt,
drops its own frames or, with ``receive_own_messages``, returns them as an
echo (``is_rx`` false), as the ``virtual`` and ``socketcan`` buses do.

Isolation: Linux delivers a multicast datagram to every socket bound to its
port that joined *any* group (``IP_MULTICAST_ALL``, on by default), so two
buses on one port hear each other whatever their groups. :class:`ProcessBus`
turns that off (IPv4), and :func:`fresh_group` picks a random group in
239.0.0.0/8 (administratively scoped) and a port free at the time:
parallel runs (test workers, two rehearsals) never share a bus. The frames
are sent with a TTL of 0: they never leave the machine.
"""

from __future__ import annotations

import copy
import os
import random
import socket
from typing import Any

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import unpack_message

#: Linux's IP_MULTICAST_ALL socket option (``<linux/in.h>``; Python's socket module does not name it).
IP_MULTICAST_ALL = 49


class ProcessBus(UdpMulticastBus):  # type: ignore[misc]
    """``udp_multicast`` that knows its own frames: dropped, or echoed with ``is_rx`` false (``receive_own_messages``).

    ``echo_ids``, when set, limits the echo to frames with these CAN ids (the others of its own are dropped
    unread, as without ``receive_own_messages``).
    """

    def __init__(self, channel: str, port: int, receive_own_messages: bool = False, **kwargs: Any) -> None:
        kwargs.pop("bitrate", None)  # canopen passes the drives' bit rate; a datagram has none
        kwargs.setdefault("hop_limit", 0)  # this machine only
        super().__init__(channel=channel, port=port, **kwargs)
        self._echo = receive_own_messages
        self.echo_ids: set[int] | None = None
        token = f"cdprctl-{os.getpid()}-{os.urandom(6).hex()}"
        # one token for the frames to echo, one of the same length for the others: neither holds the other
        self._token_echo, self._token_mute = f"{token}:e", f"{token}:m"
        self._echo_bytes, self._mute_bytes = self._token_echo.encode(), self._token_mute.encode()
        sock = self._multicast._socket
        if sock.family == socket.AF_INET:
            try:  # only the group this bus joined, not every group joined on its port
                sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
            except OSError:  # not Linux: the port alone keeps buses apart
                pass

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` marked as this bus's (a copy: the caller's message is left as it was)."""
        tagged = copy.copy(msg)
        ids = self.echo_ids
        echo = self._echo and (ids is None or msg.arbitration_id in ids)
        tagged.channel = self._token_echo if echo else self._token_mute
        super().send(tagged, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # python-can's, with this bus's own frames recognised before unpacking: dropped at the cost of a bytes
        # search (a token, 30 bytes, cannot occur in another bus's frame of at most 8 data bytes)
        result = self._multicast.recv(timeout)
        if not result:
            return None, False
        data, _, timestamp = result
        if self._mute_bytes in data:
            return None, False
        own = self._echo_bytes in data
        try:
            msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc
        msg.is_rx = not own
        return msg, False


def fresh_group() -> tuple[str, int]:
    """A random IPv4 multicast group in 239.0.0.0/8 and a UDP port free now: a bus of its own."""
    rng = random.SystemRandom()
    group = f"239.{rng.randrange(1, 255)}.{rng.randrange(0, 256)}.{rng.randrange(1, 255)}"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        port = int(s.getsockname()[1])
    return group, port
