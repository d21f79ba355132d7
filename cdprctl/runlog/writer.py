"""A chunked, indexed MCAP writer whose message path costs about one ``struct.pack``.

``mcap.writer.Writer`` builds a record object and several small writes per
message (≈ 3.3 µs each here); a control step logs four messages every 50 ms,
against a budget of 100 µs for the whole simulated step. This writer packs
message records straight into the open chunk's buffer and leaves everything
else (schemas, channels, chunks, indexes, summary, footer) to the record
classes of the ``mcap`` package, so the file layout is the library's: chunks
with message indexes, a summary with schemas, channels, statistics, chunk,
attachment and metadata indexes, and summary offsets. Files are read back
with ``mcap.reader`` in the tests.

:meth:`McapWriter.flush_chunk` closes the open chunk and flushes the file:
everything logged before it survives a crash of the process. With
``durable=True`` it also ``fsync``-s the file, so it survives a power cut
too (hardware runs; see ``benchmarks/bench_log_sync.py`` for the cost).
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from array import array
from typing import Any, Protocol

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
# opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<BQHIQQ").pack
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_OP_MESSAGE = int(Opcode.MESSAGE)  # a plain int: struct packs it without going through IntEnum
# opcode, record length, channel id, byte length of the (log time, offset) pairs that follow
_INDEX_HEAD = struct.Struct("<BQHI").pack
_LITTLE_ENDIAN = sys.byteorder == "little"


def _message_index(channel_id: int, records: array[int]) -> bytes:
    """A MessageIndex record from a flat ``array('Q')`` of (log time, offset) pairs, packed in one go."""
    if not _LITTLE_ENDIAN:
        records = array("Q", records)
        records.byteswap()
    n = len(records) * 8
    return _INDEX_HEAD(Opcode.MESSAGE_INDEX, 2 + 4 + n, channel_id, n) + records.tobytes()


class Stream(Protocol):
    """What the writer needs of its output: a binary file (or :class:`cdprctl.durable.OutputFile`)."""

    def write(self, data: bytes | bytearray, /) -> int: ...
    def flush(self) -> None: ...
    def tell(self) -> int: ...
    def fileno(self) -> int: ...


class McapWriter:
    """Write an MCAP file to a binary stream: ``start``, register, ``add_message``…, ``finish``.

    ``durable``: every flush (:meth:`flush_chunk`, :meth:`finish`) that
    wrote something also ``os.fsync``-s the stream's file descriptor.
    """

    def __init__(
        self, stream: Stream, *, chunk_size: int = 256 * 1024, compression_level: int = 1, durable: bool = False
    ):
        self._stream = stream
        self.durable = durable
        self._synced_to = 0  # stream position covered by the last fsync
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=compression_level)
        self._rb = RecordBuilder()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._reset_chunk()

    @property
    def channel_count(self) -> int:
        """Channels registered so far (the next one gets this plus 1 as its id)."""
        return len(self._channels)

    def _reset_chunk(self) -> None:
        self._buf = bytearray()
        self._index: dict[int, array[int]] = {}  # per channel: log time, offset, log time, offset…

    def _emit(self, record: Any) -> None:
        """Write one record (outside any chunk) straight to the stream."""
        record.write(self._rb)
        self._stream.write(self._rb.end())

    # ----------------------------------------------------------- records

    def start(self, profile: str = "", library: str = "") -> None:
        """Magic and header."""
        self._stream.write(MAGIC)
        self._emit(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema (written into the open chunk); returns its id."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        schema.write(self._rb)
        self._buf += self._rb.end()
        return schema.id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None
    ) -> int:
        """Add a channel (written into the open chunk); returns its id."""
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._counts[channel.id] = 0
        channel.write(self._rb)
        self._buf += self._rb.end()
        return channel.id

    def add_channel(self, topic: str, schema_name: str, schema: bytes) -> int:
        """Register a JSON channel with its JSON Schema (the :class:`~cdprctl.runlog.topics.Sink` interface)."""
        return self.register_channel(
            topic=topic,
            message_encoding="json",
            schema_id=self.register_schema(name=schema_name, encoding="jsonschema", data=schema),
        )

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """Append one message to the open chunk (closed and written when it reaches chunk_size)."""
        buf = self._buf
        index = self._index.get(channel_id)
        if index is None:
            if channel_id not in self._counts:
                raise ValueError(f"MCAP channel id {channel_id} is not registered")
            index = self._index[channel_id] = array("Q")
        # counts and the chunk's time range are taken from the indexes when the chunk closes
        index.append(log_time)
        index.append(len(buf))
        buf += _MESSAGE_HEAD(_OP_MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        if len(buf) >= self._chunk_size:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        """Close the open chunk, write it with its message indexes, and flush the stream (and sync it if durable)."""
        self._close_chunk()
        self._flush()

    def _close_chunk(self) -> None:
        """Write the open chunk, if it holds anything, and start a new one."""
        if self._buf:
            self._write_chunk()
            self._reset_chunk()

    def _flush(self) -> None:
        """Flush the stream; when durable and anything was written since the last sync, ``fsync`` it."""
        stream = self._stream
        stream.flush()
        if self.durable and stream.tell() != self._synced_to:
            sync = getattr(stream, "fsync", None)  # an OutputFile's names the file when it fails
            if sync is not None:
                sync()
            else:
                os.fsync(stream.fileno())
            self._synced_to = stream.tell()

    def _write_chunk(self) -> None:
        """Compress the open chunk's records; write the chunk and its message indexes, index it, count."""
        data, index = self._buf, self._index
        start = end = 0  # a chunk of schemas and channels only has no time range
        if index:
            start = min(min(records[0::2]) for records in index.values())
            end = max(max(records[0::2]) for records in index.values())
            for channel_id, records in index.items():
                self._counts[channel_id] += len(records) // 2
        compressed = self._zstd.compress(data)
        chunk = Chunk(
            message_start_time=start,
            message_end_time=end,
            uncompressed_size=len(data),
            uncompressed_crc=zlib.crc32(data),
            compression="zstd",
            data=compressed,
        )
        offset = self._stream.tell()
        chunk.write(self._rb)
        chunk_bytes = self._rb.end()
        self._stream.write(chunk_bytes)
        index_start = offset + len(chunk_bytes)
        offsets: dict[int, int] = {}
        index_bytes = bytearray()
        for channel_id, records in index.items():
            offsets[channel_id] = index_start + len(index_bytes)
            index_bytes += _message_index(channel_id, records)
        self._stream.write(index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=offset,
                chunk_length=len(chunk_bytes),
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )

    def add_attachment(self, *, log_time: int, create_time: int, name: str, media_type: str, data: bytes) -> None:
        """Write an attachment (after closing the open chunk) and index it."""
        self._close_chunk()
        offset = self._stream.tell()
        Attachment(log_time=log_time, create_time=create_time, name=name, media_type=media_type, data=data).write(
            self._rb
        )
        rec = self._rb.end()
        self._stream.write(rec)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=len(rec),
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def add_metadata(self, name: str, metadata: dict[str, str]) -> None:
        """Write a metadata record (after closing the open chunk) and index it."""
        self._close_chunk()
        offset = self._stream.tell()
        Metadata(name=name, metadata=dict(metadata)).write(self._rb)
        rec = self._rb.end()
        self._stream.write(rec)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(rec), name=name))

    def finish(self) -> None:
        """Last chunk, data end, summary (with offsets), footer and magic. Does not close the stream."""
        self.flush_chunk()
        self._emit(DataEnd(data_section_crc=0))
        summary_start = self._stream.tell()
        rb = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: int, records: list[Any]) -> None:
            begin = rb.count
            for r in records:
                r.write(rb)
            if records:
                groups.append(
                    SummaryOffset(group_opcode=opcode, group_start=summary_start + begin, group_length=rb.count - begin)
                )

        timed = [c for c in self._chunk_indexes if c.message_index_offsets]  # the chunks holding messages
        stats = Statistics(
            message_count=sum(self._counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=min((c.message_start_time for c in timed), default=0),
            message_end_time=max((c.message_end_time for c in timed), default=0),
            channel_message_counts=dict(self._counts),
        )
        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + rb.count
        for g in groups:
            g.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._stream.write(summary)
        self._emit(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc))
        self._stream.write(MAGIC)
        self._flush()
