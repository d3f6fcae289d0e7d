"""DDS tests of rpp_recorder: real publishers, the recorder in-process and as a
process stopped by SIGINT, SIGTERM and SIGKILL, each bag checked item by item
against mcap.md with :func:`test_bag.check_bag`.

Publishers: /joint_states (JointState, reliable, ~1 kHz), /wrench (WrenchStamped,
best effort, ~200 Hz) and /robot_description (String, reliable transient-local,
published once before the recorder starts). Every test has its own ROS domain
and localhost-only discovery.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest
import rclpy
from geometry_msgs.msg import WrenchStamped
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader as RosbagsReader
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from rpp_msgs_py import bag_info
from rpp_msgs_py.bag import LOST_METADATA, BagWriter, qos_profile_to_dict, recover
from rpp_msgs_py.bag_reader import read_bag, read_metadata
from rpp_msgs_py.cdr import JointStateCodec, WrenchStampedCodec
from rpp_msgs_py.dds import localhost_env
from rpp_msgs_py.idle import can_leave_idle
from rpp_msgs_py.recorder_node import CLOSE_TRACEBACK_AFTER_S, RecorderNode, drain
from rpp_msgs_py.topics import STREAM_QOS

# The mcap.md checklist lives in test_bag.py; make it importable in any import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bag import (  # noqa: E402
    ROBOT_DESCRIPTION,
    BagContents,
    TopicSpec,
    check_bag,
    joint_state,
    stream_prefix_counts,
    wrench,
)

REPO = Path(__file__).resolve().parents[1]
TEST_TOPICS = ("/joint_states", "/wrench", "/robot_description")
N_JOINT_STATES = 2000
WRENCH_EVERY = 5  # 200 Hz next to 1 kHz joint states


def wait_until(predicate: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class Publishers:
    """The test's publishers, in a context of their own; keeps what was sent."""

    def __init__(self, domain_id: int) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("rpp_test_publisher", context=self.context)
        self.joint_states = self.node.create_publisher(
            JointState, "/joint_states", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        )
        self.wrench = self.node.create_publisher(
            WrenchStamped, "/wrench", QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        self.description = self.node.create_publisher(
            String,
            "/robot_description",
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL),
        )
        self.description.publish(ROBOT_DESCRIPTION)
        self.sent: dict[str, list[Any]] = {
            "/robot_description": [ROBOT_DESCRIPTION],
            "/joint_states": [],
            "/wrench": [],
        }

    def specs(self) -> dict[str, TopicSpec]:
        """Per topic: type, the reliability/durability we offer, and the type hash
        rclpy reports for our publisher (items 9, 15, 16)."""
        specs = {}
        for publisher in (self.joint_states, self.wrench, self.description):
            (info,) = self.node.get_publishers_info_by_topic(publisher.topic_name)
            qos = publisher.qos_profile
            specs[publisher.topic_name] = TopicSpec(
                info.topic_type, qos.reliability.short_key, qos.durability.short_key, str(info.topic_type_hash)
            )
        return specs

    def wait_matched(self, recorder: subprocess.Popen[bytes] | None = None, timeout_s: float = 15.0) -> None:
        """Until the recorder has subscribed to all three topics."""
        publishers = (self.joint_states, self.wrench, self.description)

        def matched() -> bool:
            assert recorder is None or recorder.poll() is None, "recorder exited early"
            return all(p.get_subscription_count() > 0 for p in publishers)

        assert wait_until(matched, timeout_s), "recorder did not subscribe"

    def publish(self, indices: range, *, period_s: float = 1e-3) -> None:
        """Joint state i every ``period_s`` (absolute schedule; 0 = a burst), a wrench
        every 5th."""
        due = time.monotonic()
        for i in indices:
            self.joint_states.publish(joint_state(i))
            self.sent["/joint_states"].append(joint_state(i))
            if i % WRENCH_EVERY == 0:
                self.wrench.publish(wrench(i))
                self.sent["/wrench"].append(wrench(i))
            due += period_s
            time.sleep(max(0.0, due - time.monotonic()))

    def wait_acked(self) -> None:
        """Until every reliable sample is acknowledged, i.e. in the recorder's queue."""
        for publisher in (self.joint_states, self.description):
            assert publisher.wait_for_all_acked(Duration(seconds=5))

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def publishers(domain: int) -> Iterator[Publishers]:
    pubs = Publishers(domain)
    yield pubs
    pubs.close()


