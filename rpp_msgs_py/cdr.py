"""sensor_msgs/JointState and geometry_msgs/WrenchStamped as CDR bytes, without rosidl
message objects.

The 1 kHz loop's hot messages (``/joint_states``, ``/rpp/effort_command`` and
``/rpp/contact_wrench``) are published as serialized bytes (``Publisher.publish(bytes)``),
and the two JointStates taken raw (``raw=True`` subscriptions): building a Python
message, converting it to C and serializing it costs more than the arithmetic of a step. The layout is the one
rmw_fastrtps writes (XCDR1, little endian, ``00 01 00 00`` encapsulation; primitives
aligned to their size from the start of the payload); ``test_cdr`` checks both
directions against rclpy's own ``serialize_message``/``deserialize_message``.

Reading a bag back, thousands of messages share one layout: :class:`CdrLayout` (from one
sample, by :func:`joint_state_layout`, :func:`wrench_stamped_layout` or
:func:`cartesian_reference_layout`) and :func:`decode_batch` read them all at once with
numpy, straight from a chunk's bytes (``test_readback`` checks them against rclpy).
"""

from __future__ import annotations

import struct
from typing import NamedTuple, Sequence

import numpy as np

from .convert import MessageError, joint_arrays

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
_WRENCH = struct.Struct("<6d")
_FIELDS = ("position", "velocity", "effort")
_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False


class JointStateData(NamedTuple):
    """A decoded JointState: the stamp in ns, the frame, the names and three float arrays
    (empty when the message leaves the field empty). Field names match the message's,
    so :func:`rpp_msgs_py.convert.joint_arrays` validates it like a JointState."""

    stamp_ns: int
    frame_id: str
    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def _string(text: str, offset: int) -> bytes:
    """A CDR string (uint32 length with the NUL, bytes, NUL) at ``offset`` (4-aligned),
    padded so the next field starts 4-aligned."""
    raw = text.encode("utf-8") + b"\x00"
    return _U32.pack(len(raw)) + raw + b"\x00" * (-(offset + 4 + len(raw)) % 4)


