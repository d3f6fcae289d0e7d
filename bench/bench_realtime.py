"""How well real time holds its deadlines, next to a lockstep run of the same scenario.

First it measures the platform's floor (``--platform S``, default 10 s): how late a thread
that only sleeps to absolute 1/dt deadlines wakes, as rpp_sim's loop sleeps between steps
(:func:`wakeup_lateness`): no run of the stack can do better than that.

One run on one machine runs the scenario (default ``exp1_joint_pd_step``) twice through
:class:`rpp_control.harness.Harness` with each node its own process (``processes=True``:
rpp_sim, rpp_controller, rpp_recorder), for ``--duration`` s of sim time (default 60):

- **realtime** (``rpp_sim.mode: realtime``): the simulator steps at dt of wall time;
- **lockstep** (the default mode): the same scenario, each step waiting for its answer.

From each run's bag it measures:

- *fresh command steps*: steps that applied the command answering the state they start
  from. The state k + 1 carries the torque applied over step k (``effort``); the step was
  fresh when that torque is the command stamped t_k (exact comparison: the scenario runs
  unsaturated), stale when it is an older command, "other" when it is neither (the
  safe behaviour, or a saturated torque); at rest consecutive answers can be bit for bit
  equal, and such a step says nothing (counted apart, "ambiguous"): the simulator's own
  count is the reference, the bag's a cross-check;
- *late steps* and *missed deadlines*, as seen from outside: the DDS source time stamp
  (``publish_time``) P_k of state k against a grid t0 + (k + m_k) dt, t0 the median of
  P_k - k dt over the first 100 states and m_k the deadlines skipped so far (a state later
  than a whole dt behind its grid point skips it); late means more than
  ``LATE_TOLERANCE`` dt behind;
- the *step period*: median, p99 and max of P_{k+1} - P_k;
- the *command latency*: the controller's publish time of the answer to state k minus P_k
  (what has to fit into dt for the step to be fresh);

and, where the simulator reports them (its final ``/rpp/sim/status``), its own counts:
fresh and stale command steps, late steps, missed deadlines and its step-period figures
(measured at the step, on ``time.monotonic``). It prints a table, realtime and lockstep
side by side, and the realtime figures against the goal (fresh >= 99.9 %).

Run: ``python bench/bench_realtime.py [--duration S] [--set node.param=value ...]
[--controller-priority P] [--controller-slice S] [--platform S] [--no-lockstep]`` (``--set`` applies to both
runs, e.g. ``rpp_sim.realtime.priority=50``; ``--controller-priority`` puts the controller's
process under SCHED_FIFO from outside, as its own ``realtime.priority`` does from inside; about 2 min
at the default duration). An older simulator, which reports stale and safe-behaviour steps
only, gets its fresh count derived from those. Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in a
ROS domain leased by the harness. Timings are those of a shared machine: other work on it
makes steps late, never early.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"   # before rclpy is imported anywhere
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

SCENARIO = "exp1_joint_pd_step"
GOAL_FRESH = 0.999
#: A step more than this many dt behind its deadline is late (a whole dt: the deadline is missed).
LATE_TOLERANCE = 0.2
#: Wake-up lateness thresholds of the platform floor, in dt.
WAKEUP_THRESHOLDS = (0.2, 0.5, 1.0)
#: States used to place the deadline grid (t0) of a run seen from its bag.
GRID_STATES = 100


def _bag_streams(bag: Path) -> dict[str, Any]:
    """/joint_states and /rpp/effort_command of a bag: stamps (ns), publish times (ns), efforts."""
    from mcap.reader import make_reader

    from rpp_msgs_py.cdr import decode_joint_state

    out: dict[str, dict[str, list]] = {t: {"stamp": [], "publish": [], "effort": []}
                                       for t in ("/joint_states", "/rpp/effort_command")}
    with open(bag, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=list(out)):
            data = decode_joint_state(message.data)
            rows = out[channel.topic]
            rows["stamp"].append(data.stamp_ns)
            rows["publish"].append(message.publish_time)
            rows["effort"].append(np.array(data.effort))
    return out


def _quantiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)), "max": float(values.max())}


def analyse(bag: Path, dt: float) -> dict[str, Any]:
    """The figures of a run from its bag (see the module's docstring)."""
    streams = _bag_streams(bag)
    states, commands = streams["/joint_states"], streams["/rpp/effort_command"]
    order = np.argsort(states["stamp"], kind="stable")
    stamps = np.array(states["stamp"], dtype=np.int64)[order]
    publish = np.array(states["publish"], dtype=np.int64)[order] * 1e-9
    effort = [states["effort"][i] for i in order]
    answers: dict[int, tuple[float, np.ndarray]] = {}
    for stamp, pub, eff in zip(commands["stamp"], commands["publish"], commands["effort"]):
        answers.setdefault(stamp, (pub * 1e-9, eff))     # the first answer to each state
    # Applied torques: state k + 1 carries what step k applied. At rest consecutive answers can be
    # bit for bit equal: such a step cannot tell a fresh command from the previous one (ambiguous).
    fresh = stale = other = ambiguous = 0
    previous: list[np.ndarray] = []
    for k in range(len(stamps) - 1):
        applied = effort[k + 1]
        mine = answers.get(int(stamps[k]))
        if mine is not None and previous and np.array_equal(mine[1], previous[-1]):
            ambiguous += 1
        elif mine is not None and np.array_equal(applied, mine[1]):
            fresh += 1
        elif any(np.array_equal(applied, p) for p in previous[-50:]):
            stale += 1
        else:
            other += 1
        if mine is not None:
            previous.append(mine[1])
    latency = np.array([answers[int(s)][0] - p for s, p in zip(stamps, publish) if int(s) in answers])
    periods = np.diff(publish)
    # Deadlines seen from outside: a grid t0 + (k + m_k) dt.
    n = len(publish)
    late = missed = 0
    lateness = np.zeros(n)
    if n:
        t0 = float(np.median(publish[:GRID_STATES] - dt * np.arange(min(n, GRID_STATES))))
        offsets = publish - t0 - dt * np.arange(n)
        m = 0
        for k in range(n):
            skipped = int(math.floor(offsets[k] / dt))
            if skipped > m:
                missed += skipped - m
                m = skipped
            lateness[k] = offsets[k] - m * dt
            late += lateness[k] > LATE_TOLERANCE * dt
    return {"states": n, "steps": max(n - 1, 0), "fresh": fresh, "stale": stale, "other": other, "ambiguous": ambiguous,
            "late": int(late), "missed": missed, "period": _quantiles(periods), "latency": _quantiles(latency),
            "latency_over_dt": float(np.mean(latency > dt)) if latency.size else math.nan,
            "periods_over_dt": float(np.mean(periods > dt)) if periods.size else math.nan,
            "span": float(publish[-1] - publish[0]) if n else math.nan}


def wakeup_lateness(duration: float, dt: float, priority: int) -> dict[str, Any]:
    """The platform's own floor: how late a thread that sleeps to absolute deadlines
    t0 + k dt wakes (as rpp_sim's loop sleeps between steps: 1 ns timer slack, SCHED_FIFO at
    ``priority`` if > 0), with nothing else of the stack running. Every run of the stack pays
    at least this: a wake-up later than the poll window makes a step late, and one later than
    the controller's slack makes it stale. Run it in a process of its own (it changes the
    calling thread's scheduling). Lateness quantiles (s), counts, and ``refused`` (why the
    priority was not applied, or '')."""
    from rpp_sim.realtime import set_timer_slack

    refused = ""
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            refused = f"SCHED_FIFO {priority} refused ({exc})"
    set_timer_slack()
    n = int(round(duration / dt))
    lateness = np.empty(n)
    t0 = time.monotonic() + dt
    for k in range(n):
        deadline = t0 + k * dt
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        lateness[k] = time.monotonic() - deadline
    return {"wakeups": n, "refused": refused, **_quantiles(lateness), "p999": float(np.percentile(lateness, 99.9)),
            **{f"over_{f:g}_dt": int(np.sum(lateness > f * dt)) for f in WAKEUP_THRESHOLDS}}


def _platform_floor(duration: float, dt: float, priority: int) -> dict[str, Any]:
    """:func:`wakeup_lateness` in a child process (spawned: a clean interpreter)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(wakeup_lateness, (duration, dt, priority))


def platform_line(floor: dict[str, Any], dt: float, priority: int) -> str:
    """One line saying how late the platform wakes a sleeping thread."""
    counts = ", ".join(f"> {f:g} dt {_share(floor[f'over_{f:g}_dt'], floor['wakeups'])}" for f in WAKEUP_THRESHOLDS)
    policy = f"SCHED_FIFO {priority}" if priority and not floor["refused"] else "normal policy"
    if floor["refused"]:
        policy += "; " + floor["refused"]
    return (f"platform floor: a thread sleeping to 1/dt deadlines ({policy}) woke late by median "
            f"{_ms(floor['median'])}, p99 {_ms(floor['p99'])}, p99.9 {_ms(floor['p999'])}, max {_ms(floor['max'])} ms; "
            f"{counts} of {floor['wakeups']} wake-ups at dt = {_ms(dt)} ms")


def fifo(pid: int, priority: int) -> str:
    """SCHED_FIFO at ``priority`` for every thread of process ``pid`` (as ``chrt -f -a -p``);
    '' or why not (it needs CAP_SYS_NICE)."""
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return f"could not set SCHED_FIFO {priority} on process {pid}: {exc}"
    return ""


def fair_slice(pid: int, slice_s: float) -> str:
    """The fair scheduler's slice for every thread of process ``pid`` (what rpp_sim's
    ``realtime.slice`` does for itself); '' or why not."""
    from rpp_sim.realtime import set_fair_slice

    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            set_fair_slice(int(tid), slice_s)
    except OSError as exc:
        return f"could not set a {1e3 * slice_s:g} ms slice on process {pid}: {exc}"
    return ""


def run(mode: str, duration: float, overrides: list[str], controller_priority: int = 0,
        controller_slice: float = 0.0) -> dict[str, Any]:
    """One run of the scenario in ``mode``, each node a process (the controller's put under
    SCHED_FIFO at ``controller_priority`` if > 0, given the fair slice ``controller_slice``
    if > 0); the bag's figures and the final status."""
    from rpp_control.harness import Harness
    from rpp_control.scenario import Scenario

    scenario = Scenario.load(SCENARIO).with_overrides(list(overrides) + [f"rpp_sim.mode={mode}"])
    dt = float(scenario.parameters["rpp_sim"].get("dt", 1e-3))
    with Harness() as harness:
        with harness.start(scenario, duration=duration, processes=True) as live:
            pid = live.procs["rpp_controller"].pid
            for refused in ((fifo(pid, controller_priority) if controller_priority else ""),
                            (fair_slice(pid, controller_slice) if controller_slice else "")):
                if refused:
                    print(f"{mode}: {refused}; the run goes on without it")
            result = live.finish()
        figures = analyse(result.bag, dt)
    figures.update(mode=mode, dt=dt, status=dict(result.status), wall_time=result.wall_time,
                   expected_steps=int(round(duration / dt)))
    return figures


