"""Rebuild a readable, indexed MCAP from what a killed run left on disk.

A run killed with SIGKILL (or a power cut) leaves an MCAP without summary or
footer, possibly ending in a half-written chunk. The log is flushed chunk by
chunk every half second of wall time (paced runs), so everything up to the last complete chunk is
on disk. :func:`recover` reads the file sequentially (``mcap``'s non-seeking
``StreamReader``, chunk CRCs checked), keeps every record up to the first one
that does not read back, and writes them into a new, finished file.
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .. import __version__
from ..durable import atomic_output
from ..errors import InputError
from ..files import open_regular
from ..outputs import check_file_target, place_file
from .writer import MAGIC, McapWriter


@dataclass
class RecoveryReport:
    """What :func:`recover` found and wrote."""

    source: Path
    output: Path
    messages: int
    channels: int
    attachments: int
    metadata: int
    complete: bool
    stopped_at: str
    first_time_ns: int
    last_time_ns: int


def _write_error(e: OSError, out: Path) -> InputError:
    """One line naming ``out`` for an output that cannot be written."""
    reasons = {errno.ENOENT: "its folder does not exist", errno.ENOTDIR: "a parent is not a folder"}
    reason = reasons.get(e.errno or 0, e.strerror or type(e).__name__)
    return InputError(f"cannot be written ({reason})", file=out, field="--out")


def recover(
    source: str | os.PathLike[str], output: str | os.PathLike[str] | None = None, *, force: bool = False
) -> RecoveryReport:
    """Copy every readable record of ``source`` into a finished MCAP at ``output``.

    ``output`` defaults to ``<source stem>.recovered.mcap`` beside it. An
    existing ``output`` is refused unless ``force``, and is never replaced
    when it is not a regular file (a symbolic link, a device, a FIFO, a
    folder). The new file is written beside ``output`` under a temporary
    name, synced, and renamed into place; on any failure nothing is left.
    Raises :class:`InputError` when the source is missing or is not MCAP at
    all, or the output is refused or cannot be written.
    """
    src = Path(source)
    if not src.is_file():
        raise InputError("no such file" if not src.exists() else "not a file", file=src)
    out = Path(output) if output is not None else src.with_name(src.stem + ".recovered.mcap")
    if out.resolve() == src.resolve():
        raise InputError("the output must differ from the damaged log", file=out, field="--out")
    check_file_target(out, force=force)  # a file cdprctl wrote, with --force; never a link, a FIFO, a folder
    with open_regular(src) as f:
        head = f.read(8)
    if head != MAGIC:
        raise InputError("not an MCAP file (no MCAP magic)", file=src)

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    records: list[Message | Attachment | Metadata] = []
    complete, stopped_at = False, "end of file"
    with open_regular(src) as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, (Message, Attachment, Metadata)):
                    records.append(rec)
                elif isinstance(rec, (DataEnd, Footer)):
                    complete = True
                    break
        except Exception as exc:  # noqa: BLE001 - a truncated or corrupt tail ends the recovery there
            stopped_at = f"{type(exc).__name__}: {exc}"

    n_msg = n_att = n_meta = 0
    first, last = 0, 0
    try:
        with atomic_output(out, place=lambda tmp, dst: place_file(tmp, dst, force, "--out"), prefix=".recover-") as f:
            w = McapWriter(f, durable=True)
            w.start(profile="", library=f"cdprctl {__version__} (recovered)")
            schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in sorted(schemas.items())}
            channel_ids = {
                cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata)
                for cid, c in sorted(channels.items())
            }
            for rec in records:
                if isinstance(rec, Message):
                    if rec.channel_id not in channel_ids:
                        continue
                    w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    first = rec.log_time if n_msg == 0 else min(first, rec.log_time)
                    last = max(last, rec.log_time)
                    n_msg += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(
                        log_time=rec.log_time,
                        create_time=rec.create_time,
                        name=rec.name,
                        media_type=rec.media_type,
                        data=rec.data,
                    )
                    n_att += 1
                else:
                    w.add_metadata(rec.name, rec.metadata)
                    n_meta += 1
            w.finish()
    except FileExistsError:
        raise InputError("exists; use --force to replace it", file=out, field="--out") from None
    except OSError as e:
        raise _write_error(e, out) from None
    return RecoveryReport(src, out, n_msg, len(channels), n_att, n_meta, complete, stopped_at, first, last)
