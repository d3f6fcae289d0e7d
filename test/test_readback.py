"""Reading a run back (issue 12): :func:`rpp_control.results.load_signals` decodes only the
signals asked for, straight from the bag's CDR bytes into arrays, and gives what the old
path gave, which deserialized every message of every topic into rclpy objects first
(kept here, :func:`_old_load_signals`, as the reference).

Real bags come from lockstep runs of the harness (a wall-contact scenario and an
admittance one, whose /rpp/cartesian_reference_command carries MultiDOFJointTrajectory
messages at every step); the odd cases (other layouts, big-endian CDR, rejected
references, bags without message indexes or chunks) from bags written here.
"""

from __future__ import annotations

import re
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import Transform, Twist, WrenchStamped
from mcap.writer import IndexType, Writer
from rclpy.serialization import deserialize_message, serialize_message
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from rpp_control import results as results_module
from rpp_control.harness import Harness
from rpp_control.results import JOINT_SIGNALS, SIGNAL_TOPICS, RunError, RunResult, RunSignals, load_signals
from rpp_control.scenario import Scenario
from rpp_msgs_py import bag_info, bag_reader, convert, topics
from rpp_msgs_py.bag import BagWriter
from rpp_msgs_py.bag_reader import ParameterChange, RawBagReader, first_messages, read_bag
from rpp_msgs_py.cdr import (JointStateCodec, WrenchStampedCodec, cartesian_reference_layout, decode_batch,
                             decode_wrench_stamped)

T0_NS = 1_700_000_000_000_000_000
NAMES = ("theta1", "d2", "d3")
JOINT_TYPE, WRENCH_TYPE = "sensor_msgs/msg/JointState", "geometry_msgs/msg/WrenchStamped"
CARTESIAN_TYPE = "trajectory_msgs/msg/MultiDOFJointTrajectory"


# --------------------------------------------------------------------------- the old path


def _old_stamps(messages: list) -> np.ndarray:
    return np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in messages])


def _old_load_signals(bag: Path) -> dict[str, dict[str, np.ndarray]]:
    """load_signals before issue 12, verbatim but for the error wrapping: read_bag, then arrays;
    and the end effector's pose as plots.load_run read it then."""
    messages = read_bag(bag)
    out: dict[str, dict[str, np.ndarray]] = {}
    for topic, key in JOINT_SIGNALS.items():
        rows = [m for _, m in messages.get(topic, [])]
        out[key] = {"t": _old_stamps(rows), **{f: np.array([list(getattr(r, f)) for r in rows], dtype=float)
                                                 for f in ("position", "velocity", "effort")}}
    frames, points = [], []
    for _, m in messages.get(topics.CARTESIAN_REFERENCE_COMMAND, []):
        try:
            points.append(convert.cartesian_arrays(m, m.header.frame_id))
            frames.append(m)
        except convert.MessageError:
            continue
    out["cartesian_reference"] = {"t": _old_stamps(frames), "frame_id": np.array([m.header.frame_id for m in frames]),
                                  **{key: np.array([p[i] for p in points]).reshape(-1, 3)
                                     for i, key in enumerate(("x", "xdot", "xddot"))}}
    wrenches = [m for _, m in messages.get(topics.CONTACT_WRENCH, [])]
    out["contact_wrench"] = {
        "t": _old_stamps(wrenches),
        "force": np.array([[r.wrench.force.x, r.wrench.force.y, r.wrench.force.z] for r in wrenches]).reshape(-1, 3),
    }
    poses = [m for _, m in messages.get(topics.EE_POSE, [])]
    out["ee_pose"] = {"t": _old_stamps(poses),
                      "position": np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z]
                                            for m in poses]).reshape(-1, 3)}
    return out


def assert_same_signals(new: dict, old: dict) -> int:
    """Every key and field equal, values and dtype; a signal without message is N = 0
    either way (the old path made its N x k arrays 1-D: (0,), the new one (0, 3)).
    Returns how many signals had messages."""
    assert list(new) == list(old)
    filled = 0
    for key in old:
        assert list(new[key]) == list(old[key]), key
        if len(old[key]["t"]) == 0:
            assert all(len(v) == 0 for v in new[key].values()), key
            continue
        filled += 1
        for field, want in old[key].items():
            got = new[key][field]
            assert got.shape == want.shape and got.dtype == want.dtype, (key, field, got.shape, want.shape)
            assert np.array_equal(got, want), (key, field)
    return filled


# --------------------------------------------------------------------------- real runs


