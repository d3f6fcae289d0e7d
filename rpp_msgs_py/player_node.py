"""``rpp replay BAG`` (``ros2 run rpp_control rpp_replay BAG``): plays a bag back onto the graph.

Like ``ros2 bag play``: every recorded message goes out on its topic (or the one
``--remap`` gives it) as the CDR bytes stored in the bag (``Publisher.publish(bytes)``,
no deserialization), in log-time order, paced by the recorded log times divided by
``--rate``; publishers offer the QoS recorded in the channel's ``offered_qos_profiles``
(reliability, durability, deadline, lifespan and liveliness of the recorded offer when all
publishers agreed, else rosbag2's fallback reliable + volatile; transient-local stays
transient-local, so a late subscriber still gets /robot_description). History is
keep-last of the recorded depth, or :data:`DEFAULT_DEPTH` when the recording says
"unknown" as remote endpoints report it (rosbag2 uses 10; 1000 keeps a 1 kHz reliable
stream lossless for a subscriber that falls behind briefly).

Options with ``ros2 bag play``'s names: ``--rate``, ``--loop``, ``--topics``,
``--exclude-topics``, ``--regex``, ``--exclude-regex``, ``--remap OLD:=NEW``,
``--start-offset S``, ``--delay S``, ``--start-paused``, ``--clock [HZ]`` (publish
/clock from the bag's time at HZ, 40 by default as rosbag2; a recorded /clock is then
not played), ``--wait-for-all-acked S`` (at the end, how long to wait for reliable
subscribers to acknowledge everything; rosbag2's option takes ms, this one seconds; Fast
DDS acknowledges on its heartbeats, every 3 s, so this wait lasts up to 3 s). Not in
``ros2 bag play``: ``--wait-for-subscribers N`` starts the clock only once every topic
played has N subscriptions matched on the player's side (a subscriber seeing the
publisher is not enough: the writer may not have matched it yet, and volatile samples
sent before that are lost), bounded by ``--wait-for-subscribers-timeout``.

Control while playing, as rosbag2's player services (``~`` is the node, ``/rpp_player``
unless ``--node-name``): ``~/pause``, ``~/resume``, ``~/toggle_paused``, ``~/play_next``
(while paused: publish the next message at once), ``~/is_paused`` and ``~/stop``. They
are ``std_srvs/srv/Trigger`` services here, since ``rosbag2_interfaces`` cannot be
installed in this environment: ``success`` is whether the call did something
(``is_paused``: whether playback is paused), ``message`` says what.

Deliberate deviation: rosbag2's ``~/set_rate`` service is the live parameter ``rate``
here (``ros2 param set /rpp_player rate 2.0``, or ``--ros-args -p rate:=2.0`` at start,
which wins over ``--rate``), because no standard service type carries a float request
(Trigger and SetBool carry none) and ``rosbag2_interfaces/srv/SetRate`` is not installable;
the parameter service answers with success and a reason as ``~/set_rate`` would.
``~/seek`` and ``--qos-profile-overrides-path`` are not offered.

A bag is checked before anything plays: a truncated one, or one whose summary or any
chunk fails its CRC, ends ``rpp replay`` with one ``error:`` line naming the file and the
``rpp bag recover IN OUT`` command, exit code 1, and no node is created; a decode error met
while playing ends it the same way.

``rpp replay BAG --check [--set rpp_controller.<param>=<yaml>]`` does not play: it runs the
controller regression of :mod:`rpp_control.regression` on the bag.

ROS arguments: everything from ``--ros-args`` to the end, or to a ``--``, goes to rclpy
(:func:`split_ros_args`, done by :class:`ReplayArgumentParser` for ``rpp_replay`` and ``rpp
replay`` alike), e.g. ``rpp replay BAG --ros-args -p rate:=2.0 -r __node:=player2``.

The node does not log to /rosout (``enable_rosout=False``), so that the /rosout it plays is
the recording's alone. API: :class:`PlayerNode` (``done``, ``published`` per output topic,
``pause()``, ``resume()``, ``play_next()``, ``error``), :func:`main`, :func:`add_arguments`,
:class:`ReplayArgumentParser`.
"""

