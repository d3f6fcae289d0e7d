"""Tests of rpp_msgs_py.bag against the mcap.md checklist, read back with independent readers.

:func:`check_bag` walks a file record by record and asserts every applicable item of
``shared/reference/mcap.md`` (1-25; 28 is exercised by the recovery tests here and
the signal tests in test_recorder.py, which reuse it). Messages are serialized with
rclpy, so no DDS is needed in this file.
"""

from __future__ import annotations

import io
import math
import re
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import pytest
import yaml
from geometry_msgs.msg import WrenchStamped
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex, Metadata, Schema
from mcap.records import ChunkIndex, MetadataIndex, Statistics, SummaryOffset
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2._dynamic import generate_dynamic
from mcap_ros2.decoder import DecoderFactory
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from rpp_msgs_py.bag import BagWriter, qos_profile_to_dict, recover
from rpp_msgs_py.bag_reader import read_bag
from rpp_msgs_py.interfaces import message_class, message_definition, share_directory, type_hash_from_share
from rpp_msgs_py.dds import DomainLease, localhost_env

MAGIC = bytes([0x89, 0x4D, 0x43, 0x41, 0x50, 0x30, 0x0D, 0x0A])
CDR_LE = b"\x00\x01\x00\x00"
RULE = "=" * 80
QOS_KEYS = {
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
}
QOS_VALUES = {
    "history": {"keep_last", "keep_all", "system_default", "unknown"},
    "reliability": {"reliable", "best_effort", "system_default", "best_available", "unknown"},
    "durability": {"volatile", "transient_local", "system_default", "best_available", "unknown"},
    "liveliness": {"automatic", "manual_by_topic", "system_default", "best_available", "unknown"},
}
T0_NS = 1_700_000_000_000_000_000  # a plausible Unix-epoch receive time
JOINTS = ["q1", "d2", "d3"]


# --------------------------------------------------------------------------- checklist


@dataclass(frozen=True)
class TopicSpec:
    """What a topic of a bag must look like. ``reliability``/``durability``: the short
    keys every offered profile must carry (None: only the format is checked);
    ``type_hash``: the hash rclpy reported for the topic (None: not compared)."""

    type_name: str
    reliability: str | None = None
    durability: str | None = None
    type_hash: str | None = None


@dataclass(frozen=True)
class Recorded:
    log_time: int
    publish_time: int
    message: Any  # the rclpy message


@dataclass
class BagContents:
    """What :func:`check_bag` read: messages per topic in file order, the number of
    chunks and the chunk in which each topic's Channel record first appears."""

    messages: dict[str, list[Recorded]] = field(default_factory=dict)
    chunk_count: int = 0
    channel_chunk: dict[str, int] = field(default_factory=dict)


def top_level_records(blob: bytes) -> list[tuple[int, int, Any]]:
    """(offset, opcode, parsed record) of every record between the two magics (item 1)."""
    assert blob[:8] == MAGIC and blob[-8:] == MAGIC, "item 1: magic at start and end"
    spans = []
    position = 8
    while position < len(blob) - 8:
        (length,) = struct.unpack_from("<Q", blob, position + 1)
        spans.append((position, blob[position]))
        position += 9 + length
    assert position == len(blob) - 8, "item 1: records tile the file exactly"
    parsed = list(StreamReader(io.BytesIO(blob), emit_chunks=True, validate_crcs=True).records)
    assert len(parsed) == len(spans)
    return [(offset, opcode, record) for (offset, opcode), record in zip(spans, parsed)]


def _record_length(blob: bytes, offset: int) -> int:
    return 9 + struct.unpack_from("<Q", blob, offset + 1)[0]


def check_qos_yaml(text: str, spec: TopicSpec) -> list[dict[str, Any]]:
    """Item 15: a YAML list of rosbag2 v9 profiles with the publisher's policies."""
    profiles = yaml.safe_load(text)
    assert isinstance(profiles, list), "item 15: offered_qos_profiles is a YAML list"
    if spec.reliability is not None:
        assert profiles, "item 15: the publishers' profiles are recorded"
    for profile in profiles:
        assert set(profile) == QOS_KEYS, f"item 15: keys {sorted(profile)}"
        for key, allowed in QOS_VALUES.items():
            assert profile[key] in allowed, f"item 15: {key}={profile[key]!r}"
        assert isinstance(profile["depth"], int) and profile["depth"] >= 0
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            assert set(profile[key]) == {"sec", "nsec"} and all(isinstance(v, int) for v in profile[key].values())
            assert 0 <= profile[key]["nsec"] < 1_000_000_000
        assert isinstance(profile["avoid_ros_namespace_conventions"], bool)
        if spec.reliability is not None:
            assert profile["reliability"] == spec.reliability, "item 15: reliability as offered"
        if spec.durability is not None:
            assert profile["durability"] == spec.durability, "item 15: durability as offered"
    return profiles


