"""Real-time runs of the simulator: the absolute deadlines and how the steps kept them, and
the process's placement and priority (CPU affinity, SCHED_FIFO, nice, the fair scheduler's
slice, timer slack). Plain Python, no rclpy: :mod:`rpp_sim.sim_node`'s deadline loop uses it,
the tests and ``bench/bench_realtime.py`` call it directly. (Issue 12, "Real time".)"""

from __future__ import annotations

import os
import struct
import sys
from typing import Any

import numpy as np

from rpp_msgs_py.idle import thread_ids


class StepTiming:
    """Real time: the absolute deadlines t0 + k dt (``time.monotonic`` seconds) and how the
    steps kept them. :meth:`record` is called at each step with the time it starts:

    - more than ``late_tolerance`` dt after its deadline: a late step;
    - a whole dt or more after it: that deadline and every other one passed are missed
      (skipped, counted), the step belongs to the latest one passed (never a catch-up burst);
    - the period since the previous step (or the anchor) goes into a histogram of
      ``dt / PERIOD_RESOLUTION`` bins up to ``PERIOD_SPAN`` dt (beyond: the last bin), the
      max kept exactly.

    Counts and histogram cover every step since construction; :meth:`anchor` (start,
    resume, reset) starts a new grid without recording the period across the gap."""

    PERIOD_RESOLUTION = 1000
    PERIOD_SPAN = 10

    def __init__(self, dt: float, late_tolerance: float) -> None:
        self.dt, self.late_tolerance = float(dt), float(late_tolerance)
        self.t0, self.k = 0.0, 1
        self.steps = self.late_steps = self.missed_deadlines = 0
        self.lateness_max = 0.0
        self.period_max = 0.0
        self._bin = self.dt / self.PERIOD_RESOLUTION
        self._periods = np.zeros(self.PERIOD_RESOLUTION * self.PERIOD_SPAN, dtype=np.int64)
        self._last: float | None = None

    def anchor(self, t0: float) -> None:
        """A new grid: the next deadline is t0 + dt."""
        self.t0, self.k, self._last = float(t0), 1, float(t0)

    @property
    def next_deadline(self) -> float:
        return self.t0 + self.k * self.dt

    def record(self, now: float) -> tuple[float, float | None]:
        """A step starting at ``now``: its lateness (s, relative to the deadline it belongs to)
        and the period since the previous step or the anchor (None before any anchor)."""
        lateness = now - self.next_deadline
        if lateness >= self.dt:
            skipped = int(lateness // self.dt)
            self.missed_deadlines += skipped
            self.k += skipped
            lateness -= skipped * self.dt
        self.k += 1
        self.steps += 1
        if lateness > self.late_tolerance * self.dt:
            self.late_steps += 1
        self.lateness_max = max(self.lateness_max, lateness)
        period = None
        if self._last is not None:
            period = now - self._last
            self._periods[min(max(int(period / self._bin), 0), self._periods.size - 1)] += 1
            self.period_max = max(self.period_max, period)
        self._last = now
        return lateness, period

    def period_quantile(self, q: float) -> float:
        """The q-quantile of the recorded step periods (s, centre of its bin; 0 without any)."""
        total = int(self._periods.sum())
        if total == 0:
            return 0.0
        index = int(np.searchsorted(np.cumsum(self._periods), q * total, side="left"))
        return (min(index, self._periods.size - 1) + 0.5) * self._bin

    def figures(self) -> dict[str, Any]:
        """What the status reports (seconds)."""
        return {"late_steps": self.late_steps, "missed_deadlines": self.missed_deadlines,
                "step_period_median": round(self.period_quantile(0.5), 7),
                "step_period_p99": round(self.period_quantile(0.99), 7),
                "step_period_max": round(self.period_max, 7), "step_lateness_max": round(self.lateness_max, 7)}


def parse_cpus(text: str) -> set[int]:
    """CPU numbers from ``'1'``, ``'0,2-3'`` (empty: none); ValueError saying what is wrong."""
    cpus: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        first, dash, last = part.partition("-")
        try:
            lo, hi = int(first), int(last) if dash else int(first)
        except ValueError:
            raise ValueError(f"realtime.cpus: '{part}' is no CPU number or range (e.g. '1' or '0,2-3')") from None
        if lo < 0 or hi < lo:
            raise ValueError(f"realtime.cpus: '{part}' is no CPU range (numbers >= 0, low-high)")
        cpus.update(range(lo, hi + 1))
    return cpus


#: sched_setattr(2) and sched_getattr(2) by machine (not in Python's os module).
_SCHED_ATTR_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}
_SCHED_ATTR = struct.Struct("IIQiIQQQII")     # struct sched_attr (size 56), SCHED_ATTR_SIZE_VER1


def set_fair_slice(tid: int, slice_s: float) -> None:
    """Linux >= 6.12 (EEVDF): the time slice the fair scheduler gives thread ``tid`` (0: this
    one), as ``sched_attr.sched_runtime`` of SCHED_OTHER; no privilege needed, the kernel
    clamps it to 0.1-100 ms. A short slice means an early virtual deadline: a task waking up
    with one preempts the running task instead of waiting for its slice to end. Keeps the
    thread's policy and nice. OSError when the kernel refuses it (older kernels: EINVAL)."""
    import ctypes
    import platform

    calls = _SCHED_ATTR_SYSCALLS.get(platform.machine())
    if calls is None or not sys.platform.startswith("linux"):
        raise OSError(f"sched_setattr is not known on {platform.machine()} {sys.platform}")
    libc = ctypes.CDLL(None, use_errno=True)
    current = ctypes.create_string_buffer(_SCHED_ATTR.size)
    if libc.syscall(calls[1], tid, current, _SCHED_ATTR.size, 0) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    size, policy, flags, nice, priority, _, *rest = _SCHED_ATTR.unpack(current.raw)
    if policy != os.SCHED_OTHER:
        return                      # SCHED_FIFO (realtime.priority) has no slice
    attr = ctypes.create_string_buffer(_SCHED_ATTR.pack(_SCHED_ATTR.size, policy, 0, nice, 0, int(slice_s * 1e9),
                                                        0, 0, 0, 0))
    if libc.syscall(calls[0], tid, attr, 0) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))