from __future__ import annotations

import argparse
import array
import math
import queue
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import rclpy
import yaml
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from .bag import BagError
from .bag_reader import iter_bag_messages, open_summary
from .interfaces import message_class
from .dds import configure_middleware
from .stopping import StopRequest

NODE_NAME = "rpp_player"
#: What ``rpp replay --help`` says the command does.
DESCRIPTION = ("Play a bag back onto the graph, as ros2 bag play does (or, with --check, run the controller "
               "regression on it). ROS arguments go after --ros-args.")
CLOCK_TOPIC = "/clock"
#: History depth offered when the recording does not know it (remote endpoints report "unknown").
DEFAULT_DEPTH = 1000
#: rosbag2's default /clock rate for ``--clock`` without a value.
DEFAULT_CLOCK_HZ = 40.0
#: The last stretch before a message is due is spun rather than slept (s).
SPIN_BEFORE_DUE_S = 0.0002
RATE_RANGE = (1e-6, 1e6)
#: Messages read ahead of the one being played.
READ_AHEAD = 10000
#: The interpreter's thread switch interval in the ``rpp replay`` process (s; Python's
#: default is 5 ms): how long the reader thread may hold the GIL while the next message is due.
SWITCH_INTERVAL_S = 0.0002
_INFINITE_SEC = 9223372036


@dataclass
class PlayOptions:
    """What ``rpp replay`` does (see the module docstring for each option)."""

    rate: float = 1.0
    loop: bool = False
    topics: Sequence[str] = ()
    exclude_topics: Sequence[str] = ()
    regex: str = ""
    exclude_regex: str = ""
    remap: Mapping[str, str] = field(default_factory=dict)
    start_offset: float = 0.0
    delay: float = 0.0
    start_paused: bool = False
    clock_hz: float = 0.0                  # 0: no /clock of our own
    wait_for_all_acked: float = 5.0
    wait_for_subscribers: int = 0
    wait_for_subscribers_timeout: float = 10.0

    def __post_init__(self) -> None:
        if not RATE_RANGE[0] <= self.rate <= RATE_RANGE[1]:
            raise ValueError(f"rate must be in {RATE_RANGE}, got {self.rate}")
        if min(self.start_offset, self.delay, self.clock_hz, self.wait_for_all_acked, self.wait_for_subscribers,
               self.wait_for_subscribers_timeout) < 0:
            raise ValueError("start offset, delay, clock rate, waits and subscriber count must be >= 0")
        for name in (*self.topics, *self.exclude_topics, *self.remap, *self.remap.values()):
            if not name.startswith("/"):
                raise ValueError(f"topic names must be absolute, got {name!r}")
        re.compile(self.regex or "")
        re.compile(self.exclude_regex or "")

    def selects(self, topic: str) -> bool:
        """Whether a recorded topic is played (a recorded /clock is not, with --clock)."""
        if self.clock_hz > 0 and topic == CLOCK_TOPIC:
            return False
        included = (not self.topics and not self.regex) or topic in self.topics or \
            bool(self.regex and re.search(self.regex, topic))
        excluded = topic in self.exclude_topics or bool(self.exclude_regex and re.search(self.exclude_regex, topic))
        return included and not excluded


def _duration(value: Any) -> Duration | None:
    """A recorded ``{sec, nsec}`` as a Duration; None for infinite (the DDS default) or malformed."""
    if not isinstance(value, dict) or value.get("sec", 0) >= _INFINITE_SEC:
        return None
    nanoseconds = int(value.get("sec", 0)) * 1_000_000_000 + int(value.get("nsec", 0))
    return Duration(nanoseconds=nanoseconds) if nanoseconds > 0 else None


