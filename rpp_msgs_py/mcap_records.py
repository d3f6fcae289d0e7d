"""The MCAP records this package writes and reads without mcap's record classes: the layouts
of the Message, Chunk and MessageIndex records, shared by the bag writer and the raw reader,
and :class:`McapWriter`, the chunked record stream behind :class:`rpp_msgs_py.bag.BagWriter`
(mcap.md items cited as "item N")."""

from __future__ import annotations

import struct
import sys
import zlib
from array import array
from typing import IO, Any, Iterable, Mapping

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema, Statistics,
                          SummaryOffset)

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: A Message record up to its data: opcode, record length, channel id, sequence, log time,
#: publish time (31 bytes).
MESSAGE_HEADER = struct.Struct("<BQHIQQ")
#: A MessageIndex record up to its entries: opcode, record length, channel id, entries' byte length.
MESSAGE_INDEX_HEADER = struct.Struct("<BQHI")
# Little-endian (we produce) and big-endian plain CDR encapsulation headers (item 19).
_CDR_HEADERS = (b"\x00\x01\x00\x00", b"\x00\x00\x00\x00")
_MESSAGE_RECORD_OVERHEAD = MESSAGE_HEADER.size
# Chunk record up to its records: opcode, record length, start and end time, uncompressed
# size, uncompressed CRC, compression (an empty string: its length), records length.
_WRITE_CHUNK = struct.Struct("<BQQQQIIQ")
_LITTLE_ENDIAN = sys.byteorder == "little"


