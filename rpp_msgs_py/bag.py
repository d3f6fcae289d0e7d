"""rosbag2-compatible MCAP bags: writing, crash recovery and reading back.

The file layout follows the checklist in ``shared/reference/mcap.md`` (cited below
as "item N"). The writer works from serialized CDR bytes and type names only, so it
needs no rclpy; rclpy is imported lazily by :func:`read_bag` to deserialize.

- :class:`BagWriter` writes a chunked, indexed MCAP file with profile ``ros2``, one
  ``ros2msg`` Schema per type, ``cdr`` channels carrying ``offered_qos_profiles`` and
  ``topic_type_hash``, and a ``rosbag2`` metadata record at close. Chunks are handed
  to the OS as soon as they are complete, so a killed process loses at most the open
  chunk (item 28).
- :func:`recover` turns a file cut short by SIGKILL into a complete one.
- :func:`read_bag` returns ``{topic: [(log_time_ns, message), ...]}``.
- :class:`RawBagReader` gives the CDR bytes of chosen topics chunk by chunk as numpy
  views, without a Python object per message: what reading a run back into arrays uses
  (:func:`rpp_control.harness.load_signals`).
- :func:`read_run_metadata` returns what ran: the scenario and every node's start-up
  parameters, stored as MCAP Metadata records next to ``rosbag2`` (mcap.md item 6
  allows them; each gets its MetadataIndex in the summary):

  - ``rpp.scenario``: key ``scenario``, the scenario mapping after overrides as YAML
    (or JSON) text, as the harness hands it to the recorder (its ``run_metadata``);
  - ``rpp.parameters./<node>`` (e.g. ``rpp.parameters./rpp_controller``): one key per
    parameter, its value as JSON text, as the node reported it through its
    ``get_parameters`` service when the recorder discovered it. Keys starting with
    ``~`` (not a valid parameter name) are the recorder's own: ``~requested_ns`` and
    ``~received_ns``, the Unix-epoch wall times (the log-time base) of that request
    and of its answer;
  - ``rpp.lost`` (only when the recorder lost messages): per topic, how many were
    published but never recorded, as decimal text (written at the close).

  Live changes are in the bag's ``/parameter_events``.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import json
import os
import re
import struct
import sys
import zlib
from array import array
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Iterable, Iterator, Mapping, Sequence

import yaml
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, Metadata, MetadataIndex,
                          Schema, Statistics, SummaryOffset)
from mcap.stream_reader import StreamReader, breakup_chunk

if TYPE_CHECKING:
    from rclpy.qos import QoSProfile

#: rosbag2 Jazzy's default chunk size (mcap.md, key facts).
DEFAULT_CHUNK_SIZE = 768 * 1024
#: A chunk is closed and flushed once it spans this much log time (item 28).
DEFAULT_FLUSH_PERIOD_NS = 1_000_000_000
LIBRARY = "rpp_control"
MCAP_MAGIC = b"\x89MCAP0\r\n"

_TYPE_NAME = re.compile(r"^[A-Za-z0-9_]+/msg/[A-Za-z0-9_]+$")  # item 9
_TYPE_HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")  # item 16
# rosbag2's field-type pattern (rosbag2_cpp local_message_definition_source.cpp).
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_RESOURCE = re.compile(r"^([a-zA-Z][a-zA-Z0-9_]*)/(?:([a-zA-Z][a-zA-Z0-9_]*)/)?([a-zA-Z][a-zA-Z0-9_]*)$")
_PRIMITIVES = frozenset(
    "bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 string".split()
)
_SECTION_RULE = "=" * 80
# Message record = opcode (1) + length (8) + channel (2) + sequence (4) + two times (16).
_MESSAGE_RECORD_OVERHEAD = 31
# Little-endian (we produce) and big-endian plain CDR encapsulation headers (item 19).
_CDR_HEADERS = (b"\x00\x01\x00\x00", b"\x00\x00\x00\x00")
#: Metadata record names (see the module docstring). ``rosbag2`` is the writer's own.
ROSBAG2_METADATA = "rosbag2"
SCENARIO_METADATA = "rpp.scenario"
PARAMETERS_METADATA_PREFIX = "rpp.parameters."
LOST_METADATA = "rpp.lost"
#: Prefix of the recorder's own keys in a parameters record (no parameter name has it).
RESERVED_KEY_PREFIX = "~"


class BagError(ValueError):
    """A file that is not a complete, readable MCAP bag; the message says what to do."""


def recovery_hint(path: str | Path) -> str:
    """The command that repairs a truncated or corrupt bag (see :func:`recover`)."""
    out = Path(path).with_name(Path(path).stem + "_recovered.mcap")
    return f"rpp bag recover {path} {out}"


def corrupt_bag_error(path: str | Path, why: object) -> BagError:
    """The one-line error for a bag whose bytes do not read back: the file, what failed
    (an exception is shown as its type and message) and the command that keeps its intact chunks."""
    if isinstance(why, BaseException):
        why = f"{type(why).__name__}: {why}" if str(why) else type(why).__name__
    reason = " ".join(str(why).split())
    return BagError(f"{path} is corrupt ({reason}); recover its intact chunks with: {recovery_hint(path)}")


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


def share_directory(package: str) -> Path:
    """The ``share/<package>`` directory holding a ROS package's ``msg/`` files.

    Uses the ament index when ``AMENT_PREFIX_PATH`` knows the package, else the
    ``share`` directory of this Python environment (where the message wheels put
    them). Raises ``LookupError`` when neither has it.
    """
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError):  # not installed / unknown / no AMENT_PREFIX_PATH
        pass
    candidate = Path(sys.prefix) / "share" / package
    if candidate.is_dir():
        return candidate
    raise LookupError(f"no share directory for ROS package {package!r}")


def _split_resource(name: str) -> tuple[str, str, str]:
    """``pkg/Type`` or ``pkg/msg/Type`` -> (package, interface namespace, type)."""
    match = _RESOURCE.match(name)
    if match is None:
        raise LookupError(f"not a ROS message type name: {name!r}")
    package, namespace, base = match.groups()
    return package, namespace or "msg", base


def _read_msg_file(name: str) -> tuple[str, str]:
    """(verbatim .msg text, package) of a message type, ``LookupError`` if absent."""
    package, namespace, base = _split_resource(name)
    path = share_directory(package) / namespace / f"{base}.msg"
    try:
        return path.read_bytes().decode("utf-8"), package
    except FileNotFoundError:
        raise LookupError(f"no .msg definition for {name!r} at {path}") from None


def _dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of one .msg text, as written (relative names get
    the file's package), sorted and unique like rosbag2's ``std::set``."""
    found = set()
    for match in _FIELD_TYPE.finditer(text):
        type_name = match.group(1)
        if type_name in _PRIMITIVES:
            continue
        found.add(type_name if "/" in type_name else f"{package}/{type_name}")
    return sorted(found)


