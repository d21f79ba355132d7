"""Periodic frames by the bus (python-can's send_periodic), recorded from the bus's own echo."""

from __future__ import annotations

import itertools
import threading
import time

import can

from cdprctl_adapters.canopen.bus import LoggedNetwork, PeriodicFrame, has_kernel_scheduler

_channels = itertools.count()


def _channel() -> str:
    return f"test-periodic-{next(_channels)}"


def test_the_virtual_bus_has_no_kernel_scheduler_and_socketcan_has():
    from can.interfaces.socketcan import SocketcanBus

    bus = can.Bus(interface="virtual", channel=_channel())
    try:
        assert not has_kernel_scheduler(bus)
    finally:
        bus.shutdown()
    assert SocketcanBus._send_periodic_internal is not can.BusABC._send_periodic_internal  # the BCM


def test_the_heartbeat_is_the_bus_s_and_is_recorded_from_its_echo(monkeypatch):
    channel = _channel()
    peer = can.Bus(interface="virtual", channel=channel)
    net = LoggedNetwork()
    net.connect(interface="virtual", channel=channel)
    sent_by_python = []
    real_send = LoggedNetwork.send_message

    def spy(self, can_id, data, remote=False):
        sent_by_python.append(can_id)
        return real_send(self, can_id, data, remote)

    monkeypatch.setattr(LoggedNetwork, "send_message", spy)
    try:
        task = net.send_periodic(0x77F, bytes([0x05]), 0.02)
        assert isinstance(task, PeriodicFrame) and not task.kernel
        got = []
        deadline = time.monotonic() + 5
        while len(got) < 5 and time.monotonic() < deadline:
            msg = peer.recv(1.0)
            if msg is not None:
                got.append(msg)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x77F, b"\x05")] * 5  # what the peer saw
        net.send_message(0x80, b"")  # a frame of the loop's: recorded once, by send_message
        time.sleep(0.1)
        task.stop()
        time.sleep(0.1)
        recorded = net.drain()
        heartbeats = [f for f in recorded if f[1] == 0x77F]
        assert len(heartbeats) >= 5 and all(f[2] == b"\x05" and f[3] == "tx" for f in heartbeats)
        assert [f[1:] for f in recorded if f[1] == 0x80] == [(0x80, b"", "tx")]  # once, not echoed again
        assert 0x77F not in sent_by_python  # not a Python timer's call of send_message
        assert net.rx_count == 0  # the echo is no received frame
        while peer.recv(0.05) is not None:  # what was sent before the stop
            pass
        assert peer.recv(0.1) is None  # stopped: nothing more
    finally:
        net.disconnect()
        peer.shutdown()


def test_a_failing_periodic_send_is_reported_once_and_ends_the_task(monkeypatch):
    net = LoggedNetwork()
    net.connect(interface="virtual", channel=_channel())
    errors: list[str] = []
    reported = threading.Event()

    def on_error(text: str) -> None:
        errors.append(text)
        reported.set()

    net.on_error = on_error
    try:

        def broken(msg, timeout=None):
            raise can.CanOperationError("bus off")

        monkeypatch.setattr(net.bus, "send", broken)
        monkeypatch.setattr(can.broadcastmanager, "log", _Quiet())
        task = net.send_periodic(0x77F, b"\x05", 0.01)
        assert reported.wait(5)
        time.sleep(0.1)
        assert task.stopped
        assert errors == ["periodic frame 0x77F not sent: CanOperationError: bus off"]
    finally:
        net.disconnect()


class _Quiet:
    """Stands in for python-can's module logger (it logs the exception before calling on_error)."""

    def exception(self, *_a, **_k) -> None:
        pass