@pytest.fixture(scope="module")
def run_bags(tmp_path_factory) -> dict[str, RunResult]:
    """Lockstep runs: a compliance run against the soft wall (contact wrench), an admittance
    run (Cartesian references at 1 kHz) and an adaptive one (the law's state published)."""
    workdir = tmp_path_factory.mktemp("readback")
    with Harness(workdir=workdir) as h:
        return {name: h.run(Scenario.load(name), duration=duration) for name, duration in
                (("exp13_compliance_soft_wall", 1.5), ("exp16a_admittance_soft_wall", 2.5),
                 ("exp18_force_pi", 1.5))}


@pytest.mark.parametrize("name,filled", [("exp13_compliance_soft_wall", 6), ("exp16a_admittance_soft_wall", 8),
                                         ("exp18_force_pi", 7)])
def test_load_signals_equals_the_old_decode_everything_path(run_bags, name, filled):
    bag = run_bags[name].bag
    new, old = load_signals(bag), _old_load_signals(bag)
    assert assert_same_signals(new, old) == filled        # signals with messages (the others are empty either way)
    assert len(new["joint_states"]["t"]) == run_bags[name].steps + 1
    if name == "exp16a_admittance_soft_wall":
        assert len(new["cartesian_reference"]["t"]) == run_bags[name].steps + 1      # one frame per step
        assert set(new["cartesian_reference"]["frame_id"]) == {topics.FRAME0}
    if name == "exp18_force_pi":
        assert len(new["controller_state"]["t"]) > 0                                 # the force law's integral
    assert np.abs(new["contact_wrench"]["force"]).max() > 0.01                       # in contact with the wall
    assert len(new["ee_pose"]["t"]) == round(new["joint_states"]["t"][-1] * 100) + 1   # at 100 Hz of sim time


def test_first_messages_reads_the_first_of_each_topic_and_stops(run_bags, monkeypatch):
    bag = run_bags["exp18_force_pi"].bag
    every = read_bag(bag, [topics.CONTROLLER_REFERENCE, topics.CONTROLLER_STATE, topics.ADMITTANCE_STATE])
    assert topics.ADMITTANCE_STATE not in every and len(every[topics.CONTROLLER_REFERENCE]) > 100
    yielded = []
    original = bag_reader.iter_bag_messages
    monkeypatch.setattr(bag_reader, "iter_bag_messages", lambda *a, **k: (yielded.append(m) or m
                                                                          for m in original(*a, **k)))
    first = first_messages(bag, [topics.CONTROLLER_REFERENCE, topics.CONTROLLER_STATE, topics.ADMITTANCE_STATE])
    assert set(first) == {topics.CONTROLLER_REFERENCE, topics.CONTROLLER_STATE}        # a topic not recorded: none
    for topic, message in first.items():
        assert message == every[topic][0][1]
    assert len(yielded) <= 10          # the two topics go out together at 100 Hz: their first messages come first


def test_a_run_result_reads_only_the_signals_used(run_bags, monkeypatch):
    result = run_bags["exp13_compliance_soft_wall"]
    fresh = RunResult(result.scenario, result.bag, result.status, result.wall_time)   # signals: the bag's, lazily
    assert isinstance(fresh.signals, RunSignals) and fresh.signals.loaded == []
    decoded: list[str] = []
    add = results_module._Rows.add
    monkeypatch.setattr(results_module._Rows, "add", lambda self, batch: (decoded.append(self.topic),
                                                                           add(self, batch))[1])
    summary = fresh.summary()
    assert sorted(fresh.signals.loaded) == ["controller_error", "effort_command"]
    assert set(decoded) == {topics.CONTROLLER_ERROR, topics.EFFORT_COMMAND}
    assert summary["max_torque"] == np.abs(load_signals(result.bag, ["effort_command"])["effort_command"]["effort"]
                                           ).max(axis=0).tolist()
    decoded.clear()
    assert len(fresh.q) == result.steps + 1
    assert set(decoded) == {topics.JOINT_STATES} and "joint_states" in fresh.signals.loaded
    assert "contact_wrench" in fresh.signals and "nonsense" not in fresh.signals
    assert list(fresh.signals) == list(SIGNAL_TOPICS)
    with pytest.raises(KeyError):
        fresh.signals["nonsense"]


