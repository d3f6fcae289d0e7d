"""Idle scheduling priority for a process's helper threads, undone when they starve.

A recorder's middleware threads wake for every sample of every stream it reads: at 1 kHz with
three streams, thousands of wake-ups a second. On a 2-core machine whose cores the lockstep
loop keeps busy, each wake-up preempts a loop process (often the publisher, in the middle of
its publish), and the loop ran 25-40 % slower with the recorder than without (issue 12).
Under SCHED_IDLE (Linux; no privilege needed) a woken thread never preempts another: it runs
when a core has nothing else to do, and takes the samples queued meanwhile in one go.

A thread under SCHED_IDLE starves when the machine is busy (another CPU-bound process), and
a starved reader loses samples once they fall out of the writers' history. So the threads
are put there only when the process may bring them back (leaving SCHED_IDLE needs
CAP_SYS_NICE, or an RLIMIT_NICE of at least 20, as root has), and the caller watches the
delivery lag of what they receive (:meth:`IdlePriority.observe_lag`): above
:data:`LAG_LIMIT_S` they are put back under the normal policy for good.

Plain Python, no rclpy (the recorder node calls it).
"""

from __future__ import annotations

import os
import sys
import threading

#: Delivery lag (receive time - source time) [s] above which idle threads count as starving.
#: Seen here with the lockstep loop keeping both cores busy: at most 15 ms (the lag is the
#: middleware's receive time, whatever the recorder's poll period); with a CPU-bound competitor
#: too: 0.26-0.34 s when the guard fired, nothing lost. The writers keep 1000 samples (0.25-1 s
#: of a 1 kHz stream).
LAG_LIMIT_S = 0.1


def thread_ids() -> list[int]:
    """The ids of this process's threads (Linux: ``/proc/self/task``); [] where not known."""
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return []


def can_leave_idle() -> bool:
    """Whether a thread of this process put under SCHED_IDLE may return to SCHED_OTHER
    (tried on a thread of its own, which then ends)."""
    if not sys.platform.startswith("linux") or not hasattr(os, "SCHED_IDLE"):
        return False
    outcome: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            outcome.append(True)
        except OSError:
            outcome.append(False)

    thread = threading.Thread(target=probe, name="rpp_idle_probe")
    thread.start()
    thread.join()
    return bool(outcome and outcome[0])


class IdlePriority:
    """The threads of this process other than the calling one under SCHED_IDLE while they keep
    up: :meth:`enter` (only if :func:`can_leave_idle`), :meth:`observe_lag` with the delivery
    lag of what they brought, :meth:`leave` (the lag guard calls it too)."""

    def __init__(self, lag_limit_s: float = LAG_LIMIT_S) -> None:
        self.lag_limit_ns = int(lag_limit_s * 1e9)
        self.active = False

    def enter(self) -> str:
        """Put the other threads under SCHED_IDLE; "" on success, else why not (nothing changed)."""
        if not can_leave_idle():
            return "SCHED_IDLE could not be undone by this process (that needs CAP_SYS_NICE or RLIMIT_NICE >= 20)"
        me = threading.get_native_id()
        for tid in thread_ids():
            if tid != me:
                try:
                    os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
                except OSError:      # a thread that ended meanwhile
                    pass
        self.active = True
        return ""

    def observe_lag(self, lag_ns: int) -> str:
        """Messages delivered up to ``lag_ns`` after they were sent: above the limit the threads
        go back (:meth:`leave`); why, or "" if they stay."""
        if not self.active or lag_ns <= self.lag_limit_ns:
            return ""
        self.leave()
        return f"a message arrived {lag_ns * 1e-9:.2f} s after it was sent (limit {self.lag_limit_ns * 1e-9:g} s)"

    def leave(self) -> None:
        """Every thread of this process under SCHED_IDLE (those the threads made since
        included) back under SCHED_OTHER. Idempotent."""
        if not self.active:
            return
        self.active = False
        for tid in thread_ids():
            try:
                if os.sched_getscheduler(tid) == os.SCHED_IDLE:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
