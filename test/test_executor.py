"""StreamExecutor (the fast lane rpp_sim and rpp_controller spin on) and SimTimeThrottle:
every message delivered in order, services, clients and timers still served, the lane
following subscriptions created and destroyed while spinning."""

from __future__ import annotations

import time

import pytest
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from rpp_msgs_py import convert, topics
from rpp_msgs_py.executor import StreamExecutor


def _stamped(k: int) -> JointState:
    return convert.joint_state(("theta1", "d2", "d3"), k * 1e-3, effort=[float(k), 0.0, 0.0])


def _spin(executor: StreamExecutor, until, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not until():
        executor.spin_once(timeout_sec=0.05)
        assert time.monotonic() < deadline, "timed out"


def test_every_message_in_order_while_services_clients_and_timers_are_served(ros_context):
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
    executor = StreamExecutor(context=context, service_period=0.005)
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


def test_lane_follows_subscriptions_created_and_destroyed_while_spinning(ros_context):
    context, _ = ros_context
    node = Node("lane_dynamic", context=context)
    pub = topics.stream_publisher(node, JointState, "/lane/dynamic")
    executor = StreamExecutor(context=context)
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


def test_service_period_must_be_positive(ros_context):
    context, _ = ros_context
    with pytest.raises(ValueError, match="service_period must be > 0 s"):
        StreamExecutor(context=context, service_period=0.0)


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