def _ms(seconds: float) -> str:
    return "n/a" if seconds is None or not math.isfinite(seconds) else f"{1e3 * seconds:.3f}"


def _share(count: float, total: float) -> str:
    return f"{100.0 * count / total:.3f} % ({int(count)})" if total else "n/a"


def table(runs: list[dict[str, Any]]) -> str:
    """The figures of the runs, one column each."""
    def status(r: dict[str, Any], key: str) -> Any:
        return r["status"].get(key)

    def sim_share(r: dict[str, Any]) -> str:
        fresh = status(r, "fresh_command_steps")
        if fresh is not None:
            return _share(fresh, r["steps"])
        if status(r, "stale_command_steps") is not None:    # an older simulator: stale and safe steps only
            return _share(r["steps"] - status(r, "stale_command_steps") - status(r, "safe_behavior_steps"),
                          r["steps"]) + " derived"
        return "n/a (not reported)"

    def sim_value(r: dict[str, Any], key: str, fmt: Any = str) -> str:
        value = status(r, key)
        return "n/a (not reported)" if value is None else fmt(value)

    deadlines = lambda r: r["mode"] == "realtime"   # noqa: E731 - lockstep has no deadlines
    rows: list[tuple[str, Any]] = [
        ("steps (status) / expected", lambda r: f"{status(r, 'steps')} / {r['expected_steps']}"),
        ("wall time, real-time factor", lambda r: f"{r['wall_time']:.2f} s, {r['steps'] * r['dt'] / r['span']:.3f}"
         if r["span"] > 0 else "n/a"),
        ("fresh command steps (bag)", lambda r: _share(r["fresh"], r["steps"] - r["ambiguous"])),
        ("  stale (older command)", lambda r: _share(r["stale"], r["steps"] - r["ambiguous"])),
        ("  other (safe behaviour)", lambda r: _share(r["other"], r["steps"] - r["ambiguous"])),
        ("  ambiguous (not counted)", lambda r: str(r["ambiguous"])),
        ("fresh command steps (sim)", lambda r: sim_share(r) if deadlines(r) else "n/a (lockstep)"),
        ("late steps > 0.2 dt (bag)", lambda r: str(r["late"]) if deadlines(r) else "n/a (lockstep)"),
        ("missed deadlines (bag)", lambda r: str(r["missed"]) if deadlines(r) else "n/a (lockstep)"),
        ("late steps (sim)", lambda r: sim_value(r, "late_steps") if deadlines(r) else "n/a (lockstep)"),
        ("missed deadlines (sim)", lambda r: sim_value(r, "missed_deadlines") if deadlines(r) else "n/a (lockstep)"),
        ("period median / p99 / max, ms (bag)", lambda r: " / ".join(_ms(r["period"][q]) for q in ("median", "p99", "max"))),
        ("period median / p99 / max, ms (sim)", lambda r: " / ".join(
            _ms(status(r, key)) for key in ("step_period_median", "step_period_p99", "step_period_max"))
         if deadlines(r) and status(r, "step_period_p99") is not None else "n/a"),
        ("periods > dt (bag)", lambda r: f"{100 * r['periods_over_dt']:.3f} %"),
        ("command latency median / p99 / max, ms", lambda r: " / ".join(
            _ms(r["latency"][q]) for q in ("median", "p99", "max"))),
        ("command latency > dt", lambda r: f"{100 * r['latency_over_dt']:.3f} %"),
        ("stale command steps (sim)", lambda r: str(status(r, "stale_command_steps"))),
        ("safe behaviour steps (sim)", lambda r: str(status(r, "safe_behavior_steps"))),
    ]
    width = max(len(name) for name, _ in rows) + 2
    cells = [[str(f(r)) for r in runs] for _, f in rows]
    col = max(28, *(len(c) + 2 for row in cells for c in row))
    lines = [" " * width + "".join(r["mode"].rjust(col) for r in runs)]
    lines += [name.ljust(width) + "".join(c.rjust(col) for c in row) for (name, _), row in zip(rows, cells)]
    return "\n".join(lines)