def message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of a type, laid out as rosbag2 does
    (items 11-12): the root .msg text verbatim, then every dependency depth first,
    each once, as ``\\n`` + 80 ``=`` + ``\\nMSG: pkg/Type\\n`` + its .msg text.

    Raises ``LookupError`` when a .msg file cannot be found.
    """
    seen: set[str] = set()

    def expand(name: str) -> str:
        text, package = _read_msg_file(name)
        parts = [text]
        for dependency in _dependencies(text, package):
            if dependency not in seen:
                seen.add(dependency)
                parts.append(f"\n{_SECTION_RULE}\nMSG: {dependency}\n{expand(dependency)}")
        return "".join(parts)

    return expand(type_name)


def type_hash_from_share(type_name: str) -> str:
    """The ``RIHS01_...`` hash of a type from ``share/<pkg>/msg/<Type>.json`` (item 16)."""
    package, namespace, base = _split_resource(type_name)
    path = share_directory(package) / namespace / f"{base}.json"
    try:
        hashes = json.loads(path.read_text(encoding="utf-8"))["type_hashes"]
    except FileNotFoundError:
        raise LookupError(f"no type description for {type_name!r} at {path}") from None
    canonical = f"{package}/{namespace}/{base}"
    for entry in hashes:
        if entry["type_name"] == canonical:
            return str(entry["hash_string"])
    raise LookupError(f"{path} has no hash for {canonical!r}")


def message_class(type_name: str) -> type:
    """The generated Python class of ``pkg/msg/Type`` (imports ``pkg.msg``).
    Raises ``LookupError`` when the package or type is not installed."""
    package, namespace, base = _split_resource(type_name)
    try:
        return getattr(importlib.import_module(f"{package}.{namespace}"), base)
    except (ImportError, AttributeError) as error:
        raise LookupError(f"no Python message class for {type_name!r}: {error}") from None


def _duration(duration: Any) -> dict[str, int]:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def qos_profile_to_dict(profile: QoSProfile) -> dict[str, Any]:
    """One rclpy QoS profile as a rosbag2 v9 ``offered_qos_profiles`` entry (item 15):
    policies by their short keys, durations as ``{sec, nsec}`` (infinite is
    9223372036 / 854775807, what rclpy reports for an infinite duration)."""
    return {
        "history": profile.history.short_key,
        "depth": int(profile.depth),
        "reliability": profile.reliability.short_key,
        "durability": profile.durability.short_key,
        "deadline": _duration(profile.deadline),
        "lifespan": _duration(profile.lifespan),
        "liveliness": profile.liveliness.short_key,
        "liveliness_lease_duration": _duration(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }


def _dump_yaml(value: Any) -> str:
    return yaml.safe_dump(value, sort_keys=False, default_flow_style=False)


@dataclass
class _Topic:
    name: str
    type_name: str
    offered_qos: list[dict[str, Any]]
    type_hash: str


def _open_exclusively(path: Path) -> IO[bytes]:
    """``path`` opened for writing from scratch, under an exclusive advisory lock held until
    it is closed (the kernel drops it with the process, even on SIGKILL): a second writer of
    the same path is refused before it truncates anything, so a run never harms another's bag."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise BagError(f"{path} is being written by another recorder (another run with the same bag path?): "
                       "refusing to touch it") from None
    os.ftruncate(fd, 0)
    return os.fdopen(fd, "wb")


