"""An executor with a fast lane for topic data, for nodes on a 1 kHz loop.

rclpy's :class:`~rclpy.executors.SingleThreadedExecutor` rebuilds its wait set from
every entity of every node (subscriptions, the parameter services, timers, QoS event
waitables, guard conditions) and wraps each callback in a Task, on every turn: about
100 us of Python per message here, paid twice per lockstep step on the critical path.
:class:`StreamExecutor` takes subscription messages from a wait set that holds only
the nodes' subscriptions and calls their callbacks directly, in this thread; services,
timers, clients and waitables get a standard turn at least every ``service_period``
seconds while messages flow (a turn that leaves the lane's subscriptions out, so a
pending service request is not queued behind stream messages), and the executor falls
back to standard turns when they stop. Callbacks run one at a time in the spinning thread, exactly as on a
SingleThreadedExecutor; only the delay of non-subscription work changes while a stream
flows (at most ``service_period`` plus one callback).

With ``busy_wait`` > 0 the lane first polls its subscriptions for that long before it
sleeps in the wait set. In a lockstep loop the answer usually comes within a few hundred
microseconds; a thread that slept for it must be woken by the middleware's receive
thread, and that wake-up costs tens of microseconds (more on virtual machines, whose idle
CPUs halt). Polling trades CPU time for that latency.
"""

from __future__ import annotations

import inspect
import os
import time
from contextlib import ExitStack
from typing import Any

from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.subscription import Subscription

from .params import ParamSpec

#: The most messages taken from one subscription in one turn (then the others get a go).
MAX_TAKES_PER_TURN = 100
#: The nodes' default ``busy_wait``: longer than a lockstep round trip here (0.3-0.6 ms).
DEFAULT_BUSY_WAIT_S = 0.001


def busy_wait_spec(waits_for: str) -> ParamSpec:
    """The read-only ``busy_wait`` parameter of a node spun on a StreamExecutor."""
    return ParamSpec("busy_wait", "float", DEFAULT_BUSY_WAIT_S,
                     f"how long [s] the executor polls for {waits_for} before sleeping (0: sleep at once); "
                     "costs CPU, saves the wake-up latency", read_only=True, minimum=0.0, maximum=0.004)


def _fast_lane_eligible(sub: Subscription) -> bool:
    """Plain-function callbacks: the ones the lane can call as the standard executor
    would (coroutine callbacks stay with the standard turns)."""
    return not inspect.iscoroutinefunction(sub.callback)


def _available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:   # not Linux
        return os.cpu_count() or 1


