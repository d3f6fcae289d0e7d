"""Reading rosbag2-compatible MCAP bags back: checked summaries and chunks, messages
deserialized or raw, and the run's Metadata records (see :mod:`rpp_msgs_py.bag` for what they
hold; mcap.md items cited as "item N").

- :func:`read_bag` returns ``{topic: [(log_time_ns, message), ...]}``; :func:`first_messages`
  the first of some topics, reading only the chunks that hold them.
- :class:`RawBagReader` gives the CDR bytes of chosen topics chunk by chunk as numpy
  views, without a Python object per message: what reading a run back into arrays uses
  (:func:`rpp_control.results.load_signals`).
- :func:`read_run_metadata` returns what ran: the scenario and every node's start-up
  parameters; :func:`read_parameter_changes` the live changes on ``/parameter_events``.

Every reader turns a damaged file into :class:`~rpp_msgs_py.bag.BagError`: one line naming
what failed and the command that recovers the intact chunks.
"""

from __future__ import annotations

import contextlib
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator, Mapping, Sequence

import yaml
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Message

from .bag import (PARAMETERS_METADATA_PREFIX, RESERVED_KEY_PREFIX, SCENARIO_METADATA, BagError, corrupt_bag_error,
                  recovery_hint)
from .interfaces import message_class
from .mcap_records import MCAP_MAGIC, MESSAGE_HEADER, MESSAGE_INDEX_HEADER

#: What the mcap reader, the record parsers, the decompressors and rclpy's deserializer raise
#: on bytes that are not what was written (mcap's CRCValidationError is a ValueError, rclpy's
#: RMWError a RuntimeError).
_DECODE_ERRORS = (McapError, struct.error, EOFError, ValueError, RuntimeError, KeyError, IndexError, zlib.error)


@contextlib.contextmanager
def reading_bag(path: str | Path) -> Iterator[None]:
    """Turn a decode error met while reading ``path`` into :func:`corrupt_bag_error`, so
    that every reader of a damaged bag ends with the same one line and the recovery
    command instead of a traceback; a :class:`BagError` passes as it is."""
    try:
        yield
    except BagError:
        raise
    except _DECODE_ERRORS as error:
        raise corrupt_bag_error(path, error) from error


def iter_bag_messages(stream: IO[bytes], path: str | Path, **options: Any) -> Iterator[tuple[Any, Channel, Message]]:
    """mcap's ``iter_messages(**options)`` on an open bag, with every chunk read checked
    against its CRC and the file's decode errors raised as :func:`corrupt_bag_error`. Only
    the reading is guarded: what the caller does with a message (deserializing it) raises
    its own errors, since a recorded message that does not deserialize is no damaged file."""
    with reading_bag(path):
        yield from make_reader(stream, validate_crcs=True).iter_messages(**options)


def read_bag(path: str | Path, topics: Sequence[str] | None = None) -> dict[str, list[tuple[int, Any]]]:
    """Messages of a complete bag as ``{topic: [(log_time_ns, message), ...]}`` in
    log-time order, deserialized with rclpy into the generated message classes.
    Every channel (of ``topics``, if given) has an entry, possibly empty. Raises
    :class:`BagError` for a bag that is not complete or whose records do not read back
    (chunk CRCs are checked), ``LookupError`` for a type whose Python class is not installed."""
    from rclpy.serialization import deserialize_message

    with open(path, "rb") as stream:
        summary = open_summary(stream, path)
        wanted = set(topics) if topics is not None else None
        result: dict[str, list[tuple[int, Any]]] = {
            c.topic: [] for c in summary.channels.values() if wanted is None or c.topic in wanted
        }
        classes = {schema.id: message_class(schema.name) for schema in summary.schemas.values()}
        for schema, channel, message in iter_bag_messages(stream, path, topics=list(result)):
            value = deserialize_message(message.data, classes[schema.id])
            result[channel.topic].append((message.log_time, value))
    return result


