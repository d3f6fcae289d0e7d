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
CPUs halt). Polling trades CPU time for that latency. The poll yields the CPU after each
empty iteration (``sched_yield``): a thread waiting for this CPU, the middleware's receive
thread bringing the answer or a recorder's, runs at once rather than after the poll or
when the scheduler preempts the poller (measured here, that alone makes the lockstep
loop with the recorder ~8 % faster and without it ~5 %).

Polling pays only while the CPU has room for it. With more runnable threads than CPUs
(another process computing on a 2-core machine) a poller takes the core its peer needs,
and the loop runs slower than with no polling at all. The lane therefore watches its own
polls (:class:`PollStats`): a poll is *good* when it took a message and its thread was not
descheduled meanwhile, in the poll or the callbacks of what it took (their wall time
exceeds the thread's CPU time by less than :data:`STALL_S`: a garbage collection is not
contention); it is *bad* when its budget ran out with nothing taken (the answer was not
coming soon) or when the thread was descheduled (the CPU is contended). An exponentially weighted fraction of good
polls (``poll_score``) below :data:`BACKOFF_BELOW` sets the poll budget to 0: the lane sleeps
at once, as with ``busy_wait=0``. Backed off, it runs a probe poll with the full budget every
``probe_every`` turns, and polls again after :data:`RESUME_AFTER_PROBES` good probes in a
row. A bad probe doubles the probe interval (up to :data:`PROBE_EVERY_MAX` turns), and so does
a relapse, a back-off within :data:`RELAPSE_POLLS` polls of resuming (the probes looked fine
only because the lane was not polling): under lasting load the lane polls a few per cent of
the time at most, and within seconds of the load going away it polls again.
"""

from __future__ import annotations

import inspect
import os
import time
from contextlib import ExitStack
from dataclasses import dataclass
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
#: A poll (with the callbacks of what it took) whose wall time exceeds the polling thread's
#: CPU time by this much [s] or more: the thread was descheduled, another thread wanted its
#: CPU (the callbacks of rpp_sim and rpp_controller compute and publish; they do not block).
STALL_S = 2e-4
#: Weight of the latest poll in ``poll_score``, the moving fraction of good polls.
POLL_SCORE_WEIGHT = 1 / 8
#: ``poll_score`` below which the lane stops polling (from 1, six bad polls in a row).
BACKOFF_BELOW = 0.5
#: ``poll_score`` the lane resumes polling with (four bad polls in a row back it off again).
RESUME_SCORE = 0.75
#: Good probe polls in a row after which a backed-off lane polls again.
RESUME_AFTER_PROBES = 3
#: Lane turns between two probe polls of a backed-off lane: at first, and at most.
PROBE_EVERY_MIN = 8
PROBE_EVERY_MAX = 1024
#: A back-off within this many polls of resuming is a relapse: the probe interval doubles.
RELAPSE_POLLS = 1000
#: Called after each empty poll iteration: sched_yield(2), which returns at once when no
#: other thread waits for this CPU (and releases the GIL meanwhile).
_yield_cpu = getattr(os, "sched_yield", lambda: None)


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


@dataclass
class PollStats:
    """What the lane's polls found, counted since the executor was made (assign a new one to start over).

    polls: polls run (probes included), ``hits + misses + cut_short``; hits: those that
    took a message; misses: those whose whole budget ran out with nothing taken;
    cut_short: those with nothing taken that a standard turn falling due ended early
    (neither good nor bad unless stalled); stalls: those during which the thread was
    descheduled (any of the three); probes: polls of a backed-off lane; skipped: lane
    turns that slept at once because the budget was 0; backoffs, resumes: switches of
    the budget to 0 and back.
    """

    polls: int = 0
    hits: int = 0
    misses: int = 0
    stalls: int = 0
    cut_short: int = 0
    probes: int = 0
    skipped: int = 0
    backoffs: int = 0
    resumes: int = 0


class StreamExecutor(SingleThreadedExecutor):
    """A SingleThreadedExecutor whose subscriptions are served by a lean wait-and-take
    loop while messages keep coming; everything else gets a standard turn at least every
    ``service_period`` s then. When no message came for two periods it spins exactly as
    a SingleThreadedExecutor (timers on time, any message switching the lane back on).

    ``busy_wait`` [s]: while the lane is active, how long to poll for the next message
    before sleeping (0: sleep at once). The poll holds the GIL except when it yields the
    CPU between iterations (other Python threads of the process may run then). It is
    ignored with fewer than two CPUs available to the process, where polling would only
    keep the peer from running. The budget a poll gets, ``poll_budget``, is ``busy_wait``
    or 0: it backs off to 0 while polls fail or are descheduled (see the module
    docstring); ``poll_stats`` and ``poll_score`` show why.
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
        self.poll_budget = self.busy_wait
        self.poll_score = 1.0
        self.poll_stats = PollStats()
        self.probe_every = PROBE_EVERY_MIN
        self._turns_to_probe = PROBE_EVERY_MIN
        self._good_probes = 0
        self._polls_since_resume = RELAPSE_POLLS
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
        took = False
        if self.busy_wait > 0 and wait_s > 0:
            took = self._poll_or_probe(lane, wait_s)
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

    def _poll_or_probe(self, lane: list[Subscription], wait_s: float) -> bool:
        """Poll with the current budget (a probe with ``busy_wait`` every ``probe_every``
        turns when backed off), score the poll, adapt the budget; whether a message came."""
        stats = self.poll_stats
        probe = self.poll_budget == 0
        if probe:
            self._turns_to_probe -= 1
            if self._turns_to_probe > 0:
                stats.skipped += 1
                return False
            self._turns_to_probe = self.probe_every
            stats.probes += 1
        budget = self.busy_wait
        duration_s = min(budget, wait_s)
        took, stalled = self._poll(lane, duration_s)
        stats.polls += 1
        stats.stalls += stalled
        if took:
            stats.hits += 1
        elif duration_s < budget:       # ended by the standard turn falling due, not by the budget
            stats.cut_short += 1
            if not stalled:
                return False            # says nothing
        else:
            stats.misses += 1
        good = took and not stalled
        if probe:
            self._score_probe(good)
        else:
            self._score_poll(good)
        return took

    def _score_poll(self, good: bool) -> None:
        """A poll with the budget: update ``poll_score``, back off below BACKOFF_BELOW."""
        self.poll_score += POLL_SCORE_WEIGHT * (float(good) - self.poll_score)
        self._polls_since_resume += 1
        if self.poll_score < BACKOFF_BELOW:
            relapse = self._polls_since_resume < RELAPSE_POLLS
            self.probe_every = min(2 * self.probe_every, PROBE_EVERY_MAX) if relapse else PROBE_EVERY_MIN
            self._turns_to_probe = self.probe_every
            self._good_probes = 0
            self.poll_budget = 0.0
            self.poll_stats.backoffs += 1

    def _score_probe(self, good: bool) -> None:
        """A probe of a backed-off lane: resume after RESUME_AFTER_PROBES good ones in a
        row; a bad one doubles the probe interval."""
        if not good:
            self._good_probes = 0
            self.probe_every = min(2 * self.probe_every, PROBE_EVERY_MAX)
            self._turns_to_probe = self.probe_every
            return
        self._good_probes += 1
        if self._good_probes >= RESUME_AFTER_PROBES:
            self.poll_budget = self.busy_wait
            self.poll_score = RESUME_SCORE
            self._polls_since_resume = 0
            self.poll_stats.resumes += 1

    def _poll(self, lane: list[Subscription], duration_s: float) -> tuple[bool, bool]:
        """Take from the lane's subscriptions until one yields messages (handled) or
        ``duration_s`` passes; (whether any came, whether the thread was descheduled for
        STALL_S or more in the poll and the callbacks of what it took). The thread's CPU
        time (a system call, ~2 us here) is read at the start, when the answer is not due
        yet anyway, and at the end, after the callbacks have answered (so never between
        a message and its callback), only if the poll lasted STALL_S."""
        start = time.monotonic()
        cpu_start = time.thread_time()
        deadline = start + duration_s
        while True:
            if not self._context.ok():
                raise ExternalShutdownException()
            for i, sub in enumerate(lane):
                taken = self._take_one(sub)
                if taken is None:
                    continue
                self._handle(sub, taken)
                self._take_all(sub, MAX_TAKES_PER_TURN - 1)
                for other in lane[i + 1:]:      # every subscription is served, as in a wait-set turn
                    self._take_all(other)
                return True, _descheduled(start, cpu_start)
            if time.monotonic() >= deadline:
                return False, _descheduled(start, cpu_start)
            _yield_cpu()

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

    def _take_one(self, sub: Subscription) -> Any:
        """The next message queued on sub, as take_message gives it (None: none, or sub
        destroyed by an earlier callback of this turn)."""
        try:
            with sub.handle:
                return sub.handle.take_message(sub.msg_type, sub.raw)
        except InvalidHandle:
            self._lane_key = ()
            return None

    def _handle(self, sub: Subscription, taken: Any) -> None:
        """Call sub's callback with a taken message, as the standard executor would."""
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

    def _take_all(self, sub: Subscription, limit: int = MAX_TAKES_PER_TURN) -> bool:
        """Call the callback for each message queued on sub (up to ``limit``); whether
        there was any."""
        for taken_count in range(limit):
            taken = self._take_one(sub)
            if taken is None:
                return taken_count > 0
            self._handle(sub, taken)
        return limit > 0


def _descheduled(start: float, cpu_start: float) -> bool:
    """Whether this thread spent STALL_S or more off the CPU since ``start`` (monotonic)
    and ``cpu_start`` (its CPU time then)."""
    wall = time.monotonic() - start
    return wall >= STALL_S and wall - (time.thread_time() - cpu_start) >= STALL_S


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
