"""A canopen network that records and counts every CAN frame it sends and receives.

The winch backend writes the recorded frames to ``/can/frames`` from the
control-loop thread (the MCAP log is not thread-safe; frames arrive on
python-can's notifier thread and wait here in a thread-safe deque).

Periodic frames (the master heartbeat) are the bus's: python-can's
``BusABC.send_periodic``, which on SocketCAN is the kernel's broadcast
manager (BCM: the frames go out on time whatever this process does, a
garbage collection or a stalled interpreter included) and on interfaces
without a scheduler of their own (the virtual bus of ``hil``) python-can's
threaded fallback. They are recorded from the bus's own echo (the network
is opened with ``receive_own_messages``): what ``/can/frames`` shows is
what the bus sent, not what a timer meant to send.

The SYNC stays with the control loop on every interface: its phase is tied
to the period's RPDOs (the drives apply the targets received before it), so
a scheduler sending it on its own would need the loop to lock onto the
scheduler's grid instead of its clock; :func:`has_kernel_scheduler` tells
which buses could do it.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

import can
import canopen
from can.broadcastmanager import ThreadBasedCyclicSendTask

#: One recorded frame: (run time s, CAN id, data, "tx" | "rx").
Frame = tuple[float, int, bytes, str]


def frame_bits(dlc: int, extended: bool = False) -> int:
    """Bits a data frame occupies on the wire, worst-case bit stuffing included, plus the 3-bit interframe space.

    Standard frame: 44 + 8·DLC bits before stuffing, of which 34 + 8·DLC are
    stuffed (at most one stuff bit per 4 after the first).
    """
    base, stuffed = (64, 54) if extended else (44, 34)
    n = stuffed + 8 * dlc
    return base + 8 * dlc + (n - 1) // 4 + 3


class _ReceivedOnly(can.Listener):
    """Hands a listener (canopen's) the frames received from the bus, not the echo of this network's own."""

    def __init__(self, listener: can.Listener):
        self.listener = listener

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_rx:
            self.listener.on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        self.listener.on_error(exc)


class _RxListener(can.Listener):
    """Records received frames and reports bus errors."""

    def __init__(self, net: LoggedNetwork):
        self.net = net

    def on_message_received(self, msg: can.Message) -> None:
        net = self.net
        if not msg.is_rx:  # the echo of a frame this network sent: recorded here only when the bus sent it
            if net.record and msg.arbitration_id in net._periodic_ids and not msg.is_error_frame:
                net.frames.append((net.time_fn(), msg.arbitration_id, bytes(msg.data), "tx"))
            return
        if msg.is_error_frame:
            net._report_error(f"error frame received (id 0x{msg.arbitration_id:X}, data {bytes(msg.data).hex()})")
            return
        if net.record:
            net.frames.append((net.time_fn(), msg.arbitration_id, bytes(msg.data), "rx"))
        with net._rx_cond:
            net.rx_count += 1
            net._rx_cond.notify_all()

    def on_error(self, exc: Exception) -> None:
        """A receive error: flag it, then clear it from the notifier.

        python-can's notifier keeps receiving after an error a listener handled,
        but stores it in ``notifier.exception``, which canopen's
        ``Network.check`` (called after every send) would re-raise forever: the
        safe stop could then send nothing. The fault is flagged once here.
        """
        self.net._report_error(f"{type(exc).__name__}: {exc}")
        notifier = self.net.notifier
        if notifier is not None and notifier.exception is exc:
            notifier.exception = None


def has_kernel_scheduler(bus: can.BusABC) -> bool:
    """Whether ``bus`` sends periodic frames with a scheduler of its own (SocketCAN's BCM, an adapter's
    firmware) rather than python-can's threaded fallback."""
    return type(bus)._send_periodic_internal is not can.BusABC._send_periodic_internal


class PeriodicFrame:
    """A frame the bus sends every ``period`` s (python-can's cyclic task; canopen's ``PeriodicMessageTask``
    interface: ``stop``, ``update``)."""

    def __init__(self, net: LoggedNetwork, can_id: int, data: bytes, period: float, remote: bool = False):
        self.net, self.can_id, self.period = net, can_id, period
        bus = net.bus
        if bus is None:
            raise RuntimeError("not connected to a CAN bus")
        self._msg = can.Message(
            arbitration_id=can_id, data=bytes(data or b""), is_extended_id=can_id > 0x7FF, is_remote_frame=remote
        )
        self.stopped = False  #: set when stopped or when a send failed (the task has ended)
        self.kernel = has_kernel_scheduler(bus)
        # python-can's threaded fallback is made stopped, to share canopen's send lock and report its errors
        task = bus.send_periodic(
            self._msg, period, autostart=self.kernel, modifier_callback=None if self.kernel else self._count
        )
        self._task = task
        if isinstance(task, ThreadBasedCyclicSendTask):
            task.send_lock = net.send_lock  # one lock for every bus.send of this network
            task.on_error = self._on_error
            task.start()

    def _count(self, msg: can.Message) -> None:
        self.net.count_sent()  # before the send: a peer waiting for it waits until it arrives

    def _on_error(self, exc: Exception) -> bool:
        self.stopped = True
        self.net._report_error(f"periodic frame 0x{self.can_id:X} not sent: {type(exc).__name__}: {exc}")
        return False  # the task ends

    def stop(self) -> None:
        """Stop sending."""
        self.stopped = True
        self._task.stop()

    def join(self, timeout: float) -> None:
        """Wait for python-can's sending thread to end after :meth:`stop` (a kernel scheduler has none)."""
        thread = getattr(self._task, "thread", None)
        if isinstance(thread, threading.Thread) and thread is not threading.current_thread():
            thread.join(timeout)

    def update(self, data: bytes) -> None:
        """Send ``data`` from now on."""
        self._msg = can.Message(arbitration_id=self.can_id, data=bytes(data), is_extended_id=self._msg.is_extended_id)
        if isinstance(self._task, can.ModifiableCyclicTaskABC):
            self._task.modify_data(self._msg)


class LoggedNetwork(canopen.Network):
    """``canopen.Network`` that records every frame (if ``record``) and counts frames both ways.

    ``time_fn`` stamps recorded frames (the run clock); ``on_error`` is called
    (from any thread) when the bus reports an error or a periodic send fails.
    """

    NOTIFIER_CYCLE = 0.05  # the notifier's receive timeout: how long disconnect may wait for its thread

    def __init__(self, *, record: bool = True, time_fn: Callable[[], float] | None = None, max_frames: int = 1_000_000):
        super().__init__()
        self.record = record
        self.frames: collections.deque[Frame] = collections.deque(maxlen=max_frames)
        t0 = time.monotonic()
        self.time_fn: Callable[[], float] = time_fn or (lambda: time.monotonic() - t0)
        self.on_error: Callable[[str], None] | None = None
        self.bus_error: str | None = None
        self.tx_count = 0
        self.rx_count = 0
        self._tx_lock = threading.Lock()  # the loop's sends and the periodic task's thread both count
        self._rx_cond = threading.Condition()
        self.listeners[:] = [_ReceivedOnly(listener) for listener in self.listeners]
        self.listeners.append(_RxListener(self))
        self._tasks: list[PeriodicFrame] = []
        self._tasks_lock = threading.Lock()
        self._periodic_ids: set[int] = set()

    # ------------------------------------------------------------ sending

    def check(self) -> None:
        """Report a stored receive error instead of raising it (canopen raises it on every later send).

        The error was flagged through ``on_error`` when it happened; raising it
        again from each send would make every frame after one transient
        receive error fail, the safe stop's included.
        """
        notifier = self.notifier
        exc = notifier.exception if notifier is not None else None
        if exc is not None:
            notifier.exception = None
            self._report_error(f"{type(exc).__name__}: {exc}")

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send one frame (thread-safe) and record it; a bus error propagates as ``can.CanError``."""
        super().send_message(can_id, data, remote)
        if self.record:
            self.frames.append((self.time_fn(), can_id, bytes(data), "tx"))
        self.count_sent()

    def count_sent(self) -> None:
        """One more frame sent (thread-safe: ``+=`` on an attribute is not atomic across threads)."""
        with self._tx_lock:
            self.tx_count += 1

    def connect(self, *args: Any, **kwargs: Any) -> LoggedNetwork:
        """Open the python-can bus as canopen does; a recording network has its own frames echoed back (the
        module's text). ``interface="udp_multicast"`` (a bus between processes, ``channel`` a multicast group,
        ``port``) opens :class:`~.multicast.ProcessBus`, which tells its own frames from the others'."""
        if self.record:
            kwargs.setdefault("receive_own_messages", True)
        if kwargs.get("interface") == "udp_multicast" and self.bus is None:
            from .multicast import ProcessBus

            options = {k: v for k, v in kwargs.items() if k != "interface"}
            self.bus = bus = ProcessBus(*args, **options)
            bus.echo_ids = self._periodic_ids  # the only echoes recorded: the others are dropped unread
        super().connect(*args, **kwargs)
        return self

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> PeriodicFrame:
        """Have the bus send a frame every ``period`` s; returns a task with ``stop``/``update``.

        Its frames are recorded from the bus's echo. Those of python-can's threaded fallback are counted in
        ``tx_count`` as they go out (the peers' ``rx_count`` counts them: a lock-stepped clock compares the
        two); a kernel scheduler's are not (no lock-step runs on a real bus).
        """
        with self._tasks_lock:
            self._periodic_ids.add(can_id)
            task = PeriodicFrame(self, can_id, data, period, remote)
            self._tasks.append(task)
        return task

    # ----------------------------------------------------------- receiving

    def _report_error(self, text: str) -> None:
        if self.bus_error is None:
            self.bus_error = text
        if self.on_error is not None:
            self.on_error(text)

    def wait_rx(self, count: int, timeout: float) -> bool:
        """Wait until at least ``count`` frames have been received; False on timeout."""
        with self._rx_cond:
            return self._rx_cond.wait_for(lambda: self.rx_count >= count, timeout)

    def drain(self) -> list[Frame]:
        """Take the recorded frames out (oldest first)."""
        out = []
        pop = self.frames.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def disconnect(self) -> None:
        """Stop the periodic frames, then disconnect as canopen does."""
        with self._tasks_lock:
            tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.stop()
        for task in tasks:  # none is inside a send when the bus shuts down
            task.join(task.period + 0.5)
        if self.bus is not None:
            super().disconnect()