def test_only_the_requested_keys_are_decoded(run_bags, monkeypatch):
    bag = run_bags["exp16a_admittance_soft_wall"].bag
    asked: list[list[str]] = []
    batches = RawBagReader.batches
    monkeypatch.setattr(RawBagReader, "batches", lambda self, wanted: (asked.append(list(wanted)),
                                                                        batches(self, wanted))[1])
    layouts: list[tuple[str, ...]] = []
    original = results_module.cdr.decode_batch
    monkeypatch.setattr(results_module.cdr, "decode_batch",
                        lambda layout, *a: (layouts.append(tuple(layout.fields)), original(layout, *a))[1])
    signals = load_signals(bag, keys=["joint_states"])
    assert list(signals) == ["joint_states"] and list(signals["joint_states"]) == ["t", "position", "velocity",
                                                                                   "effort"]
    assert asked == [[topics.JOINT_STATES]]
    assert layouts and set(layouts) == {("position", "velocity", "effort")}      # JointStates alone were decoded
    both = load_signals(bag, keys=["contact_wrench", "cartesian_reference"])
    assert list(both) == ["contact_wrench", "cartesian_reference"]
    assert sorted(asked[-1]) == sorted([topics.CONTACT_WRENCH, topics.CARTESIAN_REFERENCE_COMMAND])
    old = _old_load_signals(bag)
    for key in both:
        for field in both[key]:
            assert np.array_equal(both[key][field], old[key][field]), (key, field)
    with pytest.raises(KeyError, match="unknown signal 'joint_state'"):
        load_signals(bag, ["joint_state"])


def test_the_signals_of_a_result_outlive_the_harness_temporary_directory():
    """A harness without a workdir deletes its bags when closed: the signals of a result
    still held are read first (the docstring's ``with Harness() as h: result = h.run(...)``)."""
    with Harness() as h:
        result = h.run(Scenario.load("exp1_joint_pd_step"), duration=0.2)
        assert result.signals.loaded == []
    assert not result.bag.exists()
    assert len(result.q) == 201 and result.summary()["steps"] == 200


