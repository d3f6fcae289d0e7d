"""The loop's streams in batches, for the recorder: one DDS sample per ``BATCH_SIZE`` messages.

A recorder is a second reader of the loop's critical topics (``/joint_states``,
``/rpp/effort_command``, ``/rpp/contact_wrench``). Every sample it reads costs the loop:
the writer delivers it twice, and the recorder's middleware threads wake for it on a
2-core machine whose two cores the simulator and the controller already share (measured
here: reading those three topics takes a third of the lockstep loop's rate, and reading
every other topic of a run costs nothing measurable).

So a node publishing such a stream through :class:`BatchedPublisher` publishes each message
on its topic as before (what the controller, ``ros2 topic echo`` and ``ros2 bag record``
read) and also keeps its CDR bytes, with the time it was published; every ``batch_size``
messages, or at the first message ``FLUSH_PERIOD_S`` seconds after the oldest kept, it
sends what it kept as one ``std_msgs/msg/UInt8MultiArray`` on the hidden topic
:func:`batch_topic` (``/rpp/_batch`` + the topic: ``ros2 topic list`` and ``ros2 bag
record -a`` leave hidden topics out).
``rpp_recorder`` reads the batch topic instead of the topic when every publisher of the
topic batches it, and writes each message to the topic's channel, unchanged.

Batches go out from ``publish``, right after a message: a node on a loop publishes after its
step, in the step's slack, so that sending a batch does not land on a deadline as a timer
firing at any time could (a real-time run's late steps did not measurably differ, in this
machine's noise). A node timer only sends what waited more than ``STALE_AFTER_S`` (a stream
that stopped, or one slower than 20 Hz); the end of a run calls :func:`flush_node`.

The batch's ``data`` (``layout`` empty) is little-endian: ``uint64`` index of its first
message in the stream (0, 1, 2, ... per publisher: a gap is a lost batch), then per message
``int64`` publish time [ns, Unix epoch], ``uint32`` length and the message's CDR bytes.
"""

from __future__ import annotations

import functools
import math
import struct
import time
import weakref
from typing import Any

from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.serialization import serialize_message
from std_msgs.msg import UInt8MultiArray

from .cdr import ENCAPSULATION_CDR_LE
from .topics import STREAM_QOS, stream_publisher

BATCH_PREFIX = "/rpp/_batch"
#: Messages per batch: at 1 kHz, 20 samples a second instead of 1000 for the recorder.
BATCH_SIZE = 50
#: The longest a message waits for its batch [s] (a slower stream, or one that stopped).
FLUSH_PERIOD_S = 0.05
FLUSH_PERIOD_NS = int(FLUSH_PERIOD_S * 1e9)
#: What a node's timer sends: the messages kept for longer than this [s].
STALE_AFTER_S = 2 * FLUSH_PERIOD_S
BATCH_TYPE = UInt8MultiArray

# CDR of a UInt8MultiArray with an empty layout: dim count 0, data_offset 0, data length.
_PREFIX = struct.Struct("<III")
_FIRST = struct.Struct("<Q")
_ENTRY = struct.Struct("<qI")
#: Each node's batched publishers, for :func:`flush_node` and :func:`close_node`.
_BY_NODE: "weakref.WeakKeyDictionary[Any, list[BatchedPublisher]]" = weakref.WeakKeyDictionary()


class BatchError(ValueError):
    """A batch that does not decode (not written by :func:`encode`)."""


def batch_topic(topic: str) -> str:
    """The hidden topic carrying ``topic``'s batches: ``/rpp/_batch/joint_states`` for ``/joint_states``."""
    return BATCH_PREFIX + topic


def is_batch_topic(topic: str) -> bool:
    return topic.startswith(BATCH_PREFIX + "/")


def batched_topic(topic: str) -> str:
    """The stream a batch topic carries (inverse of :func:`batch_topic`)."""
    return topic[len(BATCH_PREFIX):]