def _sim_priority(overrides: list[str]) -> int:
    """rpp_sim's realtime.priority as the runs get it (the last --set of it; 0 without)."""
    values = [item.partition("=")[2] for item in overrides if item.partition("=")[0] == "rpp_sim.realtime.priority"]
    return int(values[-1]) if values else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="sim seconds of each run (default 60)")
    parser.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                        help="override a parameter of both runs (repeatable)")
    parser.add_argument("--no-lockstep", action="store_true", help="skip the lockstep run")
    parser.add_argument("--controller-priority", type=int, default=0, metavar="P",
                        help="put the controller process under SCHED_FIFO at P (1-99; needs CAP_SYS_NICE) from "
                        "outside, as 'chrt -f -a -p P PID' would (its own realtime.priority does it from inside)")
    parser.add_argument("--platform", type=float, default=10.0, metavar="S",
                        help="first measure the platform's floor for S s: how late a thread sleeping to 1/dt "
                        "deadlines wakes, at rpp_sim's realtime.priority (default 10; 0: skip)")
    parser.add_argument("--controller-slice", type=float, default=0.0, metavar="S",
                        help="give the controller process's threads a fair-scheduler slice of S s (Linux >= 6.12, no "
                        "privilege), as rpp_sim's realtime.slice does for the simulator")
    args = parser.parse_args(argv)
    if args.duration <= 0:
        parser.error("--duration must be > 0")

    import rclpy  # noqa: F401  - fail early if ROS is missing

    started = time.monotonic()
    print(f"bench_realtime: {platform.node()}, {os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.2f} at "
          f"start), Python {platform.python_version()}, RMW {os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')}"
          f"; scenario {SCENARIO}, {args.duration:g} s per run" + (f", --set {' '.join(args.set)}" if args.set else "")
          + (f", controller under SCHED_FIFO {args.controller_priority}" if args.controller_priority else "")
          + (f", controller slice {1e3 * args.controller_slice:g} ms" if args.controller_slice else ""))
    if args.platform > 0:
        from rpp_control.scenario import Scenario

        dt = float(Scenario.load(SCENARIO).with_overrides(args.set).parameters["rpp_sim"].get("dt", 1e-3))
        priority = _sim_priority(args.set)
        print(platform_line(_platform_floor(args.platform, dt, priority), dt, priority))
    runs = []
    for mode in ("realtime",) + (() if args.no_lockstep else ("lockstep",)):
        try:
            runs.append(run(mode, args.duration, args.set, args.controller_priority, args.controller_slice))
        except Exception as exc:   # noqa: BLE001 - a bench prints what happened and goes on
            print(f"{mode} run failed: {type(exc).__name__}: {exc}")
    if not runs:
        return 1
    print(table(runs))
    rt = next((r for r in runs if r["mode"] == "realtime"), None)
    if rt is not None and rt["steps"] > rt["ambiguous"]:
        bag_fresh = rt["fresh"] / (rt["steps"] - rt["ambiguous"])
        sim_fresh = rt["status"].get("fresh_command_steps")
        if sim_fresh is None and "stale_command_steps" in rt["status"]:      # an older simulator
            sim_fresh = rt["steps"] - rt["status"]["stale_command_steps"] - rt["status"]["safe_behavior_steps"]
        fresh = sim_fresh / rt["steps"] if sim_fresh is not None else bag_fresh
        print(f"realtime: fresh command steps {100 * fresh:.3f} % ({'the simulator' if sim_fresh is not None else 'bag'}"
              f"; bag {100 * bag_fresh:.3f} % of the distinguishable steps): goal >= {100 * GOAL_FRESH:.1f} % over "
              f"{args.duration:g} s: {'meets' if fresh >= GOAL_FRESH else 'BELOW'} the goal; late "
              f"{rt['status'].get('late_steps', rt['late'])}, missed {rt['status'].get('missed_deadlines', rt['missed'])}"
              f"; period p99 {_ms(rt['period']['p99'])} ms, max {_ms(rt['period']['max'])} ms (bag) at dt = "
              f"{_ms(rt['dt'])} ms")
    print(f"total bench time {time.monotonic() - started:.1f} s (load average now {os.getloadavg()[0]:.2f}: "
          "other work on the machine makes steps late and answers stale)")
    return 0


if __name__ == "__main__":
    sys.stdout.reconfigure(line_buffering=True)  # type: ignore[union-attr]  # figures as they come, into a file too
    raise SystemExit(main())