def check_schema(schema: Schema, channel_hash: str) -> None:
    """Items 9-11 and 16: name, encoding, complete parseable text, hash from the text."""
    assert re.fullmatch(r"[A-Za-z0-9_]+/msg/[A-Za-z0-9_]+", schema.name), "item 9"
    assert schema.encoding == "ros2msg", "item 10"
    text = schema.data.decode("utf-8")
    assert text, "item 10: non-empty definition"
    sections = text.split(f"\n{RULE}\n")
    assert not sections[0].startswith("MSG:"), "item 11: root text first, no separator"
    names = [section.split("\n", 1)[0] for section in sections[1:]]
    assert all(re.fullmatch(r"MSG: [A-Za-z0-9_]+/([A-Za-z0-9_]+/)?[A-Za-z0-9_]+", n) for n in names), names
    assert len(names) == len(set(names)), "item 11: each dependency exactly once"
    assert schema.name in generate_dynamic(schema.name, text), "item 11: mcap_ros2 parses it"
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, schema.name))  # fails if a dependency is missing
    assert store.hash_rihs01(schema.name) == channel_hash, "item 16: rosbags hash of the embedded text"
    assert channel_hash == type_hash_from_share(schema.name), "item 16: hash of the share json"


def check_rosbag2_metadata(text: str, path: Path, channels: Mapping[int, Channel], stats: Statistics) -> None:
    """Item 25: complete v9 metadata consistent with the Statistics record."""
    meta = yaml.safe_load(text)
    expected_keys = {
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
        "compression_format",
        "compression_mode",
        "relative_file_paths",
        "files",
        "custom_data",
        "ros_distro",
    }
    assert set(meta) == expected_keys
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""
    assert meta["relative_file_paths"] == [path.name]
    assert meta["message_count"] == stats.message_count
    start, end = stats.message_start_time, stats.message_end_time
    assert meta["starting_time"] == {"nanoseconds_since_epoch": start}
    assert meta["duration"] == {"nanoseconds": end - start}
    assert meta["files"] == [
        {
            "path": path.name,
            "starting_time": {"nanoseconds_since_epoch": start},
            "duration": {"nanoseconds": end - start},
            "message_count": stats.message_count,
        }
    ]
    assert meta["custom_data"] == {} and meta["ros_distro"] == "jazzy"
    by_topic = {channel.topic: channel for channel in channels.values()}
    assert len(meta["topics_with_message_count"]) == len(channels)
    for entry in meta["topics_with_message_count"]:
        topic = entry["topic_metadata"]
        channel = by_topic[topic["name"]]
        assert set(topic) == {"name", "type", "serialization_format", "offered_qos_profiles", "type_description_hash"}
        assert topic["serialization_format"] == "cdr"
        assert isinstance(topic["offered_qos_profiles"], list)
        assert topic["offered_qos_profiles"] == yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert topic["type_description_hash"] == channel.metadata["topic_type_hash"]
        assert entry["message_count"] == stats.channel_message_counts.get(channel.id, 0)
    for value in _leaves(meta):
        assert value is not None, "item 25: no YAML nulls"


def _leaves(value: Any) -> list[Any]:
    if isinstance(value, dict):
        return [leaf for item in value.values() for leaf in _leaves(item)]
    if isinstance(value, list):
        return [leaf for item in value for leaf in _leaves(item)]
    return [value]


