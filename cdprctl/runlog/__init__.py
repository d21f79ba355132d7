"""The run's MCAP log (DESIGN §8 "Contracts"): topics, writer, reader, recovery.

One :class:`RunLog` writes one run's ``log.mcap``: JSON messages
(``message_encoding="json"``) described by JSON Schemas
(``schema encoding="jsonschema"``), Foxglove schema names where one fits.

==================  ============================  ==========================
topic               schema                        topic object
==================  ============================  ==========================
``/cdpr/control``   ``cdprctl.Control``           :attr:`RunLog.control`
``/sim/truth``      ``cdprctl.Truth``             :attr:`RunLog.truth`
``/cdpr/estimate``  ``cdprctl.Estimate``          :attr:`RunLog.estimate`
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
- :mod:`~cdprctl.runlog.log`: :class:`RunLog`, the topics of a run over a
  file (and any further sink, :meth:`RunLog.attach_sink`).
- :mod:`~cdprctl.runlog.reader`: :func:`read_messages`, :func:`read_config`.
- :mod:`~cdprctl.runlog.recover`: rebuilding a killed run's log.

Timestamps: ``t`` is seconds since the run start; a message's log and publish
time are ``epoch_ns + round(t * 1e9)`` nanoseconds. An unpaced simulation
uses ``epoch_ns=0`` and ``flush_interval_s=None`` (chunks close on size, not
on wall time), so two identical runs produce byte-identical files.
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
    TRUTH_SCHEMA,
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
    "TRUTH_SCHEMA",
    "McapWriter",
    "RunLog",
    "Sink",
    "Topic",
    "pose",
    "read_config",
    "read_messages",
]
