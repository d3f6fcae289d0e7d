"""rpp_msgs_py.cdr against rclpy's own serialization, both directions, and its errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState

from rpp_msgs_py.cdr import JointStateEncoder, decode_joint_state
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
    encoder = JointStateEncoder(names, frame)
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


def test_malformed_bytes_raise_message_error_saying_why():
    good = JointStateEncoder(("theta1", "d2", "d3")).encode(5, effort=[1.0, 2.0, 3.0])
    for data, why in ((b"", "encapsulation"), (b"\x00\x00\x00\x00" + good[4:], "encapsulation"),
                      (good[:30], "string of length 7 at byte 20 overruns"), (good[:-8], "effort: 3 values overrun"),
                      (good[:10], "truncated"), (good[:20] + b"\xff\xff\xff\x7f" + good[24:], "joint names cannot fit")):
        with pytest.raises(MessageError, match=why):
            decode_joint_state(data)