def check_bag(
    path: Path, expected: Mapping[str, TopicSpec], *, time_window_ns: tuple[int, int] | None = None
) -> BagContents:
    """Assert every applicable mcap.md item (1-25) on ``path``; ``expected`` lists every
    topic the bag must have (exactly). ``time_window_ns`` bounds the log times."""
    blob = path.read_bytes()
    records = top_level_records(blob)
    kinds = [type(record) for _, _, record in records]
    # Items 1-2: Header first, Footer last, one DataEnd closing the data section.
    assert kinds[0] is Header and kinds[-1] is Footer and kinds.count(DataEnd) == 1, "item 1"
    header: Header = records[0][2]
    assert header.profile == "ros2" and header.library, "item 2"
    data_end = kinds.index(DataEnd)
    data_section, summary_section = records[1:data_end], records[data_end + 1 : -1]
    footer: Footer = records[-1][2]
    assert summary_section and footer.summary_start == summary_section[0][0], "item 6: summary_start"

    contents = BagContents()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    # Per chunk: offset, record length, first and last log time, MessageIndex offsets.
    chunk_spans: list[tuple[int, int, int, int, dict[int, int]]] = []
    metadata_records: list[tuple[int, int, Metadata]] = []
    last_log_time = 0
    index = 0
    while index < len(data_section):
        offset, _, record = data_section[index]
        index += 1
        assert not isinstance(record, Message), "item 3: messages only inside chunks"
        if isinstance(record, Metadata):
            metadata_records.append((offset, _record_length(blob, offset), record))
            continue
        assert isinstance(record, Chunk), f"unexpected {type(record).__name__} in the data section"
        assert record.compression in ("", "zstd", "lz4"), "item 5"
        in_chunk: dict[int, int] = {}
        times = []
        for inner in breakup_chunk(record, validate_crc=True):
            if isinstance(inner, Schema):
                assert inner.id != 0 and schemas.setdefault(inner.id, inner) == inner, "item 13"
            elif isinstance(inner, Channel):
                assert inner.schema_id in schemas, "item 8: schema defined earlier"
                assert channels.setdefault(inner.id, inner) == inner, "item 13"
                contents.channel_chunk.setdefault(inner.topic, contents.chunk_count)
            elif isinstance(inner, Message):
                assert inner.channel_id in channels, "item 18: channel defined earlier"
                assert inner.log_time >= last_log_time, "item 21: log_time non-decreasing"
                last_log_time = inner.log_time
                times.append(inner.log_time)
                in_chunk[inner.channel_id] = in_chunk.get(inner.channel_id, 0) + 1
                _check_message(inner, time_window_ns)
                channel = channels[inner.channel_id]
                value = _deserialize(inner, schemas[channel.schema_id].name)
                contents.messages.setdefault(channel.topic, []).append(
                    Recorded(inner.log_time, inner.publish_time, value)
                )
        assert in_chunk, "item 4: no chunk without messages"
        assert (record.message_start_time, record.message_end_time) == (min(times), max(times))
        index_offsets: dict[int, int] = {}
        while index < len(data_section) and isinstance(data_section[index][2], MessageIndex):
            mi_offset, _, message_index = data_section[index]
            index_offsets[message_index.channel_id] = mi_offset
            assert len(message_index.records) == in_chunk.get(message_index.channel_id), "item 3"
            index += 1
        assert set(index_offsets) == set(in_chunk), "item 3: one MessageIndex per channel in the chunk"
        chunk_spans.append((offset, _record_length(blob, offset), min(times), max(times), index_offsets))
        for channel_id, n in in_chunk.items():
            counts[channel_id] = counts.get(channel_id, 0) + n
        contents.chunk_count += 1

    _check_summary(summary_section, schemas, channels, counts, chunk_spans, metadata_records)
    schemas = {r.id: r for _, _, r in summary_section if isinstance(r, Schema)}
    channels = {r.id: r for _, _, r in summary_section if isinstance(r, Channel)}
    _check_channels(channels, schemas, expected)
    stats = next(r for _, _, r in summary_section if isinstance(r, Statistics))
    # Item 24: one rosbag2 record; any others are the run's metadata (rpp.scenario,
    # rpp.parameters./<node>, rpp.lost: see rpp_msgs_py.bag), string to string like every Metadata.
    names = [m.name for _, _, m in metadata_records]
    assert names.count("rosbag2") == 1, "item 24"
    assert all(n == "rosbag2" or re.fullmatch(r"rpp\.(scenario|lost|parameters\./\S+)", n) for n in names), names
    assert all(isinstance(k, str) and isinstance(v, str) for _, _, m in metadata_records for k, v in m.metadata.items())
    (rosbag2,) = [m for _, _, m in metadata_records if m.name == "rosbag2"]
    assert set(rosbag2.metadata) == {"serialized_metadata"}, "item 24"
    check_rosbag2_metadata(rosbag2.metadata["serialized_metadata"], path, channels, stats)
    _check_readers(path, stats, channels, contents)
    return contents


def _check_message(message: Message, window: tuple[int, int] | None) -> None:
    """Items 19-23 for one message (the decoded value is compared by the caller)."""
    assert message.data[:4] == CDR_LE, "item 19: CDR encapsulation header"
    assert message.log_time > 0, "item 20"
    if window is not None:
        assert window[0] <= message.log_time <= window[1], "item 20: one epoch timebase"
    assert 0 < message.publish_time <= message.log_time, "item 22: sent before received"
    assert message.sequence == 0, "item 23"


def _deserialize(message: Message, type_name: str) -> Any:
    """Item 19: rclpy deserializes the bytes into the type the schema names."""
    return deserialize_message(message.data, message_class(type_name))