def encode(first_index: int, entries: list[tuple[int, bytes]]) -> bytes:
    """The CDR bytes of one batch: messages ``first_index``, ``first_index + 1``, ... as
    (publish time ns, CDR bytes)."""
    parts = [_FIRST.pack(first_index)]
    for publish_ns, data in entries:
        parts.append(_ENTRY.pack(publish_ns, len(data)))
        parts.append(data)
    payload = b"".join(parts)
    return ENCAPSULATION_CDR_LE + _PREFIX.pack(0, 0, len(payload)) + payload


@functools.lru_cache(maxsize=64)
def _uniform_entries(size: int) -> struct.Struct:
    """An entry whose message has ``size`` bytes."""
    return struct.Struct(f"{_ENTRY.format}{size}s")


def decode(data: bytes) -> tuple[int, list[tuple[int, bytes]]]:
    """(index of the first message, [(publish time ns, CDR bytes), ...]) of a batch's CDR
    bytes; :class:`BatchError` if they are not one."""
    head = len(ENCAPSULATION_CDR_LE) + _PREFIX.size
    if len(data) < head + _FIRST.size or data[:4] != ENCAPSULATION_CDR_LE:
        raise BatchError(f"not a batch: {len(data)} bytes starting {bytes(data[:4])!r}")
    dims, _, length = _PREFIX.unpack_from(data, 4)
    end = head + length
    if dims != 0 or end > len(data):
        raise BatchError(f"not a batch: {dims} layout dimensions, data of {length} bytes in {len(data)}")
    (first,) = _FIRST.unpack_from(data, head)
    offset = head + _FIRST.size
    if offset + _ENTRY.size <= end:      # a stream's messages are mostly of one size: decode them in one go
        size = _ENTRY.unpack_from(data, offset)[1]
        if (end - offset) % (_ENTRY.size + size) == 0:
            entries = [(publish_ns, message) for publish_ns, length, message
                       in _uniform_entries(size).iter_unpack(memoryview(data)[offset:end]) if length == size]
            if len(entries) * (_ENTRY.size + size) == end - offset:
                return first, entries
    entries = []
    while offset < end:
        if offset + _ENTRY.size > end:
            raise BatchError(f"batch {first}: truncated entry header at byte {offset}")
        publish_ns, size = _ENTRY.unpack_from(data, offset)
        offset += _ENTRY.size
        if offset + size > end:
            raise BatchError(f"batch {first}: entry of {size} bytes overruns the data at byte {offset}")
        entries.append((publish_ns, bytes(data[offset:offset + size])))
        offset += size
    return first, entries


def batch_qos(qos: QoSProfile, batch_size: int = BATCH_SIZE) -> QoSProfile:
    """The stream's QoS for its batches: same reliability and durability, the history
    depth in batches (a late transient-local reader gets as many messages as from the topic)."""
    return QoSProfile(history=qos.history, depth=max(1, math.ceil(qos.depth / batch_size)),
                      reliability=qos.reliability, durability=qos.durability)