class JointStateCodec:
    """JointStates of fixed joint names and frame. Encoding: the bytes up to the arrays
    are built once, per message only the stamp and the arrays are packed. Decoding
    (:meth:`arrays`): a message whose frame and names are byte-for-byte these is read
    straight to arrays; any other goes through :func:`decode_joint_state` and
    :func:`~rpp_msgs_py.convert.joint_arrays`, so the checks and errors are the same."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.names = tuple(names)
        body = _string(frame_id, 8)
        names_block = _U32.pack(len(names))
        for n in names:
            names_block += _string(n, 8 + len(body) + len(names_block))
        self._after_stamp = body + names_block
        self._offset = 8 + len(self._after_stamp)     # payload offset where the arrays start (4-aligned)
        self._prefix_end = 4 + self._offset           # byte offset of the same point in the message

    def encode(self, stamp_ns: int, position: Sequence[float] | None = None,
               velocity: Sequence[float] | None = None, effort: Sequence[float] | None = None) -> bytes:
        """The CDR bytes of the JointState (None: an empty field, as the message allows)."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        parts = [ENCAPSULATION_CDR_LE, _STAMP.pack(sec, nanosec), self._after_stamp]
        offset = self._offset
        for values in (position, velocity, effort):
            if values is None or len(values) == 0:
                parts.append(b"\x00\x00\x00\x00")
                offset += 4
                continue
            data = np.ascontiguousarray(values, dtype="<f8").tobytes()
            pad = (-(offset + 4)) % 8
            parts.append(_U32.pack(len(data) // 8) + b"\x00" * pad + data)
            offset += 4 + pad + len(data)
        return b"".join(parts)

    def arrays(self, data: bytes, fields: Sequence[str] = ("position", "velocity"),
               optional: Sequence[str] = ()) -> tuple[int, dict[str, np.ndarray | None]]:
        """The stamp (ns) and the requested fields of a JointState with these joint names,
        as :func:`~rpp_msgs_py.convert.joint_arrays` returns them; MessageError says why not."""
        if data[:2] != ENCAPSULATION_CDR_LE[:2] or data[12:self._prefix_end] != self._after_stamp:
            msg = decode_joint_state(data)
            return msg.stamp_ns, joint_arrays(msg, self.names, fields, optional)
        sec, nanosec = _STAMP.unpack_from(data, 4)
        try:
            values = dict(zip(_FIELDS, _read_arrays(memoryview(data)[4:], self._offset)))
        except struct.error as exc:
            raise MessageError(f"truncated JointState ({len(data)} bytes): {exc}") from None
        n_joints = len(self.names)
        out: dict[str, np.ndarray | None] = {}
        for field, required in [(f, True) for f in fields] + [(f, False) for f in optional]:
            v = values[field]
            if v is None and not required:
                out[field] = None
                continue
            size = 0 if v is None else v.size
            if size != n_joints:
                raise MessageError(f"{field} has {size} values for {n_joints} joints {list(self.names)}")
            if v is None:             # zero joints, zero values
                out[field] = np.zeros(0)
                continue
            if not np.isfinite(v).all():
                raise MessageError(f"{field} is not finite: {v.tolist()}")
            out[field] = v.copy()
        return sec * 1_000_000_000 + nanosec, out


class WrenchStampedCodec:
    """WrenchStamped messages of a fixed frame: the bytes between the stamp and the six
    float64 (frame string, padding to 8) are built once; per message only the stamp,
    the force and the torque are packed."""

    def __init__(self, frame_id: str) -> None:
        after_stamp = _string(frame_id, 8)
        self._after_stamp = after_stamp + b"\x00" * (-(8 + len(after_stamp)) % 8)

    def encode(self, stamp_ns: int, force: Sequence[float],
               torque: Sequence[float] = (0.0, 0.0, 0.0)) -> bytes:
        """The CDR bytes of the WrenchStamped (force and torque: 3 values each)."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        fx, fy, fz = force
        tx, ty, tz = torque
        return b"".join((ENCAPSULATION_CDR_LE, _STAMP.pack(sec, nanosec), self._after_stamp,
                         _WRENCH.pack(fx, fy, fz, tx, ty, tz)))


def _read_arrays(payload: memoryview, offset: int) -> list[np.ndarray | None]:
    """Views of the position, velocity and effort arrays starting at ``offset`` (None: empty)."""
    arrays: list[np.ndarray | None] = []
    for field in _FIELDS:
        (n,) = _U32.unpack_from(payload, offset)
        offset += 4
        if not n:
            arrays.append(None)
            continue
        offset += -offset % 8
        if offset + 8 * n > len(payload):
            raise MessageError(f"{field}: {n} values overrun the message")
        arrays.append(np.frombuffer(payload, dtype="<f8", count=n, offset=offset))
        offset += 8 * n
    return arrays


def _read_string(payload: memoryview, at: int) -> tuple[str, int]:
    """The CDR string whose length field is at ``at``, and the 4-aligned offset after it."""
    (length,) = _U32.unpack_from(payload, at)
    end = at + 4 + length
    if length < 1 or end > len(payload):
        raise MessageError(f"string of length {length} at byte {at} overruns the message")
    return str(payload[at + 4:end - 1], "utf-8"), end + (-end % 4)


def decode_joint_state(data: bytes) -> JointStateData:
    """Parse CDR bytes of a JointState; MessageError says what is wrong with them."""
    if data[:2] != ENCAPSULATION_CDR_LE[:2]:
        raise MessageError(f"not a little-endian CDR JointState (encapsulation {bytes(data[:4]).hex()})")
    payload = memoryview(data)[4:]
    try:
        sec, nanosec = _STAMP.unpack_from(payload, 0)
        frame_id, offset = _read_string(payload, 8)
        (count,) = _U32.unpack_from(payload, offset)
        offset += 4
        if 8 * count > len(payload):
            raise MessageError(f"{count} joint names cannot fit in {len(payload)} bytes")
        names = []
        for _ in range(count):
            name, offset = _read_string(payload, offset)
            names.append(name)
        arrays = [_EMPTY if a is None else a.copy() for a in _read_arrays(payload, offset)]
    except struct.error as exc:
        raise MessageError(f"truncated JointState ({len(data)} bytes): {exc}") from None
    except UnicodeDecodeError as exc:
        raise MessageError(f"JointState string is not UTF-8: {exc}") from None
    return JointStateData(sec * 1_000_000_000 + nanosec, frame_id, tuple(names), *arrays)


class WrenchStampedData(NamedTuple):
    """A decoded WrenchStamped: the stamp in ns, the frame, force and torque (3 values each)."""

    stamp_ns: int
    frame_id: str
    force: np.ndarray
    torque: np.ndarray


def decode_wrench_stamped(data: bytes) -> WrenchStampedData:
    """Parse CDR bytes of a WrenchStamped (the inverse of :class:`WrenchStampedCodec`);
    MessageError says what is wrong with them."""
    if data[:2] != ENCAPSULATION_CDR_LE[:2]:
        raise MessageError(f"not a little-endian CDR WrenchStamped (encapsulation {bytes(data[:4]).hex()})")
    payload = memoryview(data)[4:]
    try:
        sec, nanosec = _STAMP.unpack_from(payload, 0)
        frame_id, offset = _read_string(payload, 8)
        offset += -offset % 8
        values = np.array(_WRENCH.unpack_from(payload, offset))
    except struct.error as exc:
        raise MessageError(f"truncated WrenchStamped ({len(data)} bytes): {exc}") from None
    except UnicodeDecodeError as exc:
        raise MessageError(f"WrenchStamped string is not UTF-8: {exc}") from None
    return WrenchStampedData(sec * 1_000_000_000 + nanosec, frame_id, values[:3], values[3:])


# --- many messages of one layout at once (reading a bag back) -------------------------

class CdrLayout(NamedTuple):
    """Where the values are in CDR messages laid out like one sample message (what a bag
    of a run holds by the thousand: the same frame, names and sizes, message after message).

    ``size``: the message length in bytes. ``keep``/``expected``: the bytes that fix the
    layout (encapsulation, strings, sequence lengths; not the padding, which rclpy leaves
    uninitialised) and their values in the sample: a message of this size whose bytes
    there are these has the sample's layout. ``fields``: per field, the byte offset of its
    first float64 and their count (count 0: empty in the sample; None: absent, e.g. a
    Cartesian reference without velocity). The stamp is always bytes 4-12.
    ``frame_id``: the header's frame."""

    size: int
    keep: np.ndarray
    expected: np.ndarray
    fields: dict[str, tuple[int, int] | None]
    frame_id: str


class _Walker:
    """Walks one CDR message, recording the structural bytes (see :class:`CdrLayout`)."""

    def __init__(self, data: bytes, what: str) -> None:
        if data[:2] != ENCAPSULATION_CDR_LE[:2]:
            raise MessageError(f"not a little-endian CDR {what} (encapsulation {bytes(data[:4]).hex()})")
        self.data, self.what, self.pos = memoryview(data), what, 4
        self.keep: list[tuple[int, int]] = [(0, 2)]

    def _need(self, n: int) -> None:
        if self.pos + n > len(self.data):
            raise MessageError(f"truncated {self.what} ({len(self.data)} bytes): {n} bytes needed at byte {self.pos}")

    def align(self, n: int) -> None:
        self.pos += -(self.pos - 4) % n

    def stamp(self) -> None:
        self._need(8)
        self.pos += 8                      # a value, not structure

    def skip(self, n: int, alignment: int) -> None:
        """Skip ``n`` bytes of values (e.g. a Duration), aligned first."""
        self.align(alignment)
        self._need(n)
        self.pos += n

    def u32(self) -> int:
        self.align(4)
        self._need(4)
        (value,) = _U32.unpack_from(self.data, self.pos)
        self.keep.append((self.pos, self.pos + 4))
        self.pos += 4
        return value

    def string(self) -> str:
        length = self.u32()
        if length < 1:
            raise MessageError(f"string of length 0 at byte {self.pos - 4}")
        self._need(length)
        self.keep.append((self.pos, self.pos + length))
        try:
            text = str(self.data[self.pos:self.pos + length - 1], "utf-8")
        except UnicodeDecodeError as exc:
            raise MessageError(f"{self.what} string is not UTF-8: {exc}") from None
        self.pos += length
        return text

    def doubles(self, count: int) -> tuple[int, int]:
        """(offset, count) of ``count`` float64 here (aligned to 8 unless there are none)."""
        if count == 0:
            return self.pos, 0
        self.align(8)
        self._need(8 * count)
        start = self.pos
        self.pos += 8 * count
        return start, count

    def layout(self, fields: dict[str, tuple[int, int] | None], frame_id: str) -> CdrLayout:
        keep = np.concatenate([np.arange(a, b) for a, b in self.keep]).astype(np.intp)
        expected = np.frombuffer(self.data, dtype=np.uint8)[keep].copy()
        return CdrLayout(len(self.data), keep, expected, fields, frame_id)


def joint_state_layout(data: bytes) -> CdrLayout:
    """The :class:`CdrLayout` of a sensor_msgs/JointState: fields position, velocity,
    effort. MessageError if the bytes are not a JointState."""
    walk = _Walker(data, "JointState")
    walk.stamp()
    frame_id = walk.string()
    count = walk.u32()
    if 8 * count > len(data):
        raise MessageError(f"{count} joint names cannot fit in {len(data)} bytes")
    for _ in range(count):
        walk.string()
    fields: dict[str, tuple[int, int] | None] = {f: walk.doubles(walk.u32()) for f in _FIELDS}
    return walk.layout(fields, frame_id)


def _stamped_layout(data: bytes, what: str, fields: dict[str, int]) -> CdrLayout:
    """A header, then float64 fields of fixed sizes (``{name: count}``, in message order)."""
    walk = _Walker(data, what)
    walk.stamp()
    frame_id = walk.string()
    return walk.layout({name: walk.doubles(count) for name, count in fields.items()}, frame_id)


def wrench_stamped_layout(data: bytes) -> CdrLayout:
    """The :class:`CdrLayout` of a geometry_msgs/WrenchStamped: fields force, torque."""
    return _stamped_layout(data, "WrenchStamped", {"force": 3, "torque": 3})


def pose_stamped_layout(data: bytes) -> CdrLayout:
    """The :class:`CdrLayout` of a geometry_msgs/PoseStamped: fields position, orientation
    (x, y, z, w)."""
    return _stamped_layout(data, "PoseStamped", {"position": 3, "orientation": 4})


def cartesian_reference_layout(data: bytes) -> CdrLayout:
    """The :class:`CdrLayout` of a trajectory_msgs/MultiDOFJointTrajectory read as a
    Cartesian reference (:func:`rpp_msgs_py.convert.cartesian_arrays`): fields x (the
    first point's first translation), xdot and xddot (its first twist's linear part; None
    when it has none, i.e. zero). MessageError if it has no point with a transform."""
    walk = _Walker(data, "MultiDOFJointTrajectory")
    walk.stamp()
    frame_id = walk.string()
    for _ in range(walk.u32()):                       # joint_names
        walk.string()
    fields: dict[str, tuple[int, int] | None] = {}
    for k in range(walk.u32()):                       # points
        transforms = walk.u32()
        offset, _ = walk.doubles(7 * transforms)      # Transform: translation (3), rotation (4)
        twists = []
        for _ in range(2):                            # velocities, accelerations: Twist (linear 3, angular 3)
            n = walk.u32()
            start, _ = walk.doubles(6 * n)
            twists.append((start, 3) if n else None)
        walk.skip(8, 4)                               # time_from_start
        if k == 0 and transforms:
            fields = {"x": (offset, 3), "xdot": twists[0], "xddot": twists[1]}
    if not fields:
        raise MessageError("no point with a transform")
    return walk.layout(fields, frame_id)


def decode_batch(layout: CdrLayout, buffer: np.ndarray, starts: np.ndarray) -> tuple[
        np.ndarray, np.ndarray, dict[str, np.ndarray | None]]:
    """Many messages of ``layout.size`` bytes at ``starts`` in ``buffer`` (uint8) at once:
    which have the layout (bool per message), the stamp in s (``sec + 1e-9 * nanosec``,
    float64, as the message classes' fields give it), and per field an n x count float64
    array (None: absent). Rows of messages without the layout are meaningless."""
    rows = buffer[starts[:, None] + np.arange(layout.size)]
    matches = (rows[:, layout.keep] == layout.expected).all(axis=1)
    sec = np.ascontiguousarray(rows[:, 4:8]).view("<i4")[:, 0].astype(np.float64)
    nanosec = np.ascontiguousarray(rows[:, 8:12]).view("<u4")[:, 0].astype(np.float64)
    values: dict[str, np.ndarray | None] = {}
    for name, where in layout.fields.items():
        if where is None:
            values[name] = None
            continue
        offset, count = where
        values[name] = np.ascontiguousarray(rows[:, offset:offset + 8 * count]).view("<f8")
    return matches, sec + 1e-9 * nanosec, values


def layout_matches(layout: CdrLayout, buffer: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Which of the messages of ``layout.size`` bytes at ``starts`` in ``buffer`` have the layout."""
    return (buffer[starts[:, None] + layout.keep] == layout.expected).all(axis=1)


def stamps_ns(buffer: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The header stamps (ns, int64) of the CDR messages at ``starts`` in ``buffer``:
    bytes 4-12 of any message that starts with a std_msgs/Header, little endian."""
    raw = buffer[starts[:, None] + np.arange(4, 12)]
    sec = raw[:, :4].copy().view("<i4")[:, 0].astype(np.int64)
    nanosec = raw[:, 4:].copy().view("<u4")[:, 0].astype(np.int64)
    return sec * 1_000_000_000 + nanosec