def _check_summary(
    summary: list[tuple[int, int, Any]],
    schemas: Mapping[int, Schema],
    channels: Mapping[int, Channel],
    counts: Mapping[int, int],
    chunk_spans: list[tuple[int, int, int, int, dict[int, int]]],
    metadata_records: list[tuple[int, int, Metadata]],
) -> None:
    """Item 6: copies of schemas and channels, one matching Statistics, one ChunkIndex
    per chunk, a MetadataIndex per Metadata, SummaryOffsets for non-empty groups."""
    by_kind: dict[type, list[tuple[int, Any]]] = {}
    for offset, _, record in summary:
        by_kind.setdefault(type(record), []).append((offset, record))
    # A topic registered after the last chunk (or in a bag without messages) has its
    # records in the summary only: no chunk may be written without messages (item 4).
    summary_schemas = {r.id: r for _, r in by_kind.get(Schema, [])}
    summary_channels = {r.id: r for _, r in by_kind.get(Channel, [])}
    assert all(summary_schemas.get(k) == v for k, v in schemas.items()), "items 6, 13: schema copies"
    assert all(summary_channels.get(k) == v for k, v in channels.items()), "items 6, 13: channel copies"
    assert all(c.schema_id in summary_schemas for c in summary_channels.values()), "item 8"
    (stats,) = [r for _, r in by_kind[Statistics]]
    assert stats.message_count == sum(counts.values())
    assert dict(stats.channel_message_counts) == {k: v for k, v in counts.items() if v}
    assert stats.chunk_count == len(chunk_spans) and stats.metadata_count == len(metadata_records)
    assert (stats.schema_count, stats.channel_count) == (len(summary_schemas), len(summary_channels))
    if chunk_spans:
        assert stats.message_start_time == min(s[2] for s in chunk_spans)
        assert stats.message_end_time == max(s[3] for s in chunk_spans)
    chunk_indexes: list[ChunkIndex] = [r for _, r in by_kind.get(ChunkIndex, [])]
    assert len(chunk_indexes) == len(chunk_spans), "item 6: one ChunkIndex per chunk"
    for chunk_index, (offset, length, start, end, index_offsets) in zip(chunk_indexes, chunk_spans):
        assert (chunk_index.chunk_start_offset, chunk_index.chunk_length) == (offset, length)
        assert (chunk_index.message_start_time, chunk_index.message_end_time) == (start, end)
        assert chunk_index.message_index_offsets == index_offsets
        assert chunk_index.message_index_length > 0, "item 4"
        assert chunk_index.compression in ("", "zstd", "lz4"), "item 5"
    metadata_indexes: list[MetadataIndex] = [r for _, r in by_kind.get(MetadataIndex, [])]
    assert [(m.offset, m.length, m.name) for m in metadata_indexes] == [
        (offset, length, record.name) for offset, length, record in metadata_records
    ], "items 6, 24: a MetadataIndex per Metadata"
    summary_offsets: list[SummaryOffset] = [r for _, r in by_kind.get(SummaryOffset, [])]
    for group in summary_offsets:
        assert group.group_length > 0, "item 6: summary offsets only for non-empty groups"
        members = [r for o, _, r in summary if group.group_start <= o < group.group_start + group.group_length]
        assert all(_opcode(r) == group.group_opcode for r in members)


def _opcode(record: Any) -> int:
    return {
        Schema: Opcode.SCHEMA,
        Channel: Opcode.CHANNEL,
        Statistics: Opcode.STATISTICS,
        ChunkIndex: Opcode.CHUNK_INDEX,
        MetadataIndex: Opcode.METADATA_INDEX,
    }[type(record)]


def _check_channels(
    channels: Mapping[int, Channel], schemas: Mapping[int, Schema], expected: Mapping[str, TopicSpec]
) -> None:
    """Items 9, 13-17 per channel, against the expected topics."""
    topics = [channel.topic for channel in channels.values()]
    assert sorted(topics) == sorted(expected), "every expected topic, each once (item 14)"
    type_names = [schema.name for schema in schemas.values()]
    assert len(type_names) == len(set(type_names)), "item 13: one Schema per type"
    for channel in channels.values():
        spec = expected[channel.topic]
        assert channel.topic.startswith("/") and channel.message_encoding == "cdr", "item 14"
        schema = schemas[channel.schema_id]
        assert schema.name == spec.type_name, "item 9: schema name is the topic's type"
        assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}, "items 15-17"
        check_qos_yaml(channel.metadata["offered_qos_profiles"], spec)
        digest = channel.metadata["topic_type_hash"]
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", digest), "item 16"
        if spec.type_hash is not None:
            assert digest == spec.type_hash, "item 16: rclpy's topic_type_hash"
        check_schema(schema, digest)


def _check_readers(path: Path, stats: Statistics, channels: Mapping[int, Channel], contents: BagContents) -> None:
    """Item 7: mcap's indexed reader (with the mcap_ros2 decoder) and rosbags open the
    file and see the same messages; decoded values agree with rclpy's."""
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None, "item 7"
        decoded: dict[str, list[tuple[int, Any]]] = {}
        for _, channel, message, value in reader.iter_decoded_messages(log_time_order=False):
            decoded.setdefault(channel.topic, []).append((message.log_time, value))
    assert {t: len(v) for t, v in decoded.items()} == {t: len(v) for t, v in contents.messages.items()}
    for topic, values in decoded.items():
        for (log_time, value), recorded in zip(values, contents.messages[topic]):
            assert log_time == recorded.log_time
            assert same_value(recorded.message, value), f"{topic}: mcap_ros2 and rclpy decode alike"
    with RosbagsReader(path) as bag:
        assert bag.message_count == stats.message_count, "item 7: rosbags opens it"
        assert sorted(c.topic for c in bag.connections) == sorted(c.topic for c in channels.values())
        rosbags_times: dict[str, list[int]] = {}
        for connection, timestamp, _ in bag.messages():
            rosbags_times.setdefault(connection.topic, []).append(timestamp)
    assert rosbags_times == {t: [r.log_time for r in v] for t, v in contents.messages.items()}


