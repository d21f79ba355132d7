"""One thread sending the periodic frames of many nodes: the emulated drives' heartbeats.

The master's heartbeat is the bus's (:meth:`~cdprctl_adapters.canopen.bus.LoggedNetwork.send_periodic`,
python-can's ``send_periodic``). The eight emulated drives of ``hil`` share one network, in the master's
process or in one of their own; python-can's fallback would give each heartbeat a thread of its own, eight
more threads competing for the interpreter (the control loop's, when they share it) every 50 ms. Here one thread sends them all, keeping
each frame's grid (and skipping ahead when late by more than a period, as a drive's timer would).
On the robot the drives are hardware and none of this runs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class ScheduledFrame:
    """A frame of :class:`FrameScheduler` (canopen's ``PeriodicMessageTask`` interface: ``stop``, ``update``)."""

    def __init__(self, scheduler: FrameScheduler, can_id: int, data: bytes, period: float):
        self.scheduler, self.can_id, self.data, self.period = scheduler, can_id, bytes(data or b""), period
        self.due = time.monotonic()
        self.stopped = False

    def stop(self) -> None:
        """Stop sending."""
        self.stopped = True
        self.scheduler.wake.set()

    def update(self, data: bytes) -> None:
        """Send ``data`` from now on."""
        self.data = bytes(data)


class FrameScheduler:
    """Sends every frame added with :meth:`add` through ``send(can_id, data)`` from one thread.

    ``on_error(text)`` is told when a send fails; that frame then stops.
    """

    def __init__(self, send: Callable[[int, bytes], None], on_error: Callable[[str], None]) -> None:
        self._send, self._on_error = send, on_error
        self._frames: list[ScheduledFrame] = []
        self._lock = threading.Lock()
        self.wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._closing = False

    def add(self, can_id: int, data: bytes, period: float) -> ScheduledFrame:
        """Send ``data`` as ``can_id`` every ``period`` s from now on."""
        frame = ScheduledFrame(self, can_id, data, period)
        with self._lock:
            self._frames.append(frame)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="can-periodic", daemon=True)
            self._thread.start()
        self.wake.set()
        return frame

    def _run(self) -> None:
        while not self._closing:
            now = time.monotonic()
            with self._lock:
                self._frames = [f for f in self._frames if not f.stopped]
                frames = list(self._frames)
            next_due = now + 1.0
            for frame in frames:
                if frame.due <= now:
                    try:
                        self._send(frame.can_id, frame.data)
                    except Exception as exc:  # noqa: BLE001 - reported, the frame ends
                        frame.stopped = True
                        self._on_error(f"periodic frame 0x{frame.can_id:X} not sent: {type(exc).__name__}: {exc}")
                        continue
                    frame.due = max(frame.due + frame.period, now)  # keep the grid; skip ahead when late
                next_due = min(next_due, frame.due)
            self.wake.wait(max(0.0, next_due - time.monotonic()))
            self.wake.clear()

    def close(self) -> None:
        """Stop every frame and the thread."""
        self._closing = True
        self.wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
