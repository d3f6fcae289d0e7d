"""Interaction control over DDS: the admittance outer loop as a node of its own (report 5.7) -
lockstep runs with the outer node stay bit-reproducible, the inner loop waits for the
compliant frame of each state (or of each outer period), a missing or killed outer node ends
the run with an error naming the topic, leaving a readable bag - and live switching between
interaction and motion laws against the wall."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rpp_control.harness import RunError
from rpp_control.scenario import Scenario
from rpp_msgs_py import topics
from rpp_msgs_py.bag import read_bag
from rpp_sim.model import RppModel

MODEL = RppModel()
SOFT = "exp16a_admittance_soft_wall"


def test_an_admittance_run_is_bit_identical_to_its_repetition_with_the_nodes_as_processes(rpp_harness):
    scenario = Scenario.load(SOFT)
    first = rpp_harness.run(scenario, duration=2.5, processes=True)
    second = rpp_harness.run(scenario, duration=2.5, processes=True)
    assert first.steps == second.steps == 2500
    for key in ("joint_states", "effort_command"):
        for field in ("position", "velocity", "effort"):
            assert np.array_equal(first.signals[key][field], second.signals[key][field]), (key, field)
    frames_1, frames_2 = first.signals["cartesian_reference"], second.signals["cartesian_reference"]
    assert len(frames_1["t"]) == 2501                          # one compliant frame per state, t = 0 ... 2.5 s
    assert np.array_equal(frames_1["x"], frames_2["x"]) and np.array_equal(frames_1["xddot"], frames_2["xddot"])
    # the run is in contact by then, so the outer loop is doing something
    assert first.signals["contact_wrench"]["force"][:, 0].max() > 0.01
    assert np.abs(first.signals["admittance_state"]["position"][-1, 0]) > 0.01


def test_each_command_answers_the_compliant_frame_of_its_own_state(rpp_harness):
    """In lockstep the controller's reference at state k is x_t stamped t_k: the reference
    it publishes (at 100 Hz) equals the frame the outer node sent for that stamp."""
    result = rpp_harness.run(Scenario.load(SOFT), duration=1.0)
    frames, used = result.signals["cartesian_reference"], result.signals["controller_reference"]
    by_stamp = {round(t * 1e9): x for t, x in zip(frames["t"], frames["x"])}
    assert len(used["t"]) == 101          # 100 Hz, t = 0 ... 1 s
    for t, x in zip(used["t"], used["position"]):
        assert np.array_equal(x, by_stamp[round(t * 1e9)])


def test_a_slower_outer_loop_is_followed_at_its_rate(rpp_harness):
    """rate 100 Hz outer, 1 kHz inner: one compliant frame per 10 states, every state uses the
    latest frame due; the run still rests where the series springs say, and repeats exactly."""
    scenario = Scenario.load(SOFT).with_overrides(["rpp_admittance.rate=100.0",
                                                   "rpp_controller.reference.topic_rate=100.0"])
    result = rpp_harness.run(scenario, duration=9.0)
    again = rpp_harness.run(scenario, duration=1.0)
    assert np.array_equal(result.q[:1001], again.q)          # 1000 steps: 1001 states
    frames = result.signals["cartesian_reference"]
    assert len(frames["t"]) == 901 and np.allclose(np.diff(frames["t"]), 0.01)     # t = 0 ... 9 s
    k_pt, k_p, k, x_w = 1.0, 1000.0, 5.0, 0.6
    x_d = MODEL.ee_position(np.array([0.0, -0.1, 0.1]))[0]
    k_eff = 1.0 / (1.0 / k_pt + 1.0 / k_p)
    assert abs(MODEL.ee_position(result.q[-1])[0] - (k_eff * x_d + k * x_w) / (k_eff + k)) < 1e-4


def test_a_missing_outer_node_stops_a_lockstep_run_naming_the_topic(rpp_harness):
    """The controller follows a synchronised reference topic that nobody publishes: the state
    waits, the controller logs which topic it waits for, and the simulator stops the run."""
    scenario = Scenario.load("exp15a_impedance_soft_wall").with_overrides([
        "rpp_controller.reference.type=topic", "rpp_controller.reference.topic_rate=1000.0",
        "rpp_controller.reference.topic_timeout=0.3", "rpp_sim.command_timeout=1.0"])
    with pytest.raises(RunError) as info:
        rpp_harness.run(scenario, duration=1.0)
    text = str(info.value)
    assert "simulator failed" in text and topics.EFFORT_COMMAND in text
    assert f"no reference on {topics.CARTESIAN_REFERENCE_COMMAND}" in text and "rpp_admittance" in text


def test_killing_the_outer_node_mid_run_ends_it_with_a_clear_error_and_a_readable_bag(rpp_harness, tmp_path):
    bag = tmp_path / "killed.mcap"
    live = rpp_harness.start(Scenario.load(SOFT), duration=5.0, processes=True, bag=bag)
    with live:
        live.spin_until_sim_time(0.5)
        live.procs["rpp_admittance"].kill()
        with pytest.raises(RunError, match="node rpp_admittance was killed by SIGKILL"):
            live.finish()
    messages = read_bag(bag, [topics.JOINT_STATES, topics.CARTESIAN_REFERENCE_COMMAND])
    states, frames = messages[topics.JOINT_STATES], messages[topics.CARTESIAN_REFERENCE_COMMAND]
    assert 500 <= len(states) < 5000 and len(frames) <= len(states)
    assert all(p.poll() is not None for p in live.procs.values())       # nothing left running


def test_outer_gains_are_live_and_validated(rpp_harness):
    scenario = Scenario.load(SOFT)
    with rpp_harness.start(scenario, duration=0.5) as live:
        live.spin_until_sim_time(0.1)
        for change, reason in (({"m_t": [0.0, 1.0, 1.0]}, "m_t"), ({"k_pt": [1.0, -1.0, 1.0]}, "k_pt"),
                               ({"rate": 50.0}, "read-only"),
                               ({"reference.waypoints": [0.0, 0.0, 0.0, 1.5, 0.0, 0.0, -1.5, 0.0, 0.0]},
                                "outside the workspace")):
            (res,) = live.set_parameters("rpp_admittance", **change)
            assert not res.successful and reason in res.reason, (change, res.reason)
        (res,) = live.set_parameters("rpp_admittance", k_pt=[2.0, 1.0, 1.0])
        assert res.successful, res.reason
        assert live.get_parameters("rpp_admittance", "k_pt", "m_t") == [[2.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
        result = live.finish()
    assert result.steps == 500


def test_a_scenario_whose_controller_does_not_follow_the_outer_loop_is_refused(rpp_harness):
    scenario = Scenario.load(SOFT).with_overrides(["rpp_controller.reference.topic_rate=0.0"])
    with pytest.raises(ValueError, match="topic_rate"):
        rpp_harness.run(scenario, duration=0.1)
    with pytest.raises(ValueError, match="the nodes this scenario runs"):
        Scenario.load("exp1_joint_pd_step").with_overrides(["rpp_admittance.k_pt=[1,1,1]"])


def test_live_switching_between_interaction_and_motion_laws_against_the_wall_is_bumpless(rpp_harness):
    """Against the stiff wall: compliance (at rest in contact) -> impedance (reads h_e: its
    wrench subscription starts at the switch, and the writer's history gives it the wrench
    of the state being answered) -> operational PD (a motion law). Every command is what
    the law in force computes at that state with that state's h_e, so the torque steps by
    no more than the two laws differ at the same state (they rest at different points:
    their K_P differ)."""
    from rpp_control.controller_node import controller_config, controller_model, parameter_specs
    from rpp_control.laws import RobotState
    from rpp_control.trajectory import in_space

    scenario = Scenario.load("exp14_compliance_stiff_wall")
    with rpp_harness.start(scenario, duration=4.0) as live:
        for t, law in ((2.5, "impedance"), (3.3, "operational_pd")):
            live.spin_until_sim_time(t)
            (res,) = live.set_parameters("rpp_controller", controller=law)
            assert res.successful, res.reason
        result = live.finish()
    js, cmd, wrench = result.signals["joint_states"], result.signals["effort_command"], result.signals["contact_wrench"]
    assert len(js["t"]) == len(cmd["t"]) == len(wrench["t"]) == 4001      # t = 0 ... 4 s
    values = {s.name: s.default for s in parameter_specs()}
    values.update(scenario.node_parameters("rpp_controller"))
    model = controller_model(values)
    configs = {law: controller_config({**values, "controller": law}, model)
               for law in ("compliance", "impedance", "operational_pd")}

    def torque(law: str, k: int) -> np.ndarray:
        cfg = configs[law]
        state = RobotState(js["t"][k], js["position"][k], js["velocity"][k], wrench["force"][k])
        ref = in_space(model, cfg.reference.sample(state.t), cfg.law.space)
        return cfg.law.compute(model, state, ref, cfg.gains, cfg.options, None).tau

    law_at = []
    for k in range(0, 4000):
        matching = [law for law in configs if np.allclose(cmd["effort"][k], torque(law, k), rtol=0, atol=1e-9)]
        assert matching, f"the command at t = {js['t'][k]:.3f} s is no law's"
        law_at.append(matching)
    k1 = next(k for k, m in enumerate(law_at) if "compliance" not in m)
    k2 = next(k for k, m in enumerate(law_at) if "operational_pd" in m and "impedance" not in m)
    assert 2.5 <= js["t"][k1] < 2.8 and 3.3 <= js["t"][k2] < 3.6
    assert all("compliance" in m for m in law_at[:k1]) and all("impedance" in m for m in law_at[k1:k2])
    assert all("operational_pd" in m for m in law_at[k2:])
    assert wrench["force"][k1, 0] > 1.5                                        # in contact at the switch
    assert np.abs(np.diff(js["position"][k1 - 200:k1], axis=0)).max() < 1e-7   # at rest in contact before it
    for k in (k1, k2):
        step = np.abs(cmd["effort"][k] - cmd["effort"][k - 1])
        old, new = law_at[k - 1][0], law_at[k][0]
        assert np.all(step <= np.abs(torque(new, k) - torque(old, k)) + np.abs(torque(old, k) - cmd["effort"][k - 1])
                      + 1e-9)


def test_in_real_time_a_quiet_reference_topic_is_held_with_a_warning(rpp_harness):
    """Real time, free-running reference topic (reference.topic_rate 0): the inner loop
    follows the frames as they come, holds the last one when they stop, and says so."""
    from rcl_interfaces.msg import Log
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from rpp_msgs_py import convert

    target = MODEL.ee_position(np.array([0.1, -0.1, 0.0]))
    scenario = Scenario.load("exp9_operational_pd_gravity").with_overrides([
        "rpp_sim.mode=realtime", "rpp_controller.reference.type=topic", "rpp_controller.reference.topic_timeout=0.3",
        "rpp_controller.controller=compliance"])     # gains that tolerate a real-time loop's latency
    with rpp_harness.start(scenario, duration=4.0, processes=True) as live:    # real time: a process each
        pub = live.probe.create_publisher(MultiDOFJointTrajectory, topics.CARTESIAN_REFERENCE_COMMAND,
                                          topics.STREAM_QOS)
        live.spin_until(lambda: pub.get_subscription_count() >= 2)   # the controller and the recorder
        live.spin_until_sim_time(0.2)
        for _ in range(5):                                   # 20 ms apart, then quiet
            pub.publish(convert.cartesian_reference(0.0, target))
            deadline = time.monotonic() + 0.02
            live.spin_until(lambda: time.monotonic() > deadline)
        result = live.finish()
    assert np.abs(MODEL.ee_position(result.q[-1]) - target).max() < 1e-3        # held the last reference
    logs = [m for _, m in read_bag(result.bag, [topics.ROSOUT])[topics.ROSOUT]]
    held = [m for m in logs if m.name == "rpp_controller" and "holding the last one" in m.msg]
    assert len(held) == 1 and held[0].level == Log.WARN