def same_value(ros_message: Any, other: Any) -> bool:
    """Field-by-field equality of an rclpy message and a message from another decoder."""
    if hasattr(ros_message, "get_fields_and_field_types"):
        return all(
            same_value(getattr(ros_message, name), getattr(other, name))
            for name in ros_message.get_fields_and_field_types()
        )
    if isinstance(ros_message, bytes):        # a ROS `byte` field (e.g. DiagnosticStatus.level): rclpy
        other_bytes = other if isinstance(other, (bytes, bytearray, list)) else [other]   # gives b'\x00', others 0
        return list(ros_message) == list(other_bytes)
    if isinstance(ros_message, (list, tuple)) or hasattr(ros_message, "tolist"):
        items = list(ros_message)
        return len(items) == len(other) and all(same_value(a, b) for a, b in zip(items, other))
    return ros_message == other


# --------------------------------------------------------------------------- messages


def joint_state(i: int) -> JointState:
    """The i-th test sample: a 3-joint state with index-derived values."""
    message = JointState(name=list(JOINTS))
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(i, 1000)
    message.header.stamp.nanosec *= 1_000_000
    message.header.frame_id = "base"
    message.position = [math.sin(1e-3 * i), 0.1 + 1e-5 * i, -0.05 * math.cos(1e-3 * i)]
    message.velocity = [float(i), -float(i), 0.5]
    message.effort = [1e-3 * i, 2.0, -3.0]
    return message


def wrench(i: int) -> WrenchStamped:
    message = WrenchStamped()
    message.header.frame_id = f"ee_{i}"
    message.wrench.force.x, message.wrench.force.z = 0.1 * i, -9.81
    message.wrench.torque.y = 1e-3 * i
    return message


#: A rosbag2 v9 profile as rclpy reports a remote publisher (history/depth unknown).
PROFILE = {
    "history": "unknown",
    "depth": 0,
    "reliability": "reliable",
    "durability": "volatile",
    "deadline": {"sec": 9223372036, "nsec": 854775807},
    "lifespan": {"sec": 9223372036, "nsec": 854775807},
    "liveliness": "automatic",
    "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
    "avoid_ros_namespace_conventions": False,
}
ROBOT_DESCRIPTION = String(data='<robot name="rpp"><link name="base"/></robot>')


def write_test_bag(path: Path, *, n_joint: int = 2000, chunk_size: int = 32 * 1024) -> dict[str, list[Any]]:
    """Write /robot_description, then 1 kHz joint states, with /wrench added mid-file
    at 200 Hz from sample n_joint/2 on. Returns what was written per topic."""
    written: dict[str, list[Any]] = {"/robot_description": [ROBOT_DESCRIPTION], "/joint_states": [], "/wrench": []}
    with BagWriter(path, chunk_size=chunk_size) as bag:
        latched = dict(PROFILE, durability="transient_local")
        bag.add_topic("/robot_description", "std_msgs/msg/String", offered_qos=[latched])
        description = serialize_message(ROBOT_DESCRIPTION)
        bag.write("/robot_description", description, log_time_ns=T0_NS, publish_time_ns=T0_NS - 7)
        bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", offered_qos=[PROFILE])
        for i in range(n_joint):
            if i == n_joint // 2:
                best_effort = dict(PROFILE, reliability="best_effort")
                bag.add_topic("/wrench", "geometry_msgs/msg/WrenchStamped", offered_qos=[best_effort])
            log_time = T0_NS + (i + 1) * 1_000_000
            sample = serialize_message(joint_state(i))
            bag.write("/joint_states", sample, log_time_ns=log_time, publish_time_ns=log_time - 50_000)
            written["/joint_states"].append(joint_state(i))
            if i >= n_joint // 2 and i % 5 == 0:
                bag.write("/wrench", serialize_message(wrench(i)), log_time_ns=log_time)
                written["/wrench"].append(wrench(i))
    return written


WRITTEN_SPECS = {
    "/robot_description": TopicSpec("std_msgs/msg/String", "reliable", "transient_local"),
    "/joint_states": TopicSpec("sensor_msgs/msg/JointState", "reliable", "volatile"),
    "/wrench": TopicSpec("geometry_msgs/msg/WrenchStamped", "best_effort", "volatile"),
}


