"""A canopen network that records and counts every CAN frame it sends and receives.

The winch backend writes the recorded frames to ``/can/frames`` from the
control-loop thread (the MCAP log is not thread-safe; frames arrive on
python-can's notifier thread and wait here in a thread-safe deque).
Periodic frames (heartbeats) go through one scheduler thread per network
and through :meth:`LoggedNetwork.send_message`, so they are recorded too.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import can
import canopen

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


class _RxListener(can.Listener):
    """Records received frames and reports bus errors."""

    def __init__(self, net: LoggedNetwork):
        self.net = net

    def on_message_received(self, msg: can.Message) -> None:
        net = self.net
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


class _Task:
    """A periodic frame of :class:`LoggedNetwork`'s scheduler (canopen's ``PeriodicMessageTask`` interface)."""

    def __init__(self, net: LoggedNetwork, can_id: int, data: bytes, period: float):
        self.net, self.can_id, self.data, self.period = net, can_id, bytes(data or b""), period
        self.due = time.monotonic()
        self.stopped = False

    def stop(self) -> None:
        """Stop sending."""
        self.stopped = True
        self.net._wake.set()

    def update(self, data: bytes) -> None:
        """Send ``data`` from now on."""
        self.data = bytes(data)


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
        self._rx_cond = threading.Condition()
        self.listeners.append(_RxListener(self))
        self._tasks: list[_Task] = []
        self._tasks_lock = threading.Lock()
        self._wake = threading.Event()
        self._scheduler: threading.Thread | None = None
        self._closing = False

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
        self.tx_count += 1

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> _Task:
        """Send a frame every ``period`` s from the scheduler thread; returns a task with ``stop``/``update``."""
        task = _Task(self, can_id, data, period)
        with self._tasks_lock:
            self._tasks.append(task)
        if self._scheduler is None:
            self._scheduler = threading.Thread(target=self._run_scheduler, name="can-periodic", daemon=True)
            self._scheduler.start()
        self._wake.set()
        return task

    def _run_scheduler(self) -> None:
        while not self._closing:
            now = time.monotonic()
            with self._tasks_lock:
                self._tasks = [t for t in self._tasks if not t.stopped]
                tasks = list(self._tasks)
            next_due = now + 1.0
            for task in tasks:
                if task.due <= now:
                    try:
                        self.send_message(task.can_id, task.data)
                    except Exception as exc:  # noqa: BLE001 - reported, the task ends
                        task.stopped = True
                        self._report_error(f"periodic frame 0x{task.can_id:X} not sent: {type(exc).__name__}: {exc}")
                        continue
                    # keep the grid; skip ahead if the thread was late by more than a period
                    task.due = max(task.due + task.period, now)
                next_due = min(next_due, task.due)
            self._wake.wait(max(0.0, next_due - time.monotonic()))
            self._wake.clear()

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
        self._closing = True
        self._wake.set()
        if self._scheduler is not None:
            self._scheduler.join(timeout=2.0)
        if self.bus is not None:
            super().disconnect()
