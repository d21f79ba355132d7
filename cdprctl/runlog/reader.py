"""Reading a run log back: every message by topic, and the stored ``config.yaml``."""

from __future__ import annotations

import os
from typing import Any

import orjson
from mcap.reader import make_reader

from ..files import open_regular
from .log import CONFIG_ATTACHMENT

__all__ = ["read_config", "read_messages"]


def read_messages(path: str | os.PathLike[str]) -> dict[str, list[Any]]:
    """All messages of an MCAP file by topic, decoded from JSON, in log-time order.

    Every channel in the file's summary has an entry, possibly empty.
    """
    out: dict[str, list[Any]] = {}
    with open_regular(path) as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is not None:
            for channel in summary.channels.values():
                out.setdefault(channel.topic, [])
        loads = orjson.loads
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(loads(message.data))
    return out


def read_config(path: str | os.PathLike[str]) -> str:
    """The config.yaml stored in the log (attachment)."""
    with open_regular(path) as f:
        for attachment in make_reader(f).iter_attachments():
            if attachment.name == CONFIG_ATTACHMENT:
                return bytes(attachment.data).decode("utf-8")
    raise ValueError(f"{os.fspath(path)}: no {CONFIG_ATTACHMENT} attachment in the MCAP log")