def messages_in_complete_chunks(blob: bytes, cut: int) -> int:
    """Messages of the chunks of a complete file that end before byte ``cut``."""
    return sum(
        sum(isinstance(r, Message) for r in breakup_chunk(record))
        for offset, _, record in top_level_records(blob)
        if isinstance(record, Chunk) and offset + _record_length(blob, offset) <= cut
    )


def stream_prefix_counts(path: Path) -> dict[str, int]:
    """Messages per topic that a linear StreamReader reads from a (possibly truncated
    or still growing) file before it meets the cut (item 28)."""
    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, emit_chunks=True).records:
                if not isinstance(record, Chunk):
                    continue
                for inner in breakup_chunk(record, validate_crc=True):
                    if isinstance(inner, Channel):
                        topics[inner.id] = inner.topic
                    elif isinstance(inner, Message):
                        counts[topics[inner.channel_id]] = counts.get(topics[inner.channel_id], 0) + 1
        except Exception:  # noqa: BLE001 - any parse error marks the cut; what matters is what came before
            pass
    return counts


# --------------------------------------------------------------------------- tests


def test_definition_layout_matches_rosbag2() -> None:
    """Item 12: root text verbatim, then dependencies as written in the fields (relative
    ones prefixed with the package), sorted per file, depth first, each once."""

    def msg(package: str, name: str) -> str:
        return (share_directory(package) / "msg" / f"{name}.msg").read_text(encoding="utf-8")

    def section(resource: str, package: str, name: str) -> str:
        return f"\n{RULE}\nMSG: {resource}\n{msg(package, name)}"

    assert message_definition("geometry_msgs/msg/WrenchStamped") == (
        msg("geometry_msgs", "WrenchStamped")
        + section("geometry_msgs/Wrench", "geometry_msgs", "Wrench")
        + section("geometry_msgs/Vector3", "geometry_msgs", "Vector3")
        + section("std_msgs/Header", "std_msgs", "Header")
        + section("builtin_interfaces/Time", "builtin_interfaces", "Time")
    )
    assert message_definition("sensor_msgs/msg/JointState") == (
        msg("sensor_msgs", "JointState")
        + section("std_msgs/Header", "std_msgs", "Header")
        + section("builtin_interfaces/Time", "builtin_interfaces", "Time")
    )
    assert message_definition("std_msgs/msg/String") == msg("std_msgs", "String")


def test_definition_and_hash_of_missing_type_raise_lookup_error() -> None:
    for lookup in (message_definition, type_hash_from_share, message_class):
        with pytest.raises(LookupError):
            lookup("no_such_pkg/msg/Thing")


def test_qos_profile_to_dict_uses_rosbag2_v9_names() -> None:
    """Item 15 from real rclpy profiles: short keys and {sec, nsec} durations."""
    profile = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=7,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        deadline=Duration(seconds=1, nanoseconds=500_000_000),
        lifespan=Duration(nanoseconds=2**63 - 1),  # rclpy's "infinite"
    )
    entry = qos_profile_to_dict(profile)
    assert entry == {
        "history": "keep_last",
        "depth": 7,
        "reliability": "best_effort",
        "durability": "transient_local",
        "deadline": {"sec": 1, "nsec": 500_000_000},
        "lifespan": {"sec": 9223372036, "nsec": 854775807},
        "liveliness": "system_default",
        "liveliness_lease_duration": {"sec": 0, "nsec": 0},
        "avoid_ros_namespace_conventions": False,
    }
    check_qos_yaml(yaml.safe_dump([entry]), TopicSpec("std_msgs/msg/String", "best_effort", "transient_local"))


def test_written_bag_passes_checklist_and_round_trips(tmp_path: Path) -> None:
    """Items 1-25 on a multi-chunk bag whose /wrench topic starts mid-file; the decoded
    messages and times equal what was written, through read_bag too."""
    path = tmp_path / "bag.mcap"
    written = write_test_bag(path)
    contents = check_bag(path, WRITTEN_SPECS, time_window_ns=(T0_NS, T0_NS + 3_000_000_000))
    assert contents.chunk_count >= 5, "several chunks at 32 KiB"
    assert contents.channel_chunk["/wrench"] > contents.channel_chunk["/joint_states"], "new channel mid-file"
    for topic, messages in written.items():
        assert [r.message for r in contents.messages[topic]] == messages
    joint_times = [r.log_time for r in contents.messages["/joint_states"]]
    assert joint_times == [T0_NS + (i + 1) * 1_000_000 for i in range(2000)]
    assert all(r.log_time - r.publish_time == 50_000 for r in contents.messages["/joint_states"])
    assert all(r.log_time == r.publish_time for r in contents.messages["/wrench"]), "item 22: default"
    loaded = read_bag(path)
    assert {t: [m for _, m in v] for t, v in loaded.items()} == written
    assert [t for t, _ in loaded["/joint_states"]] == joint_times
    assert list(read_bag(path, topics=["/wrench"])) == ["/wrench"]


