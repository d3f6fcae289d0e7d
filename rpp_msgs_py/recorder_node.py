"""``rpp_recorder``: records ROS topics into a rosbag2-compatible MCAP file.

A thin adapter around :class:`rpp_msgs_py.bag.BagWriter`: it discovers topics,
subscribes raw (the CDR bytes are stored as received) with a QoS compatible with
what the publishers offer, and writes each message with its receive time as
``log_time`` and the DDS source timestamp as ``publish_time`` (mcap.md items 19-22).
A topic whose every publisher also sends it in batches (the loop's 1 kHz streams,
:mod:`rpp_msgs_py.batching`) is read from its batch topic instead, at a fraction of the
loop's cost; its messages go to the topic's channel as published, each with the time it was
published as ``publish_time`` and ``log_time`` (the batch came later). What is taken is
held for ``HOLD_S`` and written in ``log_time`` order (item 21), so that messages taken together
from several subscriptions and batches go in as they were received, not as they were taken.

Run: ``python -m rpp_msgs_py.recorder_node --ros-args -p output:=run.mcap``. SIGINT
or SIGTERM close the file completely; after a SIGKILL, :func:`rpp_msgs_py.bag.recover`
repairs it, losing at most the last ``flush_period`` + ``HOLD_S`` (item 28).

What ran goes into the bag as MCAP Metadata records (see :mod:`rpp_msgs_py.bag`,
:func:`~rpp_msgs_py.bag_reader.read_run_metadata`): ``rpp.scenario`` from the read-only
parameter ``run_metadata`` (the harness fills it), and one ``rpp.parameters./<node>``
per node of the graph. The recorder asks every node it discovers (hidden ``_`` nodes
excepted) for its parameters through the standard ``/<node>/list_parameters`` and
``/<node>/get_parameters`` services, asynchronously: the requests are sent and their
answers taken by timers on the executor, never waiting in a callback, so the streams
keep being recorded; a node that does not answer within ``PARAMETER_TIMEOUT_S`` is
logged and left out. Live changes are recorded on /parameter_events.

With ``idle_priority`` (opt-in) its middleware threads, which wake for every sample, run under
SCHED_IDLE (:mod:`rpp_msgs_py.idle`) so that they use only CPU time the loop leaves free (the
receive times, the bags' log_time, then come later by what they waited); its main thread,
which takes and writes what they queued every ``POLL_PERIOD_S``, stays at normal priority and
watches how late messages arrive: too late, and the middleware threads go back to normal.
"""

from __future__ import annotations

import bisect
import faulthandler
import operator
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any, Sequence

import rclpy
import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.task import Future
from rclpy.topic_endpoint_info import TopicEndpointInfo

from rpp_msgs_py.bag import (DEFAULT_CHUNK_SIZE, LOST_METADATA, PARAMETERS_METADATA_PREFIX, SCENARIO_METADATA, BagWriter,
                             parameters_metadata, qos_profile_to_dict)
from rpp_msgs_py.interfaces import message_class, message_definition, type_hash_from_share
from rpp_msgs_py import batching, idle
from rpp_msgs_py.dds import configure_middleware
from rpp_msgs_py.params import refuse_unknown_parameters
from rpp_msgs_py.stopping import StopRequest

NODE_NAME = "rpp_recorder"
#: Subscription queue depth: > 1 s of a 1 kHz topic, so a slow callback drops nothing.
SUBSCRIPTION_DEPTH = 1000
PERIOD_RANGE_S = (0.01, 60.0)
#: How often the recorder process takes what its subscriptions have queued. Each turn over its
#: subscriptions costs the CPU the loop it records runs on: at 10 ms the recorder's main thread
#: took 28 us of CPU per lockstep step, at 50 ms 17 us (the subscriptions' queues hold 1000).
POLL_PERIOD_S = 0.05
POLL_PERIOD_NS = int(POLL_PERIOD_S * 1e9)
#: How often the recorder process gives its timers, services and clients a standard executor
#: turn (at most; ~0.2 ms each, rebuilding rclpy's wait set from every entity of the node):
#: the latency of its parameter services and of the answers to its parameter requests.
STANDARD_TURN_PERIOD_S = 0.05
#: How long a taken message is held before it is written [s]: more than a batch's age
#: (rpp_msgs_py.batching.FLUSH_PERIOD_S) plus a poll, so that messages go in by log_time.
HOLD_S = 0.2
HOLD_NS = int(HOLD_S * 1e9)
#: Seconds after a stop request at which a recorder still closing prints every thread's traceback.
CLOSE_TRACEBACK_AFTER_S = 12.0
CHUNK_SIZE_RANGE = (1024, 1 << 30)
#: How often the graph is searched for new nodes (their parameters are recorded), at most.
NODE_DISCOVERY_PERIOD_S = 0.1
#: How long a node has, from its discovery, to offer and answer its parameter services.
PARAMETER_TIMEOUT_S = 5.0
#: Recorder parameters left out of its own rpp.parameters record (``run_metadata`` is rpp.scenario).
_OWN_PARAMETERS_NOT_RECORDED = ("run_metadata",)


