"""The run log's second destination for a live view: a bounded queue the control thread never waits on.

:class:`LiveSink` is a :class:`~cdprctl.runlog.topics.Sink`: attached with
:meth:`~cdprctl.runlog.RunLog.attach_sink`, it receives every channel and
every message the MCAP file receives, as the same serialised bytes. On the
publishing (control-loop) thread it only does what costs nothing: it skips
messages of channels no viewer subscribes to, thins throttled channels
(``/can/frames``) to a rate in log time (a token bucket that lets a
period's burst through), and appends to a bounded queue that drops its
oldest entry when full (counted in :attr:`LiveStats.dropped`). A publisher
thread empties the queue at the end of each control period (and at least
every ``interval_s``) and hands each message to ``publish``; a slow ``publish`` (a stalled viewer) only makes the queue drop,
it never holds up the loop.

Nothing here imports the Foxglove SDK: ``publish`` is any callable, which is
how the tests stall it on purpose.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass

__all__ = ["DEFAULT_QUEUE_SIZE", "DEFAULT_THROTTLE_HZ", "LATCHED_TOPICS", "LiveSink", "LiveStats"]

#: Messages the queue holds before it drops the oldest (about 5 s of a 20 Hz run without images).
DEFAULT_QUEUE_SIZE = 1024
#: Highest rate (messages per second of log time) a throttled topic is served at; others are served in full.
DEFAULT_THROTTLE_HZ: Mapping[str, float] = {"/can/frames": 100.0}
#: Topics whose first message is sent again when a viewer subscribes (the rigid frames are logged once, at t = 0).
LATCHED_TOPICS = frozenset({"/tf"})

#: ``publish(channel_index, log_time_ns, data)``: deliver one message to the viewers.
Publish = Callable[[int, int, bytes], None]


@dataclass
class LiveStats:
    """What the sink did with the messages it was given (a snapshot, see :meth:`LiveSink.stats`)."""

    #: Messages handed to ``publish``.
    published: int = 0
    #: Messages dropped because the queue was full (a publisher that could not keep up).
    dropped: int = 0
    #: Messages left out by a topic's rate limit (``/can/frames``).
    throttled: int = 0
    #: Messages of channels nobody subscribed to (never queued).
    unsubscribed: int = 0
    #: ``publish`` calls that raised (the message is lost, the thread goes on).
    errors: int = 0


#: A throttled topic may send this many seconds' worth of messages at once (CAN frames come in bursts, one per period).
THROTTLE_BURST_S = 0.1


class _Channel:
    __slots__ = ("capacity", "first", "last_ns", "latched", "rate_per_ns", "subscribers", "tokens", "topic")

    def __init__(self, topic: str, throttle_hz: float | None) -> None:
        self.topic = topic
        self.subscribers = 0
        # a token bucket in log time: ``throttle_hz`` tokens per second, at most THROTTLE_BURST_S of them saved
        self.rate_per_ns = throttle_hz / 1e9 if throttle_hz else 0.0
        self.capacity = max(1.0, throttle_hz * THROTTLE_BURST_S) if throttle_hz else 0.0
        self.tokens = self.capacity
        self.last_ns: int | None = None
        self.latched = topic in LATCHED_TOPICS
        self.first: tuple[int, bytes] | None = None

    def take_token(self, log_time: int) -> bool:
        """Whether a throttled message at ``log_time`` may go (spends a token)."""
        if self.last_ns is not None and log_time > self.last_ns:
            self.tokens = min(self.capacity, self.tokens + (log_time - self.last_ns) * self.rate_per_ns)
        if self.last_ns is None or log_time > self.last_ns:
            self.last_ns = log_time
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class LiveSink:
    """A :class:`~cdprctl.runlog.topics.Sink` that queues messages for a publisher thread (drop-oldest, bounded).

    :param publish: called from the publisher thread with (channel index,
        log time ns, serialised JSON) for each message.
    :param on_channel: called (on the registering thread) with (channel
        index, topic, schema name, JSON Schema bytes) when the log registers
        a channel; the index is what :meth:`add_channel` returns and what
        ``publish`` receives.
    :param on_first_message: called once, on the publishing thread, before
        the first message is handled (the server starts then, with every
        channel of the log registered).
    :param queue_size: messages held before the oldest is dropped.
    :param interval_s: the longest the publisher thread waits between two
        emptyings of the queue. It empties it at every :meth:`period_end`
        (the run log calls it at the end of each control period, see
        :meth:`~cdprctl.runlog.RunLog.attach_sink`), so that it publishes
        while the loop waits for its next period instead of competing with
        it; the interval covers what is logged outside the periods. A message
        costs the control thread one append under an uncontended lock.
    :param throttle_hz: per-topic highest mean rate in messages per second of log time
        (bursts of up to ``THROTTLE_BURST_S`` of it pass at once).
    :param subscribed_only: queue only channels with a subscriber
        (:meth:`subscribe`); False queues everything (the tests' fake viewer).
    """

    def __init__(
        self,
        publish: Publish,
        *,
        on_channel: Callable[[int, str, str, bytes], None] | None = None,
        on_first_message: Callable[[], None] | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        interval_s: float = 0.05,
        throttle_hz: Mapping[str, float] = DEFAULT_THROTTLE_HZ,
        subscribed_only: bool = True,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size}")
        self._publish = publish
        self._on_channel = on_channel
        self._on_first_message = on_first_message
        self._queue: collections.deque[tuple[int, int, bytes]] = collections.deque(maxlen=queue_size)
        self._lock = threading.Lock()
        self._channels: list[_Channel] = []
        self._throttle_hz = dict(throttle_hz)
        self._subscribed_only = subscribed_only
        self._interval_s = float(interval_s)
        self._stats = LiveStats()
        self._last_ns = 0
        self._closing = threading.Event()
        self._due = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cdprctl-live-publisher", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ Sink (the publishing thread)

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """Register a channel; returns its index (the ``channel_id`` of later :meth:`add_message` calls)."""
        index = len(self._channels)
        self._channels.append(_Channel(topic, self._throttle_hz.get(topic)))
        if self._on_channel is not None:
            self._on_channel(index, topic, schema_name, schema)
        return index

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """Queue one message for the viewers (or count why not); never blocks beyond an uncontended lock."""
        if self._on_first_message is not None:
            start, self._on_first_message = self._on_first_message, None
            start()
        ch = self._channels[channel_id]
        if ch.latched and ch.first is None:
            ch.first = (log_time, data)
        if log_time > self._last_ns:
            self._last_ns = log_time
        stats = self._stats
        if self._subscribed_only and not ch.subscribers:
            stats.unsubscribed += 1
            return
        if ch.rate_per_ns and not ch.take_token(log_time):
            stats.throttled += 1
            return
        with self._lock:
            self._push(channel_id, log_time, data)

    def _push(self, channel_id: int, log_time: int, data: bytes) -> None:
        """Append under the lock; a full queue drops its oldest entry (counted)."""
        if len(self._queue) == self._queue.maxlen:
            self._stats.dropped += 1
        self._queue.append((channel_id, log_time, data))

    # ------------------------------------------------------------ viewers (the server's threads)

    def subscribe(self, channel_index: int) -> None:
        """A viewer subscribed to the channel: queue its messages (and resend a latched topic's first one)."""
        ch = self._channels[channel_index]
        with self._lock:
            ch.subscribers += 1
            if ch.first is not None:  # at the newest log time: a viewer's clock does not jump back
                self._push(channel_index, max(self._last_ns, ch.first[0]), ch.first[1])

    def unsubscribe(self, channel_index: int) -> None:
        """A viewer unsubscribed (or went away)."""
        ch = self._channels[channel_index]
        with self._lock:
            ch.subscribers = max(0, ch.subscribers - 1)

    def topic(self, channel_index: int) -> str:
        """The topic of a registered channel."""
        return self._channels[channel_index].topic

    def subscribers(self, channel_index: int) -> int:
        """How many viewers subscribe to the channel."""
        return self._channels[channel_index].subscribers

    @property
    def queued(self) -> int:
        """Messages waiting for the publisher thread."""
        return len(self._queue)

    # ------------------------------------------------------------ publisher thread

    def stats(self) -> LiveStats:
        """A copy of the counters."""
        s = self._stats
        return LiveStats(s.published, s.dropped, s.throttled, s.unsubscribed, s.errors)

    def _take(self) -> list[tuple[int, int, bytes]]:
        with self._lock:
            batch = list(self._queue)
            self._queue.clear()
        return batch

    def period_end(self) -> None:
        """The control loop ended a period (its thread, once per period): the publisher empties the queue now."""
        self._due.set()

    def _run(self) -> None:
        stats = self._stats
        while True:
            self._due.wait(self._interval_s)
            self._due.clear()
            closing = self._closing.is_set()
            for channel_index, log_time, data in self._take():
                try:
                    self._publish(channel_index, log_time, data)
                    stats.published += 1
                except Exception:  # noqa: BLE001 - a viewer's trouble must not end the publisher
                    stats.errors += 1
            if closing:
                return

    def close(self, timeout_s: float = 1.0) -> LiveStats:
        """Publish what is queued (within ``timeout_s``), stop the thread and return the counters; idempotent."""
        self._closing.set()
        self._due.set()
        self._thread.join(timeout_s)
        return self.stats()