# Message record header: opcode, record length, channel id, sequence, log time, publish time.
_WRITE_MESSAGE = struct.Struct("<BQHIQQ")
# Chunk record up to its records: opcode, record length, start and end time, uncompressed
# size, uncompressed CRC, compression (an empty string: its length), records length.
_WRITE_CHUNK = struct.Struct("<BQQQQIIQ")
# MessageIndex record header: opcode, record length, channel id, entries' byte length.
_WRITE_MESSAGE_INDEX = struct.Struct("<BQHI")
_LITTLE_ENDIAN = sys.byteorder == "little"


class _McapWriter:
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
        pack, message_opcode = _WRITE_MESSAGE.pack, Opcode.MESSAGE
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
            stream.write(_WRITE_MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 6 + len(body), channel_id, len(body)))
            stream.write(body)
            position += _WRITE_MESSAGE_INDEX.size + len(body)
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


class BagWriter:
    """Writes one rosbag2-compatible MCAP file from serialized CDR messages.

    Usage::

        with BagWriter("run.mcap") as bag:
            bag.add_topic("/joint_states", "sensor_msgs/msg/JointState",
                          offered_qos=[qos_profile_to_dict(p) for p in publisher_qos])
            bag.write("/joint_states", cdr_bytes, log_time_ns=t_rx, publish_time_ns=t_tx)

    A chunk is closed, together with its message indexes, when it holds
    ``chunk_size`` bytes of messages or spans ``flush_period_ns`` of log time, or
    when :meth:`flush` is called; each closed chunk is handed to the OS at once, so
    a SIGKILL loses at most the open chunk (item 28). Topics may be added at any
    time; their Schema and Channel records go into the next chunk. Not thread-safe.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_period_ns: int = DEFAULT_FLUSH_PERIOD_NS,
        library: str = LIBRARY,
    ) -> None:
        if chunk_size < 1 or flush_period_ns < 1:
            raise ValueError("chunk_size and flush_period_ns must be positive")
        self.path = Path(path)
        self._chunk_size = chunk_size
        self._flush_period_ns = flush_period_ns
        self._library = library
        self._file: IO[bytes] = _open_exclusively(self.path)
        self._mcap = self._start_mcap(summary_offsets=True)
        self._schema_ids: dict[str, int] = {}
        self._definitions: dict[str, str] = {}
        self._topics: dict[str, _Topic] = {}
        self._channel_ids: dict[str, int] = {}     # topic -> its channel's id
        self._metadata: list[tuple[str, dict[str, str]]] = []
        self._closed = False

    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic (every added topic, zeros included)."""
        return {name: self._mcap.channel_count(self._channel_ids[name]) for name in self._topics}

    @property
    def closed(self) -> bool:
        return self._closed

    def add_topic(
        self,
        topic: str,
        type_name: str,
        *,
        offered_qos: Sequence[Mapping[str, Any]] = (),
        type_hash: str | None = None,
        definition: str | None = None,
    ) -> None:
        """Register a topic: its Schema (once per type) and a ``cdr`` Channel.

        ``offered_qos`` is the list of the publishers' profiles as rosbag2 v9 maps
        (see :func:`qos_profile_to_dict`); ``type_hash`` defaults to
        :func:`type_hash_from_share` and ``definition`` to :func:`message_definition`.
        Raises ``ValueError`` for a duplicate or relative topic or a malformed type
        name or hash, ``LookupError`` when the definition or hash cannot be found.
        """
        self._check_open()
        if not topic.startswith("/") or topic in self._topics:  # item 14
            raise ValueError(f"topic {topic!r} is relative or already in the bag")
        if not _TYPE_NAME.match(type_name):  # item 9
            raise ValueError(f"type {type_name!r} is not of the form pkg/msg/Type")
        digest = type_hash_from_share(type_name) if type_hash is None else type_hash
        if digest and not _TYPE_HASH.match(digest):  # item 16
            raise ValueError(f"type hash {digest!r} is not RIHS01_<64 hex>")
        if type_name not in self._definitions:
            text = message_definition(type_name) if definition is None else definition
            if not text:
                raise ValueError(f"empty definition for {type_name!r} (item 10)")
            self._definitions[type_name] = text
        entry = _Topic(topic, type_name, [dict(profile) for profile in offered_qos], digest)
        self._channel_ids[topic] = self._register(entry)
        self._topics[topic] = entry

    def write(self, topic: str, data: bytes, *, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one serialized message (CDR with its encapsulation header).

        ``log_time_ns`` is the receive time (> 0, non-decreasing: items 20-21);
        ``publish_time_ns`` the send time, defaulting to ``log_time_ns`` (item 22).
        Raises ``ValueError`` on an unknown topic, non-CDR data or a time going back.
        """
        if self._closed:
            self._check_open()
        last = self._mcap.last_log_time_ns
        if log_time_ns < last:      # write_many would raise it to the last one
            raise ValueError(f"{topic}: log time {log_time_ns} is not >= {last}")
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        for _, why in self._mcap.add_messages(((log_time_ns, topic, data, publish),), self._channel_ids):
            raise ValueError(f"{topic}: {why}")

    def write_many(self, messages: Iterable[tuple[int, str, bytes, int]]) -> list[tuple[str, str]]:
        """Append messages given as (log time ns, topic, CDR bytes, publish time ns), in
        file order: what :meth:`write` does for each, at a fraction of its cost per message
        (the recorder's path), except that a log time below the last one written is raised to
        it (so that log_time never decreases in the file, item 21). A message that
        :meth:`write` would refuse for its topic, data or a log time not > 0 is left out and
        returned as (topic, why); the others are written."""
        if self._closed:
            self._check_open()
        return self._mcap.add_messages(messages, self._channel_ids)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record (string keys and values) at once, handed to the OS
        so that it survives a SIGKILL; the summary gets its MetadataIndex (item 6).
        ``rosbag2`` is reserved: the writer writes that one at close (items 24-25).
        Raises ``ValueError`` for the reserved or an empty name, or a non-string."""
        self._check_open()
        if not name or name == ROSBAG2_METADATA:
            raise ValueError(f"metadata name {name!r} is empty or reserved")
        record = {}
        for key, value in data.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata {name!r}: keys and values must be strings, got {key!r}: {value!r}")
            record[key] = value
        self._metadata.append((name, record))
        self._mcap.add_metadata(name, record)
        self._file.flush()

    def flush(self) -> None:
        """Close the open chunk, if it has messages, and hand everything to the OS."""
        self._check_open()
        self._mcap.flush()

    def close(self) -> None:
        """Write the last chunk, the ``rosbag2`` metadata record, the summary and
        footer, then close the file (items 1, 6, 24-25). Idempotent."""
        if self._closed:
            return
        self.flush()
        if self._mcap.messages_added == 0:
            # Only the header is on disk. Start over without summary offsets, since
            # the Python writer would add one for the empty chunk-index group (item 6).
            self._file.seek(0)
            self._file.truncate()
            self._mcap = self._start_mcap(summary_offsets=False)
            self._schema_ids.clear()
            for topic in self._topics.values():
                self._channel_ids[topic.name] = self._register(topic)
            for name, record in self._metadata:
                self._mcap.add_metadata(name, record)
        self._mcap.add_metadata(ROSBAG2_METADATA, {"serialized_metadata": _dump_yaml(self._rosbag2_metadata())})
        self._mcap.finish()
        self._file.close()
        self._closed = True

    def _start_mcap(self, *, summary_offsets: bool) -> _McapWriter:
        """The MCAP writer on our file, started and flushed (items 1-2, 5). It closes
        chunks by ``chunk_size`` and the flush period, and when flush() says, each closed
        chunk handed to the OS at once; uncompressed (rosbag2's default); no attachment index group
        (item 6 wants summary offsets only for non-empty groups)."""
        writer = _McapWriter(self._file, summary_offsets=summary_offsets, chunk_size=self._chunk_size,
                             flush_period_ns=self._flush_period_ns)
        writer.start(profile="ros2", library=self._library)
        self._file.flush()
        return writer

    def _register(self, topic: _Topic) -> int:
        """Register the topic's Schema (once per type: item 13) and Channel (items 14-17)."""
        schema_id = self._schema_ids.get(topic.type_name)
        if schema_id is None:
            definition = self._definitions[topic.type_name].encode("utf-8")
            schema_id = self._mcap.register_schema(topic.type_name, "ros2msg", definition)
            self._schema_ids[topic.type_name] = schema_id
        metadata = {"offered_qos_profiles": _dump_yaml(topic.offered_qos), "topic_type_hash": topic.type_hash}
        return self._mcap.register_channel(topic.name, "cdr", schema_id, metadata)

    def _rosbag2_metadata(self) -> dict[str, Any]:
        """rosbag2 v9 bag metadata, consistent with the Statistics record (item 25)."""
        start = self._mcap.first_log_time_ns
        duration = self._mcap.last_log_time_ns - start
        count = self._mcap.messages_added
        name = self.path.name
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic.name,
                        "type": topic.type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": topic.offered_qos,
                        "type_description_hash": topic.type_hash,
                    },
                    "message_count": self._mcap.channel_count(self._channel_ids[topic.name]),
                }
                for topic in self._topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [
                {
                    "path": name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": {},
            "ros_distro": "jazzy",
        }

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _complete_records(source: IO[bytes]) -> Iterator[Schema | Channel | Message | Metadata]:
    """Schema, Channel, Message and Metadata records of an MCAP data section, in file
    order, up to DataEnd or the first record cut short (a killed writer). A whole chunk
    failing its CRC (bytes damaged in place) is skipped, and the chunks after it still read."""
    records = StreamReader(source, emit_chunks=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except (McapError, ValueError, struct.error):  # record cut short: end of the complete prefix
            return
        if isinstance(record, DataEnd):  # the summary after it only repeats records
            return
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except (McapError, ValueError, struct.error):  # damaged chunk: CRC mismatch or short record
                continue
            yield from (r for r in inner if isinstance(r, (Schema, Channel, Message)))
        elif isinstance(record, (Schema, Channel, Message, Metadata)):
            yield record


def recover(
    path_in: str | Path, path_out: str | Path, *, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> dict[str, int]:
    """Rewrite a truncated MCAP bag (recorder killed: no summary or footer, maybe a
    partial chunk) or a corrupt one (a chunk failing its CRC) as a complete file with
    every message of its complete, intact chunks. Messages of a channel whose Channel
    record was in a damaged chunk are lost with it.

    Schemas, channel metadata, timestamps, message bytes and the Metadata records
    (the run's scenario and parameters) are copied as they are; the summary and the
    ``rosbag2`` metadata are rebuilt from what survived. Returns the
    recovered message count per topic. Raises ``ValueError`` if ``path_in`` is not
    an MCAP file (a file shorter than the magic counts as an empty bag).
    """
    schemas: dict[int, Schema] = {}
    topics: dict[int, str] = {}
    with open(path_in, "rb") as source:
        head = source.read(len(MCAP_MAGIC))
        if not MCAP_MAGIC.startswith(head):
            raise ValueError(f"{path_in} is not an MCAP file")
        source.seek(0)
        with BagWriter(path_out, chunk_size=chunk_size) as bag:
            for record in _complete_records(source):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Metadata):
                    if record.name != ROSBAG2_METADATA:  # rebuilt at close
                        bag.add_metadata(record.name, record.metadata)
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    if schema is None:          # its Schema record was in a damaged chunk
                        continue
                    bag.add_topic(
                        record.topic,
                        schema.name,
                        offered_qos=yaml.safe_load(record.metadata.get("offered_qos_profiles", "")) or [],
                        type_hash=record.metadata.get("topic_type_hash", ""),
                        definition=schema.data.decode("utf-8"),
                    )
                    topics[record.id] = record.topic
                elif record.channel_id in topics:
                    bag.write(
                        topics[record.channel_id],
                        record.data,
                        log_time_ns=record.log_time,
                        publish_time_ns=record.publish_time,
                    )
            return bag.message_counts()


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


def parameters_metadata(values: Mapping[str, Any], **reserved: int) -> dict[str, str]:
    """A ``rpp.parameters./<node>`` record: each value as JSON (bytes as integers),
    plus the recorder's own ``~<key>`` entries."""
    record = {name: json.dumps(_jsonable(value)) for name, value in values.items()}
    record.update({f"{RESERVED_KEY_PREFIX}{key}": str(int(value)) for key, value in reserved.items()})
    return record


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy
        return value.tolist()
    return value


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

_MESSAGE_INDEX_HEADER = struct.Struct("<BQHI")   # opcode, length, channel id, entries' byte length
_OPCODE_MESSAGE, _OPCODE_MESSAGE_INDEX = 0x05, 0x07
#: Bytes of a Message record before its data (opcode, length, channel, sequence, log and publish time).
_MESSAGE_DATA_OFFSET = 31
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
            opcode, _, channel, size = _MESSAGE_INDEX_HEADER.unpack_from(block, at)
            if opcode != _OPCODE_MESSAGE_INDEX or channel != channel_id or size % 16:
                raise corrupt_bag_error(self.path, f"bad message index for channel {channel_id} at offset {offset}")
            entries = np.frombuffer(block, dtype="<u8", count=size // 8, offset=at + _MESSAGE_INDEX_HEADER.size)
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