#: A held message's log_time (the sort key of what is held).
_log_time = operator.itemgetter(0)


def default_output() -> str:
    """``rpp_<local date>_<time>.mcap`` in the current directory."""
    return str(Path.cwd() / datetime.now().strftime("rpp_%Y%m%d_%H%M%S.mcap"))


@dataclass(frozen=True)
class RecorderConfig:
    """The recorder's parameters, validated once.

    output: path of the .mcap file. topics: absolute topic names; empty = every
    topic of the graph. discovery_period [s]: how often the graph is searched for
    new topics. chunk_size [bytes]: chunk size target. flush_period [s]: longest
    time a written message stays in memory before reaching the OS (after ``HOLD_S``). idle_priority: the
    recorder process's middleware threads under SCHED_IDLE (:mod:`rpp_msgs_py.idle`).
    """

    output: str
    topics: tuple[str, ...] = ()
    discovery_period: float = 0.5
    chunk_size: int = DEFAULT_CHUNK_SIZE
    flush_period: float = 1.0
    run_metadata: str = ""
    record_parameters: bool = True
    idle_priority: bool = False

    def __post_init__(self) -> None:
        if not self.output:
            raise ValueError("output: must be a file path")
        bad = [name for name in self.topics if not name.startswith("/")]
        if bad:
            raise ValueError(f"topics: names must be absolute, got {bad}")
        for name in ("discovery_period", "flush_period"):
            value = getattr(self, name)
            if not PERIOD_RANGE_S[0] <= value <= PERIOD_RANGE_S[1]:
                raise ValueError(f"{name}: {value} s is outside {PERIOD_RANGE_S}")
        if not CHUNK_SIZE_RANGE[0] <= self.chunk_size <= CHUNK_SIZE_RANGE[1]:
            raise ValueError(f"chunk_size: {self.chunk_size} is outside {CHUNK_SIZE_RANGE}")
        if self.run_metadata:
            try:
                scenario = yaml.safe_load(self.run_metadata)
            except yaml.YAMLError as error:
                raise ValueError(f"run_metadata: not YAML/JSON: {error}") from None
            if not isinstance(scenario, dict):
                raise ValueError(f"run_metadata: must be a YAML/JSON mapping, got {type(scenario).__name__}")


@dataclass
class _ParameterFetch:
    """Asking one node for its parameters: list, then get, within a deadline."""

    node: str
    deadline: float
    list_client: Any
    get_client: Any
    requested_ns: int = 0
    future: Future | None = None
    names: list[str] | None = None


def subscription_qos(publishers: Sequence[TopicEndpointInfo]) -> QoSProfile:
    """A QoS that matches every publisher: reliable only if all offer reliable,
    transient-local only if all offer it (as rosbag2 adapts), keep-last deep."""
    offered = [info.qos_profile for info in publishers]
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    transient = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def _read_only(description: str, kind: int, **ranges: Any) -> ParameterDescriptor:
    return ParameterDescriptor(description=description, type=kind, read_only=True, **ranges)