def first_messages(path: str | Path, topics: Sequence[str]) -> dict[str, Any]:
    """The first message (in log time) of each of ``topics`` that has one, deserialized as
    :func:`read_bag` does; the reading stops once every one is found, so it costs a few
    chunks, not the bag (e.g. a JointState topic's names)."""
    from rclpy.serialization import deserialize_message

    with open(path, "rb") as stream:
        summary = open_summary(stream, path)
        stats = summary.statistics     # without statistics, every channel may have messages
        wanted = {c.topic for c in summary.channels.values()
                  if c.topic in topics and (stats is None or stats.channel_message_counts.get(c.id, 0))}
        classes = {schema.id: message_class(schema.name) for schema in summary.schemas.values()}
        result: dict[str, Any] = {}
        if wanted:
            for schema, channel, message in iter_bag_messages(stream, path, topics=sorted(wanted)):
                if channel.topic not in result:
                    result[channel.topic] = deserialize_message(message.data, classes[schema.id])
                    if len(result) == len(wanted):
                        break
    return result


# Footer record: opcode, record length, summary start, summary offset start, summary CRC.
_FOOTER = struct.Struct("<BQQQI")
# The bytes of the footer the summary CRC covers: all but the CRC itself.
_FOOTER_CRC_COVERED = _FOOTER.size - 4


def open_summary(stream: IO[bytes], path: str | Path, *, check_chunks: bool = False) -> Any:
    """The summary of a complete bag, or :class:`BagError` with a one-line reason: not
    MCAP, or cut short / corrupt (then with the command that recovers it). The summary
    section is checked against the footer's CRC; with ``check_chunks``, every chunk
    against its own (:func:`verify_chunks`)."""
    size = stream.seek(0, 2)
    stream.seek(0)
    head = stream.read(len(MCAP_MAGIC))
    if not (head == MCAP_MAGIC or (len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head))):
        raise BagError(f"{path} is not an MCAP file (it does not start with the MCAP magic)")
    stream.seek(max(0, size - len(MCAP_MAGIC)))
    tail = stream.read(len(MCAP_MAGIC))
    stream.seek(0)
    if size < 2 * len(MCAP_MAGIC) + _FOOTER.size or tail != MCAP_MAGIC:
        raise BagError(f"{path} is truncated ({size} bytes, no MCAP footer at the end: was its recorder killed?); "
                       f"recover its complete chunks with: {recovery_hint(path)}")
    _check_summary_crc(stream, path, size)
    try:
        summary = make_reader(stream).get_summary()
    except (McapError, ValueError, struct.error, EOFError) as error:
        summary, why = None, f"unreadable summary: {type(error).__name__} {error}".strip()
    else:
        why = "no summary section"
    stream.seek(0)
    if summary is None:
        raise corrupt_bag_error(path, why)
    if check_chunks:
        verify_chunks(stream, path, summary)
    return summary


def _check_summary_crc(stream: IO[bytes], path: str | Path, size: int) -> None:
    """The footer is a Footer record and, when it carries a summary CRC (0: none), the
    summary section and the footer's fields match it (a few kB: the summary repeats only
    schemas, channels, statistics and indexes)."""
    footer_start = size - len(MCAP_MAGIC) - _FOOTER.size
    stream.seek(footer_start)
    opcode, _, summary_start, _, summary_crc = _FOOTER.unpack(stream.read(_FOOTER.size))
    stream.seek(0)
    if opcode != Opcode.FOOTER:
        raise corrupt_bag_error(path, "no Footer record before the closing magic")
    if summary_crc == 0:
        return
    start = summary_start or footer_start
    if not len(MCAP_MAGIC) <= start <= footer_start:
        raise corrupt_bag_error(path, f"the footer puts the summary at offset {summary_start}, outside the file")
    stream.seek(start)
    crc = zlib.crc32(stream.read(footer_start + _FOOTER_CRC_COVERED - start))
    stream.seek(0)
    if crc != summary_crc:
        raise corrupt_bag_error(path, f"the summary section at offset {start} fails its CRC")