class McapWriter:
    """The MCAP records of a bag, written byte for byte as mcap's ``Writer`` writes them
    with the options BagWriter used it with (chunked, uncompressed, chunk CRCs; message,
    chunk and metadata indexes; statistics; schemas and channels repeated in the summary;
    summary offsets if asked; no data-section CRC), but with a message path of one struct
    pack and two appends in one loop over many messages: the Python writer builds a Message
    object and writes it field by field, ~8 us a message, most of the recorder's own cost per
    message.

    Schema and Channel records go into the open chunk (as mcap's Writer puts them); a chunk
    is closed, and handed to the stream with everything before it, when its messages reach
    ``chunk_size`` bytes or span ``flush_period_ns`` of log time, or by :meth:`flush`. The
    records other than Message, Chunk and MessageIndex are mcap's own classes. What stays in
    memory is the open chunk and one serialized ChunkIndex per chunk.
    """

    def __init__(self, stream: IO[bytes], *, summary_offsets: bool, chunk_size: int, flush_period_ns: int) -> None:
        self._stream = stream
        self._summary_offsets = summary_offsets
        self._chunk_size = chunk_size
        self._flush_period_ns = flush_period_ns
        self._chunk_message_bytes = 0              # Message records in the open chunk [bytes]
        self._chunk_start_ns = 0                   # log time of the open chunk's first message
        #: Messages added (the open chunk's too), the first and the last one's log time.
        self.messages_added = 0
        self.first_log_time_ns = 0
        self.last_log_time_ns = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk = bytearray()                  # the open chunk's records
        self._chunk_entries: dict[int, array] = {}   # channel id -> (log time, offset) pairs, first message first
        self._chunk_messages = 0
        self._chunk_indexes: list[bytes] = []      # serialized ChunkIndex records
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}  # first message first, as mcap's Statistics

    def start(self, profile: str, library: str) -> None:
        """The magic and the Header record."""
        self._stream.write(MCAP_MAGIC)
        self._write_records(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A Schema record into the open chunk; its id (1, 2, ...)."""
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._chunk += _serialized(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        """A Channel record into the open chunk; its id (1, 2, ...)."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=metadata)
        self._channels.append(channel)
        self._chunk += _serialized(channel)
        return channel.id

    def channel_count(self, channel_id: int) -> int:
        """Messages added on a channel so far."""
        return self._channel_counts.get(channel_id, 0)

    def add_messages(self, messages: Iterable[tuple[int, str, bytes, int]],
                     channel_ids: Mapping[str, int]) -> list[tuple[str, str]]:
        """Message records (sequence 0) into the open chunk, from (log time, topic, CDR bytes,
        publish time) in file order, the topic's channel from ``channel_ids``; a log time below
        the last one added is raised to it (item 21). Those of an unknown topic, without a CDR
        header, or with a log time not > 0 are left out: returned as (topic, why)."""
        chunk, by_channel, counts = self._chunk, self._chunk_entries, self._channel_counts
        pack, message_opcode = MESSAGE_HEADER.pack, Opcode.MESSAGE
        chunk_size, period = self._chunk_size, self._flush_period_ns
        size, start, last = self._chunk_message_bytes, self._chunk_start_ns, self.last_log_time_ns
        added, total, left_out = 0, 0, []     # added to the open chunk, in all
        for log_time, topic, data, publish_time in messages:
            channel_id = channel_ids.get(topic)
            if channel_id is None:
                left_out.append((topic, "the topic was not added"))
                continue
            if data[:4] not in _CDR_HEADERS:
                left_out.append((topic, "the data does not start with a CDR encapsulation header"))
                continue
            if log_time < last:
                log_time = last
            elif log_time <= 0:
                left_out.append((topic, f"log time {log_time} is not > 0"))
                continue
            last = log_time
            if size == 0:
                start = log_time
                if self.messages_added == 0 and total == 0:
                    self.first_log_time_ns = log_time
            entries = by_channel.get(channel_id)
            if entries is None:
                entries = by_channel[channel_id] = array("Q")
            entries.append(log_time)
            entries.append(len(chunk))
            chunk += pack(message_opcode, 22 + len(data), channel_id, 0, log_time, publish_time)
            chunk += data
            counts[channel_id] = counts.get(channel_id, 0) + 1
            added += 1
            size += _MESSAGE_RECORD_OVERHEAD + len(data)
            if size >= chunk_size or log_time - start >= period:
                self._chunk_messages += added
                total += added
                added = size = 0
                self.flush()
                chunk, by_channel = self._chunk, self._chunk_entries
        self._chunk_messages += added
        self.messages_added += total + added
        self.last_log_time_ns = last
        self._chunk_message_bytes, self._chunk_start_ns = size, start
        return left_out

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record, written at once (before the open chunk), and its index."""
        offset = self._stream.tell()
        record = _serialized(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def flush(self) -> None:
        """Close the open chunk if it has messages (else its records wait for the next
        one), then flush the stream."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, DataEnd, the summary and the footer (the stream stays open)."""
        self._close_chunk()
        self._write_records(DataEnd(0))
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []
        statistics = Statistics(
            attachment_count=0, channel_count=len(self._channels), channel_message_counts=self._channel_counts,
            chunk_count=len(self._chunk_indexes), message_count=self.messages_added,
            # log_time never decreases in the file: the first and last are the least and greatest
            message_end_time=self.last_log_time_ns, message_start_time=self.first_log_time_ns,
            metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas))
        for opcode, records in ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                                (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.METADATA_INDEX, self._metadata_indexes)):
            group_start = summary.count
            for record in records:
                if isinstance(record, bytes):
                    summary.write(record)
                else:
                    record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=summary.count - group_start))
        summary_offset_start = summary_start + summary.count if self._summary_offsets else 0
        if self._summary_offsets:
            for offset in offsets:
                offset.write(summary)
        data = summary.end()
        footer_start = summary_start if data else 0
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, footer_start, summary_offset_start),
                         zlib.crc32(data))
        self._stream.write(data)
        self._write_records(Footer(summary_start=footer_start, summary_offset_start=summary_offset_start,
                                   summary_crc=crc))
        self._stream.write(MCAP_MAGIC)

    def _close_chunk(self) -> None:
        """Write the open chunk and its MessageIndex records (one per channel in it)."""
        if self._chunk_messages == 0:
            return
        records, entries = self._chunk, self._chunk_entries
        start = min(min(pairs[0::2]) for pairs in entries.values())
        end = max(max(pairs[0::2]) for pairs in entries.values())
        size = len(records)
        stream = self._stream
        chunk_offset = stream.tell()
        stream.write(_WRITE_CHUNK.pack(Opcode.CHUNK, 40 + size, start, end, size, zlib.crc32(records), 0, size))
        stream.write(records)
        index_start = chunk_offset + _WRITE_CHUNK.size + size
        index_offsets: dict[int, int] = {}
        position = index_start
        for channel_id, pairs in entries.items():
            if not _LITTLE_ENDIAN:
                pairs.byteswap()
            body = pairs.tobytes()
            index_offsets[channel_id] = position
            stream.write(MESSAGE_INDEX_HEADER.pack(Opcode.MESSAGE_INDEX, 6 + len(body), channel_id, len(body)))
            stream.write(body)
            position += MESSAGE_INDEX_HEADER.size + len(body)
        self._chunk_indexes.append(_serialized(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=_WRITE_CHUNK.size + size, message_index_offsets=index_offsets,
            message_index_length=position - index_start, compression="", compressed_size=size,
            uncompressed_size=size)))
        self._chunk = bytearray()
        self._chunk_entries = {}
        self._chunk_messages = 0
        self._chunk_message_bytes = 0

    def _write_records(self, *records: Any) -> None:
        for record in records:
            self._stream.write(_serialized(record))


def _serialized(record: Any) -> bytes:
    """One mcap record class instance as bytes."""
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