class RecorderNode(Node):
    """Node ``rpp_recorder``: records topics to an MCAP bag until :meth:`close` (or
    ``destroy_node``), which completes the file and logs the count per topic.

    Parameters (read-only, see :class:`RecorderConfig`): ``output``, ``topics``,
    ``discovery_period``, ``chunk_size``, ``flush_period``, ``run_metadata``,
    ``record_parameters``, ``idle_priority`` (applied by :func:`main` only: in-process, the
    threads are the host process's). In-process users pass them
    as ``parameter_overrides`` and poll :meth:`message_counts`, e.g. until N joint
    states are in. Thread-safe: :meth:`message_counts` and :meth:`close` may be called
    from another thread than the one spinning the node.
    """

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.config = self._declare_parameters()
        refuse_unknown_parameters(self)
        self._lock = threading.Lock()
        self._bag = BagWriter(
            self.config.output,
            chunk_size=self.config.chunk_size,
            flush_period_ns=int(self.config.flush_period * 1e9),
        )
        # Per recorded topic: the subscription it is read from, its own or its batch topic's.
        self._subscriptions_by_topic: dict[str, Subscription] = {}
        self._batched: set[str] = set()
        self._subscribed_ns: dict[str, int] = {}
        #: The largest delivery lag [ns] (receive - source time) of a message taken since the
        #: last reset to 0 (messages a transient-local writer had sent before the subscription left out).
        self.worst_lag_ns = 0
        # Per topic: the last publication sequence number taken, and the messages lost (skipped numbers).
        self._last_sequence: dict[str, int] = {}
        self._lost: dict[str, int] = {}
        # Per topic that had several publishers: when it was seen with one again (None: not yet); see _count_lost.
        self._counted_from: dict[str, int | None] = {}
        self._unrecordable: set[str] = set()
        # Messages taken but not written yet, in the order taken: (log_time, topic, data, publish_time);
        # see _write_held.
        self._held: list[tuple[int, str, bytes, int]] = []
        self._next_write_ns = 0
        self._fetches: dict[str, _ParameterFetch] = {}
        self._nodes_seen: set[str] = {self.get_fully_qualified_name()}
        self._write_own_metadata()
        self._discover()
        self._discovery_timer = self.create_timer(self.config.discovery_period, self._discover)
        self._flush_timer = self.create_timer(self.config.flush_period, self._flush)
        self._node_timer = None
        if self.config.record_parameters:
            self._node_timer = self.create_timer(min(NODE_DISCOVERY_PERIOD_S, self.config.discovery_period),
                                                 self._discover_nodes)
            self._discover_nodes()
        self.get_logger().info(f"recording to {self.config.output}")

    def _declare_parameters(self) -> RecorderConfig:
        seconds = FloatingPointRange(from_value=PERIOD_RANGE_S[0], to_value=PERIOD_RANGE_S[1], step=0.0)
        defaults = RecorderConfig(output=default_output())
        output = self.declare_parameter(
            "output", defaults.output, _read_only("path of the .mcap file", ParameterType.PARAMETER_STRING)
        ).value
        # Declared by type: an empty list literal would be inferred as a byte array.
        topics = self.declare_parameter(
            "topics",
            Parameter.Type.STRING_ARRAY,
            _read_only("topics to record; unset or empty = every topic", ParameterType.PARAMETER_STRING_ARRAY),
        ).value
        discovery_period = self.declare_parameter(
            "discovery_period",
            defaults.discovery_period,
            _read_only("graph search period [s]", ParameterType.PARAMETER_DOUBLE, floating_point_range=[seconds]),
        ).value
        chunk_size = self.declare_parameter(
            "chunk_size",
            defaults.chunk_size,
            _read_only(
                "MCAP chunk size [bytes]",
                ParameterType.PARAMETER_INTEGER,
                integer_range=[IntegerRange(from_value=CHUNK_SIZE_RANGE[0], to_value=CHUNK_SIZE_RANGE[1], step=1)],
            ),
        ).value
        flush_period = self.declare_parameter(
            "flush_period",
            defaults.flush_period,
            _read_only(
                "longest time [s] data waits before reaching the OS",
                ParameterType.PARAMETER_DOUBLE,
                floating_point_range=[seconds],
            ),
        ).value
        run_metadata = self.declare_parameter(
            "run_metadata",
            "",
            _read_only(
                "the run's scenario (after overrides) as YAML/JSON, written as the rpp.scenario metadata record",
                ParameterType.PARAMETER_STRING,
            ),
        ).value
        record_parameters = self.declare_parameter(
            "record_parameters",
            True,
            _read_only(
                "ask every node discovered for its parameters (rpp.parameters./<node> metadata records)",
                ParameterType.PARAMETER_BOOL,
            ),
        ).value
        idle_priority = self.declare_parameter(
            "idle_priority",
            False,
            _read_only(
                "the recorder process's middleware threads under SCHED_IDLE (rpp_msgs_py.idle): they take only "
                "CPU time the other processes leave, back to normal priority when a message arrives "
                f"{idle.LAG_LIMIT_S:g} s late; where that cannot be undone (no CAP_SYS_NICE), normal priority. "
                "Receive times (log_time) then include the wait for a free core",
                ParameterType.PARAMETER_BOOL,
            ),
        ).value
        return RecorderConfig(
            idle_priority=idle_priority,
            output=output,
            topics=tuple(topics or ()),
            discovery_period=discovery_period,
            chunk_size=chunk_size,
            flush_period=flush_period,
            run_metadata=run_metadata,
            record_parameters=record_parameters,
        )

    def _write_own_metadata(self) -> None:
        """rpp.scenario (if given) and the recorder's own rpp.parameters record."""
        now = time.time_ns()
        if self.config.run_metadata:
            self._bag.add_metadata(SCENARIO_METADATA, {"scenario": self.config.run_metadata})
        if self.config.record_parameters:
            values = {name: parameter.value for name, parameter in sorted(self._parameters.items())
                      if name not in _OWN_PARAMETERS_NOT_RECORDED}
            self._bag.add_metadata(PARAMETERS_METADATA_PREFIX + self.get_fully_qualified_name(),
                                   parameters_metadata(values, requested_ns=now, received_ns=now))

    # --- the parameters of the graph's nodes ------------------------------------
    def parameters_pending(self) -> list[str]:
        """The nodes whose parameters are being asked for (not yet answered or given up)."""
        return sorted(self._fetches)

    def _discover_nodes(self) -> None:
        """Start asking each new node for its parameters; advance the requests under way."""
        for name, namespace in self.get_node_names_and_namespaces():
            if name.startswith("_"):  # hidden nodes (ros2cli daemon and the like)
                continue
            node = (namespace.rstrip("/") + "/" + name) if namespace else "/" + name
            if node in self._nodes_seen:
                continue
            self._nodes_seen.add(node)
            self._fetches[node] = _ParameterFetch(
                node,
                time.monotonic() + PARAMETER_TIMEOUT_S,
                self.create_client(ListParameters, f"{node}/list_parameters"),
                self.create_client(GetParameters, f"{node}/get_parameters"),
            )
        for fetch in list(self._fetches.values()):
            self._advance_fetch(fetch)

    def _advance_fetch(self, fetch: _ParameterFetch) -> None:
        """One step of the request chain: service ready -> list -> get -> write. Never waits."""
        if fetch.future is not None and fetch.future.done():
            try:
                result = fetch.future.result()
            except Exception as error:  # noqa: BLE001 - whatever the call raised, this node is given up
                result = None
                self.get_logger().debug(f"{fetch.node}: {error}")
            fetch.future = None
            if result is None:
                self._end_fetch(fetch, "the service call failed")
                return
            if fetch.names is None:
                fetch.names = sorted(set(result.result.names))
                self._send(fetch, fetch.get_client, GetParameters.Request(names=fetch.names))
            else:
                self._write_parameters(fetch, result.values)
                self._end_fetch(fetch)
                return
        if fetch.future is None and fetch.names is None:
            if fetch.list_client.service_is_ready() and fetch.get_client.service_is_ready():
                fetch.requested_ns = time.time_ns()
                self._send(fetch, fetch.list_client, ListParameters.Request(prefixes=[], depth=0))
        if fetch.node in self._fetches and time.monotonic() > fetch.deadline:
            self._end_fetch(fetch, f"no answer from its parameter services within {PARAMETER_TIMEOUT_S:g} s")

    def _send(self, fetch: _ParameterFetch, client: Any, request: Any) -> None:
        """Send a request; its answer advances the chain at once (the done callback runs
        in the executor's thread, when the response is taken), the node timer otherwise."""
        future = client.call_async(request)
        fetch.future = future

        def answered(_: Future) -> None:
            if self._fetches.get(fetch.node) is fetch and fetch.future is future:
                self._advance_fetch(fetch)

        future.add_done_callback(answered)

    def _write_parameters(self, fetch: _ParameterFetch, values: Sequence[Any]) -> None:
        names = fetch.names or []
        if len(values) != len(names):
            self.get_logger().warning(f"{fetch.node}/get_parameters answered {len(values)} values "
                                      f"for {len(names)} names; not recording its parameters")
            return
        decoded = {name: parameter_value_to_python(value) for name, value in zip(names, values)}
        record = parameters_metadata(decoded, requested_ns=fetch.requested_ns, received_ns=time.time_ns())
        with self._lock:
            if self._bag.closed:
                return
            self._bag.add_metadata(PARAMETERS_METADATA_PREFIX + fetch.node, record)
        self.get_logger().info(f"recorded the {len(names)} parameters of {fetch.node}")

    def _end_fetch(self, fetch: _ParameterFetch, failure: str = "") -> None:
        if failure:
            self.get_logger().warning(f"not recording the parameters of {fetch.node}: {failure}")
        self._fetches.pop(fetch.node, None)
        if fetch.future is not None:
            fetch.future.cancel()
            fetch.future = None
        self.destroy_client(fetch.list_client)
        self.destroy_client(fetch.get_client)

    def message_counts(self) -> dict[str, int]:
        """Messages recorded so far per subscribed topic (zeros included), those taken but
        not yet written (held, see :meth:`_write_held`) among them."""
        with self._lock:
            counts = self._bag.message_counts()
            for _, topic, _, _ in self._held:
                counts[topic] += 1
            return counts

    def lost_counts(self) -> dict[str, int]:
        """Messages lost so far per topic that lost any: published but never recorded (see
        :meth:`_count_lost`)."""
        with self._lock:
            return dict(self._lost)

    def _count_lost(self, topic: str, sequences: Sequence[Any], taken: Sequence[tuple[int, str, bytes, int]]) -> None:
        """Count the publication sequence numbers skipped between messages taken in a row: the
        messages the subscription's queue (SUBSCRIPTION_DEPTH) dropped when the recorder fell
        behind, or the publisher's history did. The numbers are per publisher, and a message
        does not say whose it is, so they count only while the topic has one publisher, and
        once it had another, only from the first message published (by the publish times of
        ``taken``, the messages as held) after the recorder saw it alone again (those queued
        before may be the other's, their numbers interleaved); a number that goes back (a new
        publisher) starts over. A warning, at most once a second."""
        if not sequences or sequences[-1] is None:
            return
        last = self._last_sequence.get(topic)
        self._last_sequence[topic] = sequences[-1]
        if self._subscriptions_by_topic[topic].get_publisher_count() != 1:
            self._counted_from[topic] = None
            return
        if topic in self._counted_from:        # it had another publisher: count what is surely this one's
            since = self._counted_from[topic]
            if since is None:
                since = self._counted_from[topic] = time.time_ns()
            start = next((i for i, entry in enumerate(taken) if entry[3] > since), None)
            if start is None:
                return
            del self._counted_from[topic]
            if start:
                last, sequences = sequences[start - 1], sequences[start:]
        lost = 0
        if isinstance(sequences, range):      # a batch's messages: numbered in a row
            if last is not None and sequences[0] > last + 1:
                lost = sequences[0] - last - 1
        else:
            for sequence in sequences:
                if last is not None and sequence > last + 1:
                    lost += sequence - last - 1
                last = sequence
        if lost:
            self._lost[topic] = self._lost.get(topic, 0) + lost
            self.get_logger().warning(
                f"{topic}: {self._lost[topic]} messages lost so far (the publisher's sequence numbers skip them): "
                f"the recorder fell behind its queue of {SUBSCRIPTION_DEPTH}, or the publisher's history "
                "dropped them", throttle_duration_sec=1.0)

    def close(self) -> None:
        """Stop recording, complete the file and log the counts. Idempotent."""
        with self._lock:
            if self._bag.closed:
                return
            self._discovery_timer.cancel()
            self._flush_timer.cancel()
            if self._node_timer is not None:
                self._node_timer.cancel()
            self._write_held(everything=True)
            if self._lost:
                self._bag.add_metadata(LOST_METADATA, {topic: str(n) for topic, n in self._lost.items()})
            self._bag.close()
            counts = self._bag.message_counts()
        listing = ", ".join(f"{topic}: {count}" for topic, count in counts.items())
        lost = "".join(f"; LOST {count} of {topic}" for topic, count in self._lost.items())
        self.get_logger().info(f"wrote {sum(counts.values())} messages to {self.config.output} ({listing}){lost}")

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()

    def _discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher and is new: to its batch
        topic if every publisher batches it (:mod:`rpp_msgs_py.batching`), else to the topic.
        A topic read from its batches that gains a publisher which does not batch it is
        read from the topic from then on."""
        wanted = set(self.config.topics)
        for topic, types in self.get_topic_names_and_types():
            if batching.is_batch_topic(topic) or topic in self._unrecordable:
                continue
            if topic in self._subscriptions_by_topic:
                if topic in self._batched and self._batch_publishers(topic) is None:
                    self._read_directly(topic, types)
                continue
            if wanted and topic not in wanted:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if publishers:  # their QoS decides ours; wait for one to appear
                self._subscribe(topic, types, publishers, self._batch_publishers(topic, publishers))

    def _batch_publishers(self, topic: str, publishers: Sequence[TopicEndpointInfo] | None = None
                          ) -> list[TopicEndpointInfo] | None:
        """The publishers of ``topic``'s batch topic if every publisher of ``topic`` is among
        them (its node publishes both), else None."""
        if publishers is None:
            publishers = self.get_publishers_info_by_topic(topic)
        batchers = self.get_publishers_info_by_topic(batching.batch_topic(topic))
        if not batchers:
            return None
        batching_nodes = {(info.node_namespace, info.node_name) for info in batchers}
        if all((info.node_namespace, info.node_name) in batching_nodes for info in publishers):
            return batchers
        return None

    def _read_directly(self, topic: str, types: Sequence[str]) -> None:
        """Switch ``topic`` from its batches to its own subscription (a publisher that does not
        batch appeared). Messages of the batching publisher still in its last unsent batch
        are recorded twice or not at all: said in the log."""
        with self._lock:
            if self._bag.closed:
                return
            self._take_batches(topic)
            old = self._subscriptions_by_topic.pop(topic)
            self._batched.discard(topic)
            self._last_sequence.pop(topic, None)
        self.destroy_subscription(old)
        publishers = self.get_publishers_info_by_topic(topic)
        self._subscriptions_by_topic[topic] = self.create_subscription(
            message_class(types[0]), topic, partial(self._on_message, topic), subscription_qos(publishers), raw=True)
        self.get_logger().warning(f"{topic} has a publisher that does not batch it: reading the topic itself from "
                                  "now on (the last batch's messages may be recorded twice or missed)")

    def _subscribe(self, topic: str, types: Sequence[str], publishers: Sequence[TopicEndpointInfo],
                   batch_publishers: Sequence[TopicEndpointInfo] | None = None) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.get_logger().warning(f"{topic} has several types {list(types)}; recording {type_name}")
        reported = str(publishers[0].topic_type_hash)
        try:
            msg_type = message_class(type_name)
            definition = message_definition(type_name)
            digest = reported if reported.startswith("RIHS01_") else type_hash_from_share(type_name)
            with self._lock:
                if self._bag.closed:
                    return
                self._bag.add_topic(
                    topic,
                    type_name,
                    offered_qos=[qos_profile_to_dict(info.qos_profile) for info in publishers],
                    type_hash=digest,
                    definition=definition,
                )
        except (LookupError, ValueError) as error:  # no definition, or not a pkg/msg/Type message
            self.get_logger().warning(f"not recording {topic}: {error}")
            self._unrecordable.add(topic)
            return
        self._subscribed_ns[topic] = time.time_ns()
        if batch_publishers:
            self._batched.add(topic)
            self._subscriptions_by_topic[topic] = self.create_subscription(
                batching.BATCH_TYPE, batching.batch_topic(topic), partial(self._on_batch, topic),
                subscription_qos(batch_publishers), raw=True)
            self.get_logger().info(f"recording {topic} [{type_name}] from its batches on {batching.batch_topic(topic)}")
            return
        self._subscriptions_by_topic[topic] = self.create_subscription(
            msg_type, topic, partial(self._on_message, topic), subscription_qos(publishers), raw=True
        )
        self.get_logger().info(f"recording {topic} [{type_name}]")

    def _on_message(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        """Take this message, then every message already queued on the same subscription:
        one executor turn per batch rather than per message (in-process recorders)."""
        with self._lock:
            if self._bag.closed:
                return
            self._hold(topic, data, info)
            self._count_lost(topic, [info.get("publication_sequence_number")], self._held[-1:])
            self._take_queued(topic)
            self._write_held()

    def _on_batch(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        """Take this batch's messages, then those of every batch already queued."""
        with self._lock:
            if self._bag.closed:
                return
            self._hold_batch(topic, data, info)
            self._take_batches(topic)
            self._write_held()

    def take_all(self) -> int:
        """Take every message queued on any subscription, without an executor turn per
        message (the polling loop of :func:`main`), and write those held for long enough
        (:meth:`_write_held`); returns how many were taken."""
        with self._lock:
            if self._bag.closed:
                return 0
            taken = sum(self._take_batches(topic) if topic in self._batched else self._take_queued(topic)
                        for topic in list(self._subscriptions_by_topic))
            self._write_held()
            return taken

    def _take_queued(self, topic: str) -> int:
        """Take what is queued on ``topic``'s subscription and hold it for writing (as
        :meth:`_hold` does, inlined: this loop is the recorder's cost per message). The
        caller holds the lock."""
        sub, taken = self._subscriptions_by_topic[topic], 0
        msg_type, held = sub.msg_type, self._held
        handle = sub.handle
        # The delivery lag of messages sent after the subscription (not the history a
        # transient-local writer replays to a new reader): the idle-priority guard's measure.
        since, worst_lag = self._subscribed_ns[topic], 0
        sequences: list[Any] = []
        first = len(held)
        with handle:
            take = handle.take_message
            while taken < SUBSCRIPTION_DEPTH:
                message = take(msg_type, True)
                if message is None:
                    break
                data, info = message
                received = info.get("received_timestamp") or time.time_ns()
                published = info.get("source_timestamp") or received
                if published > since and received - published > worst_lag:
                    worst_lag = received - published
                held.append((received, topic, data, published))
                sequences.append(info.get("publication_sequence_number"))
                taken += 1
        if worst_lag > self.worst_lag_ns:
            self.worst_lag_ns = worst_lag
        self._count_lost(topic, sequences, held[first:])
        return taken

    def _hold(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        """Hold one message for writing: log_time = its DDS receive time (Unix epoch ns),
        publish_time = the sender's source timestamp (items 20-22). The caller holds the lock."""
        received = info.get("received_timestamp") or time.time_ns()
        published = info.get("source_timestamp") or received
        if published > self._subscribed_ns[topic]:
            self.worst_lag_ns = max(self.worst_lag_ns, received - published)
        self._held.append((received, topic, data, published))

    def _take_batches(self, topic: str) -> int:
        """Take the batches queued for ``topic`` and hold their messages (see
        :meth:`_hold_batch`); returns how many messages. The caller holds the lock."""
        sub, taken = self._subscriptions_by_topic[topic], 0
        with sub.handle:
            for _ in range(SUBSCRIPTION_DEPTH):
                message = sub.handle.take_message(sub.msg_type, True)
                if message is None:
                    break
                taken += self._hold_batch(topic, *message)
        return taken

    def _hold_batch(self, topic: str, data: bytes, info: dict[str, Any]) -> int:
        """Hold a batch's messages for ``topic``'s channel: log_time = publish_time = the time
        each was published (the batch's receive time says when the batch came, not the
        message; a publisher's times increase, so the topic stays in order); the batch's
        message indices count the lost ones. A batch that does not decode is logged and
        skipped. The caller holds the lock."""
        try:
            first, entries = batching.decode(data)
        except batching.BatchError as error:
            self.get_logger().error(f"{batching.batch_topic(topic)}: skipping a batch: {error}",
                                    throttle_duration_sec=1.0)
            return 0
        received = info.get("received_timestamp") or time.time_ns()
        sent = info.get("source_timestamp") or received
        if sent > self._subscribed_ns[topic]:
            self.worst_lag_ns = max(self.worst_lag_ns, received - sent)
        held = [(published or sent, topic, message, published or sent) for published, message in entries]
        self._held += held
        self._count_lost(topic, range(first, first + len(entries)), held)
        return len(entries)

    def _write_held(self, everything: bool = False) -> None:
        """Write, in log_time order, the held messages whose log_time is more than HOLD_S old
        (or all): the messages of several subscriptions and batches taken in one go
        interleave in time, and a batch brings messages up to ``batching.FLUSH_PERIOD_S``
        old. A message that comes later still than one already written with a later log_time
        gets that one's, so log_time never decreases in the file (item 21). At most once a
        poll period unless ``everything``. The caller holds the lock."""
        held = self._held
        if not held:
            return
        now = time.time_ns()
        if not everything:
            if now < self._next_write_ns:     # at most once a poll period (in-process: a callback per message)
                return
            self._next_write_ns = now + POLL_PERIOD_NS
        held.sort(key=_log_time)     # stable: messages of one log time stay in the order taken
        # Due: older than HOLD_S before now, or before the newest held (should the clock step back).
        due_before = max(now, held[-1][0]) - HOLD_NS
        cut = len(held) if everything else bisect.bisect_right(held, due_before, key=_log_time)
        if cut == 0:
            return
        due, self._held = held[:cut], held[cut:]
        for topic, why in self._bag.write_many(due):   # not CDR (a raw publisher sent other bytes)
            self.get_logger().error(f"{topic}: skipping a message: {why}", throttle_duration_sec=1.0)

    def _flush(self) -> None:
        """Write what was held long enough and hand the open chunk to the OS, even when no
        new message comes."""
        with self._lock:
            if not self._bag.closed:
                self._write_held()
                self._bag.flush()


def drain(executor: SingleThreadedExecutor, recorder: RecorderNode, idle_spins: int = 3,
          timeout_s: float = 2.0) -> None:
    """Record what DDS has already delivered but no callback has taken yet (before a
    close on SIGINT/SIGTERM): spin until ``idle_spins`` consecutive spins record nothing, or
    for ``timeout_s`` at most (nodes still running after the run, e.g. two whose periodic
    messages interleave, never leave the topics quiet for long)."""
    idle = 0
    deadline = time.monotonic() + timeout_s
    while idle < idle_spins and time.monotonic() < deadline:
        before = sum(recorder.message_counts().values())
        recorder.take_all()
        executor.spin_once(timeout_sec=0.01)
        idle = idle + 1 if sum(recorder.message_counts().values()) == before else 0


def finish_parameter_requests(executor: SingleThreadedExecutor, recorder: RecorderNode,
                              timeout_s: float = 2.0) -> None:
    """Before a close: give the parameter requests under way up to ``timeout_s`` to be
    answered (a node discovered just before the stop), recording meanwhile."""
    deadline = time.monotonic() + timeout_s
    while recorder.parameters_pending() and time.monotonic() < deadline:
        recorder.take_all()
        executor.spin_once(timeout_sec=0.01)


def main(args: list[str] | None = None) -> None:
    """Entry point of ``rpp_recorder``: record until SIGINT or SIGTERM, then drain
    the subscriptions and close the file."""
    configure_middleware()
    # Our own handlers: both signals only set a flag the loop looks at, so the file is
    # completed here rather than by an exception at an arbitrary point. Not a
    # threading.Event: its set() takes the lock its wait() holds now and then, and a
    # signal landing then deadlocked the recorder on that lock, forever.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    recorder = RecorderNode()
    executor = SingleThreadedExecutor()
    executor.add_node(recorder)
    priority = idle.IdlePriority()
    if recorder.config.idle_priority:
        why_not = priority.enter()
        recorder.get_logger().info(f"recording at normal priority: {why_not}" if why_not else
                                   "middleware threads under SCHED_IDLE (idle_priority)")
    try:
        # Poll rather than wake per message: every POLL_PERIOD_S take what is queued
        # (depth 1000 holds far more), and every STANDARD_TURN_PERIOD_S serve timers and
        # services once. At 1 kHz this costs the recorder ~20 wake-ups and 20 executor
        # turns a second instead of thousands.
        next_turn = 0.0
        while not stop.requested:
            recorder.take_all()
            starving = priority.observe_lag(recorder.worst_lag_ns)
            if starving:
                recorder.get_logger().warning(f"middleware threads back to normal priority: {starving}")
            recorder.worst_lag_ns = 0
            now = time.monotonic()
            if now >= next_turn:
                next_turn = now + STANDARD_TURN_PERIOD_S
                executor.spin_once(timeout_sec=0.0)
            time.sleep(POLL_PERIOD_S)
        # Should the close hang anyway, the threads' tracebacks go to stderr (the harness shows
        # a node's last output when it gives up on it).
        faulthandler.dump_traceback_later(CLOSE_TRACEBACK_AFTER_S, exit=False)
        priority.leave()       # the close must not wait for idle CPU
        finish_parameter_requests(executor, recorder)
        drain(executor, recorder)
    except ExternalShutdownException:
        pass
    finally:
        priority.leave()
        recorder.close()
        executor.shutdown()
        recorder.destroy_node()
        rclpy.try_shutdown()
        stop.restore()


if __name__ == "__main__":
    main()