def test_chunks_close_by_size_and_by_flush_period(tmp_path: Path) -> None:
    """A chunk closes at ``chunk_size`` bytes or after ``flush_period_ns`` of log time,
    whichever comes first; each closed chunk is on disk while the writer is open."""
    path = tmp_path / "bag.mcap"
    payload = serialize_message(joint_state(1))
    record_size = 31 + len(payload)
    bag = BagWriter(path, chunk_size=10 * record_size, flush_period_ns=100_000_000)
    bag.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    for i in range(25):  # 1 ms apart: the size limit closes chunks of 10
        bag.write("/joint_states", payload, log_time_ns=T0_NS + i * 1_000_000)
    assert stream_prefix_counts(path) == {"/joint_states": 20}
    # 176 ms after the open chunk's first message: the period closes it (6 messages).
    bag.write("/joint_states", payload, log_time_ns=T0_NS + 200_000_000)
    assert stream_prefix_counts(path) == {"/joint_states": 26}
    bag.write("/joint_states", payload, log_time_ns=T0_NS + 250_000_000)
    assert stream_prefix_counts(path) == {"/joint_states": 26}, "50 ms: still open"
    bag.flush()
    assert stream_prefix_counts(path) == {"/joint_states": 27}
    bag.close()
    assert check_bag(path, {"/joint_states": TopicSpec("sensor_msgs/msg/JointState")}).chunk_count == 4  # 10, 10, 6, 1


def test_write_many_raises_a_log_time_that_goes_back_and_leaves_out_what_write_refuses(tmp_path: Path) -> None:
    """The recorder's path: messages in file order, one going back in log time written at the
    last one's (item 21: log_time never decreases in the file), those of an unknown topic,
    without a CDR header or with a log time not > 0 left out and returned, the rest written."""
    path = tmp_path / "bag.mcap"
    payload = serialize_message(joint_state(1))
    with BagWriter(path) as bag:
        bag.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        left_out = bag.write_many([
            (0, "/joint_states", payload, 0),                          # no log time yet: left out
            (T0_NS + 10, "/joint_states", payload, T0_NS),
            (T0_NS + 5, "/joint_states", payload, T0_NS + 1),          # back in time: written at T0_NS + 10
            (T0_NS + 20, "/not_added", payload, T0_NS + 2),
            (T0_NS + 30, "/joint_states", b"not cdr", T0_NS + 3),
            (T0_NS + 40, "/joint_states", payload, T0_NS + 4)])
        assert [topic for topic, _ in left_out] == ["/joint_states", "/not_added", "/joint_states"]
        assert "not > 0" in left_out[0][1] and "not added" in left_out[1][1] and "CDR" in left_out[2][1]
        assert bag.message_counts() == {"/joint_states": 3}
        with pytest.raises(ValueError, match="log time"):
            bag.write("/joint_states", payload, log_time_ns=T0_NS + 39)
    with path.open("rb") as stream:
        times = [(m.log_time, m.publish_time) for _, _, m in make_reader(stream).iter_messages()]
    assert times == [(T0_NS + 10, T0_NS), (T0_NS + 10, T0_NS + 1), (T0_NS + 40, T0_NS + 4)]
    check_bag(path, {"/joint_states": TopicSpec("sensor_msgs/msg/JointState")})


