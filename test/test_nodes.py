"""Node behaviour over DDS: malformed commands, missing controllers, real-time mode,
the simulator's services, every shipped scenario, and the rpp command."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from rpp_control.scenario import Scenario, available_scenarios
from rpp_msgs_py import convert, topics
from rpp_msgs_py.dds import DomainLease, localhost_env
from rpp_sim.sim_node import SimNode


def _spin(executor, until, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not until():
        executor.spin_once(timeout_sec=0.01)
        assert time.monotonic() < deadline, "timed out"


def test_malformed_commands_never_reach_the_dynamics(ros_context):
    """A hand-written controller answers every state, but steps 10-12 with NaN, two
    joints, wrong names: each is dropped with its reason, those steps run the brake,
    and the simulator keeps stepping to the end. Before answering state 20 it also sends
    bytes that are no JointState at all: dropped, and state 20 waits for its answer."""
    context, _ = ros_context
    sim = SimNode(context=context, parameter_overrides=[Parameter("duration", value=0.05)])
    peer = Node("rogue_controller", context=context)
    pub = peer.create_publisher(JointState, topics.EFFORT_COMMAND, topics.STREAM_QOS)
    states: list[JointState] = []
    bad = {10: ([0.0, float("nan"), 0.0], sim.model.joint_names), 11: ([0.0, 0.0], sim.model.joint_names[:2]),
           12: ([0.0, 0.0, 0.0], ("a", "b", "c"))}

    def answer(msg: JointState) -> None:
        k = len(states)
        states.append(msg)
        effort, names = bad.get(k, (list(sim.model.gravity(np.array(msg.position))), sim.model.joint_names))
        cmd = convert.joint_state(names, 0.0, effort=effort)
        cmd.header.stamp = msg.header.stamp
        if k == 20:
            pub.publish(b"\x00\x01\x00\x00" + b"\xff" * 12)   # raw bytes go out as they are
        pub.publish(cmd)

    peer.create_subscription(JointState, topics.JOINT_STATES, answer, topics.STREAM_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer)
    _spin(executor, lambda: sim.finished)
    assert sim.status == "done" and sim.sim.step_count == 50 and len(states) == 51    # + the state at t = 0.05 s
    assert sim.dropped_commands == 4 and "overruns the message" in sim.last_drop_reason
    efforts = np.array([s.effort for s in states])
    assert np.all(np.isfinite(efforts))
    qdot = np.array([s.velocity for s in states])
    for k in (10, 11, 12):   # the effort at state k+1 is what was applied over step k: the brake
        assert np.allclose(efforts[k + 1], -5.0 * qdot[k], atol=1e-12)
    q = np.array([s.position for s in states])
    assert np.allclose(efforts[21], sim.model.gravity(q[20]), atol=1e-12)   # state 20 got its real answer
    executor.shutdown(timeout_sec=0)
    sim.destroy_node()
    peer.destroy_node()


def test_lockstep_without_a_controller_stops_with_an_error_naming_the_topic(ros_context):
    context, _ = ros_context
    sim = SimNode(context=context, parameter_overrides=[Parameter("command_timeout", value=0.3),
                                                        Parameter("min_subscribers", value=0)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    started = time.monotonic()
    _spin(executor, lambda: sim.finished, timeout=5.0)
    assert sim.status == "failed" and topics.EFFORT_COMMAND in sim.reason
    assert time.monotonic() - started < 2.0
    executor.shutdown(timeout_sec=0)
    sim.destroy_node()


def test_sigint_in_the_middle_of_a_lockstep_run_ends_each_node_cleanly():
    """SIGINT shuts rclpy's context down at any moment, often inside the 1 kHz callback:
    the node must exit with code 0 and no traceback, first the controller, then the sim."""
    with DomainLease() as domain_id:
        env = localhost_env(domain_id)
        sim = subprocess.Popen([sys.executable, "-m", "rpp_sim.sim_node", "--ros-args", "-p", "duration:=60.0"],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        ctrl = subprocess.Popen([sys.executable, "-m", "rpp_control.controller_node"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            time.sleep(4.0)                       # start-up, discovery, then stepping at ~1 kHz
            assert sim.poll() is None and ctrl.poll() is None
            for proc in (ctrl, sim):
                proc.send_signal(subprocess.signal.SIGINT)
                out, _ = proc.communicate(timeout=20)
                assert proc.returncode == 0 and "Traceback" not in out, out[-2000:]
        finally:
            for proc in (ctrl, sim):
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()


def test_realtime_holds_a_fresh_command_then_brakes_never_a_stale_torque(ros_context):
    """Real time: one command (5 N m on theta1) is applied while fresh; once it is older
    than command_timeout every step applies the brake, -brake_damping * qdot."""
    context, _ = ros_context
    sim = SimNode(context=context, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("min_subscribers", value=1),
        Parameter("command_timeout", value=0.05), Parameter("brake_damping", value=2.0)])
    peer = Node("one_shot_controller", context=context)
    pub = peer.create_publisher(JointState, topics.EFFORT_COMMAND, topics.STREAM_QOS)
    states: list[JointState] = []
    peer.create_subscription(JointState, topics.JOINT_STATES, states.append, topics.STREAM_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer)
    _spin(executor, lambda: len(states) >= 5)
    pub.publish(convert.joint_state(sim.model.joint_names, 0.0, effort=[5.0, 0.0, 0.0]))
    _spin(executor, lambda: len(states) >= 400)
    executor.shutdown(timeout_sec=0)
    sim.destroy_node()
    peer.destroy_node()
    effort = np.array([s.effort for s in states])
    qdot = np.array([s.velocity for s in states])
    held = np.flatnonzero(np.all(effort == [5.0, 0.0, 0.0], axis=1))
    assert held.size > 0                                   # the command was applied while fresh
    last_held = held[-1]
    assert np.all(np.diff(held) == 1)                      # one contiguous stretch, then never again
    after = np.arange(last_held + 1, len(states))
    assert after.size > 100
    assert np.allclose(effort[after], -2.0 * qdot[after - 1], atol=1e-12)   # the brake, on the previous state


def test_pause_resume_and_reset_services(rpp_harness):
    with rpp_harness.start(Scenario.load("exp1_joint_pd_step"), duration=1.0) as live:
        live.spin_until_sim_time(0.2)
        assert live.trigger("/rpp_sim/pause").success
        live.spin_until(lambda: live.status["status"] == "paused")
        held = live.status["steps"]
        wait = time.monotonic() + 0.3
        live.spin_until(lambda: time.monotonic() > wait)
        assert live.status["steps"] == held                     # nothing steps while paused
        assert not live.trigger("/rpp_sim/pause").success       # already paused: refused, with a message
        assert live.trigger("/rpp_sim/resume").success
        live.spin_until_sim_time(0.5)
        assert live.trigger("/rpp_sim/reset").success
        result = live.finish()
    t = result.t
    assert np.count_nonzero(t == 0.0) == 2                       # the start, and the reset
    assert result.steps == 1000 and np.allclose(result.q[-1], [0.3, -0.1, 0.1], atol=0.02)


def test_publish_rates_thin_the_side_topics_and_are_checked_against_the_step_rate(rpp_harness):
    """Rates are in Hz of sim time, so the counts are exact; a rate above 1/dt is refused
    with the reason and the run keeps the old one."""
    from rpp_msgs_py.bag_reader import read_bag

    scenario = Scenario.load("exp1_joint_pd_step").with_overrides([
        "rpp_sim.publish_rate.contact_wrench=250", "rpp_sim.publish_rate.ee_pose=20",
        "rpp_controller.state_publish_rate=0"])
    with rpp_harness.start(scenario, duration=0.4) as live:
        live.spin_until_sim_time(0.1)
        (res,) = live.set_parameters("rpp_sim", **{"publish_rate.ee_pose": 5000.0})
        assert not res.successful and "faster than the step rate 1/dt = 1000 Hz" in res.reason
        (res,) = live.set_parameters("rpp_controller", state_publish_rate=-1.0)
        assert not res.successful and "out of range" in res.reason     # the descriptor's range
        assert live.get_parameters("rpp_sim", "publish_rate.ee_pose") == [20.0]
        result = live.finish()
    counts = {t: len(v) for t, v in read_bag(result.bag).items()}
    # 400 steps, 401 states (t = 0 ... 0.4 s, each answered): the end state opens one more period of each rate
    assert counts[topics.JOINT_STATES] == counts[topics.EFFORT_COMMAND] == 401
    assert counts[topics.CONTACT_WRENCH] == 101 and counts[topics.EE_POSE] == 9 and counts[topics.CLOCK] == 41
    assert counts[topics.CONTROLLER_REFERENCE] == counts[topics.CONTROLLER_ERROR] == 401
    # the thinned wrench is the first of each 4 ms period: stamps 0, 4, 8 ... ms
    assert np.allclose(np.diff(result.signals["contact_wrench"]["t"]), 0.004)


@pytest.mark.parametrize("name", available_scenarios())
def test_every_shipped_scenario_loads_and_runs(rpp_harness, name):
    scenario = Scenario.load(name)
    assert scenario.duration > 0 and scenario.description
    result = rpp_harness.run(scenario, duration=0.2)
    steps = round(0.2 / scenario.node_parameters("rpp_sim").get("dt", 1e-3))
    assert result.status["status"] == "done" and result.steps == steps and len(result.q) == steps + 1
    assert np.all(np.isfinite(result.command))


def test_rpp_run_prints_a_summary_and_writes_the_bag(tmp_path):
    with DomainLease() as domain:
        out = subprocess.run([sys.executable, "-m", "rpp_control.cli", "run", "exp1_joint_pd_step", "--duration", "0.5",
                              "--bag", str(tmp_path / "run.mcap"), "--set", "rpp_controller.joint_pd.kp=[500,380,250]",
                              "--json"], capture_output=True, text=True, env=localhost_env(domain), timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout[out.stdout.index("{"):])
    assert summary["status"] == "done" and summary["steps"] == 500
    assert (tmp_path / "run.mcap").stat().st_size > 10_000
    assert summary["max_torque"][0] > 100, out.stderr[-3000:]    # the step's first commands are in the bag


def test_rpp_model_prints_the_report_quantities():
    out = subprocess.run([sys.executable, "-m", "rpp_control.cli", "model", "--q", "0.1", "-0.1", "0.1"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "0.646753" in out.stdout and "0.0648917" in out.stdout and "B(q)" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "rpp_control.cli", "run", "no_such_scenario"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no scenario 'no_such_scenario'" in bad.stderr
