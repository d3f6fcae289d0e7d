"""The simulator's hardening: divergence detection, effort limits by default, dropped and
stale commands in real time, a second simulator on the domain, periodic status and
/diagnostics, the final state.

The first tests need no DDS (the Simulation core); the others run a real SimNode driven
by a tiny hand-written controller node (:class:`Peer`) on a leased domain."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from rpp_control.scenario import Scenario, available_scenarios
from rpp_msgs_py import convert, topics
from rpp_msgs_py.dds import localhost_env
from rpp_sim.description import RppParameters, config_dir
from rpp_sim.model import RppModel, load_model
from rpp_sim.sim_node import DIAGNOSTIC_NAME, HARDWARE_ID, UNKNOWN_NODE_NAME, SimNode
from rpp_sim.simulator import (DIVERGENCE_VELOCITY_FACTOR, DivergenceError, SimConfig, Simulation, effort_limits,
                               velocity_limits)
from test_nodes import _spin

MODEL = RppModel()
NAMES = MODEL.joint_names
EFFORT_MAX = np.array([20.0, 20.0, 10.0])      # config/robot.yaml effort_max: theta1 N m, d2 N, d3 N
NO_LIMIT = Parameter("torque_limit", value=[0.0, 0.0, 0.0])


def _stamp_ns(msg: JointState) -> int:
    return convert.time_ns(msg.header.stamp)


class Peer:
    """A tiny controller: answers each /joint_states (stamp-matched) with ``policy(k, msg)``
    (None: no answer); records the states, the statuses and the diagnostics it reads."""

    def __init__(self, context, policy: Callable[[int, JointState], object] | None, name: str = "hardening_peer"):
        self.node = Node(name, context=context)
        self.policy = policy
        self.pub = self.node.create_publisher(JointState, topics.EFFORT_COMMAND, topics.STREAM_QOS)
        self.states: list[JointState] = []
        self.received: list[float] = []          # time.monotonic() at each state's callback
        self.status: list[dict] = []
        self.diagnostics: list[DiagnosticStatus] = []
        self.node.create_subscription(JointState, topics.JOINT_STATES, self._on_state, topics.STREAM_QOS)
        self.node.create_subscription(String, topics.SIM_STATUS, lambda m: self.status.append(json.loads(m.data)),
                                      topics.LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS,
                                      lambda m: self.diagnostics.extend(m.status), 10)

    def _on_state(self, msg: JointState) -> None:
        k = len(self.states)
        self.states.append(msg)
        self.received.append(time.monotonic())
        effort = self.policy(k, msg) if self.policy is not None else None
        if effort is not None:
            self.send(effort, msg.header.stamp)

    def send(self, effort, stamp) -> None:
        cmd = convert.joint_state(NAMES, 0.0, effort=[float(x) for x in effort])
        cmd.header.stamp = stamp
        self.pub.publish(cmd)

    def array(self, field: str) -> np.ndarray:
        return np.array([getattr(s, field) for s in self.states])

    def trigger(self, executor, service: str) -> Trigger.Response:
        client = self.node.create_client(Trigger, service)
        _spin(executor, client.service_is_ready)
        future = client.call_async(Trigger.Request())
        _spin(executor, future.done)
        return future.result()


def _gravity(k: int, msg: JointState) -> np.ndarray:
    return MODEL.gravity(np.array(msg.position))


def _graph(context, overrides: list[Parameter], policy, realtime: bool = False):
    sim = SimNode(context=context, parameter_overrides=overrides + (
        [Parameter("mode", value="realtime")] if realtime else []))
    peer = Peer(context, policy)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer.node)
    return sim, peer, executor


def _close(executor, *nodes) -> None:
    executor.shutdown(timeout_sec=0)
    for node in nodes:
        node.destroy_node()


# --- the core (no DDS) ------------------------------------------------------------
def test_the_urdf_carries_the_effort_limits_of_robot_yaml():
    data = yaml.safe_load((config_dir() / "robot.yaml").read_text())
    assert data["effort_max"] == EFFORT_MAX.tolist() == list(RppParameters().effort_max)
    assert np.array_equal(effort_limits(MODEL), EFFORT_MAX)
    assert 'effort="20.0"' in (config_dir() / "rpp.urdf").read_text() and "1000.0" not in MODEL.urdf
    # theta1's limit covers gravity at full reach (7.24 N m) with margin
    worst = max(abs(MODEL.gravity(np.array([0.0, d2, 0.15]))[0]) for d2 in (-0.4, 0.0))
    assert 7.2 < worst < EFFORT_MAX[0] / 2
    link = load_model("link1dof")
    assert np.array_equal(effort_limits(link), [10.0]) and 'effort="10.0"' in link.urdf


@pytest.mark.parametrize("command", [1e308, 1e10])
def test_a_diverging_step_is_refused_and_leaves_the_state_as_it_was(command):
    sim = Simulation(MODEL, SimConfig(q0=(0.1, -0.1, 0.05)))       # torque_limit zeros: unsaturated
    for _ in range(5):
        sim.step(MODEL.gravity(sim.q))
    q, qdot, steps = sim.q.copy(), sim.qdot.copy(), sim.step_count
    with pytest.raises(DivergenceError, match=r"theta1.*t = 0\.005") as info:
        sim.step(np.array([command, 0.0, 0.0]))
    assert info.value.joint == "theta1" and info.value.t == pytest.approx(0.005)
    assert info.value.quantity == ("qddot" if command == 1e308 else "qdot")
    assert np.array_equal(sim.q, q) and np.array_equal(sim.qdot, qdot) and sim.step_count == steps
    sim.step(MODEL.gravity(sim.q))                                # and it goes on from there
    assert sim.step_count == steps + 1 and np.all(np.isfinite(sim.q))


def test_the_divergence_bound_is_a_factor_of_the_urdf_velocity_limits():
    sim = Simulation(MODEL)
    assert np.array_equal(sim.velocity_bound, DIVERGENCE_VELOCITY_FACTOR * velocity_limits(MODEL))
    assert np.array_equal(sim.velocity_bound, [100.0, 100.0, 100.0])     # rad/s, m/s, m/s
    fast = Simulation(MODEL, SimConfig(qdot0=(99.0, 0.0, 0.0)))
    fast.step(np.zeros(3))                                               # within the bound: a step
    with pytest.raises(DivergenceError, match=r"\|qdot\| of d2 = .* m/s is beyond the divergence bound 100 m/s"):
        Simulation(MODEL, SimConfig(q0=(0.0, -0.2, 0.0), qdot0=(0.0, 101.0, 0.0))).step(np.zeros(3))


def test_saturated_steps_are_counted_and_zero_means_none():
    sim = Simulation(MODEL, SimConfig(torque_limit=(20.0, 0.0, 10.0)))
    applied = sim.step(np.array([1e4, 50.0, -1e4]))
    assert np.array_equal(applied, [20.0, 50.0, -10.0]) and sim.saturated_steps == 1
    assert list(sim.saturated) == [True, False, True]
    sim.step(np.array([1.0, 50.0, 1.0]))
    assert sim.saturated_steps == 1 and not sim.saturated.any()
    sim.reset()
    assert sim.saturated_steps == 0


# --- divergence over DDS --------------------------------------------------------
@pytest.mark.parametrize("command", [1e308, 1e10])
def test_lockstep_divergence_fails_the_run_cleanly_and_never_publishes_nan(ros_context, command):
    """A stamp-matched command of 1e308 (or 1e10) N m on theta1, unsaturated: the step
    would diverge; the run fails with the joint and the time, no state after it is
    published, nothing is NaN, and the node still answers its services."""
    context, _ = ros_context

    def policy(k, msg):
        return [command, 0.0, 0.0] if k == 10 else _gravity(k, msg)

    sim, peer, executor = _graph(context, [Parameter("duration", value=1.0), NO_LIMIT], policy)
    try:
        _spin(executor, lambda: sim.finished and peer.status and peer.status[-1]["status"] == "failed")
        status = peer.status[-1]
        assert status["status"] == "failed" and status["steps"] == 10 and status["t"] == pytest.approx(0.01)
        assert "diverged" in status["reason"] and "theta1" in status["reason"] and "t = 0.01 s" in status["reason"]
        assert len(peer.states) == 11                            # states 0 ... 10: the step from 10 was refused
        for field in ("position", "velocity", "effort"):
            assert np.all(np.isfinite(peer.array(field)))
        assert not sim._unexpected_logged                        # a divergence, not an exception
        response = peer.trigger(executor, "/rpp_sim/pause")      # alive, and it says why not
        assert not response.success and "failed" in response.message
        _spin(executor, lambda: peer.diagnostics and peer.diagnostics[-1].level == DiagnosticStatus.ERROR)
        assert "diverged" in peer.diagnostics[-1].message
    finally:
        _close(executor, sim, peer.node)


@pytest.mark.parametrize("command", [1e308, 1e10])
def test_realtime_divergence_fails_the_run_without_an_exception_in_the_timer(ros_context, command):
    context, _ = ros_context

    def policy(k, msg):
        return [command, 0.0, 0.0] if k >= 20 else _gravity(k, msg)

    sim, peer, executor = _graph(context, [NO_LIMIT, Parameter("brake_damping", value=5.0)], policy, realtime=True)
    try:
        _spin(executor, lambda: sim.finished)          # an exception in a timer would escape spin_once
        assert sim.status == "failed" and "diverged" in sim.reason and "theta1" in sim.reason, sim.reason
        assert not sim._unexpected_logged
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "failed")
        for field in ("position", "velocity", "effort"):
            assert np.all(np.isfinite(peer.array(field)))
        steps = sim.sim.step_count
        deadline = time.monotonic() + 0.2
        _spin(executor, lambda: time.monotonic() > deadline)
        assert sim.sim.step_count == steps                          # stepping stopped
        response = peer.trigger(executor, "/rpp_sim/reset")
        assert not response.success and "failed" in response.message
    finally:
        _close(executor, sim, peer.node)


def test_an_unexpected_exception_in_a_callback_fails_the_run_and_is_logged_once(ros_context):
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=1.0)], _gravity)
    calls = []

    def broken(tau):
        calls.append(tau)
        raise RuntimeError("boom")

    try:
        _spin(executor, lambda: len(peer.states) >= 5)
        sim.sim.step = broken
        _spin(executor, lambda: sim.finished)
        assert sim.status == "failed" and "unexpected error in the effort command callback" in sim.reason
        assert "RuntimeError: boom" in sim.reason and sim._unexpected_logged
    finally:
        _close(executor, sim, peer.node)


# --- effort limits by default ---------------------------------------------------
@pytest.mark.parametrize("limit, expected", [
    (None, EFFORT_MAX),                                    # the default: the URDF's effort limits
    ([5.0, 0.0, 0.0], [5.0, 50.0, 30.0]),                  # explicit per joint, 0: none on that joint
    ([0.0, 0.0, 0.0], [50.0, 50.0, 30.0]),                 # lifted (the report's unsaturated experiments)
], ids=["default", "explicit", "none"])
def test_commands_are_saturated_to_the_urdf_effort_limits_by_default(ros_context, limit, expected):
    context, _ = ros_context
    command = np.array([50.0, 50.0, 30.0])
    overrides = [Parameter("duration", value=0.05)] + ([Parameter("torque_limit", value=limit)] if limit else [])
    sim, peer, executor = _graph(context, overrides, lambda k, msg: command)
    try:
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "done")
        effort = peer.array("effort")
        assert np.allclose(effort[1:], expected, atol=0.0)      # state k + 1 carries what step k applied
        saturating = bool(np.any(np.asarray(expected) < command))
        assert peer.status[-1]["saturated_steps"] == (50 if saturating else 0)
        _spin(executor, lambda: peer.diagnostics and peer.diagnostics[-1].message.startswith("done"))
        final = peer.diagnostics[-1]      # the report at the end: the saturation since the last one
        assert final.level == (DiagnosticStatus.WARN if saturating else DiagnosticStatus.OK), final
        assert ("50 saturated steps" in final.message) == saturating
    finally:
        _close(executor, sim, peer.node)


def test_a_huge_finite_command_is_only_clipped_by_default(ros_context):
    """With the default limits 1e308 is the effort limit: no divergence, the run completes."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=0.05)], lambda k, msg: [1e308, -1e308, 1e308])
    try:
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "done")
        assert np.allclose(peer.array("effort")[1:], EFFORT_MAX * [1, -1, 1])
        assert peer.status[-1]["saturated_steps"] == 50
    finally:
        _close(executor, sim, peer.node)