class BatchedPublisher:
    """A stream's publisher (as :func:`rpp_msgs_py.topics.stream_publisher`) that also sends
    its messages in batches on :func:`batch_topic` (see the module docstring). ``publish``
    takes CDR bytes or a message (serialized once, for both). The batch publisher is created
    first, so that a recorder which discovers the topic also sees that it is batched."""

    def __init__(self, node: Any, msg_type: type, topic: str, qos: QoSProfile = STREAM_QOS,
                 batch_size: int = BATCH_SIZE) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.topic, self.batch_size = topic, batch_size
        self.batch_publisher = node.create_publisher(
            BATCH_TYPE, batch_topic(topic), batch_qos(qos, batch_size),
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
        self.publisher = stream_publisher(node, msg_type, topic, qos)
        # A volatile batch nobody reads is dropped unsent, as DDS would drop it; but until its
        # first reader matched, the latest ``qos.depth`` messages wait for it (see flush).
        self._keeps_history = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self._unread_limit = qos.depth
        self._was_read = False
        self._entries: list[tuple[int, bytes]] = []
        self._flush_at_len, self._flush_at_ns = batch_size, 0
        self.next_index = 0     # the stream index of the first message in _entries
        if node not in _BY_NODE:     # one timer per node, for all its batched publishers
            _BY_NODE[node] = []
            node.create_timer(FLUSH_PERIOD_S, lambda: flush_node(node, STALE_AFTER_S))
        _BY_NODE[node].append(self)

    def publish(self, data: bytes | Any) -> None:
        """Publish one message (CDR bytes, or a message of the topic's type) on the topic and
        keep it for the next batch."""
        if not isinstance(data, bytes):
            data = serialize_message(data)
        now = time.time_ns()
        self.publisher.publish(data)
        entries = self._entries
        if not entries:
            self._flush_at_ns = now + FLUSH_PERIOD_NS
        entries.append((now, data))
        if len(entries) >= self._flush_at_len or now >= self._flush_at_ns:
            self.flush()

    def flush(self) -> bool:
        """Send the messages kept so far as one batch; whether a batch went out. None goes out
        when no message is kept, or when nobody reads a volatile stream's batches: the messages
        are dropped, as DDS drops a volatile sample, except before the first reader matched,
        when the latest ``qos.depth`` wait for it: a recorder subscribes before a run starts, but
        on a loaded machine this writer may match it only after the run's first messages."""
        entries = self._entries
        if not entries:
            return False
        if self._keeps_history or self.batch_publisher.get_subscription_count() > 0:
            self._was_read = True
            self._entries, self._flush_at_len = [], self.batch_size
            first, self.next_index = self.next_index, self.next_index + len(entries)
            self.batch_publisher.publish(encode(first, entries))
            return True
        dropped = len(entries) if self._was_read else max(0, len(entries) - self._unread_limit)
        if dropped:
            del entries[:dropped]
            self.next_index += dropped
        self._flush_at_len = len(entries) + self.batch_size
        self._flush_at_ns = time.time_ns() + FLUSH_PERIOD_NS
        return False

    @property
    def waiting_since_ns(self) -> int | None:
        """When the oldest message waiting for its batch was published (ns), None if none waits."""
        return self._entries[0][0] if self._entries else None

    def close(self, timeout_s: float = 0.5) -> None:
        """Before the node goes: send what is kept and give the readers up to ``timeout_s``
        to acknowledge that batch (reliable ones)."""
        try:
            if self.flush():
                self.batch_publisher.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9)))
        except Exception:  # noqa: BLE001 - the context is shut down already: nothing can be sent
            pass

    def get_subscription_count(self) -> int:
        """Readers of the topic, of itself or of its batches (a recorder)."""
        return self.publisher.get_subscription_count() + self.batch_publisher.get_subscription_count()

    def wait_for_all_acked(self, timeout: Duration) -> bool:
        """Whether the reliable readers of the topic and of its batches acknowledged every
        message (a message still waiting for its batch is not sent yet: :meth:`flush` first)."""
        return self.publisher.wait_for_all_acked(timeout) and self.batch_publisher.wait_for_all_acked(timeout)


def flush_node(node: Any, older_than_s: float = 0.0) -> None:
    """Send the messages of ``node``'s batched publishers still waiting for their batch (e.g. at
    the end of a run, before saying so); ``older_than_s``: only batches whose oldest message
    waited longer."""
    oldest = time.time_ns() - int(older_than_s * 1e9)
    for publisher in _BY_NODE.get(node, ()):
        since = publisher.waiting_since_ns
        if since is not None and since <= oldest:
            publisher.flush()


def close_node(node: Any, timeout_s: float = 0.5) -> None:
    """:meth:`BatchedPublisher.close` for each of ``node``'s batched publishers, before it is destroyed."""
    for publisher in _BY_NODE.get(node, ()):
        publisher.close(timeout_s)
