"""rpp_msgs_py.cdr against rclpy's own serialization, both directions, and its errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from rpp_msgs_py.cdr import JointStateCodec, WrenchStampedCodec, decode_joint_state
from rpp_msgs_py.convert import MessageError

CASES = [(("theta1", "d2", "d3"), ""), (("a",), "ab"), (("abcd", "", "x" * 7), "frame0"), ((), ""),
         (("joint é",), "ü")]


def _message(stamp_ns: int, names, frame: str, arrays) -> JointState:
    msg = JointState(name=list(names))
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    for field, values in zip(("position", "velocity", "effort"), arrays):
        if values is not None:
            setattr(msg, field, values.tolist())
    return msg


@pytest.mark.parametrize("names,frame", CASES)
def test_both_directions_agree_with_rclpy(names, frame):
    rng = np.random.default_rng(len(names))
    encoder = JointStateCodec(names, frame)
    for sizes in itertools.product([None, 1, 3], repeat=3):
        arrays = [None if n is None else rng.standard_normal(n) for n in sizes]
        stamp = int(rng.integers(0, 2**40))
        expected = [np.zeros(0) if a is None else a for a in arrays]
        ours = deserialize_message(encoder.encode(stamp, *arrays), JointState)   # our bytes, rclpy reads
        assert ours.header.stamp.sec * 10**9 + ours.header.stamp.nanosec == stamp
        assert ours.header.frame_id == frame and tuple(ours.name) == names
        for want, got in zip(expected, (ours.position, ours.velocity, ours.effort)):
            assert np.array_equal(want, np.array(got))
        theirs = decode_joint_state(serialize_message(_message(stamp, names, frame, arrays)))   # and back
        assert (theirs.stamp_ns, theirs.frame_id, theirs.name) == (stamp, frame, names)
        for want, got in zip(expected, (theirs.position, theirs.velocity, theirs.effort)):
            assert np.array_equal(want, got)


@pytest.mark.parametrize("frame", ["", "a", "ab", "abc", "abcd", "frame0", "x" * 11, "ü"])
def test_wrench_codec_agrees_with_rclpy(frame):
    """Every padding case of the frame string before the 8-aligned doubles. (rclpy leaves
    padding bytes uninitialised, so the bytes are compared as rclpy reads them.)"""
    rng = np.random.default_rng(len(frame))
    codec = WrenchStampedCodec(frame)
    for _ in range(5):
        stamp, force, torque = int(rng.integers(0, 2**40)), rng.standard_normal(3), rng.standard_normal(3)
        msg = WrenchStamped()
        msg.header.frame_id = frame
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        (f := msg.wrench.force).x, f.y, f.z = force.tolist()
        (m := msg.wrench.torque).x, m.y, m.z = torque.tolist()
        ours = codec.encode(stamp, force, torque)
        assert len(ours) == len(serialize_message(msg))
        assert deserialize_message(ours, WrenchStamped) == msg
        back = deserialize_message(codec.encode(stamp, force), WrenchStamped)
        assert (back.header, back.wrench.force) == (msg.header, msg.wrench.force)
        assert [back.wrench.torque.x, back.wrench.torque.y, back.wrench.torque.z] == [0.0, 0.0, 0.0]


def test_malformed_bytes_raise_message_error_saying_why():
    good = JointStateCodec(("theta1", "d2", "d3")).encode(5, effort=[1.0, 2.0, 3.0])
    for data, why in ((b"", "encapsulation"), (b"\x00\x00\x00\x00" + good[4:], "encapsulation"),
                      (good[:30], "string of length 7 at byte 20 overruns"), (good[:-8], "effort: 3 values overrun"),
                      (good[:10], "truncated"), (good[:20] + b"\xff\xff\xff\x7f" + good[24:], "joint names cannot fit")):
        with pytest.raises(MessageError, match=why):
            decode_joint_state(data)


def test_codec_arrays_agree_with_joint_arrays_on_both_paths():
    names = ("theta1", "d2", "d3")
    codec = JointStateCodec(names)
    q, qdot = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0])
    fast = codec.arrays(codec.encode(7_000_001, q, qdot))                    # names and frame as the codec's
    slow = codec.arrays(JointStateCodec(names, "frame0").encode(7_000_001, q, qdot))   # another frame
    for stamp, arrays in (fast, slow):
        assert stamp == 7_000_001 and np.array_equal(arrays["position"], q) and np.array_equal(arrays["velocity"], qdot)
    stamp, arrays = codec.arrays(codec.encode(3, effort=q), fields=("effort",), optional=("position",))
    assert np.array_equal(arrays["effort"], q) and arrays["position"] is None
    for data, why in ((codec.encode(3, [0.0, float("nan"), 0.0], qdot), "position is not finite"),
                      (codec.encode(3, q[:2], qdot), "position has 2 values for 3 joints"),
                      (codec.encode(3, q), "velocity has 0 values"),
                      (JointStateCodec(("a", "b", "c")).encode(3, q, qdot), "joint names"),
                      (codec.encode(3, q, qdot)[:-12], "velocity: 3 values overrun")):
        with pytest.raises(MessageError, match=why):
            codec.arrays(data)
