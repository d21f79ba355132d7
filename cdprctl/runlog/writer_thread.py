"""The log's writer thread: the control loop serialises and enqueues, a thread closes, compresses, writes and syncs.

:class:`WriterThread` stands in front of a :class:`~cdprctl.runlog.writer.McapWriter`
as the run log's file sink. On the loop's thread a message costs one
``list.append``; the period's messages go to the writer thread as one batch
at each :meth:`submit` (:meth:`~cdprctl.runlog.RunLog.tick`), and every
other writer operation (a channel, a flush, the summary) goes in the same
queue, in order, so the file holds exactly the bytes an inline writer would
have written for the same calls.

The queue is bounded and lossless: when it holds ``max_bytes`` of messages
the loop waits for the writer (back-pressure), and :attr:`stats` records how
long it waited in all and the queue's high-water mark. A failure on the
writer thread (a full disk: :class:`~cdprctl.errors.StorageError` naming the
file) is raised again on the loop's thread by the next call that enqueues,
and by :meth:`close`; the writer drops what is still queued once it failed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .writer import McapWriter

__all__ = ["QueueStats", "WriterThread"]

#: A message as the loop hands it over: channel id, log time, bytes, publish time, sequence.
_Message = tuple[int, int, bytes, int, int]


@dataclass
class QueueStats:
    """Back-pressure of the log's queue over a run (``log_queue`` in metrics.json)."""

    #: Most bytes of messages queued at once.
    high_water_bytes: int = 0
    #: Most batches (periods' worth of messages, or writer operations) queued at once.
    high_water: int = 0
    #: Total time the loop waited for room in the queue (ms).
    blocked_ms: float = 0.0
    #: How many times it waited.
    blocked_times: int = 0
    #: The bound (bytes of messages).
    capacity_bytes: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The figures as a JSON object."""
        return {
            "high_water": self.high_water,
            "high_water_bytes": self.high_water_bytes,
            "blocked_ms": round(self.blocked_ms, 3),
            "blocked_times": self.blocked_times,
            "capacity_bytes": self.capacity_bytes,
        }


class WriterThread:
    """The file sink of a run log whose writing happens on a thread of its own.

    :param writer: the started writer (header and attachments already
        written); from now on only the writer thread touches it.
    :param max_bytes: bound of the queue, in bytes of queued messages; a
        batch larger than that is queued alone.
    :param batch_bytes: the loop's pending messages are queued as soon as
        they reach this size, not only at :meth:`submit`.
    """

    def __init__(self, writer: McapWriter, *, max_bytes: int = 16 << 20, batch_bytes: int = 256 << 10) -> None:
        self._writer = writer
        self._max_bytes = int(max_bytes)
        self._batch_bytes = int(batch_bytes)
        self._next_channel = writer.channel_count + 1
        self._pending: list[_Message] = []
        self._pending_bytes = 0
        self._cond = threading.Condition()
        self._queue: deque[tuple[Callable[..., Any], tuple[Any, ...], int]] = deque()
        self._queued_bytes = 0
        self._busy = False  # the writer is running an item taken off the queue
        self._closing = False
        self._error: BaseException | None = None
        self.stats = QueueStats(capacity_bytes=self._max_bytes)
        self._thread = threading.Thread(target=self._run, name="cdprctl-log-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the loop's side (Sink)

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """Register a JSON channel (queued); returns the id the writer gives it."""
        channel_id = self._next_channel
        self._next_channel += 1
        self._call(self._add_channel, topic, schema_name, schema, channel_id)
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """Keep one message for the next batch."""
        self._pending.append((channel_id, log_time, data, publish_time, sequence))
        self._pending_bytes += len(data)
        if self._pending_bytes >= self._batch_bytes:
            self.submit()

    def submit(self) -> None:
        """Queue the messages kept since the last call (waits while the queue is full)."""
        if self._pending:
            batch, size = self._pending, self._pending_bytes
            self._pending, self._pending_bytes = [], 0
            self._put(self._write_messages, (batch,), size)
        elif self._error is not None:
            self._raise()

    def flush_chunk(self) -> None:
        """Queue a chunk close and file flush (and sync, when the writer is durable)."""
        self._call(self._writer.flush_chunk)

    def drain(self) -> None:
        """Wait until the writer has done everything queued so far; raises its failure if it had one."""
        self.submit()
        with self._cond:
            while (self._queue or self._busy) and self._error is None:
                self._cond.wait()
        if self._error is not None:
            self._raise()

    def close(self, finish: bool = True) -> None:
        """Finish the file (summary, footer) on the writer thread and wait for it; raises the writer's failure.

        ``finish=False``: write what is queued and end the thread, without the summary.
        """
        try:
            if finish and self._error is None:
                self._call(self._writer.finish)
        finally:
            with self._cond:
                self._closing = True
                self._cond.notify_all()
            self._thread.join()
        if self._error is not None:
            self._raise()

    # ------------------------------------------------------------ queue

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        self.submit()
        self._put(fn, args, 0)

    def _put(self, fn: Callable[..., Any], args: tuple[Any, ...], size: int) -> None:
        with self._cond:
            if self._error is None and self._queue and self._queued_bytes + size > self._max_bytes:
                t0 = time.perf_counter()
                while self._error is None and self._queue and self._queued_bytes + size > self._max_bytes:
                    self._cond.wait()
                self.stats.blocked_ms += (time.perf_counter() - t0) * 1e3
                self.stats.blocked_times += 1
            if self._error is not None:
                self._raise()
            self._queue.append((fn, args, size))
            self._queued_bytes += size
            stats = self.stats
            if len(self._queue) > stats.high_water:
                stats.high_water = len(self._queue)
            if self._queued_bytes > stats.high_water_bytes:
                stats.high_water_bytes = self._queued_bytes
            self._cond.notify_all()

    def _raise(self) -> None:
        error = self._error
        assert error is not None
        raise error.with_traceback(None)

    # ------------------------------------------------------------ the writer's side

    def _add_channel(self, topic: str, schema_name: str, schema: bytes, expected: int) -> None:
        got = self._writer.add_channel(topic, schema_name, schema)
        if got != expected:  # the ids are handed out on the loop's side: they must be the writer's
            raise RuntimeError(f"MCAP channel {topic!r} got id {got}, expected {expected}")

    def _write_messages(self, batch: list[_Message]) -> None:
        add = self._writer.add_message
        for channel_id, log_time, data, publish_time, sequence in batch:
            add(channel_id, log_time, data, publish_time, sequence)

    def _run(self) -> None:
        cond = self._cond
        while True:
            with cond:
                while not self._queue and not self._closing:
                    cond.wait()
                if not self._queue:
                    return
                fn, args, size = self._queue.popleft()
                self._busy = True
            try:
                fn(*args)
            except BaseException as exc:  # handed to the loop's thread, which raises it
                with cond:
                    self._error = exc
                    self._queue.clear()
                    self._queued_bytes = 0
                    self._busy = False
                    cond.notify_all()
                return
            with cond:
                self._queued_bytes -= size
                self._busy = False
                cond.notify_all()
