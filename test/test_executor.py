"""StreamExecutor (the fast lane rpp_sim and rpp_controller spin on) and SimTimeThrottle:
every message delivered in order, services, clients and timers still served, the lane
following subscriptions created and destroyed while spinning, with and without polling
(``busy_wait``), and the poll's back-off (budget 0 while polls find nothing, back when
messages flow), checked by counting polls and turns, not by timing them."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from typing import Callable

import pytest
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from rpp_msgs_py import convert, executor as executor_module, topics
from rpp_msgs_py.dds import localhost_env
from rpp_msgs_py.executor import (
    BACKOFF_BELOW,
    DEFAULT_BUSY_WAIT_S,
    POLL_SCORE_WEIGHT,
    PROBE_EVERY_MIN,
    RESUME_AFTER_PROBES,
    RESUME_SCORE,
    StreamExecutor,
)

BUSY_WAITS = (0.0, DEFAULT_BUSY_WAIT_S)


def _stamped(k: int) -> JointState:
    return convert.joint_state(("theta1", "d2", "d3"), k * 1e-3, effort=[float(k), 0.0, 0.0])


def _spin(executor: StreamExecutor, until, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not until():
        executor.spin_once(timeout_sec=0.05)
        assert time.monotonic() < deadline, "timed out"


@pytest.mark.parametrize("busy_wait", BUSY_WAITS)
def test_every_message_in_order_while_services_clients_and_timers_are_served(ros_context, busy_wait):
    context, _ = ros_context
    talker, listener = Node("lane_talker", context=context), Node("lane_listener", context=context)
    received: list[int] = []
    ticks: list[float] = []
    topics.stream_subscription(listener, JointState, "/lane/data",
                               lambda m: received.append(int(m.effort[0])))
    listener.create_timer(0.01, lambda: ticks.append(time.monotonic()))
    listener.create_service(Trigger, "~/ping", lambda req, res: Trigger.Response(success=True, message="pong"))
    pub = topics.stream_publisher(talker, JointState, "/lane/data")
    client = talker.create_client(Trigger, "/lane_listener/ping")
    executor = StreamExecutor(context=context, service_period=0.005, busy_wait=busy_wait)
    executor.add_node(talker)
    executor.add_node(listener)
    try:
        _spin(executor, lambda: pub.get_subscription_count() == 1 and client.service_is_ready())
        for k in range(500):
            pub.publish(_stamped(k))
        future = client.call_async(Trigger.Request())
        started = time.monotonic()
        _spin(executor, lambda: len(received) == 500 and future.done())
        assert received == list(range(500))
        assert future.result().success and future.result().message == "pong"
        _spin(executor, lambda: time.monotonic() - started > 0.3)
        # A 10 ms timer over >= 0.3 s: at least 15 ticks even with turns at most 10 ms late.
        assert len(ticks) >= 15
    finally:
        executor.shutdown(timeout_sec=0)
        talker.destroy_node()
        listener.destroy_node()


@pytest.mark.parametrize("busy_wait", BUSY_WAITS)
def test_lane_follows_subscriptions_created_and_destroyed_while_spinning(ros_context, busy_wait):
    context, _ = ros_context
    node = Node("lane_dynamic", context=context)
    pub = topics.stream_publisher(node, JointState, "/lane/dynamic")
    executor = StreamExecutor(context=context, busy_wait=busy_wait)
    executor.add_node(node)
    first: list[int] = []
    second: list[int] = []
    try:
        executor.spin_once(timeout_sec=0.01)           # lane built with no subscription
        sub = topics.stream_subscription(node, JointState, "/lane/dynamic", lambda m: first.append(int(m.effort[0])))
        _spin(executor, lambda: pub.get_subscription_count() == 1)
        pub.publish(_stamped(1))
        _spin(executor, lambda: first == [1])
        node.destroy_subscription(sub)
        topics.stream_subscription(node, JointState, "/lane/dynamic", lambda m: second.append(int(m.effort[0])))
        _spin(executor, lambda: pub.get_subscription_count() == 1)
        pub.publish(_stamped(2))
        _spin(executor, lambda: second == [2])
        assert first == [1]                              # the destroyed one got nothing more
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()


ROUND_TRIPS = 200


class _Phases(StreamExecutor):
    """Counts the turns that sleep in the wait set, and says in which phase of a turn a
    callback runs: ``poll`` (taken while polling), ``wait`` (after sleeping in the wait
    set) or ``standard`` (a standard turn)."""

    waits = 0
    waits_after_a_hit = 0
    phase = "standard"
    _hit = False

    def spin_once(self, timeout_sec=None):
        self.phase, self._hit = "standard", False
        super().spin_once(timeout_sec)
        self.phase = "standard"

    def _poll(self, lane, duration_s):
        self.phase = "poll"
        took, stalled = super()._poll(lane, duration_s)
        self._hit, self.phase = took, "standard"
        return took, stalled

    def _wait(self, lane, wait_s):
        self.waits += 1
        self.waits_after_a_hit += self._hit
        live = super()._wait(lane, wait_s)
        self.phase = "wait"
        return live


#: Answers every /lane/ping with the same message on /lane/pong 0.3 ms later (a peer
#: computing), in its own process.
ECHO = """
import time
import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from rpp_msgs_py import topics
rclpy.init()
node = rclpy.create_node("lane_echo")
pub = topics.stream_publisher(node, JointState, "/lane/pong")

