"""The 1 kHz streams in batches (rpp_msgs_py.batching): the batch codec, and rpp_recorder
reading a batched topic from its batches over DDS, bag checked against mcap.md.

Every DDS test has its own ROS domain and localhost-only discovery.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable

import pytest
import rclpy
from mcap.reader import make_reader
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import UInt8MultiArray

from rpp_control.harness import Harness
from rpp_control.results import RunError
from rpp_control.scenario import Scenario
from rpp_msgs_py import batching
from rpp_msgs_py.bag import LOST_METADATA
from rpp_msgs_py.bag_reader import read_metadata
from rpp_msgs_py.recorder_node import RecorderNode
from rpp_msgs_py.topics import STREAM_QOS, WRENCH_QOS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bag import TopicSpec, check_bag, joint_state, wrench  # noqa: E402

TOPIC = "/joint_states"


def test_a_batch_is_a_uint8_multi_array_whose_data_frames_each_message_with_its_publish_time() -> None:
    """encode/decode round trip; rclpy reads the bytes as a UInt8MultiArray whose data holds
    the first index, then (publish time, length, CDR bytes) per message."""
    messages = [serialize_message(joint_state(i)) for i in range(3)]
    entries = [(1_700_000_000_000_000_000 + i, data) for i, data in enumerate(messages)]
    data = batching.encode(40, entries)
    assert batching.decode(data) == (40, entries)
    as_ros = deserialize_message(data, UInt8MultiArray)
    assert list(as_ros.layout.dim) == [] and as_ros.layout.data_offset == 0
    payload = bytes(as_ros.data)
    assert payload[:8] == (40).to_bytes(8, "little")
    assert len(payload) == 8 + sum(12 + len(m) for m in messages)
    assert deserialize_message(batching.decode(serialize_message(as_ros))[1][2][1], JointState) == joint_state(2)
    assert batching.decode(batching.encode(7, [])) == (7, [])


@pytest.mark.parametrize("sizes", [[148] * 50, [148], [10, 2, 2], [2, 2, 16], [16, 2, 2], [0, 0, 4]])
def test_a_batch_decodes_the_same_whether_its_messages_are_of_one_size_or_not(sizes: list[int]) -> None:
    """Messages of one size are decoded in one go, others one by one: the same entries. Among
    the cases, batches whose length is a whole number of the first entry's strides though the
    sizes differ ([2, 2, 16]: 56 bytes of entries, 4 strides of 14; [16, 2, 2]: 2 strides of 28),
    which must not be read at that stride."""
    entries = [(1_700_000_000_000_000_000 + i, bytes([i % 256]) * size) for i, size in enumerate(sizes)]
    assert batching.decode(batching.encode(3, entries)) == (3, entries)


@pytest.mark.parametrize("bad", [b"", b"\x00\x01\x00\x00" + bytes(12), b"\x00\x00\x00\x00" + bytes(20)])
def test_bytes_that_are_not_a_batch_are_refused(bad: bytes) -> None:
    with pytest.raises(batching.BatchError, match="not a batch"):
        batching.decode(bad)


def test_a_truncated_batch_is_refused_not_read_past_its_end() -> None:
    message = serialize_message(joint_state(0))
    data = batching.encode(0, [(1, message)])
    with pytest.raises(batching.BatchError, match="not a batch"):
        batching.decode(data[:-1])                  # the data field says more bytes than there are
    overrun = bytearray(data)
    overrun[24 + 8:24 + 12] = (len(message) + 1).to_bytes(4, "little")   # the entry says one byte more
    with pytest.raises(batching.BatchError, match="overruns"):
        batching.decode(bytes(overrun))
    with pytest.raises(batching.BatchError, match="truncated entry header"):
        cut = batching.encode(0, []) + bytes(4)
        batching.decode(cut[:12] + (12).to_bytes(4, "little") + cut[16:])


def test_the_batch_topic_is_hidden_and_keeps_the_streams_qos_with_its_depth_in_batches() -> None:
    assert batching.batch_topic("/rpp/effort_command") == "/rpp/_batch/rpp/effort_command"
    assert batching.batched_topic(batching.batch_topic(TOPIC)) == TOPIC
    assert batching.is_batch_topic("/rpp/_batch/joint_states") and not batching.is_batch_topic(TOPIC)
    qos = batching.batch_qos(WRENCH_QOS, batch_size=20)
    assert (qos.reliability, qos.durability, qos.depth) == (ReliabilityPolicy.RELIABLE,
                                                              DurabilityPolicy.TRANSIENT_LOCAL, 50)
    assert batching.batch_qos(STREAM_QOS, batch_size=300).depth == 4     # 1000 messages: 3.3 batches
    assert batching.batch_qos(STREAM_QOS, batch_size=3000).depth == 1


class Graph:
    """A publisher context and an in-process recorder of /joint_states, in one domain."""

    def __init__(self, domain_id: int, output: Path, topics: tuple[str, ...] = (TOPIC,)) -> None:
        self.context, self.recorder_context = Context(), Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        rclpy.init(context=self.recorder_context, domain_id=domain_id)
        self.node = rclpy.create_node("rpp_test_batcher", context=self.context)
        self.recorder = RecorderNode(context=self.recorder_context, parameter_overrides=[
            Parameter("output", value=str(output)), Parameter("topics", value=list(topics)),
            Parameter("record_parameters", value=False), Parameter("discovery_period", value=0.1)])
        self.executor = SingleThreadedExecutor(context=self.recorder_context)
        self.executor.add_node(self.recorder)

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def recorded(self) -> int:
        return self.recorder.message_counts().get(TOPIC, 0)

    def close(self) -> None:
        self.executor.shutdown()
        self.recorder.destroy_node()
        self.node.destroy_node()
        self.context.try_shutdown()
        self.recorder_context.try_shutdown()


def test_the_recorder_reads_a_batched_stream_from_its_batches_and_records_every_message(
    domain: int, tmp_path: Path
) -> None:
    """1000 joint states through a BatchedPublisher: the recorder subscribes to the batch topic,
    not to /joint_states, and the bag's /joint_states channel holds all 1000 as published (the
    topic's type, hash and offered QoS: every mcap.md item), each with the time it was published
    as publish_time and log_time. A second publisher of
    /joint_states that does not batch: the recorder reads the topic itself from then on."""
    output = tmp_path / "batched.mcap"
    graph = Graph(domain, output)
    try:
        publisher = batching.BatchedPublisher(graph.node, JointState, TOPIC)
        assert graph.spin_until(lambda: publisher.batch_publisher.get_subscription_count() == 1)
        assert publisher.publisher.get_subscription_count() == 0, "the recorder does not read the topic itself"
        assert publisher.get_subscription_count() == 1, "but it is a reader of the topic's messages"
        sent, started = [], time.time_ns()
        for i in range(1000):
            publisher.publish(serialize_message(joint_state(i)))
            sent.append(joint_state(i))
        ended = time.time_ns()
        publisher.close()
        assert publisher.next_index == 1000
        assert graph.spin_until(lambda: graph.recorded() == 1000)
        assert graph.recorder.lost_counts() == {}

        other = rclpy.create_node("rpp_test_plain", context=graph.context)   # a node that does not batch
        plain = other.create_publisher(JointState, TOPIC, STREAM_QOS)
        assert graph.spin_until(lambda: plain.get_subscription_count() == 1), "switched to the topic"
        assert publisher.publisher.get_subscription_count() == 1
        for i in range(1000, 1010):
            plain.publish(joint_state(i))
            sent.append(joint_state(i))
        assert graph.spin_until(lambda: graph.recorded() == 1010)
        graph.recorder.close()
        (info,) = [i for i in graph.node.get_publishers_info_by_topic(TOPIC)][:1]
        spec = TopicSpec(info.topic_type, "reliable", "volatile", str(info.topic_type_hash))
        contents = check_bag(output, {TOPIC: spec})
    finally:
        graph.close()
    records = contents.messages[TOPIC]
    assert [r.message for r in records] == sent
    batched = records[:1000]
    assert all(started <= r.publish_time <= ended for r in batched)
    assert all(a.publish_time <= b.publish_time for a, b in zip(batched, batched[1:]))
    assert all(r.log_time == r.publish_time for r in batched), "the time it was published, not its batch's"
    assert all(r.publish_time < r.log_time for r in records[1000:]), "read from the topic: the receive time"


def test_a_stream_that_starts_before_its_batch_reader_matched_keeps_its_latest_messages_for_it(
    domain: int, tmp_path: Path
) -> None:
    """300 joint states published before the recorder's batch subscription matched (a run's
    first commands, on a loaded machine): the publisher keeps the latest 200, its history
    depth, for the first reader instead of dropping them; then 10 more. The bag has messages
    100-309, and nothing counted lost (the recorder did not see the stream start)."""
    output = tmp_path / "late_match.mcap"
    graph = Graph(domain, output)
    try:
        qos = QoSProfile(history=STREAM_QOS.history, depth=200, reliability=STREAM_QOS.reliability,
                         durability=STREAM_QOS.durability)
        publisher = batching.BatchedPublisher(graph.node, JointState, TOPIC, qos)
        for i in range(300):
            publisher.publish(serialize_message(joint_state(i)))
        assert publisher.batch_publisher.get_subscription_count() == 0, "published before any reader matched"
        assert (publisher.next_index, publisher.waiting_since_ns is not None) == (100, True)
        assert graph.spin_until(lambda: publisher.batch_publisher.get_subscription_count() == 1)
        for i in range(300, 310):
            publisher.publish(serialize_message(joint_state(i)))
        publisher.close()
        assert graph.spin_until(lambda: graph.recorded() == 210)
        time.sleep(0.1)
        graph.recorder.take_all()
        assert graph.recorded() == 210 and graph.recorder.lost_counts() == {}
        graph.recorder.close()
        contents = check_bag(output, {TOPIC: TopicSpec("sensor_msgs/msg/JointState")})
    finally:
        graph.close()
    assert [r.message for r in contents.messages[TOPIC]] == [joint_state(i) for i in range(100, 310)]


def test_the_recorder_counts_a_lost_batchs_messages_and_skips_a_malformed_batch(
    domain: int, tmp_path: Path
) -> None:
    """Batches sent by hand: messages 0-4, bytes that are not a batch, messages 10-14. The bag
    has the 10 messages that came; the recorder counts 5 lost (the indices skip 5-9) and goes on."""
    output = tmp_path / "gap.mcap"
    graph = Graph(domain, output)
    try:
        batches = graph.node.create_publisher(UInt8MultiArray, batching.batch_topic(TOPIC), STREAM_QOS)
        graph.node.create_publisher(JointState, TOPIC, STREAM_QOS)
        assert graph.spin_until(lambda: batches.get_subscription_count() == 1)

        def batch(first: int) -> bytes:
            return batching.encode(first, [(time.time_ns(), serialize_message(joint_state(i)))
                                           for i in range(first, first + 5)])

        batches.publish(batch(0))
        batches.publish(b"\x00\x01\x00\x00" + bytes(16))          # a UInt8MultiArray, but not a batch
        batches.publish(batch(10))
        assert graph.spin_until(lambda: graph.recorded() == 10)
        time.sleep(0.1)
        graph.recorder.take_all()
        assert graph.recorded() == 10
        assert graph.recorder.lost_counts() == {TOPIC: 5}
        graph.recorder.close()
        contents = check_bag(output, {TOPIC: TopicSpec("sensor_msgs/msg/JointState")})
    finally:
        graph.close()
    assert [r.message for r in contents.messages[TOPIC]] == [joint_state(i) for i in (*range(5), *range(10, 15))]


def test_messages_of_a_batched_and_a_plain_topic_go_into_the_bag_interleaved_as_published(
    domain: int, tmp_path: Path
) -> None:
    """300 joint states through a BatchedPublisher alternating with 300 plain /wrench messages,
    1 ms apart: the recorder takes a batch of 50 joint states at once, but writes by log_time,
    so in the file the two topics alternate as they were published (not in blocks of 50)."""
    output = tmp_path / "interleaved.mcap"
    graph = Graph(domain, output, topics=(TOPIC, "/wrench"))
    try:
        states = batching.BatchedPublisher(graph.node, JointState, TOPIC)
        wrenches = graph.node.create_publisher(WrenchStamped, "/wrench", STREAM_QOS)
        assert graph.spin_until(lambda: states.get_subscription_count() == 1 and wrenches.get_subscription_count() == 1)
        for i in range(300):
            states.publish(serialize_message(joint_state(i)))
            wrenches.publish(wrench(i))
            graph.executor.spin_once(timeout_sec=0.001)
        states.close()
        assert graph.spin_until(lambda: graph.recorded() == 300 and graph.recorder.message_counts()["/wrench"] == 300)
        graph.recorder.close()
        contents = check_bag(output, {TOPIC: TopicSpec("sensor_msgs/msg/JointState"),
                                      "/wrench": TopicSpec("geometry_msgs/msg/WrenchStamped")})
    finally:
        graph.close()
    assert [r.message for r in contents.messages[TOPIC]] == [joint_state(i) for i in range(300)]
    with open(output, "rb") as stream:
        order = [channel.topic for _, channel, _ in make_reader(stream).iter_messages(log_time_order=False)]
    switches = sum(a != b for a, b in zip(order, order[1:]))
    assert switches >= 300, f"{switches} changes of topic in file order: written in blocks, not as published"


STREAMS = ("/joint_states", "/rpp/effort_command", "/rpp/contact_wrench", "/rpp/ee_pose", "/clock",
           "/rpp/controller/reference", "/rpp/controller/error")


@pytest.mark.parametrize("processes", [False, True], ids=["in_process", "processes"])
def test_in_a_run_the_recorder_reads_every_stream_from_its_batches_and_misses_no_message(
    rpp_harness: Harness, processes: bool
) -> None:
    """exp1 for 0.3 s: while it runs, the recorder reads none of the nodes' streams itself, only
    their batch topics; the bag has every step's state, command and wrench (301, the final
    state's command included), the 100 Hz topics' 31 messages each, and no loss."""
    seen: dict[str, tuple[list[str], list[str]]] = {}
    with rpp_harness.start(Scenario.load("exp1_joint_pd_step"), duration=0.3, processes=processes) as live:
        for topic in STREAMS:
            seen[topic] = ([i.node_name for i in live.probe.get_subscriptions_info_by_topic(topic)],
                           [i.node_name for i in live.probe.get_subscriptions_info_by_topic(batching.batch_topic(topic))])
        result = live.finish()
    for topic, (direct, batched) in seen.items():
        assert "rpp_recorder" not in direct and batched == ["rpp_recorder"], (topic, direct, batched)
    with open(result.bag, "rb") as stream:
        summary = make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert {t: counts[t] for t in STREAMS[:3]} == dict.fromkeys(STREAMS[:3], 301)
    assert {t: counts[t] for t in STREAMS[3:]} == dict.fromkeys(STREAMS[3:], 31)
    assert result.warnings == []
    assert LOST_METADATA not in read_metadata(result.bag)


def test_an_in_process_run_that_times_out_keeps_the_states_still_waiting_for_their_batch(
    rpp_harness: Harness, tmp_path: Path
) -> None:
    """A run that fails while the simulator steps (here: its wall-time bound) is closed node by
    node, the recorder last: the bag holds every state the simulator published, the last batch's
    too (each node sends what waits for its batch as it goes, and the recorder takes it first)."""
    live = rpp_harness.start(Scenario.load("exp1_joint_pd_step"), duration=60.0, timeout=1.5,
                             bag=tmp_path / "timed_out.mcap")
    with live:
        sim = live.nodes["rpp_sim"]
        with pytest.raises(RunError, match="did not finish within 1.5 s"):
            live.finish()
    with open(live.bag, "rb") as stream:
        summary = make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert sim.sim.step_count > 100 and counts["/joint_states"] == sim.sim.step_count + 1, (counts, sim.sim.step_count)
