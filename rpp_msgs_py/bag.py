"""rosbag2-compatible MCAP bags: the writer, crash recovery, and what the writer and the
readers (:mod:`rpp_msgs_py.bag_reader`) share: the run's Metadata record names and the
error a damaged bag raises.

The file layout follows the checklist in ``shared/reference/mcap.md`` (cited below
as "item N"). The writer works from serialized CDR bytes and type names only, so it
needs no rclpy.

- :class:`BagWriter` writes a chunked, indexed MCAP file with profile ``ros2``, one
  ``ros2msg`` Schema per type, ``cdr`` channels carrying ``offered_qos_profiles`` and
  ``topic_type_hash`` (from :mod:`rpp_msgs_py.interfaces`), and a ``rosbag2`` metadata
  record at close; its records go through :class:`rpp_msgs_py.mcap_records.McapWriter`.
  Chunks are handed to the OS as soon as they are complete, so a killed process loses at
  most the open chunk (item 28).
- :func:`recover` turns a file cut short by SIGKILL into a complete one.
- What ran is stored as MCAP Metadata records next to ``rosbag2`` (mcap.md item 6 allows
  them; each gets its MetadataIndex in the summary), read back by
  :func:`rpp_msgs_py.bag_reader.read_run_metadata`:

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

import fcntl
import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Iterable, Iterator, Mapping, Sequence

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from .interfaces import message_definition, type_hash_from_share
from .mcap_records import MCAP_MAGIC, McapWriter

if TYPE_CHECKING:
    from rclpy.qos import QoSProfile

#: rosbag2 Jazzy's default chunk size (mcap.md, key facts).
DEFAULT_CHUNK_SIZE = 768 * 1024
#: A chunk is closed and flushed once it spans this much log time (item 28).
DEFAULT_FLUSH_PERIOD_NS = 1_000_000_000
LIBRARY = "rpp_control"

_TYPE_NAME = re.compile(r"^[A-Za-z0-9_]+/msg/[A-Za-z0-9_]+$")  # item 9
_TYPE_HASH = re.compile(r"^RIHS01_[0-9a-f]{64}$")  # item 16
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

    def _start_mcap(self, *, summary_offsets: bool) -> McapWriter:
        """The MCAP writer on our file, started and flushed (items 1-2, 5). It closes
        chunks by ``chunk_size`` and the flush period, and when flush() says, each closed
        chunk handed to the OS at once; uncompressed (rosbag2's default); no attachment index group
        (item 6 wants summary offsets only for non-empty groups)."""
        writer = McapWriter(self._file, summary_offsets=summary_offsets, chunk_size=self._chunk_size,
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