def qos_from_offered(profiles: Sequence[Mapping[str, Any]], default_depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """The QoS to offer on replay, from a channel's recorded ``offered_qos_profiles``, the
    way rosbag2's ``adapt_offer_to_recorded_offers`` does: the recorded offer when every
    publisher made the same one (history aside, a local matter), else reliable + volatile.
    Depth: the recorded one if known, else ``default_depth``."""
    fallback = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=default_depth,
                          reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    keys = ("reliability", "durability", "deadline", "lifespan", "liveliness", "liveliness_lease_duration")
    offers = [p for p in profiles if isinstance(p, Mapping)]
    if not offers or any({k: p.get(k) for k in keys} != {k: offers[0].get(k) for k in keys} for p in offers):
        return fallback
    offer = offers[0]
    reliability = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
    durability = {"volatile": DurabilityPolicy.VOLATILE, "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
    liveliness = {"automatic": LivelinessPolicy.AUTOMATIC, "manual_by_topic": LivelinessPolicy.MANUAL_BY_TOPIC}
    depth = int(offer.get("depth") or 0)
    known_depth = offer.get("history") == "keep_last" and depth > 0
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth if known_depth else default_depth,
                     reliability=reliability.get(str(offer.get("reliability")), ReliabilityPolicy.RELIABLE),
                     durability=durability.get(str(offer.get("durability")), DurabilityPolicy.VOLATILE))
    if offer.get("liveliness") in liveliness:
        qos.liveliness = liveliness[offer["liveliness"]]
    for key, attribute in (("deadline", "deadline"), ("lifespan", "lifespan"),
                           ("liveliness_lease_duration", "liveliness_lease_duration")):
        value = _duration(offer.get(key))
        if value is not None:
            setattr(qos, attribute, value)
    return qos


@dataclass(frozen=True)
class _Track:
    """A recorded channel that is played: where it goes and with what."""

    topic: str           # as recorded
    output: str          # after --remap
    type_name: str
    qos: QoSProfile


class PlayerNode(Node):
    """Plays ``bag`` with ``options`` (see :class:`PlayOptions`); :meth:`start` starts
    the playback thread (the constructor does not). The executor spinning the node serves
    the control services and the ``rate`` parameter; publishing happens in the playback
    thread, paced by :func:`time.monotonic_ns`. ``done`` is set at the end (after the
    reliable subscribers acknowledged, or ``wait_for_all_acked`` passed), on stop or on a
    failure, which is then in ``error`` (a :class:`BagError` for a bag that stopped reading).

    The bag is checked whole (summary and chunk CRCs) before the node is created: a damaged
    one raises :class:`BagError` from the constructor, with nothing on the graph."""

    def __init__(self, bag: str | Path, options: PlayOptions | None = None, *, node_name: str = NODE_NAME,
                 **node_kwargs: Any) -> None:
        with open(bag, "rb") as stream:
            summary = open_summary(stream, bag, check_chunks=True)
        node_kwargs.setdefault("enable_rosout", False)
        super().__init__(node_name, **node_kwargs)
        self.bag = Path(bag)
        self.options = options or PlayOptions()
        #: Why the playback ended early (None: it did not).
        self.error: Exception | None = None
        stats = summary.statistics
        self.start_ns = stats.message_start_time if stats and stats.message_count else 0
        self.end_ns = stats.message_end_time if stats and stats.message_count else 0
        self._tracks: dict[int, _Track] = {}
        self._outputs: dict[str, Any] = {}
        self.published: dict[str, int] = {}
        for channel in summary.channels.values():
            if not self.options.selects(channel.topic):
                continue
            schema = summary.schemas.get(channel.schema_id)
            if schema is None or channel.message_encoding != "cdr":
                self.get_logger().warning(f"not playing {channel.topic}: no schema or not CDR")
                continue
            try:
                msg_type = message_class(schema.name)
            except LookupError as error:
                self.get_logger().warning(f"not playing {channel.topic}: {error}")
                continue
            try:
                profiles = yaml.safe_load(channel.metadata.get("offered_qos_profiles", "")) or []
            except yaml.YAMLError:
                profiles = []
            track = _Track(channel.topic, self.options.remap.get(channel.topic, channel.topic), schema.name,
                           qos_from_offered(profiles if isinstance(profiles, list) else []))
            if track.output not in self._outputs:
                self._outputs[track.output] = self.create_publisher(msg_type, track.output, track.qos)
                self.published[track.output] = 0
            elif self._outputs[track.output].msg_type is not msg_type:
                self.get_logger().warning(f"not playing {channel.topic}: {track.output} already carries another type")
                continue
            self._tracks[channel.id] = track
        self._clock_pub = None
        if self.options.clock_hz > 0:
            self._clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(
                depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        # The playback clock: bag time advances from _anchor_bag at `rate` since _anchor_wall.
        self._cond = threading.Condition()
        self._rate = self.options.rate
        self._paused = self.options.start_paused
        self._anchor_bag = self.start_ns + int(round(self.options.start_offset * 1e9))
        self._anchor_wall = time.monotonic_ns()
        self._step_requests = 0
        self._step_results: list[bool] = []
        self._stop = False
        self.done = threading.Event()
        #: Per message played on schedule: how late it went out, ns after it was due (not
        #: kept for steps). See :meth:`lateness_summary`.
        self.lateness_ns = array.array("q")
        self._thread: threading.Thread | None = None
        self.declare_parameter("rate", self.options.rate, ParameterDescriptor(
            description="playback rate (live: ros2 bag play's ~/set_rate)",
            floating_point_range=[FloatingPointRange(from_value=RATE_RANGE[0], to_value=RATE_RANGE[1])]))
        self._rate = float(self.get_parameter("rate").value)   # --ros-args -p rate:=... wins
        self.add_on_set_parameters_callback(self._on_set_parameters)
        for name, handler in (("pause", self._srv_pause), ("resume", self._srv_resume),
                              ("toggle_paused", self._srv_toggle), ("play_next", self._srv_play_next),
                              ("is_paused", self._srv_is_paused), ("stop", self._srv_stop)):
            self.create_service(Trigger, f"~/{name}", handler)
        listing = ", ".join(sorted({t.output for t in self._tracks.values()}))
        self.get_logger().info(f"playing {self.bag} at rate {self._rate:g}: {listing or 'no topic'}")

    # --- the playback clock ----------------------------------------------------------
    def _bag_now(self, wall_ns: int) -> int:
        """The bag time (ns) at monotonic ``wall_ns``. The caller holds the condition."""
        if self._paused:
            return self._anchor_bag
        return self._anchor_bag + int((wall_ns - self._anchor_wall) * self._rate)

    def _reanchor(self, bag_ns: int | None = None) -> None:
        """Restart the clock from now (at ``bag_ns``, default the current bag time). Holds the condition."""
        wall = time.monotonic_ns()
        self._anchor_bag = self._bag_now(wall) if bag_ns is None else bag_ns
        self._anchor_wall = wall

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def paused(self) -> bool:
        return self._paused

    def set_rate(self, rate: float) -> None:
        if not RATE_RANGE[0] <= rate <= RATE_RANGE[1] or not math.isfinite(rate):
            raise ValueError(f"rate must be in {RATE_RANGE}, got {rate}")
        with self._cond:
            self._reanchor()
            self._rate = float(rate)
            self._cond.notify_all()

    def pause(self) -> bool:
        with self._cond:
            if self._paused:
                return False
            self._reanchor()
            self._paused = True
            self._cond.notify_all()
            return True

    def resume(self) -> bool:
        with self._cond:
            if not self._paused:
                return False
            self._anchor_wall = time.monotonic_ns()
            self._paused = False
            self._cond.notify_all()
            return True

    def play_next(self, timeout_s: float = 5.0) -> bool:
        """While paused: publish the next message now (bag time jumps to it). False when
        not paused, at the end of the bag, or if the playback thread did not answer."""
        with self._cond:
            if not self._paused or self.done.is_set():
                return False
            self._step_requests += 1
            self._cond.notify_all()
            deadline = time.monotonic() + timeout_s
            while not self._step_results:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.done.is_set():
                    self._step_requests = max(0, self._step_requests - 1)
                    return False
                self._cond.wait(remaining)
            return self._step_results.pop(0)

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()

    # --- services and parameter --------------------------------------------------------
    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        for param in params:
            if param.name != "rate":
                continue
            value = param.value
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not RATE_RANGE[0] <= value <= RATE_RANGE[1]:
                return SetParametersResult(successful=False, reason=f"rate must be a number in {RATE_RANGE}")
            self.set_rate(float(value))
            self.get_logger().info(f"rate set to {float(value):g}")
        return SetParametersResult(successful=True)

    @staticmethod
    def _answer(response: Trigger.Response, success: bool, message: str) -> Trigger.Response:
        response.success, response.message = bool(success), message
        return response

    def _srv_pause(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return self._answer(response, self.pause(), "paused")

    def _srv_resume(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return self._answer(response, self.resume(), "playing")

    def _srv_toggle(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        changed = self.resume() or self.pause()
        return self._answer(response, changed, "paused" if self._paused else "playing")

    def _srv_play_next(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        played = self.play_next()
        return self._answer(response, played, "played the next message" if played else
                            "not paused, or no message left")

    def _srv_is_paused(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        return self._answer(response, self._paused, "paused" if self._paused else "playing")

    def _srv_stop(self, _: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.stop()
        return self._answer(response, True, "stopping")

    # --- the playback thread -----------------------------------------------------------------
    def start(self) -> None:
        """Start playing (after ``--delay``), in a thread of its own."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="rpp_player", daemon=True)
            self._thread.start()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the end of the playback; True if it ended."""
        return self.done.wait(timeout)

    def _messages(self) -> Iterator[tuple[int, _Track, bytes]]:
        """One pass over the selected messages from the start offset, in log-time order."""
        first = self.start_ns + int(round(self.options.start_offset * 1e9))
        topics = sorted({t.topic for t in self._tracks.values()})
        if not topics:
            return
        with open(self.bag, "rb") as stream:
            for _, channel, message in iter_bag_messages(stream, self.bag, topics=topics, starting_at=first,
                                                         log_time_order=True):
                track = self._tracks.get(channel.id)
                if track is not None:
                    yield message.log_time, track, message.data

    def _wait_for_subscribers(self) -> None:
        """``--wait-for-subscribers N``: until every topic played has N subscriptions matched
        on our (the writer's) side, so that nothing volatile goes out unheard; bounded."""
        wanted = self.options.wait_for_subscribers
        if wanted <= 0:
            return
        deadline = time.monotonic() + self.options.wait_for_subscribers_timeout
        with self._cond:
            while not self._stop:
                missing = [t for t, pub in self._outputs.items() if pub.get_subscription_count() < wanted]
                if not missing:
                    return
                if time.monotonic() > deadline:
                    self.get_logger().warning(f"playing although {', '.join(missing)} have fewer than {wanted} "
                                              f"subscribers after {self.options.wait_for_subscribers_timeout:g} s")
                    return
                self._cond.wait(0.01)

    def _read_ahead(self) -> tuple[queue.Queue, threading.Event, threading.Event]:
        """A thread reading one pass into a bounded queue (``None`` at the end), so that
        parsing a chunk does not hold up publishing (rosbag2 reads ahead likewise). The
        second event is set once the queue is full or the pass is read: the clock starts
        then, so that a short bag is read before its first message is due."""
        buffer: queue.Queue = queue.Queue(maxsize=READ_AHEAD)
        cancel, filled = threading.Event(), threading.Event()

        def put(item: Any) -> bool:
            while not cancel.is_set():
                try:
                    buffer.put(item, block=filled.is_set(), timeout=0.1)
                    return True
                except queue.Full:
                    filled.set()
            return False

        def read() -> None:
            try:
                for item in self._messages():
                    if not put(item):
                        return
                put(None)
            except Exception as error:  # noqa: BLE001 - the playback thread reports it
                put(error)
            finally:
                filled.set()

        threading.Thread(target=read, name="rpp_player_reader", daemon=True).start()
        return buffer, cancel, filled

    def _run(self) -> None:
        try:
            if self.options.delay > 0:
                with self._cond:
                    self._cond.wait_for(lambda: self._stop, self.options.delay)
            self._wait_for_subscribers()
            self._next_clock_wall = time.monotonic_ns()
            first_pass = True
            while not self._stop:
                buffer, cancel, filled = self._read_ahead()
                try:
                    while not filled.wait(0.1) and not self._stop:
                        pass
                    head = buffer.get()
                    with self._cond:
                        start = self.start_ns + int(round(self.options.start_offset * 1e9))
                        self._reanchor(self._anchor_bag if first_pass else start)
                    first_pass = False
                    ended = self._play_pass(head, buffer)
                finally:
                    cancel.set()
                if self._stop or not ended or not self.options.loop:
                    break
            self._wait_acked()
        except BagError as error:   # the caller reports it (rpp replay: one error line)
            self.error = error
        except Exception as error:  # noqa: BLE001 - report and end, rather than die silently in a thread
            self.error = error
            self.get_logger().error(f"playback failed: {type(error).__name__}: {error}")
        finally:
            with self._cond:
                self.done.set()
                self._cond.notify_all()

    def _play_pass(self, item: Any, buffer: queue.Queue) -> bool:
        """Play every message of a pass once; True at the end of the bag, False when stopped."""
        while item is not None:
            if isinstance(item, Exception):
                raise item
            log_time, track, data = item
            due = self._wait_due(log_time)
            if due is None:
                return False
            self._outputs[track.output].publish(data)
            if due:
                self.lateness_ns.append(time.monotonic_ns() - due)
            self.published[track.output] += 1
            item = buffer.get()
        with self._cond:       # a step asked at the very end finds nothing
            while self._step_requests:
                self._step_requests -= 1
                self._step_results.append(False)
            self._cond.notify_all()
        return True

    def _wait_due(self, log_time: int) -> int | None:
        """Wait until ``log_time`` is due (publishing /clock meanwhile) or a step asks for it:
        the monotonic time it was due at (0 for a step), None when stopped."""
        period = int(1e9 / self.options.clock_hz) if self._clock_pub is not None else 0
        with self._cond:
            while True:
                if self._stop:
                    return None
                now = time.monotonic_ns()
                if period and now >= self._next_clock_wall:
                    self._publish_clock(self._bag_now(now))
                    self._next_clock_wall = max(self._next_clock_wall + period, now - period)
                if self._paused:
                    if self._step_requests:
                        self._step_requests -= 1
                        self._anchor_bag = max(self._anchor_bag, log_time)
                        self._step_results.append(True)
                        self._cond.notify_all()
                        return 0
                    self._cond.wait((self._next_clock_wall - now) * 1e-9 if period else None)
                    continue
                due_wall = self._anchor_wall + int((log_time - self._anchor_bag) / self._rate)
                remaining = (due_wall - now) * 1e-9
                if remaining <= 0:
                    return max(due_wall, 1)
                if period:
                    remaining = min(remaining, max(0.0, (self._next_clock_wall - now) * 1e-9))
                if remaining > SPIN_BEFORE_DUE_S:
                    self._cond.wait(remaining - SPIN_BEFORE_DUE_S)
                else:
                    self._cond.release()     # spin the last stretch, letting other threads in
                    try:
                        time.sleep(0)
                    finally:
                        self._cond.acquire()

    def lateness_summary(self) -> dict[str, float]:
        """Median, 95th percentile and largest delay [s] between when a message was due
        and when its publish call returned, over the messages played on schedule."""
        values = sorted(self.lateness_ns)
        if not values:
            return {"messages": 0, "median_s": 0.0, "p95_s": 0.0, "max_s": 0.0}
        return {"messages": len(values), "median_s": values[len(values) // 2] * 1e-9,
                "p95_s": values[min(len(values) - 1, int(0.95 * len(values)))] * 1e-9, "max_s": values[-1] * 1e-9}

    def _publish_clock(self, bag_ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        if self._clock_pub is not None:
            self._clock_pub.publish(msg)

    def _wait_acked(self) -> None:
        if self._stop or self.options.wait_for_all_acked <= 0:
            return
        deadline = time.monotonic() + self.options.wait_for_all_acked
        for publisher in self._outputs.values():
            if publisher.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9))):
                self.get_logger().warning(f"{publisher.topic_name}: not every subscriber acknowledged "
                                          f"within {self.options.wait_for_all_acked:g} s")
                return


def _remap(text: str) -> tuple[str, str]:
    old, sep, new = text.partition(":=")
    if not sep or not old or not new:
        raise argparse.ArgumentTypeError(f"remap {text!r} is not OLD:=NEW")
    return old, new


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp replay`` (then call :func:`run` with the namespace)."""
    parser.add_argument("bag", help="the bag: a .mcap file")
    parser.add_argument("-r", "--rate", type=float, default=1.0, help="playback rate (default 1)")
    parser.add_argument("-l", "--loop", action="store_true", help="play again and again")
    parser.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="play only these topics")
    parser.add_argument("--exclude-topics", nargs="+", default=[], metavar="TOPIC", help="do not play these")
    parser.add_argument("-e", "--regex", default="", help="play only the topics matching this regular expression")
    parser.add_argument("-x", "--exclude-regex", default="", help="do not play the topics matching this one")
    parser.add_argument("--remap", "-m", nargs="+", default=[], type=_remap, metavar="OLD:=NEW",
                        help="publish topic OLD as NEW")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="S",
                        help="start S seconds after the bag's first message")
    parser.add_argument("-d", "--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    parser.add_argument("-p", "--start-paused", action="store_true", help="start paused (then ~/resume, ~/play_next)")
    parser.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=0.0, metavar="HZ",
                        help=f"publish /clock from the bag's time at HZ (default {DEFAULT_CLOCK_HZ:g}); "
                        "the recorded /clock is then not played")
    parser.add_argument("--wait-for-all-acked", type=float, default=5.0, metavar="S",
                        help="at the end, wait up to S seconds for reliable subscribers to acknowledge")
    parser.add_argument("--wait-for-subscribers", type=int, default=0, metavar="N",
                        help="start playing once every topic played has N matched subscribers (not in ros2 bag play)")
    parser.add_argument("--wait-for-subscribers-timeout", type=float, default=10.0, metavar="S",
                        help="play anyway after S seconds of --wait-for-subscribers (default 10)")
    parser.add_argument("--node-name", default=NODE_NAME, help=f"the player's node name (default {NODE_NAME})")
    parser.add_argument("--check", action="store_true", help="do not play: compare a fresh controller's commands "
                        "with the recorded ones (rpp_control.regression)")
    parser.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                        help="with --check: change a controller parameter, e.g. rpp_controller.joint_pd.kp=[500,380,250]")
    parser.set_defaults(ros_args=[])
    return parser


def options_from_args(args: argparse.Namespace) -> PlayOptions:
    return PlayOptions(rate=args.rate, loop=args.loop, topics=tuple(args.topics),
                       exclude_topics=tuple(args.exclude_topics), regex=args.regex, exclude_regex=args.exclude_regex,
                       remap=dict(args.remap), start_offset=args.start_offset, delay=args.delay,
                       start_paused=args.start_paused, clock_hz=args.clock, wait_for_all_acked=args.wait_for_all_acked,
                       wait_for_subscribers=args.wait_for_subscribers,
                       wait_for_subscribers_timeout=args.wait_for_subscribers_timeout)


def run(args: argparse.Namespace) -> int:
    """``rpp replay`` on parsed arguments (``args.ros_args``: the ROS arguments, for rclpy):
    play until the end, ``~/stop``, SIGINT or SIGTERM. 0 when played, 1 for a bag that cannot
    be played (one ``error:`` line) or a failed playback, 2 for bad options."""
    if args.check:
        from rpp_control.regression import run_check   # the controller lives above this package

        return run_check(args)
    if args.set:
        print("error: --set goes with --check", file=sys.stderr)
        return 2
    try:
        options = options_from_args(args)
    except (ValueError, re.error) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    configure_middleware()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    main_thread = threading.current_thread() is threading.main_thread()
    context = rclpy.context.Context()
    rclpy.init(args=["rpp_replay", *args.ros_args], context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    # A flag, not a threading.Event: a second signal landing in the first one's Event.set()
    # would take the lock that set() holds, and deadlock.
    stop = StopRequest() if main_thread else None
    try:
        player = PlayerNode(args.bag, options, node_name=args.node_name, context=context)
    except (BagError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        context.try_shutdown()
        if stop is not None:
            stop.restore()
        return 1
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(player)
    try:
        player.start()
        while not player.done.is_set():
            if stop is not None and stop.requested:
                player.stop()
            executor.spin_once(timeout_sec=0.02)
        late = player.lateness_summary()
        player.get_logger().info("published " + ", ".join(f"{t}: {n}" for t, n in player.published.items())
                                 + f"; late by median {late['median_s'] * 1e3:.3f} ms, 95 % "
                                 f"{late['p95_s'] * 1e3:.3f} ms, max {late['max_s'] * 1e3:.3f} ms")
    except ExternalShutdownException:
        player.stop()
    finally:
        player.stop()
        player.join(timeout=5.0)
        executor.shutdown()
        player.destroy_node()
        context.try_shutdown()
        if stop is not None:
            stop.restore()
    if isinstance(player.error, BagError):
        print(f"error: {player.error}", file=sys.stderr)
    return 1 if player.error is not None else 0


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(our arguments, the ``--ros-args ... [--]`` sections for rclpy). Done by hand: rclpy's
    ``remove_ros_args`` would also take ``OLD:=NEW`` (old remap syntax) away from ``--remap``."""
    ours: list[str] = []
    ros: list[str] = []
    inside = False
    for arg in argv:
        if arg == "--ros-args":
            inside = True
            ros.append(arg)
        elif inside and arg == "--":
            inside = False
        elif inside:
            ros.append(arg)
        else:
            ours.append(arg)
    return ours, ros


class ReplayArgumentParser(argparse.ArgumentParser):
    """The parser of ``rpp replay`` and ``rpp_replay``: it sets the ``--ros-args`` sections
    aside (:func:`split_ros_args`) as ``ros_args`` and parses the rest, so that ROS
    arguments may follow the options (``BAG --rate 2 --ros-args -p rate:=3.0``), which
    argparse alone would call unrecognized."""

    def parse_known_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                         namespace: argparse.Namespace | None = None) -> tuple[argparse.Namespace, list[str]]:
        ours, ros_args = split_ros_args(sys.argv[1:] if args is None else list(args))
        parsed, extras = super().parse_known_args(ours, namespace)
        parsed.ros_args = ros_args
        return parsed, extras


def main(argv: list[str] | None = None) -> int:
    """``rpp replay BAG [options] [--ros-args ...]`` (also ``ros2 run rpp_control rpp_replay``)."""
    parser = add_arguments(ReplayArgumentParser(prog="rpp replay", description=DESCRIPTION))
    return run(parser.parse_args(sys.argv[1:] if argv is None else list(argv)))


if __name__ == "__main__":
    sys.exit(main())