def verify_chunks(stream: IO[bytes], path: str | Path, summary: Any) -> int:
    """Check every chunk the summary indexes: a whole Chunk record where the index says,
    whose records match the CRC written with them. One pass over the chunks (not their
    message indexes): 25-60 ms for a 120 s run's 62 MB bag in the page cache. Returns the
    number checked; raises :func:`corrupt_bag_error` naming the first bad chunk's offset."""
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        stream.seek(index.chunk_start_offset)
        chunk_records(stream.read(index.chunk_length), index.chunk_start_offset, path)
    stream.seek(0)
    return len(summary.chunk_indexes)


# Chunk record up to its compression name: opcode, length, start, end, uncompressed size, CRC, name length.
_CHUNK_HEAD = struct.Struct("<BQQQQII")


def chunk_records(block: bytes, at: int, path: str | Path) -> memoryview | bytes:
    """The uncompressed records of the Chunk record at the start of ``block`` (read from
    offset ``at`` of ``path``), checked against the chunk's CRC (0: none written);
    :func:`corrupt_bag_error` for a record that is not a whole chunk or fails it."""
    def corrupt(why: object) -> BagError:
        return corrupt_bag_error(path, f"the chunk at offset {at} {why}")

    if len(block) < _CHUNK_HEAD.size:
        raise corrupt("is cut short")
    opcode, _, _, _, uncompressed_size, crc, name_length = _CHUNK_HEAD.unpack_from(block, 0)
    if opcode != Opcode.CHUNK:
        raise corrupt(f"is not a Chunk record (opcode {opcode:#04x})")
    pos = _CHUNK_HEAD.size + name_length
    if pos + 8 > len(block):
        raise corrupt("is cut short")
    compression = bytes(block[_CHUNK_HEAD.size:pos]).decode(errors="replace")
    (length,) = struct.unpack_from("<Q", block, pos)
    if pos + 8 + length > len(block):
        raise corrupt("is cut short")
    data = memoryview(block)[pos + 8:pos + 8 + length]
    try:
        if compression == "":
            records: memoryview | bytes = data
        elif compression == "zstd":
            import zstandard

            records = zstandard.decompress(data, uncompressed_size)
        elif compression == "lz4":
            import lz4.frame

            records = lz4.frame.decompress(data)
        else:
            raise BagError(f"{path}: unsupported chunk compression {compression!r} (chunk at offset {at})")
    except BagError:
        raise
    except Exception as error:  # noqa: BLE001 - each decompressor has its own error types
        raise corrupt(f"does not decompress ({type(error).__name__}: {error})") from error
    if crc and zlib.crc32(records) != crc:
        raise corrupt("fails its CRC")
    return records


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every Metadata record of a complete bag, ``{name: {key: value}}`` (the last of a
    name wins, as rosbag2 does with ``rosbag2``). Raises :class:`BagError`."""
    with open(path, "rb") as stream:
        open_summary(stream, path)
        with reading_bag(path):
            return {record.name: dict(record.metadata) for record in make_reader(stream).iter_metadata()}


def run_metadata_from_records(records: Mapping[str, Mapping[str, str]]) -> dict[str, Any]:
    """:func:`read_run_metadata` from records already read."""
    scenario = None
    text = records.get(SCENARIO_METADATA, {}).get("scenario")
    if text:
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError:
            loaded = None
        scenario = loaded if isinstance(loaded, dict) else None
    parameters: dict[str, dict[str, Any]] = {}
    times: dict[str, dict[str, int]] = {}
    for name, record in records.items():
        if not name.startswith(PARAMETERS_METADATA_PREFIX):
            continue
        node = name[len(PARAMETERS_METADATA_PREFIX):]
        parameters[node] = {k: json.loads(v) for k, v in record.items() if not k.startswith(RESERVED_KEY_PREFIX)}
        times[node] = {k[1:]: int(v) for k, v in record.items() if k.startswith(RESERVED_KEY_PREFIX)}
    return {"scenario": scenario, "parameters": parameters, "parameter_times": times}


def read_run_metadata(path: str | Path) -> dict[str, Any]:
    """What ran, from a bag's Metadata records::

        {"scenario": {name, description, duration, rpp_sim: {ros__parameters: ...}, ...} | None,
         "parameters": {"/rpp_controller": {"joint_pd.kp": [400.0, 380.0, 250.0], ...}, ...},
         "parameter_times": {"/rpp_controller": {"requested_ns": ..., "received_ns": ...}, ...}}

    ``parameters`` holds each node's values as its ``get_parameters`` service reported
    them when the recorder discovered it (the start-up values, unless a live change
    came first: compare ``parameter_times`` with /parameter_events). Raises
    :class:`BagError` for a file that is not a complete bag."""
    return run_metadata_from_records(read_metadata(path))


@dataclass(frozen=True)
class ParameterChange:
    """One live change from a bag's /parameter_events: which node, what was set,
    the recorder's receive time (``log_time``) and the node's send time (``publish_time``)."""

    log_time: int
    publish_time: int
    node: str
    values: dict[str, Any]


def read_parameter_changes(path: str | Path, node: str | None = None) -> list[ParameterChange]:
    """The ``changed_parameters`` of every ParameterEvent recorded on /parameter_events
    (of ``node`` only, if given: a fully qualified name like ``/rpp_controller``), in
    file order. Declarations (``new_parameters``, the start-up values) are left out:
    they are in the ``rpp.parameters.<node>`` records. Raises :class:`BagError`."""
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter import parameter_value_to_python
    from rclpy.serialization import deserialize_message

    changes = []
    with open(path, "rb") as stream:
        summary = open_summary(stream, path)
        if not any(c.topic == "/parameter_events" for c in summary.channels.values()):
            return []
        for _, _, message in iter_bag_messages(stream, path, topics=["/parameter_events"]):
            event = deserialize_message(message.data, ParameterEvent)
            if node is not None and event.node != node:
                continue
            values = {p.name: parameter_value_to_python(p.value) for p in event.changed_parameters}
            if values:
                changes.append(ParameterChange(message.log_time, message.publish_time, event.node, values))
    return changes


# --- raw messages chunk by chunk (reading a run back into arrays) ---------------------

_OPCODE_MESSAGE, _OPCODE_MESSAGE_INDEX = int(Opcode.MESSAGE), int(Opcode.MESSAGE_INDEX)
#: Bytes of a Message record before its data.
_MESSAGE_DATA_OFFSET = MESSAGE_HEADER.size
_FALLBACK_BATCH = 4096


@dataclass(frozen=True)
class RawMessages:
    """Messages of one topic from one chunk, not deserialized and not copied: the chunk's
    records (uint8) and per message where its data (CDR bytes) starts in them, its size,
    its log time and its publish time (int64 arrays), in file order."""

    topic: str
    buffer: Any
    starts: Any
    sizes: Any
    log_times: Any
    publish_times: Any

    def data(self, k: int) -> bytes:
        """The CDR bytes of message ``k``."""
        start = int(self.starts[k])
        return self.buffer[start:start + int(self.sizes[k])].tobytes()


class RawBagReader:
    """The messages of chosen topics of a complete bag, chunk by chunk, as numpy views of
    the chunk's bytes (:class:`RawMessages`): what reading a run back into arrays needs,
    with memory bounded by a chunk whatever the bag's length, and time spent only on the
    chunks and topics asked for. The chunk's MessageIndex records say where each message
    is, so no record is parsed in Python (a bag without them is read through the mcap
    reader instead, slower). Raises :class:`BagError` for a file that is not a complete bag.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._stream: IO[bytes] = open(self.path, "rb")
        try:
            self.summary = open_summary(self._stream, self.path)
        except BaseException:
            self._stream.close()
            raise

    @property
    def topic_types(self) -> dict[str, str]:
        """``{topic: type name}`` of every channel."""
        schemas = self.summary.schemas
        return {c.topic: (schemas[c.schema_id].name if c.schema_id in schemas else "")
                for c in self.summary.channels.values()}

    def message_counts(self) -> dict[str, int]:
        """Messages per topic from the summary's statistics (every channel, zeros
        included; channels of one topic summed). Empty if the bag has no statistics."""
        stats = self.summary.statistics
        if stats is None:
            return {}
        counts = dict.fromkeys((c.topic for c in self.summary.channels.values()), 0)
        for channel_id, n in stats.channel_message_counts.items():
            channel = self.summary.channels.get(channel_id)
            if channel is not None:
                counts[channel.topic] += n
        return counts

    @property
    def chunks_in_time_order(self) -> bool:
        """Whether the bag's chunks, in file order, span successive log times (each starts
        no earlier than the one before ends), as every chunk our writer makes: then
        :meth:`batches` come in read_bag's log-time order, else a stable sort of all of
        them by log time gives it."""
        chunks = sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        return bool(chunks) and all(b.message_start_time >= a.message_end_time for a, b in zip(chunks, chunks[1:]))

    def batches(self, topics: Sequence[str]) -> Iterator[RawMessages]:
        """The messages of ``topics``, a chunk at a time in file order (one RawMessages per
        topic and chunk), each chunk's in log-time order (ties in file order, as read_bag
        orders them); a bag without chunk indexes gives its messages in file order. Each
        chunk read is checked against its CRC: a damaged one raises :func:`corrupt_bag_error`."""
        with reading_bag(self.path):
            yield from self._batches(topics)

    def _batches(self, topics: Sequence[str]) -> Iterator[RawMessages]:
        import numpy as np

        wanted = {cid: c.topic for cid, c in self.summary.channels.items() if c.topic in set(topics)}
        if not wanted:
            return
        chunks = sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        if not chunks:
            yield from self._fallback(wanted)
            return
        for index in chunks:
            indexed = index.message_index_length > 0
            if indexed and not wanted.keys() & index.message_index_offsets.keys():
                continue
            self._stream.seek(index.chunk_start_offset)
            block = self._stream.read(index.chunk_length + index.message_index_length)
            if len(block) < index.chunk_length + index.message_index_length:
                raise corrupt_bag_error(self.path, f"the chunk at offset {index.chunk_start_offset} is cut short")
            records = np.frombuffer(chunk_records(block[:index.chunk_length], index.chunk_start_offset, self.path),
                                    dtype=np.uint8)
            if indexed:
                located = self._indexed(block, index, wanted)
            else:
                located = self._scanned(records, wanted)
            for channel_id, (offsets, log_times) in located.items():
                if offsets.size == 0:
                    continue
                if offsets.size > 1 and not (np.diff(offsets) > 0).all():
                    order = np.argsort(offsets, kind="stable")
                    offsets, log_times = offsets[order], log_times[order]
                if offsets.size > 1 and (np.diff(log_times) < 0).any():
                    order = np.argsort(log_times, kind="stable")
                    offsets, log_times = offsets[order], log_times[order]
                if offsets.min() < 0 or offsets.max() + _MESSAGE_DATA_OFFSET > records.size:
                    raise corrupt_bag_error(self.path, f"the message index of the chunk at offset "
                                            f"{index.chunk_start_offset} points outside it")
                head = records[offsets[:, None] + np.arange(_MESSAGE_DATA_OFFSET)]
                if (head[:, 0] != _OPCODE_MESSAGE).any() or (
                        np.ascontiguousarray(head[:, 9:11]).view("<u2")[:, 0] != channel_id).any():
                    raise corrupt_bag_error(self.path, f"the message index of the chunk at offset "
                                            f"{index.chunk_start_offset} does not point at its channel's messages")
                lengths = np.ascontiguousarray(head[:, 1:9]).view("<u8")[:, 0].astype(np.int64)
                starts = offsets + _MESSAGE_DATA_OFFSET
                sizes = lengths - (_MESSAGE_DATA_OFFSET - 9)
                if (sizes < 0).any() or (starts + sizes > records.size).any():
                    raise corrupt_bag_error(self.path, f"a message of the chunk at offset {index.chunk_start_offset} "
                                            "overruns it")
                publish_times = np.ascontiguousarray(head[:, 23:31]).view("<u8")[:, 0].astype(np.int64)
                yield RawMessages(wanted[channel_id], records, starts, sizes, log_times, publish_times)

    def _indexed(self, block: bytes, index: Any, wanted: Mapping[int, str]) -> dict[int, tuple[Any, Any]]:
        """(offsets in the records, log times) of the wanted channels' messages, from the
        MessageIndex records that follow the chunk."""
        import numpy as np

        out = {}
        for channel_id, offset in index.message_index_offsets.items():
            if channel_id not in wanted:
                continue
            at = offset - index.chunk_start_offset
            opcode, _, channel, size = MESSAGE_INDEX_HEADER.unpack_from(block, at)
            if opcode != _OPCODE_MESSAGE_INDEX or channel != channel_id or size % 16:
                raise corrupt_bag_error(self.path, f"bad message index for channel {channel_id} at offset {offset}")
            entries = np.frombuffer(block, dtype="<u8", count=size // 8, offset=at + MESSAGE_INDEX_HEADER.size)
            entries = entries.reshape(-1, 2).astype(np.int64)
            out[channel_id] = (entries[:, 1].copy(), entries[:, 0].copy())
        return out

    @staticmethod
    def _scanned(records: Any, wanted: Mapping[int, str]) -> dict[int, tuple[Any, Any]]:
        """The same, for a chunk without message indexes: its records walked one by one."""
        import numpy as np

        found: dict[int, tuple[list[int], list[int]]] = {cid: ([], []) for cid in wanted}
        raw, pos = records.tobytes(), 0
        while pos + 9 <= len(raw):
            opcode, length = struct.unpack_from("<BQ", raw, pos)
            if opcode == _OPCODE_MESSAGE:
                channel_id, _, log_time = struct.unpack_from("<HIQ", raw, pos + 9)
                if channel_id in found:
                    found[channel_id][0].append(pos)
                    found[channel_id][1].append(log_time)
            pos += 9 + length
        return {cid: (np.array(o, dtype=np.int64), np.array(t, dtype=np.int64)) for cid, (o, t) in found.items()}

    def _fallback(self, wanted: Mapping[int, str]) -> Iterator[RawMessages]:
        """A bag without chunk indexes: the mcap reader's messages, packed in batches."""
        import numpy as np

        self._stream.seek(0)
        pending: dict[str, list[Message]] = {}

        def pack(topic: str, messages: list[Message]) -> RawMessages:
            sizes = np.array([len(m.data) for m in messages], dtype=np.int64)
            starts = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
            buffer = np.frombuffer(b"".join(m.data for m in messages), dtype=np.uint8)
            return RawMessages(topic, buffer, starts, sizes, np.array([m.log_time for m in messages], dtype=np.int64),
                               np.array([m.publish_time for m in messages], dtype=np.int64))

        for _, channel, message in iter_bag_messages(self._stream, self.path, topics=sorted(set(wanted.values())),
                                                     log_time_order=False):
            batch = pending.setdefault(channel.topic, [])
            batch.append(message)
            if len(batch) >= _FALLBACK_BATCH:
                yield pack(channel.topic, batch)
                pending[channel.topic] = []
        for topic, batch in pending.items():
            if batch:
                yield pack(topic, batch)

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> RawBagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
