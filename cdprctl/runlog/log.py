"""The run's MCAP log: :class:`RunLog`, a set of topics writing to an MCAP file (and any extra sink)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any, TypeVar

from .. import __version__
from ..durable import OutputFile, fsync_dir, write_error
from .schemas import (
    CONTROL_SCHEMA,
    ESTIMATE_SCHEMA,
    FRAME_TRANSFORMS_SCHEMA,
    LOG_SCHEMA,
    TAG_SCHEMA,
    TRUTH_SCHEMA,
    TRUTH_TENSIONS_SCHEMA,
    WINCHES_SCHEMA,
    WINCHES_TENSIONS_SCHEMA,
)
from .topics import (
    ControlTopic,
    EstimateTopic,
    LogTopic,
    PeriodicSink,
    Sink,
    TagTopic,
    Topic,
    TransformsTopic,
    TruthTopic,
    WinchesTopic,
)
from .writer import McapWriter
from .writer_thread import QueueStats, WriterThread

__all__ = ["CONFIG_ATTACHMENT", "CONFIG_METADATA", "RUN_METADATA", "RunLog"]

#: Name of the attachment holding the run's resolved ``config.yaml``.
CONFIG_ATTACHMENT = "config.yaml"
#: Name of the metadata record holding ``{"config.yaml": <text>}``.
CONFIG_METADATA = "cdprctl.config"
#: Name of the metadata record holding the caller's run metadata.
RUN_METADATA = "cdprctl.run"

_T = TypeVar("_T", bound=Topic)


class RunLog:
    """Writes one run's MCAP file.

    The stable topics are attributes, each a callable topic object:
    :attr:`control` (``/cdpr/control``), :attr:`truth` (``/sim/truth``),
    :attr:`estimate` (``/cdpr/estimate``), :attr:`winches` (``/cdpr/winches``),
    :attr:`tag` (``/camera/tag``), :attr:`transforms` (``/tf``) and
    :attr:`log` (``/log``). Backends add their own topics (e.g.
    ``/can/frames``) with :meth:`add_channel` and publish with
    :meth:`write` or the returned :class:`~cdprctl.runlog.topics.Topic`.
    :meth:`attach_sink` adds a second destination (e.g. a live view) that
    receives every channel and every later message.

    :param path: the ``.mcap`` file to create (its directory must exist).
    :param config_yaml: the run's fully resolved configuration; stored as the
        attachment ``config.yaml`` and as the metadata record
        ``cdprctl.config`` (``{"config.yaml": config_yaml}``).
    :param metadata: optional string key/values, stored as the metadata record
        ``cdprctl.run``.
    :param chunk_size: MCAP chunk size in bytes (chunks are zstd-compressed).
    :param epoch_ns: nanoseconds added to ``t`` for log/publish times; the
        simulation keeps 0 so runs are reproducible bit for bit.
    :param flush_interval_s: :meth:`tick` closes the open chunk and flushes
        the file when this much wall time has passed, so a killed process
        loses at most that much of its log (see ``cdprctl recover``); None:
        on chunk size only (what an unpaced simulation uses).
    :param durable: ``fsync`` the file at every flush and its folder once it
        is created, so a power cut loses at most the open chunk (hardware
        runs; a simulation does not need it).
    :param tensions: the run knows cable tensions: ``/cdpr/winches`` and
        ``/sim/truth`` get the schemas that list them (``tensions``, and the
        truth's ``free_lengths``); without, the schemas of a run with rigid
        cables, unchanged.
    :param writer_thread: chunk close, compression, write and ``fsync`` on a
        thread of its own behind a bounded lossless queue
        (:class:`~cdprctl.runlog.writer_thread.WriterThread`): the caller's
        thread only serialises and enqueues (paced runs: the control loop
        must not wait for the disk). False: everything on the caller's
        thread (an unpaced simulation, whose speed is the queue's overhead).
        The file's bytes are the same either way.

    Use as a context manager, or call :meth:`close`; after a crash inside a
    ``with`` block the file is still finished and readable.
    """

    control: ControlTopic
    truth: TruthTopic
    estimate: EstimateTopic
    winches: WinchesTopic
    tag: TagTopic
    transforms: TransformsTopic
    log: LogTopic

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        config_yaml: str,
        metadata: dict[str, str] | None = None,
        chunk_size: int = 256 * 1024,
        epoch_ns: int = 0,
        flush_interval_s: float | None = 0.5,
        durable: bool = False,
        tensions: bool = False,
        writer_thread: bool = False,
    ) -> None:
        if not isinstance(config_yaml, str):
            raise TypeError(f"config_yaml must be str, got {type(config_yaml).__name__}")
        if metadata is not None:
            for k, v in metadata.items():
                if not isinstance(k, str) or not isinstance(v, str):
                    raise TypeError(f"metadata must map str to str, got {k!r}: {type(v).__name__}")
        self.path = os.fspath(path)
        self.epoch_ns = int(epoch_ns)
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._tick_hooks: list[Callable[[], None]] = []
        self._topics: dict[str, Topic] = {}
        self._sinks: list[Sink] = []
        self._thread: WriterThread | None = None
        self._file = OutputFile(self.path)  # any failure to write it is a StorageError naming it
        try:
            w = McapWriter(self._file, chunk_size=chunk_size, durable=durable)
            self._writer: McapWriter | None = w
            w.start(profile="", library=f"cdprctl {__version__}")
            w.add_attachment(
                create_time=self.epoch_ns,
                log_time=self.epoch_ns,
                name=CONFIG_ATTACHMENT,
                media_type="application/yaml",
                data=config_yaml.encode("utf-8"),
            )
            w.add_metadata(CONFIG_METADATA, {CONFIG_ATTACHMENT: config_yaml})
            if metadata is not None:
                w.add_metadata(RUN_METADATA, dict(metadata))
            w.flush_chunk()  # header, attachment and metadata on disk (and synced when durable)…
            if durable:
                try:  # …and the file's name in its folder
                    fsync_dir(os.path.dirname(os.path.abspath(self.path)))
                except OSError as exc:
                    raise write_error(self.path, exc) from None
            if writer_thread:
                self._thread = WriterThread(w)
                self._sinks.append(self._thread)
            else:
                self._sinks.append(w)
            self.control = self._add(
                ControlTopic("/cdpr/control", "cdprctl.Control", CONTROL_SCHEMA, epoch_ns=self.epoch_ns)
            )
            truth_schema = TRUTH_TENSIONS_SCHEMA if tensions else TRUTH_SCHEMA
            self.truth = self._add(TruthTopic("/sim/truth", "cdprctl.Truth", truth_schema, epoch_ns=self.epoch_ns))
            self.estimate = self._add(
                EstimateTopic("/cdpr/estimate", "cdprctl.Estimate", ESTIMATE_SCHEMA, epoch_ns=self.epoch_ns)
            )
            self.winches = self._add(
                WinchesTopic(
                    "/cdpr/winches",
                    "cdprctl.Winches",
                    WINCHES_TENSIONS_SCHEMA if tensions else WINCHES_SCHEMA,
                    epoch_ns=self.epoch_ns,
                )
            )
            self.tag = self._add(TagTopic("/camera/tag", "cdprctl.TagMeasurement", TAG_SCHEMA, epoch_ns=self.epoch_ns))
            self.transforms = self._add(
                TransformsTopic("/tf", "foxglove.FrameTransforms", FRAME_TRANSFORMS_SCHEMA, epoch_ns=self.epoch_ns)
            )
            self.log = self._add(LogTopic("/log", "foxglove.Log", LOG_SCHEMA, epoch_ns=self.epoch_ns))
        except BaseException:
            self._writer = None
            try:
                if self._thread is not None:
                    self._thread.close(finish=False)
            finally:
                self._file.close()
            raise

    # ------------------------------------------------------------ topics and sinks

    def _add(self, topic: _T) -> _T:
        if topic.name in self._topics:
            raise ValueError(f"MCAP channel {topic.name!r} is already registered")
        for sink in self._sinks:
            topic.attach(sink)
        self._topics[topic.name] = topic
        return topic

    def add_channel(self, topic: str, schema_name: str, json_schema: dict[str, Any]) -> Topic:
        """Register a JSON channel ``topic`` with JSON Schema ``json_schema`` named ``schema_name``.

        Backends call this once (e.g. for ``/can/frames``) and then :meth:`write`
        or the returned topic's :meth:`~cdprctl.runlog.topics.Topic.publish`.
        Raises ``ValueError`` if the topic is already registered.
        """
        if self._writer is None:
            raise ValueError("RunLog is closed")
        return self._add(Topic(topic, schema_name, json_schema, epoch_ns=self.epoch_ns))

    def attach_sink(self, sink: Sink) -> None:
        """Deliver every topic (those registered so far and later ones) to ``sink`` as well as the file.

        A :class:`~cdprctl.runlog.topics.PeriodicSink` is also told at every :meth:`tick`.
        """
        if self._writer is None:
            raise ValueError("RunLog is closed")
        for topic in self._topics.values():
            topic.attach(sink)
        self._sinks.append(sink)
        if isinstance(sink, PeriodicSink):
            self.every_tick(sink.period_end)

    def topic(self, name: str) -> Topic:
        """The registered topic ``name``; ``KeyError`` naming it otherwise."""
        try:
            return self._topics[name]
        except KeyError:
            raise KeyError(f"MCAP topic {name!r} is not registered (use RunLog.add_channel)") from None

    @property
    def topics(self) -> list[str]:
        """Topics registered so far, in registration order."""
        return list(self._topics)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._writer is None

    def write(self, topic: str, t: float, message: dict[str, Any]) -> None:
        """Write ``message`` (JSON-serialisable, numpy allowed) on a registered ``topic`` at ``t`` s.

        The message is written as given: include ``t`` in it if the topic's
        contract names one (``/can/frames`` does).
        """
        self.topic(topic).publish(t, message)

    # ------------------------------------------------------------ lifetime

    def flush(self) -> None:
        """Close the open chunk and flush the file: what was logged survives a crash.

        With the writer thread the flush is queued behind what was logged
        before it; :meth:`drain` waits for it.
        """
        if self._writer is not None:
            (self._thread or self._writer).flush_chunk()
            self._last_flush = time.monotonic()

    def drain(self) -> None:
        """Wait until everything logged so far has been handed to the file (no-op without the writer thread)."""
        if self._thread is not None and self._writer is not None:
            self._thread.drain()

    @property
    def queue_stats(self) -> QueueStats | None:
        """The writer thread's back-pressure figures (None without the writer thread)."""
        return self._thread.stats if self._thread is not None else None

    def every_tick(self, hook: Callable[[], None]) -> None:
        """Call ``hook`` at the start of every :meth:`tick`.

        A backend whose threads record messages (the CAN frames) writes them
        there: at the end of the period, after the command went out, not in
        the period's time-critical part.
        """
        self._tick_hooks.append(hook)

    def tick(self) -> None:
        """Called once per control iteration, after the period's work: runs the :meth:`every_tick` hooks, then
        flushes when ``flush_interval_s`` of wall time has passed.

        With ``flush_interval_s=None`` (unpaced simulation) chunks close on
        size only, so identical runs write identical files.
        """
        for hook in self._tick_hooks:
            hook()
        if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()
        elif self._thread is not None:
            self._thread.submit()  # the period's messages to the writer

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer) and close it; idempotent."""
        w = self._writer
        if w is None:
            return
        self._writer = None
        for topic in self._topics.values():
            topic.close()
        try:
            if self._thread is not None:
                self._thread.close()
            else:
                w.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RunLog:
        """Return the log itself."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the log, also when the block raised."""
        self.close()
