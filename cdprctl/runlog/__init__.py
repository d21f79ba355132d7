"""The run's MCAP log (its topics are listed in the README): topics, writer, reader, recovery.

One :class:`RunLog` writes one run's ``log.mcap``: JSON messages
(``message_encoding="json"``) described by JSON Schemas
(``schema encoding="jsonschema"``), Foxglove schema names where one fits.

==================  ============================  ==========================
topic               schema                        topic object
==================  ============================  ==========================
``/cdpr/control``   ``cdprctl.Control``           :attr:`RunLog.control`
``/sim/truth``      ``cdprctl.Truth``             :attr:`RunLog.truth`
``/cdpr/estimate``  ``cdprctl.Estimate``          :attr:`RunLog.estimate`
``/cdpr/winches``   ``cdprctl.Winches``           :attr:`RunLog.winches`
``/camera/tag``     ``cdprctl.TagMeasurement``    :attr:`RunLog.tag`
``/tf``             ``foxglove.FrameTransforms``  :attr:`RunLog.transforms`
``/log``            ``foxglove.Log``              :attr:`RunLog.log`
==================  ============================  ==========================

Backends add their own topics (e.g. ``/can/frames``) with
:meth:`RunLog.add_channel` and write to them with :meth:`RunLog.write`.

Modules:

- :mod:`~cdprctl.runlog.schemas`: the JSON Schemas.
- :mod:`~cdprctl.runlog.topics`: :class:`~cdprctl.runlog.topics.Topic`, one
  object per channel and the only publishing path (stamp, number, serialise,
  hand to every :class:`~cdprctl.runlog.topics.Sink`).
- :mod:`~cdprctl.runlog.writer`: :class:`McapWriter`, the chunked, indexed
  MCAP file sink.
- :mod:`~cdprctl.runlog.writer_thread`: the writer thread of a paced run's
  log (``RunLog(writer_thread=True)``): chunk close, compression, write and
  ``fsync`` off the control loop, behind a bounded lossless queue whose
  back-pressure is recorded (``log_queue`` in metrics.json).
- :mod:`~cdprctl.runlog.log`: :class:`RunLog`, the topics of a run over a
  file (and any further sink, :meth:`RunLog.attach_sink`).
- :mod:`~cdprctl.runlog.reader`: :func:`read_messages`, :func:`read_config`.
- :mod:`~cdprctl.runlog.recover`: rebuilding a killed run's log.

Timestamps: ``t`` is seconds since the run start; a message's log and publish
time are ``epoch_ns + round(t * 1e9)`` nanoseconds. An unpaced simulation
uses ``epoch_ns=0`` and ``flush_interval_s=None`` (chunks close on size, not
on wall time), so two identical runs produce byte-identical files. Every
channel numbers its messages 1, 2, 3… in the MCAP ``sequence`` field.

Durability: :meth:`RunLog.flush` closes the open chunk and flushes the file
(every 0.5 s of wall time in a paced run), so a killed process loses at most
that much and ``cdprctl recover`` rebuilds the rest. A hardware run
(``durable=True``; ``hil`` with ``durable_log: true``) also ``fsync``-s every flushed chunk and, once, the
folder holding the new file, so the same holds after a power cut; the cost
is measured by ``benchmarks/bench_log_sync.py``.

Why the file is written by cdprctl's own :class:`McapWriter` and not by
foxglove-sdk's context + MCAP writer (measured with
``benchmarks/bench_log_sinks.py``, foxglove-sdk 0.30.3, 20 000 control
messages, on a 2-core machine under a load average of about 19, so the
absolute numbers are inflated and only the ratios are meaningful):

- speed: writer only 10.2 µs (cdprctl) against 11.5 µs (foxglove,
  ``Channel.log(bytes, log_time=)``), 1.12×; dict to file 39.6 against
  42.5 µs with orjson in both, 1.07×; with the SDK's own JSON encoding of
  the dict 289 µs, 7.3×, and it refuses numpy arrays, so the serialising
  stays here either way.
- chunk durability: both keep it (``MCAPWriter.flush`` closes the chunk;
  1234 of 1234 messages logged before a flush recovered from the file as it
  was right after it); an ``fsync`` needs a Python file object handed to
  the SDK (it calls ``write``/``seek``/``flush`` on it about once per chunk).
- byte-identical reproduction: both, given ``log_time`` (the SDK numbers
  sequences 1, 2, 3… too), but the SDK writes its own name and version as
  the header's ``library``, so an SDK upgrade changes every file.
- a channel whose context has been garbage-collected drops each message
  with a log line ("Cannot log on closed channel") instead of raising.
- 54 MB of compiled dependency for what is, for the file, a rename of
  this writer.

So the SDK would keep the three properties and nearly the speed, but
brings nothing for the file that this writer lacks. What it does bring is
the WebSocket server of a live view: that goes in as a second
:class:`~cdprctl.runlog.topics.Sink` attached with :meth:`RunLog.attach_sink`
(``add_channel`` → a ``foxglove.Channel`` in the server's context,
``add_message`` → ``Channel.log(data, log_time=)``), fed the bytes the
topics already serialised, with the file path unchanged.
"""

from __future__ import annotations

from .log import CONFIG_ATTACHMENT, CONFIG_METADATA, RUN_METADATA, RunLog
from .reader import read_config, read_messages
from .schemas import (
    CONTROL_SCHEMA,
    ESTIMATE_SCHEMA,
    FRAME_TRANSFORMS_SCHEMA,
    LOG_LEVELS,
    LOG_SCHEMA,
    TAG_SCHEMA,
    TRUTH_SCHEMA,
    WINCHES_SCHEMA,
)
from .topics import Sink, Topic, pose
from .writer import MAGIC, McapWriter

__all__ = [
    "CONFIG_ATTACHMENT",
    "CONFIG_METADATA",
    "CONTROL_SCHEMA",
    "ESTIMATE_SCHEMA",
    "FRAME_TRANSFORMS_SCHEMA",
    "LOG_LEVELS",
    "LOG_SCHEMA",
    "MAGIC",
    "RUN_METADATA",
    "TAG_SCHEMA",
    "TRUTH_SCHEMA",
    "WINCHES_SCHEMA",
    "McapWriter",
    "RunLog",
    "Sink",
    "Topic",
    "pose",
    "read_config",
    "read_messages",
]