def apply_process_placement(cpus: str, priority: int, nice: int, slice_s: float = 0.0) -> list[str]:
    """Place and prioritise every thread of this process (the middleware's receive threads
    too): CPU affinity ``cpus`` (:func:`parse_cpus`; empty: unchanged), SCHED_FIFO at
    ``priority`` (0: unchanged), ``nice`` (0: unchanged), the fair scheduler's slice
    ``slice_s`` (:func:`set_fair_slice`; 0: unchanged). What could not be applied comes back
    as warnings (e.g. no CAP_SYS_NICE); the rest is applied regardless."""
    warnings: list[str] = []
    threads = thread_ids() or [0]       # [0]: this thread, where threads are not listed
    wanted = parse_cpus(cpus)
    if wanted:
        try:
            usable = wanted & os.sched_getaffinity(0)
            if usable != wanted:
                warnings.append(f"realtime.cpus: CPUs {sorted(wanted - usable)} are not available to this process "
                                f"(it may use {sorted(os.sched_getaffinity(0))})")
            if usable:
                for tid in threads:
                    os.sched_setaffinity(tid, usable)
        except (OSError, AttributeError) as exc:
            warnings.append(f"realtime.cpus: could not set the CPU affinity: {exc}")
    if nice:
        try:
            for tid in threads:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
        except (OSError, AttributeError) as exc:
            warnings.append(f"realtime.nice: could not set nice {nice} ({exc}; a lower nice needs CAP_SYS_NICE)")
    if priority:
        try:
            for tid in threads:      # one level for all (the middleware's threads one above: no better here)
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"realtime.priority: could not run under SCHED_FIFO at priority {priority} ({exc}; it "
                            "needs CAP_SYS_NICE or an rtprio limit, e.g. 'ulimit -r 99' as root or limits.conf)")
    if slice_s:
        try:
            for tid in threads:
                set_fair_slice(tid, slice_s)
        except OSError as exc:
            warnings.append(f"realtime.slice: could not set a {1e3 * slice_s:g} ms slice ({exc}; it needs Linux "
                            ">= 6.12)")
    return warnings


def placement_specs(process: str, applied: str) -> list[Any]:
    """The read-only ``realtime.cpus``, ``.priority``, ``.slice`` and ``.nice`` parameters of a
    node process (``process``: its name in the descriptions; ``applied``: when, e.g. "at
    start-up"), as every node of the real-time loop declares them: where its threads run and
    how they are scheduled (:func:`apply_placement`)."""
    from rpp_msgs_py.params import ParamSpec, float_spec

    return [
        ParamSpec("realtime.cpus", "str", "", f"CPUs the {process} process runs on (sched_setaffinity), "
                  f"e.g. '1' or '0,2-3'; empty: as started. Applied {applied} by its own process (not "
                  "in-process), like the other realtime.* placement parameters; a CPU not available gives a "
                  "warning", read_only=True),
        ParamSpec("realtime.priority", "int", 0, f"SCHED_FIFO priority of the {process} process (1-99; "
                  "0: the normal policy). Needs CAP_SYS_NICE (or an rtprio limit): without, a warning and the "
                  "run goes on", read_only=True, minimum=0, maximum=99),
        float_spec("realtime.slice", 0.0, f"the fair scheduler's time slice for the {process} process's "
                   "threads, s (Linux >= 6.12, EEVDF; no privilege needed; clamped to 1e-4 .. 0.1 s by the kernel; "
                   "0: as started): a short one lets a thread that wakes preempt the running task. Not with "
                   "realtime.priority (SCHED_FIFO has no slice)", read_only=True, minimum=0.0, maximum=0.1),
        ParamSpec("realtime.nice", "int", 0, f"nice value of the {process} process (-20 .. 19; 0: as "
                  "started); below the current one needs CAP_SYS_NICE: without, a warning and the run goes on",
                  read_only=True, minimum=-20, maximum=19),
    ]


def apply_placement(values: Any) -> list[str]:
    """:func:`apply_process_placement` with a node's :func:`placement_specs` values; the warnings."""
    return apply_process_placement(values["realtime.cpus"], values["realtime.priority"], values["realtime.nice"],
                                   values["realtime.slice"])


def under_realtime_policy() -> bool:
    """Whether this thread runs under SCHED_FIFO or SCHED_RR (Linux; False elsewhere)."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (OSError, AttributeError):
        return False


def set_timer_slack(ns: int = 1) -> None:
    """Linux: this thread's timer slack (default 50 us), by which the kernel may delay the
    end of every sleep and wait; the loop's sleeps end closer to the deadline with 1 ns."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import ctypes.util

    pr_set_timerslack = 29
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").prctl(pr_set_timerslack, ns, 0, 0, 0)
    except (OSError, AttributeError):
        pass