def test_a_cut_short_or_foreign_bag_is_a_run_error_naming_it(run_bags, tmp_path):
    data = run_bags["exp13_compliance_soft_wall"].bag.read_bytes()
    for name, content in (("cut.mcap", data[:len(data) // 2]), ("empty.mcap", b""),
                          ("garbage.mcap", b"\x89MCAP0\r\n" + bytes(range(256)) * 4)):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(RunError, match=re.escape(f"cannot read the bag {path}: ")):
            load_signals(path, ["joint_states"])
        with pytest.raises(RunError, match=re.escape(f"cannot read the bag {path}: ")):
            results_module.run_signals(path)          # what a finished run checks before returning lazily
    with pytest.raises(RunError, match="rpp bag recover"):
        load_signals(tmp_path / "cut.mcap")


# --------------------------------------------------------------------------- written bags


def _cartesian(t: float, x, xdot=None, xddot=None, frame: str = "frame0", points: int = 1,
               transforms: int = 1) -> MultiDOFJointTrajectory:
    msg = convert.cartesian_reference(t, x, xdot, xddot, frame_id=frame)
    point = msg.points[0]
    if xdot is None:
        point.velocities = []
    if xddot is None:
        point.accelerations = []
    point.transforms = point.transforms * transforms
    msg.points = [point] * points
    return msg


def _write_odd_bag(path: Path) -> None:
    """Every layout the fast path does not take at once, mixed with ones it does: rclpy's
    serialization (uninitialised padding), names and sizes changing mid-topic, big-endian
    CDR, references without a point, not finite, without velocity, in other frames."""
    rng = np.random.default_rng(12)
    codec, wrench = JointStateCodec(NAMES), WrenchStampedCodec("ee")
    with BagWriter(path, chunk_size=4096) as bag:
        for topic, type_name in ((topics.JOINT_STATES, JOINT_TYPE), (topics.EFFORT_COMMAND, JOINT_TYPE),
                                 (topics.CONTACT_WRENCH, WRENCH_TYPE),
                                 (topics.CARTESIAN_REFERENCE_COMMAND, CARTESIAN_TYPE),
                                 (topics.CONTROLLER_STATE, JOINT_TYPE)):
            bag.add_topic(topic, type_name)
        log = T0_NS
        for i in range(600):
            t = i * 1e-3
            stamp = convert.sim_time_ns(t)
            q, qd, tau = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(3)
            log += 1000
            if i % 7 == 3:      # rclpy's bytes, another frame
                data = serialize_message(convert.joint_state(NAMES, t, q, qd, tau, frame_id="base" * (i % 3)))
            elif i % 11 == 5:   # other names, same sizes
                data = JointStateCodec(("a", "bb", "ccc")).encode(stamp, q, qd, tau)
            else:
                data = codec.encode(stamp, q, qd, tau)
            bag.write(topics.JOINT_STATES, data, log_time_ns=log)
            bag.write(topics.EFFORT_COMMAND, codec.encode(stamp, effort=tau), log_time_ns=log)
            if i % 13 == 1:     # big-endian CDR, read through rclpy
                frame = b"ee\x00"
                data = (b"\x00\x00\x00\x00" + struct.pack(">iII", *divmod(stamp, 10**9), len(frame)) + frame
                        + b"\x00" + struct.pack(">6d", *q, *qd))
            elif i % 5 == 2:
                msg = WrenchStamped()
                msg.header.stamp = convert.time_msg(t)
                msg.header.frame_id = "tool"
                msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = q.tolist()
                data = serialize_message(msg)
            else:
                data = wrench.encode(stamp, q, qd)
            bag.write(topics.CONTACT_WRENCH, data, log_time_ns=log)
            kind = i % 9
            msg = (_cartesian(t, q, qd, tau) if kind < 3 else
                   _cartesian(t, q) if kind == 3 else
                   _cartesian(t, q, qd, frame="") if kind == 4 else
                   _cartesian(t, [np.nan, 0, 0], qd, tau) if kind == 5 else
                   _cartesian(t, q, qd, tau, points=0) if kind == 6 else
                   _cartesian(t, q, qd, tau, transforms=0) if kind == 7 else
                   _cartesian(t, q, qd, tau, frame="world", points=2, transforms=2))
            bag.write(topics.CARTESIAN_REFERENCE_COMMAND, serialize_message(msg), log_time_ns=log)
            if i % 50 == 0:     # the law's state: position only
                bag.write(topics.CONTROLLER_STATE, codec.encode(stamp, position=q), log_time_ns=log)


def test_odd_layouts_read_as_the_old_path_reads_them(tmp_path, monkeypatch):
    path = tmp_path / "odd.mcap"
    _write_odd_bag(path)
    through_rclpy: list[str] = []
    store = results_module._Rows._store_message
    monkeypatch.setattr(results_module._Rows, "_store_message",
                        lambda self, row, data: (through_rclpy.append(self.topic), store(self, row, data))[1])
    new, old = load_signals(path), _old_load_signals(path)
    assert through_rclpy.count(topics.CONTACT_WRENCH) == len(range(1, 600, 13))          # the big-endian ones
    assert through_rclpy.count(topics.CARTESIAN_REFERENCE_COMMAND) == 2 * len(range(6, 600, 9))  # no point/transform
    assert assert_same_signals(new, old) == 5
    assert set(new["cartesian_reference"]["frame_id"]) == {"frame0", "", "world"}
    rejected = (5, 6, 7)                                      # not finite, no point, no transform
    assert len(new["cartesian_reference"]["t"]) == sum(1 for i in range(600) if i % 9 not in rejected)
    assert new["controller_state"]["velocity"].shape == (12, 0)


def test_a_topic_whose_rows_change_size_is_a_run_error(tmp_path):
    path = tmp_path / "ragged.mcap"
    with BagWriter(path) as bag:
        bag.add_topic(topics.CONTROLLER_STATE, JOINT_TYPE)
        bag.write(topics.CONTROLLER_STATE, JointStateCodec(NAMES).encode(0, [1.0, 2.0, 3.0]), log_time_ns=T0_NS)
        bag.write(topics.CONTROLLER_STATE, JointStateCodec(("a",)).encode(1, [1.0]), log_time_ns=T0_NS + 1)
    why = "ValueError: .*position has (1|3) values in some messages and (3|1) in others"
    with pytest.raises(RunError, match=re.escape(f"cannot read the bag {path}: ") + why):
        load_signals(path, ["controller_state"])


def test_empty_topics_give_empty_arrays_of_three_columns(tmp_path):
    path = tmp_path / "empty.mcap"
    with BagWriter(path) as bag:
        for topic in (topics.JOINT_STATES, topics.CONTROLLER_STATE):
            bag.add_topic(topic, JOINT_TYPE)
        bag.add_topic(topics.CONTACT_WRENCH, WRENCH_TYPE)
        bag.add_topic(topics.CARTESIAN_REFERENCE_COMMAND, CARTESIAN_TYPE)
        bag.write(topics.JOINT_STATES, JointStateCodec(NAMES).encode(0, [0.0] * 3, [0.0] * 3), log_time_ns=T0_NS)
    for signals in (load_signals(path), RunSignals(path)):           # recorded but empty, or not in the bag at all
        for key in SIGNAL_TOPICS:
            if key == "joint_states":
                continue
            assert signals[key]["t"].shape == (0,) and signals[key]["t"].dtype == np.float64, key
            for field, values in signals[key].items():
                want = (0,) if field in ("t", "frame_id") else (0, 3)
                assert values.shape == want, (key, field)
    assert load_signals(path)["joint_states"]["effort"].shape == (1, 0)       # an empty field of a message
    assert load_signals(tmp_path / "empty.mcap", []) == {}


def _write_with_mcap(path: Path, messages: list[tuple[str, str, bytes, int]], **writer_options) -> None:
    """A bag written by the mcap library itself, with the options given (no chunks, no message indexes)."""
    with open(path, "wb") as stream:
        writer = Writer(stream, **writer_options)
        writer.start(profile="ros2", library="test")
        channels: dict[str, int] = {}
        for topic, type_name, data, log_time in messages:
            if topic not in channels:
                schema = writer.register_schema(type_name, "ros2msg", b"")
                channels[topic] = writer.register_channel(topic, "cdr", schema)
            writer.add_message(channels[topic], log_time, data, log_time)
        writer.finish()


@pytest.mark.parametrize("options", [{"use_chunking": False},
                                     {"index_types": IndexType.CHUNK, "chunk_size": 2000}],
                         ids=["no chunks", "no message indexes"])
def test_bags_without_chunks_or_message_indexes_read_the_same(tmp_path, options):
    codec, wrench = JointStateCodec(NAMES), WrenchStampedCodec("ee")
    messages = []
    for i in range(300):
        messages.append((topics.JOINT_STATES, JOINT_TYPE, codec.encode(i, [i, 1.0, 2.0], [0.5] * 3), T0_NS + i))
        messages.append((topics.CONTACT_WRENCH, WRENCH_TYPE, wrench.encode(i, [i, 0.0, -1.0]), T0_NS + i))
    path = tmp_path / "plain.mcap"
    _write_with_mcap(path, messages, **options)
    new, old = load_signals(path), _old_load_signals(path)
    assert assert_same_signals(new, old) == 2
    assert len(new["joint_states"]["t"]) == 300


def test_rows_follow_log_time_order_as_read_bag_does(tmp_path):
    """Chunks whose log times overlap (not a bag our writer makes, but valid MCAP): the
    rows are in log-time order, ties in file order, as read_bag yields them."""
    codec = JointStateCodec(NAMES)
    log_times = [T0_NS + t for t in (5, 1, 3, 3, 2, 9, 0, 3, 7, 4) * 30]
    messages = [(topics.JOINT_STATES, JOINT_TYPE, codec.encode(i, [float(i)] * 3), log_time)
                for i, log_time in enumerate(log_times)]
    path = tmp_path / "unordered.mcap"
    _write_with_mcap(path, messages, chunk_size=500)
    new, old = load_signals(path), _old_load_signals(path)
    assert assert_same_signals(new, old) == 1
    assert not (np.diff(new["joint_states"]["t"]) >= 0).all()      # stamps follow, not lead, the order


def test_memory_follows_the_arrays_not_the_messages(tmp_path):
    """50 000 JointStates: the peak of Python allocations while reading them back stays
    within the arrays returned plus a chunk's worth of work, far below what message
    objects would take (~2 kB each)."""
    path = tmp_path / "long.mcap"
    codec = JointStateCodec(NAMES)
    n = 50_000
    with BagWriter(path) as bag:
        bag.add_topic(topics.JOINT_STATES, JOINT_TYPE)
        q = np.arange(3.0)
        for i in range(n):
            bag.write(topics.JOINT_STATES, codec.encode(i * 1_000_000, q + i, q, q), log_time_ns=T0_NS + i)
    arrays_bytes = n * 8 * (1 + 3 * 3)
    tracemalloc.start()
    try:
        signals = load_signals(path, ["joint_states"])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert signals["joint_states"]["position"][-1, 0] == n - 1
    assert peak < arrays_bytes * 1.5 + 16e6, (peak, arrays_bytes)


# --------------------------------------------------------------------------- codecs


@pytest.mark.parametrize("frame", ["", "a", "abc", "abcd", "frame0", "x" * 11])
def test_wrench_decoding_agrees_with_rclpy(frame):
    rng = np.random.default_rng(len(frame))
    msg = WrenchStamped()
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    (f := msg.wrench.force).x, f.y, f.z = rng.standard_normal(3).tolist()
    (m := msg.wrench.torque).x, m.y, m.z = rng.standard_normal(3).tolist()
    data = serialize_message(msg)
    decoded = decode_wrench_stamped(data)
    assert (decoded.stamp_ns, decoded.frame_id) == (12_000_000_345, frame)
    assert decoded.force.tolist() == [f.x, f.y, f.z] and decoded.torque.tolist() == [m.x, m.y, m.z]
    with pytest.raises(convert.MessageError, match="truncated"):
        decode_wrench_stamped(data[:-8])


def test_cartesian_layout_reads_what_cartesian_arrays_reads():
    cases = [_cartesian(0.5, [1, 2, 3], [4, 5, 6], [7, 8, 9]), _cartesian(1.0, [1, 2, 3]),
             _cartesian(2.0, [1, 2, 3], None, [7, 8, 9], points=3, transforms=2), _cartesian(0.0, [0, 0, 1], frame="")]
    for msg in cases:
        data = serialize_message(msg)
        layout = cartesian_reference_layout(data)
        matches, t, values = decode_batch(layout, np.frombuffer(data, dtype=np.uint8), np.zeros(1, dtype=np.int64))
        assert matches.all() and t[0] == msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        assert layout.frame_id == msg.header.frame_id
        want = convert.cartesian_arrays(deserialize_message(data, MultiDOFJointTrajectory), msg.header.frame_id)
        for name, w in zip(("x", "xdot", "xddot"), want):
            got = np.zeros(3) if values[name] is None else values[name][0]
            assert np.array_equal(got, w), name
    for bad in (_cartesian(0.0, [1, 2, 3], points=0), _cartesian(0.0, [1, 2, 3], transforms=0)):
        with pytest.raises(convert.MessageError, match="no point with a transform"):
            cartesian_reference_layout(serialize_message(bad))
    assert Transform and Twist and MultiDOFJointTrajectoryPoint       # the message types the layout walks


# --------------------------------------------------------------------------- rpp bag info


def _old_effective_sim_times(path: Path, changes: list[ParameterChange]) -> list[float | None]:
    """bag_info._effective_sim_times before issue 12: every command's stamp in a list."""
    from bisect import bisect_right

    from mcap.reader import make_reader

    from rpp_msgs_py.cdr import decode_joint_state

    sent = []
    with open(path, "rb") as stream:
        for _, _, message in make_reader(stream).iter_messages(topics=["/rpp/effort_command"], log_time_order=False):
            try:
                sent.append((message.publish_time, decode_joint_state(message.data).stamp_ns))
            except convert.MessageError:
                continue
    sent.sort()
    out = []
    for change in changes:
        k = bisect_right(sent, (change.publish_time, 1 << 63))
        out.append(sent[k][1] * 1e-9 if k < len(sent) else None)
    return out


def test_bag_info_finds_when_each_change_took_effect_as_before(tmp_path):
    path = tmp_path / "commands.mcap"
    codec = JointStateCodec(NAMES)
    rng = np.random.default_rng(3)
    publish = T0_NS + np.sort(rng.integers(0, 10**9, 3000))
    with BagWriter(path, chunk_size=2048) as bag:
        bag.add_topic(topics.EFFORT_COMMAND, JOINT_TYPE)
        for i, sent in enumerate(publish):
            data = codec.encode(int(rng.integers(0, 10**10)), effort=[1.0, 2.0, 3.0])
            if i % 17 == 0:
                data = data[:20 if i % 34 else 6]                         # malformed: skipped
            elif i % 19 == 0:
                data = serialize_message(convert.joint_state(("x",), i * 1e-3, effort=[1.0]))  # another layout
            bag.write(topics.EFFORT_COMMAND, data, log_time_ns=T0_NS + i, publish_time_ns=int(sent))
    picks = [int(publish[k]) for k in (0, 5, 5, 1000, 2999)] + [T0_NS - 1, T0_NS + 2 * 10**9, int(publish[17]) - 1]
    changes = [ParameterChange(T0_NS, p, "/rpp_controller", {"controller": "x"}) for p in picks]
    rng.shuffle(changes)
    got, want = bag_info._effective_sim_times(path, changes), _old_effective_sim_times(path, changes)
    assert got == want and want.count(None) >= 2