def test_scenarios_that_saturate_run_unsaturated_explicitly():
    """Every shipped scenario of the arm either stays within the effort limits (the measured
    max |command| of its unsaturated run) or lifts them with torque_limit zeros; exp6b keeps its own."""
    unsaturated = {name for name in available_scenarios()
                   if Scenario.load(name).node_parameters("rpp_sim").get("torque_limit") is not None
                   and not any(Scenario.load(name).node_parameters("rpp_sim")["torque_limit"])}
    assert {"exp1_joint_pd_step", "exp2_joint_pd_no_gravity", "exp9_operational_pd_gravity",
            "exp15a_impedance_soft_wall", "exp17_force_p", "exp12c_adaptive_link_sinusoid"} <= unsaturated
    assert Scenario.load("exp6b_inverse_dynamics_saturation").node_parameters("rpp_sim")["torque_limit"] == [7.25] * 3
    for name in ("exp6_inverse_dynamics_quintic", "exp11_operational_inverse_dynamics",
                 "exp16a_admittance_soft_wall", "exp12a_adaptive_link_cubic"):
        assert "torque_limit" not in Scenario.load(name).node_parameters("rpp_sim")    # within the limits


# --- real time: dropped and stale commands ----------------------------------------
def test_realtime_nan_stream_keeps_the_last_valid_command_then_the_safe_behaviour(ros_context):
    """One valid command (gravity compensation), then two NaN commands per state (a 2 kHz
    stream, all dropped): the valid one stays applied, unchanged, until command_timeout,
    then the brake; the drops are counted and the arm stays quiet. How many states the
    peer receives in that time depends on the machine's load (one run here got 97 of
    about 300), so the stretch is asserted by the wall time it lasts, with a margin."""
    context, _ = ros_context
    timeout, damping = 0.3, 50.0
    valid: list[np.ndarray] = []

    def policy(k, msg):
        if k == 5:
            valid.append(_gravity(k, msg))
            return valid[0]
        if k > 5:
            nan = [float("nan")] * 3
            peer.send(nan, msg.header.stamp)
            return nan
        return None

    sim, peer, executor = _graph(context, [Parameter("command_timeout", value=timeout),
                                           Parameter("brake_damping", value=damping)], policy, realtime=True)
    try:
        _spin(executor, lambda: len(peer.states) >= 5 + 1000 * timeout + 300)
        effort, qdot = peer.array("effort"), peer.array("velocity")
        held = np.flatnonzero(np.all(effort == valid[0], axis=1))
        assert held.size > 20 and np.all(np.diff(held) == 1)       # one stretch, the valid command unchanged
        after = np.arange(held[-1] + 1, len(effort))
        assert peer.received[after[0]] - peer.received[held[0]] > 0.5 * timeout    # held until the timeout
        assert after.size > 100
        assert np.allclose(effort[after], -damping * qdot[after - 1], atol=1e-12)    # then the brake
        assert sim.dropped_commands >= 2 * (held.size - 2)
        assert np.abs(qdot).max() < 0.5
        assert sim.safe_behavior_steps >= after.size
    finally:
        _close(executor, sim, peer.node)