#: How long a stopped recorder process gets to close: the close takes a second or two, but on a
#: loaded machine once took over 10 s; past CLOSE_TRACEBACK_AFTER_S its log shows where it hangs.
CLOSE_WAIT_S = CLOSE_TRACEBACK_AFTER_S + 10.0


def wait_closed(recorder: subprocess.Popen[bytes], log: Path) -> int:
    """The stopped recorder's exit code; a failure with its log if it is still running after CLOSE_WAIT_S."""
    try:
        return recorder.wait(timeout=CLOSE_WAIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the recorder did not close within {CLOSE_WAIT_S:g} s; its log:\n{log.read_text()}")


def start_recorder(domain: int, output: Path, log: Path, *parameters: str) -> subprocess.Popen[bytes]:
    """``python -m rpp_msgs_py.recorder_node`` on the test topics, logging to ``log``."""
    env = localhost_env(domain)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    topic_list = "[" + ", ".join(f"'{t}'" for t in TEST_TOPICS) + "]"
    arguments = [f"output:={output}", f"topics:={topic_list}", "discovery_period:=0.1", *parameters]
    command = [sys.executable, "-m", "rpp_msgs_py.recorder_node", "--ros-args"]
    for argument in arguments:
        command += ["-p", argument]
    with open(log, "wb") as log_file:
        return subprocess.Popen(command, env=env, cwd=log.parent, stdout=log_file, stderr=subprocess.STDOUT)


def assert_recorded_what_was_sent(contents: BagContents, sent: dict[str, list[Any]]) -> None:
    """Item 19 and no drops: reliable topics exactly as sent, in order; the best-effort
    /wrench an in-order subset of at least 95 %; every message carries the sender's
    timestamp as publish_time, earlier than its receive time (two-argument callback)."""
    recorded = {topic: [r.message for r in contents.messages.get(topic, [])] for topic in sent}
    assert recorded["/joint_states"] == sent["/joint_states"], "every joint state, nothing dropped"
    assert recorded["/robot_description"] == sent["/robot_description"], "transient-local sample received"
    frame_ids = [m.header.frame_id for m in sent["/wrench"]]
    positions = [frame_ids.index(m.header.frame_id) for m in recorded["/wrench"]]
    assert positions == sorted(positions), "in order"
    assert all(recorded["/wrench"][k] == sent["/wrench"][p] for k, p in enumerate(positions))
    assert len(recorded["/wrench"]) >= 0.95 * len(sent["/wrench"])
    for topic in sent:
        assert all(r.publish_time < r.log_time for r in contents.messages.get(topic, [])), "items 20, 22"


def test_in_process_recorder_records_every_topic_of_the_graph(
    domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """Unset ``topics``: every topic, /rosout and /parameter_events included; all 2000
    joint states at 1 kHz; message_counts() reports progress; checklist items 1-25."""
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    output = tmp_path / "in_process.mcap"
    start_ns = time.time_ns()
    recorder = RecorderNode(
        context=context,
        parameter_overrides=[
            Parameter("output", value=str(output)),
            Parameter("discovery_period", value=0.1),
            Parameter("chunk_size", value=64 * 1024),
        ],
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        publishers.wait_matched()
        assert recorder.message_counts()["/joint_states"] == 0
        publishers.publish(range(N_JOINT_STATES))
        assert wait_until(lambda: recorder.message_counts()["/joint_states"] >= N_JOINT_STATES, 5.0)
        wait_until(lambda: recorder.message_counts()["/wrench"] >= len(publishers.sent["/wrench"]), 1.0)
        specs = publishers.specs()
        recorder.close()
        end_ns = time.time_ns()
        assert recorder.message_counts()["/joint_states"] == N_JOINT_STATES
    finally:
        executor.shutdown()
        spinner.join(timeout=5)
        recorder.destroy_node()
        context.try_shutdown()
    specs["/rosout"] = TopicSpec("rcl_interfaces/msg/Log")
    specs["/parameter_events"] = TopicSpec("rcl_interfaces/msg/ParameterEvent")
    contents = check_bag(output, specs, time_window_ns=(start_ns, end_ns))
    assert_recorded_what_was_sent(contents, publishers.sent)
    assert contents.messages["/rosout"], "the recorder's own log lines"


def test_drain_records_what_was_delivered_before_the_stop(domain: int, publishers: Publishers, tmp_path: Path) -> None:
    """What main() does between SIGINT/SIGTERM and close: a burst that DDS has
    acknowledged but no callback has taken yet is still written."""
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    output = tmp_path / "drained.mcap"
    recorder = RecorderNode(
        context=context,
        parameter_overrides=[Parameter("output", value=str(output)), Parameter("topics", value=list(TEST_TOPICS))],
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    try:
        streams = (publishers.joint_states, publishers.wrench)
        deadline = time.monotonic() + 15.0
        while not all(p.get_subscription_count() > 0 for p in streams):
            assert time.monotonic() < deadline, "recorder did not subscribe"
            executor.spin_once(timeout_sec=0.05)
        burst = 300
        publishers.publish(range(burst), period_s=0.0)
        publishers.wait_acked()
        assert recorder.message_counts()["/joint_states"] == 0, "not spun since: all still queued"
        drain(executor, recorder)
        assert recorder.message_counts()["/joint_states"] == burst
    finally:
        executor.shutdown()
        recorder.destroy_node()
        context.try_shutdown()
    assert [m for _, m in read_bag(output)["/joint_states"]] == publishers.sent["/joint_states"]


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_process_completes_the_file_when_stopped(
    stop_signal: signal.Signals, domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """Item 28: SIGINT and SIGTERM both give a complete file (items 1-25) with every
    message acknowledged before the signal; the counts are logged at close."""
    output = tmp_path / "run.mcap"
    log = tmp_path / "recorder.log"
    start_ns = time.time_ns()
    recorder = start_recorder(domain, output, log)
    try:
        publishers.wait_matched(recorder)
        publishers.publish(range(N_JOINT_STATES))
        publishers.wait_acked()
        recorder.send_signal(stop_signal)
        specs = publishers.specs()
        assert wait_closed(recorder, log) == 0, log.read_text()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    contents = check_bag(output, specs, time_window_ns=(start_ns, time.time_ns()))
    assert_recorded_what_was_sent(contents, publishers.sent)
    assert f"/joint_states: {N_JOINT_STATES}" in log.read_text()


@pytest.mark.parametrize("idle_priority", [True, False], ids=["idle_priority", "normal_priority"])
def test_recorder_process_middleware_threads_under_sched_idle(
    idle_priority: bool, domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """``idle_priority`` (opt-in): while it records, every thread of the recorder process
    but its main one runs under SCHED_IDLE, where the process may undo it (else all stay
    normal and it says why; on a machine so loaded that a message came 0.1 s late, all went
    back together); false: none. Either way every joint state is recorded."""
    output, log = tmp_path / "run.mcap", tmp_path / "recorder.log"
    recorder = start_recorder(domain, output, log, f"idle_priority:={str(idle_priority).lower()}")
    try:
        publishers.wait_matched(recorder)
        publishers.publish(range(N_JOINT_STATES))
        publishers.wait_acked()
        policies = {int(tid): os.sched_getscheduler(int(tid)) for tid in os.listdir(f"/proc/{recorder.pid}/task")}
        specs = publishers.specs()
        recorder.send_signal(signal.SIGINT)
        assert wait_closed(recorder, log) == 0, log.read_text()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    text = log.read_text()
    assert policies.pop(recorder.pid) == os.SCHED_OTHER, "the main thread takes and writes: normal priority"
    assert len(policies) >= 2, "the middleware's threads"
    if idle_priority and can_leave_idle():
        assert "middleware threads under SCHED_IDLE" in text
        if "back to normal priority: a message arrived" in text:     # a loaded machine: the guard fired
            assert set(policies.values()) in ({os.SCHED_IDLE}, {os.SCHED_OTHER}), text
        else:
            assert set(policies.values()) == {os.SCHED_IDLE}, text
    else:
        assert os.SCHED_IDLE not in policies.values(), text
        assert ("recording at normal priority" in text) == idle_priority
    assert_recorded_what_was_sent(check_bag(output, specs), publishers.sent)


def test_recorder_delivery_lag_leaves_out_what_was_sent_before_it_subscribed(
    domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """The idle-priority guard's measure, ``worst_lag_ns``: the transient-local sample published
    before the recorder existed is recorded but not counted as late (it is 0.5 s old); messages
    sent after the subscription are, each with a lag below the time from its send to its take."""
    time.sleep(0.5)             # the /robot_description sample is now at least 0.5 s old
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    recorder = RecorderNode(context=context, parameter_overrides=[
        Parameter("output", value=str(tmp_path / "lag.mcap")),
        Parameter("topics", value=list(TEST_TOPICS)), Parameter("record_parameters", value=False)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)

    def recorded(topic: str, n: int) -> Callable[[], bool]:
        return lambda: (executor.spin_once(timeout_sec=0.01), recorder.message_counts().get(topic, 0) >= n)[1]

    try:
        assert wait_until(recorded("/robot_description", 1), 10.0)
        assert recorder.worst_lag_ns == 0, "the replayed history is not late"
        publishers.wait_matched()
        sent_from = time.time_ns()
        publishers.publish(range(100))
        assert wait_until(recorded("/joint_states", 100), 10.0)
        taken_by = time.time_ns()
        assert 0 < recorder.worst_lag_ns < taken_by - sent_from
        assert recorder.lost_counts() == {}
    finally:
        executor.shutdown()
        recorder.destroy_node()
        context.try_shutdown()


def test_a_recorder_that_falls_behind_its_queue_counts_the_lost_messages(
    domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """A burst of 1500 joint states while the recorder takes nothing: its queue of 1000 keeps
    the newest, and the publisher's sequence numbers tell how many never reached the bag. The
    recorder warns, the close line says LOST, the bag's rpp.lost record and ``rpp bag info``
    give the count; the topics that lost nothing are not listed."""
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    output = tmp_path / "behind.mcap"
    recorder = RecorderNode(context=context, parameter_overrides=[
        Parameter("output", value=str(output)), Parameter("topics", value=list(TEST_TOPICS)),
        Parameter("record_parameters", value=False)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    try:
        assert wait_until(lambda: (executor.spin_once(timeout_sec=0.01),     # the recorder discovers the topics
                                   publishers.joint_states.get_subscription_count() > 0)[1], 10.0)
        publishers.publish(range(1))
        assert wait_until(lambda: (executor.spin_once(timeout_sec=0.01),
                                   recorder.message_counts().get("/joint_states", 0) == 1)[1], 10.0)
        publishers.publish(range(1, 1501), period_s=0.0)        # a burst, nothing taken meanwhile
        publishers.wait_acked()
        recorder.take_all()
        recorded = recorder.message_counts()["/joint_states"]
        lost = recorder.lost_counts()
        assert recorded <= 1001 and lost == {"/joint_states": 1501 - recorded}
        recorder.close()
    finally:
        executor.shutdown()
        recorder.destroy_node()
        context.try_shutdown()
    assert read_metadata(output)[LOST_METADATA] == {"/joint_states": str(1501 - recorded)}
    assert f"Lost:              /joint_states: {1501 - recorded} messages published but not recorded" \
        in bag_info.info(output)
    assert len(read_bag(output, ["/joint_states"])["/joint_states"]) == recorded


def test_idle_priority_leaves_when_messages_come_late() -> None:
    """rpp_msgs_py.idle in a process of its own: enter() puts the other threads under SCHED_IDLE
    (threads they start inherit it), a lag at the limit keeps them there, one above it brings
    every one back under SCHED_OTHER, once."""
    script = """
import json, os, threading
from rpp_msgs_py.idle import IdlePriority, can_leave_idle
go, done, ids = threading.Event(), threading.Event(), {}
def grandchild():
    ids["grandchild"] = threading.get_native_id(); done.wait()
def child():
    ids["child"] = threading.get_native_id(); go.wait()
    threading.Thread(target=grandchild).start(); done.wait()
threading.Thread(target=child).start()
while "child" not in ids: pass
priority = IdlePriority(lag_limit_s=0.1)
why_not = priority.enter()
go.set()
while "grandchild" not in ids: pass
policy = lambda: {name: os.sched_getscheduler(tid) for name, tid in ids.items()}
out = {"can": can_leave_idle(), "why_not": why_not, "entered": policy(), "main": os.sched_getscheduler(0),
       "at_limit": priority.observe_lag(100_000_000), "kept": policy()}
out["above"] = priority.observe_lag(250_000_000)
out["left"], out["again"], out["active"] = policy(), priority.observe_lag(10**9), priority.active
done.set()
print(json.dumps(out))
"""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    idle, other = os.SCHED_IDLE, os.SCHED_OTHER
    if not out["can"]:
        assert "CAP_SYS_NICE" in out["why_not"] and set(out["entered"].values()) == {other}
        return
    assert out["why_not"] == "" and out["main"] == other
    assert out["entered"] == {"child": idle, "grandchild": idle} == out["kept"]
    assert out["at_limit"] == ""
    assert out["above"] == "a message arrived 0.25 s after it was sent (limit 0.1 s)"
    assert out["left"] == {"child": other, "grandchild": other}
    assert out["again"] == "" and out["active"] is False


def test_sigkill_leaves_a_prefix_that_recover_completes(domain: int, publishers: Publishers, tmp_path: Path) -> None:
    """Item 28. While the topics idle, everything received reaches the disk within a
    flush period. Then kill -9 mid-stream: the Python readers refuse the file, a
    StreamReader reads its complete prefix, and recover() turns it into a
    checklist-valid bag with all of it: the first joint states in order, losing at
    most about one flush period before the kill."""
    output = tmp_path / "killed.mcap"
    flush_period_s = 0.1
    recorder = start_recorder(
        domain, output, tmp_path / "recorder.log", "chunk_size:=16384", f"flush_period:={flush_period_s}"
    )
    idle_at, kill_at = 500, 1500
    try:
        publishers.wait_matched(recorder)
        specs = publishers.specs()
        publishers.publish(range(idle_at))
        # Idle now: no message closes the open chunk, the recorder's flush timer must.
        assert wait_until(lambda: stream_prefix_counts(output).get("/joint_states") == idle_at, 2.0)
        publishers.publish(range(idle_at, kill_at))
        recorder.kill()
        publishers.publish(range(kill_at, kill_at + 200))  # publishing goes on; nobody records
        assert recorder.wait(timeout=5) == -signal.SIGKILL
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()

    with open(output, "rb") as stream, pytest.raises(Exception):  # noqa: B017 - mcap: no footer
        make_reader(stream).get_summary()
    with pytest.raises(Exception):  # noqa: B017 - rosbags: invalid end magic
        RosbagsReader(output).open()
    prefix = stream_prefix_counts(output)

    recovered = tmp_path / "recovered.mcap"
    recovered_counts = {topic: n for topic, n in recover(output, recovered).items() if n}
    assert recovered_counts == prefix, "recover keeps every complete chunk"
    contents = check_bag(recovered, specs)
    joint_states = [r.message for r in contents.messages["/joint_states"]]
    assert joint_states == publishers.sent["/joint_states"][: len(joint_states)], "a gap-free prefix"
    # At 1 kHz a flush period holds 100 samples; allow 0.5 s more for delivery and for
    # a recorder starved of CPU by a loaded machine (2 cores here, shared).
    max_lost = int(1000 * (flush_period_s + 0.5))
    assert kill_at - max_lost <= len(joint_states) <= kill_at
    assert [r.message for r in contents.messages["/robot_description"]] == [ROBOT_DESCRIPTION]


# --- the writer's own cost: byte for byte what mcap's Writer writes, no state per message ---
class _McapReference(Writer):
    """mcap's own ``Writer`` behind the interface BagWriter writes through, configured as
    BagWriter used it before it wrote its records itself, each message added by mcap's
    ``add_message``, and a chunk closed when its messages reach ``chunk_size`` bytes or span
    ``flush_period_ns`` (BagWriter's documented rule): the reference for byte-for-byte equality."""

    def __init__(self, stream: Any, *, summary_offsets: bool, chunk_size: int, flush_period_ns: int) -> None:
        super().__init__(stream, chunk_size=sys.maxsize, compression=CompressionType.NONE,
                         index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                         use_summary_offsets=summary_offsets)
        self._chunk_limits = (chunk_size, flush_period_ns)
        self._chunk_bytes = self._chunk_start_ns = 0
        self._counts: dict[int, int] = {}
        self.messages_added = self.first_log_time_ns = self.last_log_time_ns = 0

    def channel_count(self, channel_id: int) -> int:
        return self._counts.get(channel_id, 0)

    def add_messages(self, messages: Any, channel_ids: dict[str, int]) -> list[tuple[str, str]]:
        for log_time, topic, data, publish_time in messages:
            log_time = max(log_time, self.last_log_time_ns)
            if self._chunk_bytes == 0:
                self._chunk_start_ns = log_time
            self.add_message(channel_ids[topic], log_time, data, publish_time)
            self._counts[channel_ids[topic]] = self.channel_count(channel_ids[topic]) + 1
            self.first_log_time_ns = self.first_log_time_ns or log_time
            self.last_log_time_ns = log_time
            self.messages_added += 1
            self._chunk_bytes += 31 + len(data)
            if self._chunk_bytes >= self._chunk_limits[0] or log_time - self._chunk_start_ns >= self._chunk_limits[1]:
                self.flush()
        return []

    def flush(self) -> None:
        super().flush()
        self._chunk_bytes = 0


class _McapWriterBag(BagWriter):
    """BagWriter on mcap's own ``Writer`` (:class:`_McapReference`)."""

    def _start_mcap(self, *, summary_offsets: bool) -> Any:
        writer = _McapReference(self._file, summary_offsets=summary_offsets, chunk_size=self._chunk_size,
                                flush_period_ns=self._flush_period_ns)
        writer.start(profile="ros2", library=self._library)
        self._file.flush()
        return writer


def _write_mixed_bag(cls: type, path: Path, *, n: int, chunk_size: int, flush_period_ns: int,
                     many: bool = False) -> bytes:
    """Metadata before and among the messages, a topic added mid-file, explicit flushes,
    chunks closed by size and by log time; the file's bytes. ``many``: the messages between
    two of those calls go in with one ``write_many``."""
    codec = JointStateCodec(("theta1", "d2", "d3"))
    wrench_codec = WrenchStampedCodec("frame0")
    with cls(path, chunk_size=chunk_size, flush_period_ns=flush_period_ns) as bag:
        waiting: list[tuple[int, str, bytes, int]] = []

        def write(topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
            if many:
                waiting.append((log_time_ns, topic, data, log_time_ns if publish_time_ns is None else publish_time_ns))
            else:
                bag.write(topic, data, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns)

        def write_waiting() -> None:
            if waiting:
                assert bag.write_many(waiting) == []
                waiting.clear()

        bag.add_metadata("rpp.scenario", {"scenario": "name: mixed"})
        bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", offered_qos=[qos_profile_to_dict(STREAM_QOS)])
        bag.add_topic("/rpp/effort_command", "sensor_msgs/msg/JointState")
        t = 1_700_000_000_000_000_000
        for k in range(n):
            if k == n // 3:
                write_waiting()
                bag.add_topic("/rpp/contact_wrench", "geometry_msgs/msg/WrenchStamped")
            if k == n // 2:
                write_waiting()
                bag.add_metadata("rpp.parameters./rpp_sim", {"dt": "0.001"})
            t += 250_000 + 137 * (k % 7)
            q = (0.001 * k, -0.5, 0.25)
            write("/joint_states", codec.encode(k * 1_000_000, q, q, q), t, t - 9_000)
            write("/rpp/effort_command", codec.encode(k * 1_000_000, effort=q), t + 1)
            if k >= n // 3:
                write("/rpp/contact_wrench", wrench_codec.encode(k * 1_000_000, q), t + 2)
            if k % 997 == 996:
                write_waiting()
                bag.flush()
        write_waiting()
    return path.read_bytes()


@pytest.mark.parametrize(("n", "chunk_size", "flush_period_ms"), [(0, 768 * 1024, 1000), (1, 768 * 1024, 1000),
                                                                  (3000, 768 * 1024, 1000), (3000, 4096, 1000),
                                                                  (3000, 768 * 1024, 20)])
def test_bag_writer_writes_what_mcaps_writer_writes_byte_for_byte(tmp_path: Path, n: int, chunk_size: int,
                                                                   flush_period_ms: int) -> None:
    """The writer's records (its own message path) are the bytes mcap's Writer gives for
    the same calls: a bag without messages (written again without summary offsets), one
    message, chunks closed by flush(), by size and by log time; the same with the messages
    written many at a time (the recorder's path), chunks closed amid one call."""
    (tmp_path / "mcap").mkdir()
    (tmp_path / "ours").mkdir()
    kwargs = {"n": n, "chunk_size": chunk_size, "flush_period_ns": flush_period_ms * 1_000_000}
    reference = _write_mixed_bag(_McapWriterBag, tmp_path / "mcap" / "run.mcap", **kwargs)
    ours = _write_mixed_bag(BagWriter, tmp_path / "ours" / "run.mcap", **kwargs)
    assert ours == reference
    (tmp_path / "many").mkdir()
    assert _write_mixed_bag(BagWriter, tmp_path / "many" / "run.mcap", many=True, **kwargs) == reference, "write_many"
    if n:
        check_bag(tmp_path / "ours" / "run.mcap", {
            "/joint_states": TopicSpec("sensor_msgs/msg/JointState", "reliable", "volatile"),
            "/rpp/effort_command": TopicSpec("sensor_msgs/msg/JointState"),
            "/rpp/contact_wrench": TopicSpec("geometry_msgs/msg/WrenchStamped")})


def test_bag_writer_keeps_no_python_state_per_message(tmp_path: Path) -> None:
    """A long run's memory is flat: what the writer holds grows with the chunks (one
    ChunkIndex each, a chunk a second in a recorder run), not with the messages. 40 s of
    a 1 kHz run's three streams, traced from 20 s on: 60 000 messages add a few kB."""
    codec = JointStateCodec(("theta1", "d2", "d3"))
    data = codec.encode(1, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (1.0, 2.0, 3.0))
    streams = ("/joint_states", "/rpp/effort_command", "/rpp/controller/error")
    t0 = 1_700_000_000_000_000_000
    with BagWriter(tmp_path / "long.mcap") as bag:
        for topic in streams:
            bag.add_topic(topic, "sensor_msgs/msg/JointState")

        def run(seconds: range) -> None:
            for ms in range(seconds.start * 1000, seconds.stop * 1000):
                for i, topic in enumerate(streams):
                    bag.write(topic, data, log_time_ns=t0 + ms * 1_000_000 + i)

        run(range(0, 20))
        bag.flush()
        tracemalloc.start()
        try:
            before = tracemalloc.take_snapshot()
            run(range(20, 40))
            bag.flush()
            after = tracemalloc.take_snapshot()
        finally:
            tracemalloc.stop()
    grown = sum(stat.size_diff for stat in after.compare_to(before, "filename"))
    assert grown < 20 * 1024, f"{grown} bytes more after 60000 messages in 20 chunks"


def test_a_second_publisher_that_leaves_with_messages_queued_is_no_loss(
    domain: int, publishers: Publishers, tmp_path: Path
) -> None:
    """Two publishers of /joint_states, their messages queued interleaved (sequence numbers
    1, 2, ... of the one between 101, 102, ... of the other), the second leaves before the
    recorder takes them: the jumps between the two publishers' numbers are no loss. Every
    message is in the bag, and a real loss afterwards is still counted."""
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    recorder = RecorderNode(context=context, parameter_overrides=[
        Parameter("output", value=str(tmp_path / "two.mcap")), Parameter("topics", value=list(TEST_TOPICS)),
        Parameter("record_parameters", value=False)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    second = rclpy.create_node("rpp_test_second_publisher", context=publishers.context)
    other = second.create_publisher(JointState, "/joint_states", QoSProfile(depth=1000,
                                                                            reliability=ReliabilityPolicy.RELIABLE))

    def spin() -> None:
        executor.spin_once(timeout_sec=0.01)

    try:
        assert wait_until(lambda: (spin(), publishers.joint_states.get_subscription_count() > 0
                                   and other.get_subscription_count() > 0)[1], 10.0)
        publishers.publish(range(100), period_s=0.0)
        assert wait_until(lambda: (spin(), recorder.message_counts().get("/joint_states", 0) == 100)[1], 10.0)
        for i in range(100, 300):                      # queued, nothing taken meanwhile
            (publishers.joint_states if i % 2 else other).publish(joint_state(i))
        assert publishers.joint_states.wait_for_all_acked(Duration(seconds=5))
        assert other.wait_for_all_acked(Duration(seconds=5))
        second.destroy_node()
        assert wait_until(lambda: recorder.count_publishers("/joint_states") == 1, 10.0)
        recorder.take_all()
        assert recorder.message_counts()["/joint_states"] == 300
        assert recorder.lost_counts() == {}
        publishers.publish(range(300, 1800), period_s=0.0)     # now a real loss: a burst beyond the queue
        publishers.wait_acked()
        recorder.take_all()
        recorded = recorder.message_counts()["/joint_states"]
        assert recorded < 1800 and recorder.lost_counts() == {"/joint_states": 1800 - recorded}
    finally:
        executor.shutdown()
        recorder.destroy_node()
        context.try_shutdown()


def test_a_run_whose_recorder_lost_messages_says_so_in_its_warnings(rpp_harness) -> None:
    """In-process, the recorder is spun by the harness: a burst of 1500 outer-loop references
    (a topic of the run nothing else publishes here) published without spinning overflows its
    queue. The run itself is unharmed; its result, its summary and what ``rpp run`` prints warn
    that the bag is incomplete, with the count the bag's rpp.lost record has."""
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from rpp_control.scenario import Scenario
    from rpp_msgs_py import convert, topics

    topic, sent = topics.ADMITTANCE_REFERENCE_COMMAND, 0
    with rpp_harness.start(Scenario.load("exp1_joint_pd_step"), duration=0.5) as live:
        recorder = live.nodes["rpp_recorder"]
        pub = live.probe.create_publisher(MultiDOFJointTrajectory, topic, QoSProfile(depth=2000))

        def publish() -> None:
            nonlocal sent
            pub.publish(convert.cartesian_reference(float(sent), [0.5, 0.0, 0.4], [0.0] * 3, [0.0] * 3))
            sent += 1             # the stamp numbers the messages

        deadline = time.monotonic() + 10.0
        while recorder.message_counts().get(topic, 0) == 0 and time.monotonic() < deadline:
            publish()
            live.executor.spin_once(timeout_sec=0.05)
        assert recorder.message_counts().get(topic, 0) > 0, "the recorder did not subscribe"
        for _ in range(1500):           # nothing spins meanwhile: the recorder cannot take
            publish()
        result = live.finish()
    stamps = [m.header.stamp.sec for _, m in read_bag(result.bag, [topic])[topic]]
    lost = int(read_metadata(result.bag)[LOST_METADATA][topic])
    # from the first one recorded (those before the subscription are not the recorder's to count)
    assert len(stamps) + lost == sent - stamps[0] and lost >= 400 and stamps[-1] == sent - 1
    assert result.warnings == [f"rpp_recorder lost {lost} messages of {topic} (published, never recorded): "
                               "the bag is incomplete"]
    assert result.summary()["warnings"] == result.warnings and result.steps == 500
    from rpp_control.cli import summary_text

    text = summary_text(result.summary()).splitlines()           # what rpp run prints
    assert text[0] == "status            done" and text[-1] == f"warning           {result.warnings[0]}"
