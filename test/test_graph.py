"""The graph over DDS in the launch-free harness: the report's experiments 1, 2, 6, 7,
live switching, bad parameters, lockstep determinism, nodes as processes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import fsolve

from rpp_control.controller_node import controller_config, parameter_specs
from rpp_control.laws import LAWS, JointPDGravity, RobotState
from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.bag_reader import read_bag
from rpp_sim.model import RppModel

Q_D = np.array([0.3, -0.1, 0.1])


def test_exp1_pd_gravity_reaches_the_step(rpp_harness):
    result = rpp_harness.run(Scenario.load("exp1_joint_pd_step"))
    assert result.status["status"] == "done"
    assert result.steps == 4000
    assert len(result.q) == result.steps + 1      # one /joint_states message per state, t = 0 ... 4 s, none dropped
    assert np.all(np.abs(result.q[-1] - Q_D) < 1e-3)
    assert np.all(np.abs(result.error[-1]) < 1e-3)


def test_exp2_without_gravity_settles_where_kp_error_balances_gravity(rpp_harness):
    result = rpp_harness.run(Scenario.load("exp2_joint_pd_no_gravity"))
    model, kp = RppModel(), np.array([400.0, 380.0, 250.0])
    q_ss = fsolve(lambda q: kp * (Q_D - q) - model.gravity(q), Q_D, xtol=1e-10)
    assert np.abs(kp * (Q_D - q_ss) - model.gravity(q_ss)).max() < 1e-9
    assert np.allclose(result.q[-1], q_ss, atol=2e-5)
    offset = Q_D - q_ss
    assert 0.015 < offset[0] < 0.02                # the report's ~0.017 rad on theta1
    assert abs(offset[1]) < 1e-12                  # joint 2 never carries gravity
    assert 1e-5 < offset[2] < 1e-3                 # tiny on d3


def test_exp6_inverse_dynamics_tracks_the_quintic(rpp_harness):
    result = rpp_harness.run(Scenario.load("exp6_inverse_dynamics_quintic"))
    assert result.steps == 5000
    assert np.all(np.abs(result.error).max(axis=0) < 1e-3)
    # it is the quintic it tracks: at the middle waypoint (t = 3 s) q_d = (0.3, -0.1, 0.1)
    k = int(np.argmin(np.abs(result.signals["controller_reference"]["t"] - 3.0)))
    assert np.allclose(result.q_d[k], Q_D, atol=1e-9)


def test_exp7_wrong_masses_show_on_joint_3(rpp_harness):
    exact = rpp_harness.run(Scenario.load("exp6_inverse_dynamics_quintic"))
    wrong = rpp_harness.run(Scenario.load("exp7_inverse_dynamics_wrong_masses"))
    err_exact, err_wrong = np.abs(exact.error).max(axis=0), np.abs(wrong.error).max(axis=0)
    assert err_wrong[2] > 1e-3 and err_wrong[2] > 50 * err_exact[2]   # joint 3 clearly affected
    assert err_wrong[1] < 1e-3                                         # m2 was right: d2 still tracks


def _law_torque(name: str, values: dict, model: RppModel, t: float, q, qdot) -> np.ndarray:
    cfg = controller_config(values, model)
    ref = cfg.reference.sample(t)
    return LAWS[name].compute(model, RobotState(t, q, qdot), ref, cfg.gains, cfg.options, None).tau


def test_live_switch_is_bumpless_and_uses_the_new_law(rpp_harness):
    """Through the parameter services: PD -> inverse dynamics at rest (t = 2 s), a new step
    target (t = 2.2 s), back to PD mid-transient (t = 2.5 s). Every command is what the law
    in force computes at the state it answers (no spike of its own), and at rest the
    switch moves the torque by nothing."""
    scenario = Scenario.load("exp1_joint_pd_step")
    target_b = [0.2, -0.05, 0.05]
    with rpp_harness.start(scenario, duration=3.0) as live:
        for t, change in ((2.0, {"controller": "inverse_dynamics"}), (2.2, {"reference.q_final": target_b}),
                          (2.5, {"controller": "joint_pd"})):
            live.spin_until_sim_time(t)
            (res,) = live.set_parameters("rpp_controller", **change)
            assert res.successful, res.reason
        assert live.get_parameters("rpp_controller", "controller", "reference.q_final") == ["joint_pd", target_b]
        result = live.finish()
    cmd, js = result.signals["effort_command"], result.signals["joint_states"]
    assert len(cmd["t"]) == len(js["t"]) == 3001          # 3000 steps: t = 0 ... 3 s, each state answered
    values = {s.name: s.default for s in parameter_specs()}
    values.update(scenario.node_parameters("rpp_controller"))
    model = RppModel()
    phases = [("joint_pd", list(Q_D)), ("inverse_dynamics", list(Q_D)), ("inverse_dynamics", target_b),
              ("joint_pd", target_b)]

    def phases_matching(k: int) -> set[int]:
        state = (js["t"][k], js["position"][k], js["velocity"][k])
        return {i for i, (law, target) in enumerate(phases)
                if np.allclose(cmd["effort"][k], _law_torque(law, {**values, "controller": law,
                               "reference.q_final": target}, model, *state), rtol=0, atol=1e-9)}

    matching = [phases_matching(k) for k in range(3001)]
    s2 = next(k for k, m in enumerate(matching) if m == {2})   # new target under inverse dynamics
    s3 = next(k for k, m in enumerate(matching) if m == {3})   # back to PD, mid-transient
    # Each change lands after the sim time it was sent at, within the service round trip
    # (how many steps that is depends on how fast the loop runs).
    assert 2200 <= s2 < 2500 <= s3 < 2900
    expected = [0] * 2000 + [1] * (s2 - 2000) + [2] * (s3 - s2) + [3] * (3001 - s3)
    assert all(e in m for e, m in zip(expected, matching))
    # At rest both laws command g(q): the switch to inverse dynamics leaves no step in the torque.
    assert np.abs(np.diff(cmd["effort"][1990:2100], axis=0)).max() < 1e-6
    # The changes are in the bag, on /parameter_events.
    events = [m for _, m in read_bag(result.bag, [topics.PARAMETER_EVENTS])[topics.PARAMETER_EVENTS]]
    switches = [p.value.string_value for e in events if e.node == "/rpp_controller"
                for p in e.changed_parameters if p.name == "controller"]
    assert switches == ["inverse_dynamics", "joint_pd"]


BAD_PARAMETERS = [
    ({"controller": "pid_deluxe"}, "must be one of"),
    ({"joint_pd.kp": [400.0, 380.0]}, "joint_pd.kp must have 3 values"),
    ({"joint_pd.kp": [400.0, -1.0, 250.0]}, "must be >= 0"),
    ({"joint_pd.kd": [30.0, float("nan"), 15.0]}, "must be finite"),
    ({"joint_pd.kp": "stiff"}, "expected a list of numbers"),
    ({"joint_pd.gravity_compensation": "sometimes"}, "must be one of"),
    ({"reference.q_final": [0.3, -0.1, 0.9]}, "outside the joint limits"),
    ({"model_mass_scale": [1.0, 1.0, 1.0]}, "read-only"),
]


def test_bad_parameters_are_rejected_with_a_reason_and_the_run_goes_on(rpp_harness):
    scenario = Scenario.load("exp1_joint_pd_step")
    clean = rpp_harness.run(scenario, duration=1.0)
    with rpp_harness.start(scenario, duration=1.0) as live:
        live.spin_until_sim_time(0.3)
        for values, reason in BAD_PARAMETERS:
            (res,) = live.set_parameters("rpp_controller", **values)
            assert not res.successful and reason in res.reason, (values, res.reason)
        assert live.get_parameters("rpp_controller", "controller", "joint_pd.kp") == ["joint_pd", [400.0, 380.0, 250.0]]
        perturbed = live.finish()
    assert perturbed.steps == clean.steps == 1000
    assert np.array_equal(perturbed.q, clean.q)       # lockstep: the run went on exactly unchanged


def test_two_lockstep_runs_record_identical_trajectories(rpp_harness):
    scenario = Scenario.load("exp6_inverse_dynamics_quintic")
    first = rpp_harness.run(scenario, duration=1.0)
    second = rpp_harness.run(scenario, duration=1.0)
    assert first.steps == second.steps == 1000
    assert np.array_equal(first.q, second.q) and np.array_equal(first.qdot, second.qdot)
    assert np.array_equal(first.effort, second.effort)


def test_each_node_as_its_own_process(rpp_harness):
    result = rpp_harness.run(Scenario.load("exp1_joint_pd_step"), duration=1.0, processes=True)
    assert result.status["status"] == "done" and result.steps == 1000
    counts = {t: len(v) for t, v in read_bag(result.bag).items()}
    assert counts[topics.JOINT_STATES] == counts[topics.EFFORT_COMMAND] == 1001     # the end state too, answered
    assert counts[topics.ROBOT_DESCRIPTION] == 1
    # same physics as in one process
    in_process = rpp_harness.run(Scenario.load("exp1_joint_pd_step"), duration=1.0)
    assert np.array_equal(result.q, in_process.q)


def test_controller_with_a_wrong_model_file_fails_at_start(rpp_harness, tmp_path):
    bad = tmp_path / "robot.yaml"
    bad.write_text("l1: 0.4\nmass_of_link_one: 2.0\n")
    scenario = Scenario.load("exp1_joint_pd_step").with_overrides([f"rpp_controller.robot_parameters_file={bad}"])
    with pytest.raises(ValueError, match="unknown keys"):
        rpp_harness.run(scenario, duration=0.1)


class _WrenchEcho(JointPDGravity):
    """A test law that reads h_e: joint PD, reporting the h_e it was given as its error."""

    name = "test_wrench_echo"
    needs_wrench = True

    def compute(self, model, state, ref, gains, options, internal):
        out = super().compute(model, state, ref, gains, options, internal)
        return out.__class__(out.tau, state.h_e.copy(), out.error_dot)


def test_a_law_that_needs_h_e_gets_the_wrench_of_the_same_step(rpp_harness, monkeypatch):
    monkeypatch.setitem(LAWS, _WrenchEcho.name, _WrenchEcho())
    scenario = Scenario.load("exp1_joint_pd_step").with_overrides([
        "rpp_controller.controller=test_wrench_echo", "rpp_controller.test_wrench_echo.kp=[400,380,250]",
        "rpp_controller.test_wrench_echo.kd=[30,40,15]", "rpp_controller.state_publish_rate=0",
        "rpp_sim.wall.enabled=true", "rpp_sim.wall.position=0.6",
        "rpp_sim.wall.stiffness=200.0"])
    result = rpp_harness.run(scenario, duration=1.0)
    wrench, seen = result.signals["contact_wrench"], result.signals["controller_error"]
    assert np.array_equal(wrench["t"], seen["t"]) and len(seen["t"]) == 1001
    assert np.array_equal(wrench["force"], seen["position"])       # each law call saw its own step's h_e
    # q_d = (0.3, -0.1, 0.1) puts the end effector at x0 = 0.65 * cos(0.3) = 0.621, beyond the wall
    assert wrench["force"][-1, 0] > 1.0 and wrench["force"][0, 0] == 0.0


def test_a_run_bag_passes_the_mcap_checklist(rpp_harness):
    """The bag of a real run (nodes as processes, stopped by SIGINT) against every
    applicable item of mcap.md, with the QoS each publisher of the graph really offers."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_bag import TopicSpec, check_bag

    result = rpp_harness.run(Scenario.load("exp1_joint_pd_step"), duration=0.5, processes=True)
    stream = {"reliability": "reliable", "durability": "volatile"}
    latched = {"reliability": "reliable", "durability": "transient_local"}
    expected = {
        topics.JOINT_STATES: TopicSpec("sensor_msgs/msg/JointState", **stream),
        topics.EFFORT_COMMAND: TopicSpec("sensor_msgs/msg/JointState", **stream),
        topics.CONTROLLER_REFERENCE: TopicSpec("sensor_msgs/msg/JointState", **stream),
        topics.CONTROLLER_ERROR: TopicSpec("sensor_msgs/msg/JointState", **stream),
        topics.CONTROLLER_STATE: TopicSpec("sensor_msgs/msg/JointState", **stream),
        topics.CONTACT_WRENCH: TopicSpec("geometry_msgs/msg/WrenchStamped", reliability="reliable",
                                         durability="transient_local"),
        topics.EE_POSE: TopicSpec("geometry_msgs/msg/PoseStamped", **stream),
        topics.CLOCK: TopicSpec("rosgraph_msgs/msg/Clock", **stream),
        topics.ROBOT_DESCRIPTION: TopicSpec("std_msgs/msg/String", **latched),
        topics.SIM_STATUS: TopicSpec("std_msgs/msg/String", **latched),
        topics.DIAGNOSTICS: TopicSpec("diagnostic_msgs/msg/DiagnosticArray", **stream),
        topics.PARAMETER_EVENTS: TopicSpec("rcl_interfaces/msg/ParameterEvent"),
        topics.ROSOUT: TopicSpec("rcl_interfaces/msg/Log"),
    }
    contents = check_bag(result.bag, expected)
    assert contents is not None
    counts = {t: len(v) for t, v in read_bag(result.bag).items()}
    # every state (500 steps: t = 0 ... 0.5 s): the loop's data; at the default 100 Hz of sim
    # time: one message per 10 steps, and the end state's
    assert counts[topics.JOINT_STATES] == counts[topics.EFFORT_COMMAND] == counts[topics.CONTACT_WRENCH] == 501
    assert counts[topics.EE_POSE] == counts[topics.CLOCK] == 51
    assert counts[topics.CONTROLLER_REFERENCE] == counts[topics.CONTROLLER_ERROR] == 51


def test_references_from_the_topic(rpp_harness):
    """reference.type: topic follows /rpp/reference_command (position, velocity, acceleration)."""
    from sensor_msgs.msg import JointState

    from rpp_msgs_py import convert

    scenario = Scenario.load("exp1_joint_pd_step").with_overrides(["rpp_controller.reference.type=topic"])
    target = [0.2, -0.05, 0.05]
    with rpp_harness.start(scenario, duration=3.0) as live:
        pub = live.probe.create_publisher(JointState, topics.REFERENCE_COMMAND, topics.STREAM_QOS)
        live.spin_until_sim_time(0.5)
        pub.publish(convert.joint_state(("theta1", "d2", "d3"), 0.0, target))
        pub.publish(convert.joint_state(("a", "b", "c"), 0.0, [9.0, 9.0, 9.0]))   # dropped: wrong names
        result = live.finish()
    assert np.allclose(result.q_d[0], 0.0)                      # before any reference: hold q = 0
    assert np.allclose(result.q_d[-1], target)
    assert np.allclose(result.q[-1], target, atol=1e-3)