def answer(data):
    time.sleep(3e-4)
    pub.publish(data)

topics.stream_subscription(node, JointState, "/lane/ping", answer, raw=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
"""


@pytest.mark.parametrize("busy_wait", BUSY_WAITS)
def test_busy_wait_takes_the_answer_of_another_process_without_sleeping(ros_context, busy_wait):
    """A lockstep ping-pong with a peer process. Counted, not timed (how many answers come
    within the poll depends on the machine's load, and a loaded machine backs the poll
    off): every answer a poll took is a poll hit and saved its turn the sleep; without
    busy_wait nothing polls and every answer the lane takes is taken after a sleep."""
    context, domain_id = ros_context
    node = Node("lane_pinger", context=context)
    pub = topics.stream_publisher(node, JointState, "/lane/ping")
    answers: list[int] = []
    phases: list[str] = []
    executor = _Phases(context=context, busy_wait=busy_wait)

    def on_pong(msg: JointState) -> None:
        answers.append(int(msg.effort[0]))
        phases.append(executor.phase)
        if len(answers) < ROUND_TRIPS:
            pub.publish(_stamped(len(answers)))

    topics.stream_subscription(node, JointState, "/lane/pong", on_pong)
    echo = subprocess.Popen([sys.executable, "-c", ECHO], env=localhost_env(domain_id))
    executor.add_node(node)
    try:
        _spin(executor, lambda: pub.get_subscription_count() == 1 and len(list(node.subscriptions)) == 1
              and node.count_publishers("/lane/pong") == 1, timeout=30.0)
        time.sleep(0.2)                                     # let both sides of the match settle
        executor.waits = executor.waits_after_a_hit = 0
        pub.publish(_stamped(0))
        _spin(executor, lambda: len(answers) == ROUND_TRIPS)
        assert answers == list(range(ROUND_TRIPS))
        stats = executor.poll_stats
        assert phases.count("poll") == stats.hits           # one answer outstanding: one per hit
        assert executor.waits_after_a_hit == 0              # a hit saves the turn its sleep
        assert executor.waits >= phases.count("wait")
        if busy_wait:
            assert stats.polls == stats.hits + stats.misses + stats.cut_short
        else:
            assert stats.polls == 0 and phases.count("poll") == 0
            assert phases.count("wait") + phases.count("standard") == ROUND_TRIPS
    finally:
        echo.send_signal(signal.SIGINT)
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:   # the peer is not what is tested here
            echo.kill()
            echo.wait()
        executor.shutdown(timeout_sec=0)
        node.destroy_node()


def _endless_stream(node: Node, topic: str) -> tuple[list[int], Callable[[], None]]:
    """A stream that never runs dry once started: each callback publishes the next
    message (delivered within the publish: the nodes share the context's participant).
    Returns the count of messages taken and the function that starts it."""
    count = [0]
    pub = topics.stream_publisher(node, JointState, topic)

    def again(msg: JointState) -> None:
        count[0] += 1
        pub.publish(msg)

    topics.stream_subscription(node, JointState, topic, again)
    return count, lambda: pub.publish(_stamped(0))


def _bad_polls_to_back_off() -> int:
    """Bad polls in a row that take poll_score from 1 below BACKOFF_BELOW."""
    n, score = 0, 1.0
    while score >= BACKOFF_BELOW:
        score *= 1 - POLL_SCORE_WEIGHT
        n += 1
    return n


@pytest.fixture
def only_what_polls_find(monkeypatch):
    """Polls scored by what they find alone: the stall threshold out of reach, so that the
    machine's load (a poll descheduled is a bad one) cannot decide the counts a test checks."""
    monkeypatch.setattr(executor_module, "STALL_S", float("inf"))


def test_time_off_the_cpu_is_a_stall():
    """What makes a poll bad although it found a message: its thread was off the CPU for
    STALL_S (a sleep here; a competing thread in a poll). Time computing is not (a
    garbage collection in a take), which only an unloaded machine could show."""
    start, cpu_start = time.monotonic(), time.thread_time()
    time.sleep(2 * executor_module.STALL_S)
    assert executor_module._descheduled(start, cpu_start)


def test_a_stream_of_messages_keeps_the_full_poll_budget(ros_context, only_what_polls_find):
    """Every poll finds a message at once (the next one is queued by the callback of the
    last): every poll a hit, no turn sleeps, the budget stays the configured one."""
    context, _ = ros_context
    node = Node("lane_stream", context=context)
    count, start = _endless_stream(node, "/lane/stream")
    executor = _Phases(context=context, service_period=1.0, busy_wait=DEFAULT_BUSY_WAIT_S)
    executor.add_node(node)
    try:
        _spin(executor, lambda: node.count_subscribers("/lane/stream") == 1)
        start()
        _spin(executor, lambda: count[0] > 0)                # a standard turn switches the lane on
        executor.waits, before = 0, executor.poll_stats.polls
        for _ in range(50):
            executor.spin_once(timeout_sec=0.1)
        stats = executor.poll_stats
        assert stats.polls - before == 50 and stats.hits == stats.polls
        assert stats.misses == 0 and stats.backoffs == 0 and stats.skipped == 0
        assert executor.waits == 0
        assert executor.poll_budget == DEFAULT_BUSY_WAIT_S and executor.poll_score > BACKOFF_BELOW
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()


def test_polls_that_find_nothing_back_off_and_messages_bring_the_poll_back(ros_context, only_what_polls_find):
    """A lane whose polls never find a message (the stream stopped, the lane still active):
    after the bad polls that take poll_score below BACKOFF_BELOW the budget is 0 (the lane
    sleeps at once), a probe every probe_every turns, doubling after a bad probe. Then a
    stream: RESUME_AFTER_PROBES good probes and the full budget is back."""
    context, _ = ros_context
    node = Node("lane_backoff", context=context)
    received: list[int] = []
    topics.stream_subscription(node, JointState, "/lane/quiet", lambda m: received.append(int(m.effort[0])))
    pub = topics.stream_publisher(node, JointState, "/lane/quiet")
    count, start = _endless_stream(node, "/lane/flowing")     # in the lane from the start, flowing later
    # service_period 1 s: the lane stays active 2 s after a message, and no standard turn
    # falls due meanwhile to cut a poll short.
    executor = _Phases(context=context, service_period=1.0, busy_wait=DEFAULT_BUSY_WAIT_S)
    executor.add_node(node)
    try:
        _spin(executor, lambda: pub.get_subscription_count() == 1 and node.count_subscribers("/lane/flowing") == 1)
        pub.publish(_stamped(1))
        _spin(executor, lambda: received == [1])             # the lane is active
        stats = executor.poll_stats
        n = _bad_polls_to_back_off()
        for k in range(n):
            assert executor.poll_budget == DEFAULT_BUSY_WAIT_S, f"backed off after {k} of {n} bad polls"
            executor.spin_once(timeout_sec=0.005)           # a whole budget polled in vain, then a sleep
        assert (stats.polls, stats.hits, stats.misses) == (n, 0, n)
        assert executor.poll_budget == 0.0 and stats.backoffs == 1 and executor.poll_score < BACKOFF_BELOW
        assert executor.probe_every == PROBE_EVERY_MIN
        for _ in range(PROBE_EVERY_MIN):                    # skipped turns, then a probe: in vain too
            executor.spin_once(timeout_sec=0.005)
        assert stats.polls == n + 1 and stats.probes == 1 and stats.skipped == PROBE_EVERY_MIN - 1
        assert executor.probe_every == 2 * PROBE_EVERY_MIN and executor.poll_budget == 0.0

        start()
        turns = 0
        while executor.poll_budget == 0.0:
            executor.spin_once(timeout_sec=0.1)
            turns += 1
            assert turns <= RESUME_AFTER_PROBES * 2 * PROBE_EVERY_MIN + 1, f"no resume: {stats}"
        assert count[0] > 0 and stats.resumes == 1 and stats.probes == 1 + RESUME_AFTER_PROBES
        assert executor.poll_budget == DEFAULT_BUSY_WAIT_S and executor.poll_score == RESUME_SCORE
        executor.spin_once(timeout_sec=0.1)
        assert stats.polls == n + 1 + RESUME_AFTER_PROBES + 1 and executor.poll_score > RESUME_SCORE
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()


class _CountingStandardTakes(StreamExecutor):
    """Counts the subscription messages a standard turn (not the lane) takes."""

    standard_takes = 0

    def _take_subscription(self, sub):
        self.standard_takes += 1
        return super()._take_subscription(sub)


def test_standard_turns_leave_a_flowing_stream_to_the_lane_and_serve_the_service(ros_context):
    """Three streams that never run dry (each callback publishes the next message): the
    standard turns go to the service, none to the streams' messages, which stay the lane's."""
    context, _ = ros_context
    node = Node("lane_flood", context=context)
    counts = [0, 0, 0]
    for i in range(3):
        pub = topics.stream_publisher(node, JointState, f"/lane/flood_{i}")

        def again(msg: JointState, i: int = i, pub=pub) -> None:
            counts[i] += 1
            pub.publish(msg)

        topics.stream_subscription(node, JointState, f"/lane/flood_{i}", again)
    node.create_service(Trigger, "~/ping", lambda req, res: Trigger.Response(success=True, message="pong"))
    client = node.create_client(Trigger, "/lane_flood/ping")
    executor = _CountingStandardTakes(context=context)
    executor.add_node(node)
    try:
        _spin(executor, lambda: client.service_is_ready() and node.count_subscribers("/lane/flood_2") == 1)
        for sub in list(node.subscriptions):                    # start each stream
            sub.callback(_stamped(0))
        _spin(executor, lambda: min(counts) > 1000)             # the lane is flowing
        executor.standard_takes = 0
        future = client.call_async(Trigger.Request())
        _spin(executor, future.done)
        assert future.result().message == "pong"
        assert executor.standard_takes == 0
        assert min(counts) > 1000
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()


def test_service_period_and_busy_wait_are_checked(ros_context, monkeypatch):
    context, _ = ros_context
    with pytest.raises(ValueError, match="service_period must be > 0 s"):
        StreamExecutor(context=context, service_period=0.0)
    for bad in (-1e-3, 0.005):
        with pytest.raises(ValueError, match="busy_wait must be >= 0 s and below service_period"):
            StreamExecutor(context=context, service_period=0.005, busy_wait=bad)
    monkeypatch.setattr(executor_module, "_available_cpus", lambda: 1)   # polling would starve the peer
    single = StreamExecutor(context=context, busy_wait=DEFAULT_BUSY_WAIT_S)
    assert single.busy_wait == 0.0 and single.poll_budget == 0.0


def test_sim_time_throttle_lets_one_message_per_period_through():
    stamps = [k * 1_000_000 for k in range(1000)]          # 1 s of 1 ms steps
    hundred = topics.SimTimeThrottle(100.0)
    passed = [s for s in stamps if hundred.due(s)]
    assert len(passed) == 100 and passed[:2] == [0, 10_000_000]
    assert hundred.due(0)                                  # time went back (a reset): out at once
    every = topics.SimTimeThrottle(0.0)
    assert all(every.due(s) for s in stamps)
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="publish rate"):
            topics.SimTimeThrottle(bad)
