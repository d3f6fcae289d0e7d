"""Real time (``rpp_sim`` ``mode: realtime``): steps at absolute deadlines t0 + k dt, the
status and diagnostics say how they were kept (fresh and stale command steps, late steps,
missed deadlines, the step period), ``rpp run`` prints it, and SIGINT ends the nodes cleanly.

Timings on a loaded machine say little: the tests check counts and identities (fresh + stale
= steps; the states' span is the deadlines passed times dt), with only loose functional bounds
on rates."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String

from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.dds import localhost_env
from rpp_sim.realtime import StepTiming, apply_process_placement, parse_cpus, under_realtime_policy
from rpp_sim.sim_node import SimNode
from test_nodes import _spin
from test_sim_hardening import Peer, _close, _gravity

DT = 0.001
REALTIME_FIELDS = ("fresh_command_steps", "fresh_fraction", "late_steps", "missed_deadlines", "step_period_median",
                   "step_period_p99", "step_period_max", "step_lateness_max")


# --- the deadline bookkeeping (no DDS) ------------------------------------------------
def test_step_timing_counts_late_steps_and_skips_missed_deadlines_without_drifting():
    timing = StepTiming(DT, late_tolerance=0.2)
    timing.anchor(10.0)
    assert timing.next_deadline == pytest.approx(10.001)
    timing.record(10.001)                     # on time
    timing.record(10.00215)                   # 0.15 dt behind: on time
    timing.record(10.0035)                    # 0.5 dt behind: late
    assert (timing.late_steps, timing.missed_deadlines) == (1, 0)
    lateness, period = timing.record(10.0071)  # deadline 4 (10.004) passed by 3.1 dt: 4, 5, 6 missed, it is 7's
    assert timing.missed_deadlines == 3 and lateness == pytest.approx(0.1 * DT) and period == pytest.approx(3.6 * DT)
    assert timing.next_deadline == pytest.approx(10.008)     # the grid, not now + dt
    timing.record(10.008)
    assert timing.steps == 5 and timing.late_steps == 1 and timing.missed_deadlines == 3
    figures = timing.figures()
    assert figures["step_period_max"] == pytest.approx(3.6 * DT)
    assert DT * 0.99 < figures["step_period_median"] < DT * 1.2
    assert figures["step_lateness_max"] == pytest.approx(0.5 * DT)
    timing.anchor(20.0)                       # a resume: a new grid, no period across the gap
    timing.record(20.001)
    assert timing.figures()["step_period_max"] == pytest.approx(3.6 * DT) and timing.missed_deadlines == 3


def test_step_period_quantiles_come_from_the_histogram():
    timing = StepTiming(DT, late_tolerance=0.2)
    assert timing.figures()["step_period_p99"] == 0.0                # nothing recorded yet
    timing.anchor(0.0)
    now = 0.0
    for k in range(1000):
        now += 2 * DT if k % 100 == 0 else DT   # 1 % of the periods at 2 dt
        timing.record(now)
    assert timing.period_quantile(0.5) == pytest.approx(DT, abs=DT / 1000)
    assert timing.period_quantile(0.995) == pytest.approx(2 * DT, abs=DT / 1000)
    assert timing.missed_deadlines == 10         # each long period passed one deadline


def test_cpu_lists_are_parsed_and_unavailable_cpus_only_warn():
    assert parse_cpus("") == set() and parse_cpus("1") == {1} and parse_cpus("0, 2-3") == {0, 2, 3}
    for bad in ("x", "3-1", "-1"):
        with pytest.raises(ValueError, match="realtime.cpus"):
            parse_cpus(bad)
    warnings = apply_process_placement("4096", 0, 0)       # applies nothing, says why
    assert len(warnings) == 1 and "not available" in warnings[0]


def _without_cap_sys_nice() -> list[str] | None:
    """A command prefix running a child without CAP_SYS_NICE and without rtprio / nice limits
    that would grant the same ([] if this process has none of them), or None (cannot)."""
    import re
    import resource
    import shutil
    from pathlib import Path

    if resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] > 20:
        return None
    capabilities = int(re.search(r"CapEff:\s*([0-9a-f]+)", Path("/proc/self/status").read_text()).group(1), 16)
    if not capabilities & (1 << 23):          # CAP_SYS_NICE
        return []
    if os.geteuid() == 0 and shutil.which("setpriv"):
        return ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice", "--"]
    return None


def test_without_cap_sys_nice_priority_and_nice_only_warn():
    """SCHED_FIFO and a lower nice need CAP_SYS_NICE: without it each gives a warning naming
    what was refused, the rest is applied and nothing raises."""
    prefix = _without_cap_sys_nice()
    if prefix is None:
        pytest.skip("cannot run a child without CAP_SYS_NICE here")
    code = ("import json, os, sys; from rpp_sim.realtime import apply_process_placement; "
            "print(json.dumps([apply_process_placement('', 50, -5), os.sched_getscheduler(0)]))")
    done = subprocess.run(prefix + [sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    warnings, policy = json.loads(done.stdout.strip().splitlines()[-1])
    assert policy == os.SCHED_OTHER and len(warnings) == 2, warnings
    assert "realtime.nice" in warnings[0] and "realtime.priority" in warnings[1] and "CAP_SYS_NICE" in warnings[1]


def test_the_deadline_poll_yields_only_under_a_realtime_policy():
    """rpp_sim's poll before a deadline yields the CPU after each turn under SCHED_FIFO only
    (a woken middleware thread of the same priority waits for that; the fair scheduler
    preempts the poller for it anyway): the check, in a thread of its own."""
    import threading

    seen: list[tuple[bool, bool]] = []

    def probe() -> None:
        normal = under_realtime_policy()
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            seen.append((normal, False))
            return
        seen.append((normal, under_realtime_policy()))

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    normal, fifo = seen[0]
    assert normal is False and under_realtime_policy() is False
    if not fifo:
        pytest.skip("SCHED_FIFO refused here (no CAP_SYS_NICE)")
    assert fifo is True


@pytest.mark.parametrize("override, why", [
    (Parameter("realtime.poll_window", value=0.002), "below dt"),
    (Parameter("realtime.cpus", value="one"), "realtime.cpus"),
])
def test_inconsistent_realtime_parameters_are_refused_at_start(ros_context, override, why):
    context, _ = ros_context
    with pytest.raises(ValueError, match=why):
        SimNode(context=context, parameter_overrides=[Parameter("mode", value="realtime"), override])


# --- in-process (a step timer on the shared executor) ------------------------------------
def test_in_process_realtime_counts_every_step_and_diagnostics_warn_on_stale_commands(ros_context):
    """On a shared executor real time steps on its timer with the same bookkeeping. A peer
    answering each state with the previous state's stamp: every step applies a command one
    state old (stale, never the safe behaviour); /diagnostics warns about the fresh fraction."""
    context, _ = ros_context
    last: list = []

    def one_behind(k, msg):
        stamp, effort = (last[-1] if last else (None, None))
        last.append((msg.header.stamp, _gravity(k, msg)))
        if stamp is not None:
            peer.send(effort, stamp)
        return None

    sim = SimNode(context=context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("duration", value=0.5), Parameter("command_timeout", value=0.5),
        Parameter("diagnostic_period", value=0.1), Parameter("status_rate", value=20.0)])
    peer = Peer(context, one_behind)
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer.node)
    try:
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "done")
        final = peer.status[-1]
        assert final["steps"] == 500
        for key in REALTIME_FIELDS:
            assert key in final, key
        assert final["fresh_command_steps"] + final["stale_command_steps"] == 500
        assert final["fresh_command_steps"] <= 1 and final["stale_command_steps"] >= 499 - final["safe_behavior_steps"]
        assert final["fresh_fraction"] == pytest.approx(final["fresh_command_steps"] / 500, abs=1e-6)
        _spin(executor, lambda: any(d.level == DiagnosticStatus.WARN and "fresh command steps" in d.message
                                    for d in peer.diagnostics))
    finally:
        _close(executor, sim, peer.node)


def test_lockstep_status_has_no_realtime_fields(ros_context):
    context, _ = ros_context
    sim = SimNode(context=context)
    try:
        report = sim.status_report()
        assert not any(key in report for key in REALTIME_FIELDS)
    finally:
        sim.destroy_node()


# --- a real-time run through the harness (the node's own deadline loop) ----------------
def _publish_times(bag) -> np.ndarray:
    from mcap.reader import make_reader

    with open(bag, "rb") as stream:
        return np.array([m.publish_time for _, _, m in make_reader(stream).iter_messages(topics=["/joint_states"])],
                        dtype=np.int64) * 1e-9


def test_a_realtime_run_of_exp1_keeps_its_deadline_grid_and_reports_how(rpp_harness):
    """3 s of exp1 in real time, each node a process: 3000 steps, 3001 states; the status
    reports consistent figures (fresh + stale = steps, finite jitter figures >= 0); the grid
    never drifts: state k goes out at t0 + (k + deadlines missed so far) dt plus its step's
    own delay, so the lower envelope of publish time - k dt moves from the first states to the
    last by the missed deadlines, within a couple of dt (the envelope of three states: one
    state's publish delayed by a stall of the machine, 15 ms once, is no drift); and the loop
    never steps ahead of its deadlines."""
    duration = 3.0
    scenario = Scenario.load("exp1_joint_pd_step").with_overrides(["rpp_sim.mode=realtime"])
    result = rpp_harness.run(scenario, duration=duration, processes=True)
    status = result.status
    steps = int(round(duration / DT))
    assert status["status"] == "done" and result.steps == steps and len(result.t) == steps + 1
    for key in REALTIME_FIELDS:
        assert key in status, key
    assert status["fresh_command_steps"] + status["stale_command_steps"] == steps
    assert status["fresh_fraction"] == pytest.approx(status["fresh_command_steps"] / steps, abs=1e-6)
    assert 0 <= status["late_steps"] <= steps and status["missed_deadlines"] >= 0
    figures = [status[k] for k in ("step_period_median", "step_period_p99", "step_period_max", "step_lateness_max")]
    assert all(math.isfinite(v) and v >= 0 for v in figures), figures
    assert status["step_period_median"] <= status["step_period_p99"] <= status["step_period_max"] + DT / 1000
    assert status["step_lateness_max"] < DT                  # beyond a dt the deadline counts as missed
    assert 0.9 * DT < status["step_period_median"] < 1.1 * DT
    publish = _publish_times(result.bag)
    span = publish[-1] - publish[0]
    assert span >= (steps - 1) * DT                           # never ahead of the deadlines
    offsets = publish - DT * np.arange(len(publish))
    drift = offsets[-3:].min() - offsets[:3].min()
    assert abs(drift - status["missed_deadlines"] * DT) < 2 * DT + 1e-3 * span, (drift, status["missed_deadlines"])
    assert 0.5 < steps * DT / span <= 1.01                      # loosely: it runs in real time


def test_rpp_run_prints_the_realtime_lines_in_realtime_only(tmp_path, capsys):
    from rpp_control.cli import main

    assert main(["run", "exp1_joint_pd_step", "--duration", "1", "--set", "rpp_sim.mode=realtime",
                 "--bag", str(tmp_path / "rt.mcap")]) == 0
    out = capsys.readouterr().out
    assert "real time         " in out and "% fresh command steps (" in out and "missed deadlines" in out, out
    assert "step period       median " in out, out
    assert main(["run", "exp1_joint_pd_step", "--duration", "0.2", "--in-process", "--bag",
                 str(tmp_path / "lockstep.mcap")]) == 0
    out = capsys.readouterr().out
    assert "real time  " not in out and "step period" not in out, out
    assert main(["run", "exp1_joint_pd_step", "--duration", "1", "--set", "rpp_sim.mode=realtime", "--json",
                 "--bag", str(tmp_path / "rt2.mcap")]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("\n{") + 1:])            # after the 'running ...' line
    assert summary["realtime"]["fresh_command_steps"] + summary["realtime"]["stale_command_steps"] == 1000


# --- SIGINT ----------------------------------------------------------------------------
ROUNDS = 6


def test_sigint_ends_a_realtime_simulator_and_its_controller_cleanly_every_time(ros_context):
    """Issue 11: rpp_sim in real time sometimes printed an RCLError traceback (or crashed) on
    SIGINT. Repeatedly: a real-time simulator and a controller as processes, SIGINT once the
    run steps, at a varying moment and in either order: both exit 0, no traceback."""
    context, domain_id = ros_context
    env = localhost_env(domain_id)
    probe = Node("sigint_probe", context=context)
    status: list[dict] = []
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    rng = random.Random(11)
    try:
        for round_ in range(ROUNDS):
            status.clear()      # a new subscription each round: only this round's simulator is heard
            sub = probe.create_subscription(String, topics.SIM_STATUS, lambda m: status.append(json.loads(m.data)),
                                            topics.LATCHED_QOS)
            sim = subprocess.Popen([sys.executable, "-m", "rpp_sim.sim_node", "--ros-args", "-p", "mode:=realtime",
                                    "-p", "duration:=60.0", "-p", "status_rate:=20.0"],
                                   env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            ctrl = subprocess.Popen([sys.executable, "-m", "rpp_control.controller_node"],
                                    env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            procs = {"rpp_sim": sim, "rpp_controller": ctrl}
            try:
                # stepping: the controller, the reader it waited for, is up too
                _spin(executor, lambda: status and status[-1]["status"] == "running" and status[-1]["steps"] > 100,
                      timeout=60.0)
                settle = time.monotonic() + rng.uniform(0.0, 1.5)
                _spin(executor, lambda: time.monotonic() > settle)
                order = ["rpp_sim", "rpp_controller"] if round_ % 2 else ["rpp_controller", "rpp_sim"]
                for name in order:
                    procs[name].send_signal(signal.SIGINT)
                    time.sleep(rng.uniform(0.0, 0.02))
                for name, proc in procs.items():
                    out, err = proc.communicate(timeout=30)
                    assert proc.returncode == 0 and "Traceback" not in err and "Traceback" not in out, (
                        f"round {round_}: {name} exited with {proc.returncode}:\n{err[-3000:]}")
            finally:
                probe.destroy_subscription(sub)
                for proc in procs.values():
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
    finally:
        executor.shutdown(timeout_sec=0)
        probe.destroy_node()