def test_realtime_ignores_commands_answering_no_recent_state(ros_context):
    """Real time takes a command only if it answers a recent state: one stamped far back
    (older than command_timeout) or after the newest state (as one from before a reset)
    is ignored and counted; a fresh one is applied, and the steps that apply a command
    older than the state they start from are counted."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("command_timeout", value=0.05)], None, realtime=True)
    try:
        _spin(executor, lambda: len(peer.states) >= 200)
        peer.send([1.0, 0.0, 0.0], convert.time_msg(0.0))              # answers t = 0: stale by > 0.05 s
        peer.send([2.0, 0.0, 0.0], convert.time_msg(1000.0))           # answers no state published
        _spin(executor, lambda: sim.stale_commands == 2)
        latest = peer.states[-1]
        peer.send([3.0, 0.0, 0.0], latest.header.stamp)
        _spin(executor, lambda: any(s.effort[0] == 3.0 for s in peer.states[-20:]))
        efforts = peer.array("effort")[:, 0]
        assert not np.any((efforts == 1.0) | (efforts == 2.0))
        assert sim.stale_command_steps >= 1
        _spin(executor, lambda: peer.status and peer.status[-1]["stale_commands"] == 2
              and peer.status[-1]["stale_command_steps"] >= 1, timeout=5.0)
    finally:
        _close(executor, sim, peer.node)


# --- a second simulator -------------------------------------------------------------
def test_a_second_simulator_on_the_domain_is_refused_naming_it(ros_context):
    """A second SimNode (namespace /second) while the first runs: the running one stops,
    the second refuses to start, each naming the other."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=60.0)], _gravity)
    second = None
    try:
        _spin(executor, lambda: len(peer.states) >= 50)
        second = SimNode(context=context, namespace="/second")
        executor.add_node(second)
        _spin(executor, lambda: sim.finished and second.finished, timeout=10.0)
        assert sim.status == "failed" and "another simulator" in sim.reason and "/second/rpp_sim" in sim.reason
        assert second.status == "failed" and "refusing to start" in second.reason and "/rpp_sim" in second.reason
        assert not second._started and second.sim.step_count == 0
    finally:
        _close(executor, sim, peer.node, *([second] if second else []))