def test_recover_truncated_files_keeps_every_complete_chunk(tmp_path: Path) -> None:
    """Item 28: cut a complete bag anywhere (as SIGKILL would), the Python readers
    refuse it, and recover() yields a checklist-valid bag with exactly the messages of
    the chunks that were complete before the cut, equal to the originals."""
    source = tmp_path / "full.mcap"
    written = write_test_bag(source, n_joint=1000, chunk_size=16 * 1024)
    blob = source.read_bytes()
    cuts = [3, 8, 40, *range(500, len(blob), len(blob) // 13), len(blob) - 20]  # last: in the footer
    for k, cut in enumerate(cuts):
        truncated = tmp_path / f"cut_{k}.mcap"
        truncated.write_bytes(blob[:cut])
        # Both readers refuse: mcap with McapError (or struct.error on a stub), rosbags
        # with ReaderError (or TypeError when the file ends right after the magic).
        with open(truncated, "rb") as stream, pytest.raises(Exception):  # noqa: B017
            make_reader(stream).get_summary()
        with pytest.raises(Exception):  # noqa: B017
            RosbagsReader(truncated).open()
        expected_count = messages_in_complete_chunks(blob, cut)
        assert sum(stream_prefix_counts(truncated).values()) == expected_count
        repaired = tmp_path / f"recovered_{k}.mcap"
        counts = recover(truncated, repaired)
        assert sum(counts.values()) == expected_count
        present = {t: s for t, s in WRITTEN_SPECS.items() if t in counts}
        contents = check_bag(repaired, present)
        assert sum(len(v) for v in contents.messages.values()) == expected_count
        for topic, recorded in contents.messages.items():
            assert [r.message for r in recorded] == written[topic][: len(recorded)], "a prefix, in order"
    assert sum(recover(source, tmp_path / "again.mcap").values()) == 1 + 1000 + 100, "complete file: all"


def test_writer_core_needs_no_rclpy(tmp_path: Path) -> None:
    """bag.py imports and writes a valid bag from raw CDR bytes with rclpy blocked."""
    script = (
        "import sys; sys.modules['rclpy'] = None\n"
        "from rpp_msgs_py.bag import BagWriter\n"
        f"with BagWriter({str(tmp_path / 'raw.mcap')!r}) as bag:\n"
        "    bag.add_topic('/robot_description', 'std_msgs/msg/String')\n"
        f"    bag.write('/robot_description', {serialize_message(ROBOT_DESCRIPTION)!r}, log_time_ns={T0_NS})\n"
    )
    with DomainLease() as domain_id:  # no DDS here, but every process gets its own domain
        repo = Path(__file__).resolve().parents[1]
        subprocess.run([sys.executable, "-c", script], check=True, cwd=repo, env=localhost_env(domain_id))
    contents = check_bag(tmp_path / "raw.mcap", {"/robot_description": TopicSpec("std_msgs/msg/String")})
    assert [r.message for r in contents.messages["/robot_description"]] == [ROBOT_DESCRIPTION]


def test_recover_rejects_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    path = tmp_path / "not.mcap"
    path.write_bytes(b"SQLite format 3\x00")
    with pytest.raises(ValueError):
        recover(path, tmp_path / "out.mcap")


@pytest.mark.parametrize(
    "case",
    [
        "relative topic",
        "duplicate topic",
        "type without /msg/",
        "malformed hash",
        "unknown topic",
        "not CDR",
        "zero log time",
        "log time going back",
        "write after close",
    ],
)
def test_writer_rejects_what_would_break_the_checklist(tmp_path: Path, case: str) -> None:
    """Items 9, 14, 16, 19-21: the writer refuses input that would make an invalid bag."""
    bag = BagWriter(tmp_path / "bag.mcap")
    bag.add_topic("/a", "std_msgs/msg/String")
    data = serialize_message(String(data="x"))
    bag.write("/a", data, log_time_ns=T0_NS)
    actions = {
        "relative topic": lambda: bag.add_topic("b", "std_msgs/msg/String"),
        "duplicate topic": lambda: bag.add_topic("/a", "std_msgs/msg/String"),
        "type without /msg/": lambda: bag.add_topic("/b", "std_msgs/String"),
        "malformed hash": lambda: bag.add_topic("/b", "std_msgs/msg/String", type_hash="RIHS01_xyz"),
        "unknown topic": lambda: bag.write("/b", data, log_time_ns=T0_NS),
        "not CDR": lambda: bag.write("/a", b"\x01\x02\x03\x04" + data[4:], log_time_ns=T0_NS),
        "zero log time": lambda: bag.write("/a", data, log_time_ns=0),
        "log time going back": lambda: bag.write("/a", data, log_time_ns=T0_NS - 1),
        "write after close": lambda: (bag.close(), bag.write("/a", data, log_time_ns=T0_NS + 1)),
    }
    with pytest.raises(ValueError):
        actions[case]()
    bag.close()
    assert [m for _, m in read_bag(tmp_path / "bag.mcap")["/a"]] == [deserialize_message(data, String)]


def test_an_unreadable_run_bag_is_a_run_error_naming_the_file(tmp_path):
    from rpp_control.results import RunError, load_signals

    for name, content in (("empty.mcap", b""), ("garbage.mcap", b"\x89MCAP0\r\n" + bytes(range(256)) * 4)):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(RunError, match=re.escape(f"cannot read the bag {path}: ")):
            load_signals(path)


def test_a_second_writer_of_the_same_path_is_refused_and_the_first_bag_is_unharmed(tmp_path):
    """Two runs with the same bag path: the second recorder refuses it before truncating
    anything; the first bag completes and reads back whole."""
    from rpp_msgs_py.bag import BagError

    path = tmp_path / "shared.mcap"
    with BagWriter(path) as first:
        first.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for i in range(10):
            first.write("/joint_states", serialize_message(joint_state(i)), log_time_ns=i + 1)
        first.flush()
        size = path.stat().st_size
        with pytest.raises(BagError, match="being written by another recorder"):
            BagWriter(path)
        assert path.stat().st_size == size
    assert len(read_bag(path)["/joint_states"]) == 10
    with BagWriter(path) as later:              # once closed, the path is free again
        later.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    assert read_bag(path).get("/joint_states", []) == []