class StreamExecutor(SingleThreadedExecutor):
    """A SingleThreadedExecutor whose subscriptions are served by a lean wait-and-take
    loop while messages keep coming; everything else gets a standard turn at least every
    ``service_period`` s then. When no message came for two periods it spins exactly as
    a SingleThreadedExecutor (timers on time, any message switching the lane back on).

    ``busy_wait`` [s]: while the lane is active, how long to poll for the next message
    before sleeping (0: sleep at once). The poll holds the GIL, so other Python threads
    of the process wait for it to end (at most ``busy_wait``). It is ignored with fewer
    than two CPUs available to the process, where polling would only keep the peer from
    running.
    """

    def __init__(self, *, context: Any = None, service_period: float = 0.005, busy_wait: float = 0.0) -> None:
        super().__init__(context=context)
        if not service_period > 0:
            raise ValueError(f"service_period must be > 0 s, got {service_period!r}")
        if not 0 <= busy_wait < service_period:
            raise ValueError(f"busy_wait must be >= 0 s and below service_period ({service_period} s), "
                             f"got {busy_wait!r}")
        self.service_period = float(service_period)
        self.busy_wait = float(busy_wait) if _available_cpus() >= 2 else 0.0
        self._next_standard_turn = 0.0
        self._lane_active_until = 0.0
        self._lane_key: tuple[int, ...] = ()
        self._lane: list[Subscription] = []
        self._standard_turn_of_lane = False
        self._wait_set: Any = None

    def _lane_subscriptions(self) -> list[Subscription]:
        """The eligible subscriptions of the executor's nodes; the wait set is rebuilt
        only when they change (a node subscribed or unsubscribed)."""
        subs = [s for node in self.get_nodes() for s in node.subscriptions]
        key = tuple(id(s) for s in subs)
        if key != self._lane_key:
            self._lane_key = key
            self._lane = [s for s in subs if _fast_lane_eligible(s)]
            self._wait_set = (_rclpy.WaitSet(len(self._lane), 0, 0, 0, 0, 0, self._context.handle)
                              if self._lane else None)
        return self._lane

    def _mark_lane_active(self) -> None:
        self._lane_active_until = time.monotonic() + 2 * self.service_period

    def can_execute(self, entity: Any) -> bool:
        """In the standard turn the lane gives, its own subscriptions are left out: the
        lane serves them, and the turn goes to the services, timers and clients waiting."""
        if self._standard_turn_of_lane and entity in self._lane:
            return False
        return super().can_execute(entity)

    def _take_subscription(self, sub: Subscription) -> Any:
        """A standard turn taking a lane subscription's message: the stream is flowing."""
        if sub in self._lane:
            self._mark_lane_active()
        return super()._take_subscription(sub)

    def spin_once(self, timeout_sec: float | None = None) -> None:
        """One turn. While the lane is active: poll (``busy_wait``), then wait (at most
        ``timeout_sec``, and until the next standard turn is due) for subscription
        messages, handle them, then give the standard turn if due. Idle: one standard turn.

        The due standard turn goes right after the callbacks, when the node has just
        published and its peers are busy answering: in a lockstep loop that is slack
        time, so services and timers cost the loop nearly nothing.
        """
        lane = self._lane_subscriptions()
        now = time.monotonic()
        if not lane or now > self._lane_active_until:
            super().spin_once(timeout_sec)
            self._next_standard_turn = time.monotonic() + self.service_period
            return
        wait_s = max(0.0, self._next_standard_turn - now)
        if timeout_sec is not None and timeout_sec >= 0:
            wait_s = min(wait_s, timeout_sec)
        deadline = now + wait_s
        took = self.busy_wait > 0 and self._poll(lane, min(self.busy_wait, wait_s))
        if not took:
            live = self._wait(lane, max(0.0, deadline - time.monotonic()))
            if self._is_shutdown:
                return
            if not self._context.ok():
                raise ExternalShutdownException()
            took = any([self._take_all(sub) for sub in live])   # a list: every subscription is served
        if took:
            self._mark_lane_active()
        now = time.monotonic()
        if now >= self._next_standard_turn:
            self._next_standard_turn = now + self.service_period
            self._standard_turn_of_lane = True
            try:
                super().spin_once(timeout_sec=0)
            finally:
                self._standard_turn_of_lane = False

    def _poll(self, lane: list[Subscription], duration_s: float) -> bool:
        """Take from the lane's subscriptions until one yields messages (handled) or
        ``duration_s`` passes; whether any came."""
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            if not self._context.ok():
                raise ExternalShutdownException()
            if any([self._take_all(sub) for sub in lane]):
                return True
        return False

    def _wait(self, lane: list[Subscription], wait_s: float) -> list[Subscription]:
        """Wait at most wait_s for data on the lane; the subscriptions still alive (a
        failed take is cheaper than asking the wait set which ones are ready)."""
        wait_set = self._wait_set
        with ExitStack() as handles:
            live = []
            for sub in lane:
                try:
                    handles.enter_context(sub.handle)
                except InvalidHandle:   # destroyed since the lane was built: skip it
                    self._lane_key = ()
                    continue
                live.append(sub)
            handles.enter_context(self._context.handle)
            wait_set.clear_entities()
            for sub in live:
                wait_set.add_subscription(sub.handle)
            wait_set.wait(max(0, int(wait_s * 1e9)))
        return live

    def _take_all(self, sub: Subscription) -> bool:
        """Call the callback for each message queued on sub (up to MAX_TAKES_PER_TURN);
        whether there was any."""
        for taken_count in range(MAX_TAKES_PER_TURN):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:   # destroyed by an earlier callback of this turn
                self._lane_key = ()
                return taken_count > 0
            if taken is None:
                return taken_count > 0
            try:
                if sub._callback_type is Subscription.CallbackType.MessageOnly:
                    sub.callback(taken[0])
                else:                    # (msg, message info), as the standard executor passes them
                    sub.callback(*taken)
            except Exception:
                # SIGINT shuts the context down asynchronously: a callback publishing at that
                # moment fails. That is the shutdown, not an error of the callback.
                if not self._context.ok():
                    raise ExternalShutdownException() from None
                raise
        return True


def spin_until_shutdown(node: Node, executor: SingleThreadedExecutor | None = None) -> None:
    """A node's main loop: spin it (on ``executor``, default rclpy's global one) until
    SIGINT or an external shutdown, then destroy it and shut rclpy down."""
    import rclpy

    try:
        rclpy.spin(node, executor=executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