def test_a_second_simulator_process_of_the_same_name_is_refused(ros_context):
    """Two `ros2 run rpp_control rpp_sim` on one domain: the in-process one, running, stops
    naming /rpp_sim (the other node of that name); the process refuses to start, or, when
    discovery brought it the controller's endpoints a look of the graph before the running
    simulator's (DDS gives no order; seen once in a full-suite run here), stops as soon as it
    sees it, naming it too. Either way it exits with 1."""
    context, domain_id = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=60.0)], _gravity)
    proc = None
    try:
        _spin(executor, lambda: len(peer.states) >= 50)
        proc = subprocess.Popen([sys.executable, "-m", "rpp_sim.sim_node", "--ros-args", "-p", "exit_on_done:=true"],
                                env=localhost_env(domain_id), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        _spin(executor, lambda: sim.finished, timeout=20.0)
        assert sim.status == "failed" and "/rpp_sim (another node of this very name)" in sim.reason, sim.reason
        out, _ = proc.communicate(timeout=20)
        refused = "refusing to start: another simulator" in out
        stopped = re.search(r"run failed after \d+ steps .*: another simulator .*/rpp_sim \(another node of this "
                            r"very name\); stopping", out)
        assert proc.returncode == 1 and (refused or stopped) and "Traceback" not in out, out[-2000:]
    finally:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
        _close(executor, sim, peer.node)


def test_another_simulator_whose_node_is_not_discovered_yet_is_named_once_it_is(ros_context):
    """DDS can show a publisher before its node's name (``_NODE_NAME_UNKNOWN_``); the failure
    waits for the name (up to NODE_NAME_WAIT) instead of reporting the placeholder."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=60.0)], _gravity)
    looks: list[str] = []
    unnamed = f"_NODE_NAMESPACE_UNKNOWN_/{UNKNOWN_NODE_NAME}"

    def discovered_late() -> str:
        looks.append(unnamed if len(looks) < 4 else "/other_sim")
        return looks[-1]

    try:
        _spin(executor, lambda: len(peer.states) >= 50)
        sim._other_simulators = discovered_late     # what the graph shows, as a late discovery does
        _spin(executor, lambda: sim.finished, timeout=10.0)
        assert sim.status == "failed" and sim.reason.endswith(
            "publishes /joint_states or /rpp/sim/status: /other_sim; stopping, since a controller would answer both "
            "(one simulator per domain)"), sim.reason
        assert looks == [unnamed] * 4 + ["/other_sim"], looks
    finally:
        _close(executor, sim, peer.node)


# --- status, diagnostics, the final state ---------------------------------------------
def test_status_is_published_periodically_with_the_counters_and_diagnostics_say_ok(ros_context):
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=1.0), Parameter("status_rate", value=50.0)],
                                 _gravity)
    try:
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "done")
        running = [s for s in peer.status if s["status"] == "running"]
        steps = [s["steps"] for s in running]
        assert len(set(steps)) >= 3 and steps == sorted(steps) and steps[-1] > 0, steps
        for key in ("status", "steps", "t", "dropped_commands", "reason", "saturated_steps", "stale_command_steps",
                    "stale_commands", "safe_behavior_steps", "real_time_factor"):
            assert key in peer.status[-1]
        final = peer.status[-1]
        assert final["steps"] == 1000 and final["t"] == pytest.approx(1.0) and final["real_time_factor"] > 0
        assert final["dropped_commands"] == final["saturated_steps"] == final["stale_commands"] == 0
        assert final["stale_command_steps"] == final["safe_behavior_steps"] == 0
        _spin(executor, lambda: peer.diagnostics and peer.diagnostics[-1].message == "done")
        assert all(d.level == DiagnosticStatus.OK for d in peer.diagnostics)
        d = peer.diagnostics[-1]
        assert d.name == DIAGNOSTIC_NAME == "rpp_sim: simulation" and d.hardware_id == HARDWARE_ID == "rpp"
        values = {kv.key: kv.value for kv in d.values}
        assert values["steps"] == "1000" and values["saturated_steps"] == "0" and values["status"] == "done"
    finally:
        _close(executor, sim, peer.node)


def test_diagnostics_go_from_ok_to_error_when_the_run_fails(ros_context):
    """A controller that stops answering: OK while running, ERROR (with the reason) once
    the lockstep timeout fails the run."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("command_timeout", value=0.3),
                                           Parameter("diagnostic_period", value=0.05)],
                                 lambda k, msg: _gravity(k, msg) if k < 100 else None)
    try:
        _spin(executor, lambda: sim.finished)
        _spin(executor, lambda: peer.diagnostics and peer.diagnostics[-1].level == DiagnosticStatus.ERROR)
        levels = [d.level for d in peer.diagnostics]
        assert levels[0] == DiagnosticStatus.OK and levels.count(DiagnosticStatus.OK) >= 2
        assert "failed" in peer.diagnostics[-1].message and topics.EFFORT_COMMAND in peer.diagnostics[-1].message
    finally:
        _close(executor, sim, peer.node)


def test_the_final_state_at_the_duration_is_published(ros_context):
    """0.2 s at dt = 1 ms: 200 steps, 201 states (t = 0 ... 0.2 s), each answered; the
    run is done when the answer to the last one comes, and that answer is not applied."""
    context, _ = ros_context
    sim, peer, executor = _graph(context, [Parameter("duration", value=0.2)], _gravity)
    try:
        _spin(executor, lambda: peer.status and peer.status[-1]["status"] == "done")
        assert len(peer.states) == 201 and peer.status[-1]["steps"] == 200
        stamps = [_stamp_ns(s) for s in peer.states]
        assert stamps[-1] == 200_000_000 and stamps == [k * 1_000_000 for k in range(201)]
        assert sim.sim.step_count == 200 and sim.sim.t == pytest.approx(0.2)
    finally:
        _close(executor, sim, peer.node)
