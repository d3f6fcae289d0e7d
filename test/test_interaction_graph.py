"""Interaction control over DDS: the admittance outer loop as a node of its own (report 5.7) -
lockstep runs with the outer node stay bit-reproducible, the inner loop waits for the
compliant frame of each state (or of each outer period), a missing or killed outer node ends
the run with an error naming the topic, leaving a readable bag; in real time the inner loop
answers at once and holds a dead outer node's last frame, with a warning; the outer loop's
gains and nominal reference topic act live - and live switching between interaction and
motion laws against the wall, with the force laws' integrator seeded at switch-in."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from rpp_control.results import RunError
from rpp_control.scenario import Scenario
from rpp_msgs_py import batching, topics
from rpp_msgs_py.bag_reader import read_bag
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
    latest frame due (the repetition publishes the controller's reference for every state:
    state k's is the frame stamped floor(100 t_k) / 100, each frame differing from the one
    before); the run still rests where the series springs say, and repeats exactly."""
    scenario = Scenario.load(SOFT).with_overrides(["rpp_admittance.rate=100.0",
                                                   "rpp_controller.reference.topic_rate=100.0"])
    result = rpp_harness.run(scenario, duration=9.0)
    again = rpp_harness.run(scenario.with_overrides(["rpp_controller.state_publish_rate=0.0"]), duration=1.0)
    assert np.array_equal(result.q[:1001], again.q)          # 1000 steps: 1001 states
    used, sent = again.signals["controller_reference"], again.signals["cartesian_reference"]
    assert np.allclose(used["t"], again.t, atol=1e-9) and len(sent["t"]) == 101       # every state's; 100 Hz
    assert np.all(np.abs(np.diff(sent["x"], axis=0)).max(axis=1) > 0.0)             # each frame new
    due = np.floor(used["t"] * 100.0 + 1e-6).astype(int)                             # the latest frame due
    assert np.allclose(sent["t"][due], due / 100.0, atol=1e-9)
    for field, sent_field in (("position", "x"), ("velocity", "xdot"), ("effort", "xddot")):
        assert np.array_equal(used[field], sent[sent_field][due]), field
    frames = result.signals["cartesian_reference"]
    assert len(frames["t"]) == 901 and np.allclose(np.diff(frames["t"]), 0.01)     # t = 0 ... 9 s
    x_rest, _ = _series_rest(1.0, 1000.0, 5.0, 0.6, MODEL.ee_position(np.array([0.0, -0.1, 0.1]))[0])
    assert abs(MODEL.ee_position(result.q[-1])[0] - x_rest) < 1e-4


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
        with pytest.raises(RunError) as info:
            live.finish()
    text = str(info.value)
    assert (f"node rpp_admittance (publisher of {topics.CARTESIAN_REFERENCE_COMMAND}, which rpp_controller waits "
            "for) was killed by SIGKILL before the run ended") in text, text
    assert f"the bag {bag} holds the run so far" in text, text
    messages = read_bag(bag, [topics.JOINT_STATES, topics.CARTESIAN_REFERENCE_COMMAND])
    states, frames = messages[topics.JOINT_STATES], messages[topics.CARTESIAN_REFERENCE_COMMAND]
    assert 500 <= len(states) < 5000 and len(frames) <= len(states)
    assert all(p.poll() is not None for p in live.procs.values())       # nothing left running


def _series_rest(k_pt: float, k_p: float, k: float, x_w: float, x_d: float) -> tuple[float, float]:
    """(x, f) at rest along the normal: K_Pt and the inner K_P in series against the wall
    (control-laws.md, "Admittance"): 1/K_eff = 1/K_Pt + 1/K_P, x = (K_eff x_d + K x_w) / (K_eff + K)."""
    k_eff = 1.0 / (1.0 / k_pt + 1.0 / k_p)
    x = (k_eff * x_d + k * x_w) / (k_eff + k)
    return x, k * (x - x_w)


def test_outer_gains_are_live_and_validated_and_a_new_k_pt_moves_the_rest(rpp_harness):
    """Bad values are refused naming the field; k_pt = (2, 1, 1) set at 0.5 s is taken, and the
    run comes to the series-spring rest of the new K_Pt (not the old one's, 6 mm away). 16a
    started at rest in contact at its final nominal pose (a constant x_d) with M_t = 0.1 along x,
    so that the outer loop settles within the run (slowest pole ~4.5 /s)."""
    params = Scenario.load(SOFT).node_parameters("rpp_admittance")
    q_final = np.array(params["reference.waypoints"], dtype=float).reshape(-1, 3)[-1].tolist()
    scenario = Scenario.load(SOFT).with_overrides([
        f"rpp_sim.q0={q_final}", "rpp_admittance.reference.type=step", f"rpp_admittance.reference.q_final={q_final}",
        "rpp_admittance.m_t=[0.1, 1.0, 1.0]"])
    with rpp_harness.start(scenario, duration=3.0) as live:
        live.spin_until_sim_time(0.5)
        for change, reason in (({"m_t": [0.0, 1.0, 1.0]}, "m_t"), ({"k_pt": [1.0, -1.0, 1.0]}, "k_pt"),
                               ({"rate": 50.0}, "read-only"),
                               ({"reference.q_final": [0.0, -0.1, 0.5]}, "outside the joint limits")):
            (res,) = live.set_parameters("rpp_admittance", **change)
            assert not res.successful and reason in res.reason, (change, res.reason)
        (res,) = live.set_parameters("rpp_admittance", k_pt=[2.0, 1.0, 1.0])
        assert res.successful, res.reason
        assert live.get_parameters("rpp_admittance", "k_pt", "m_t") == [[2.0, 1.0, 1.0], [0.1, 1.0, 1.0]]
        result = live.finish()
    assert result.steps == 3000
    x_d, k_p = MODEL.ee_position(np.array(q_final))[0], 1000.0           # 16a's inner impedance.kp along x
    x_new, f_new = _series_rest(2.0, k_p, 5.0, 0.6, x_d)
    x_old, _ = _series_rest(1.0, k_p, 5.0, 0.6, x_d)
    x_e, h_e = MODEL.ee_position(result.q[-1])[0], result.signals["contact_wrench"]["force"][-1, 0]
    assert abs(x_e - x_new) < 1e-4 and abs(h_e / f_new - 1.0) < 1e-3, (x_e, x_new, h_e, f_new)
    assert abs(x_e - x_old) > 5e-3
    state = result.signals["admittance_state"]                            # z = h_e / K_Pt with the new K_Pt
    assert abs(2.0 * state["position"][-1, 0] - h_e) < 1e-3 * f_new


def test_the_outer_loops_nominal_reference_topic_is_followed(rpp_harness):
    """rpp_admittance with reference.type topic: before any nominal x_d it holds the home pose
    (with a warning); then x_d = A, later B, streamed on /rpp/admittance/reference_command. Out
    of contact (h_e = 0, z = 0) the compliant frame is the nominal bit for bit: every frame is
    home, then A, then B, in that order, and the end effector comes to B. (A goes out at the sim
    time the publisher is matched by, up to 0.5 s: the run goes on during that discovery; B 0.4 s
    of sim time after A.)"""
    from rcl_interfaces.msg import Log
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from rpp_msgs_py import convert

    home, a, b = MODEL.ee_position(np.zeros(3)), np.array([0.56, 0.0, 0.42]), np.array([0.58, 0.02, 0.40])
    scenario = Scenario.load(SOFT).with_overrides(["rpp_admittance.reference.type=topic"])
    with rpp_harness.start(scenario, duration=2.0) as live:
        pub = live.probe.create_publisher(MultiDOFJointTrajectory, topics.ADMITTANCE_REFERENCE_COMMAND,
                                          topics.STREAM_QOS)
        live.spin_until(lambda: pub.get_subscription_count() >= 2)        # rpp_admittance and the recorder
        live.spin_until_sim_time(0.2)
        sent_a = live.sim_time
        pub.publish(convert.cartesian_reference(sent_a, a, np.zeros(3), np.zeros(3)))
        live.spin_until_sim_time(sent_a + 0.4)
        pub.publish(convert.cartesian_reference(live.sim_time, b, np.zeros(3), np.zeros(3)))
        result = live.finish()
    frames = result.signals["cartesian_reference"]
    assert len(frames["t"]) == 2001 and not result.signals["contact_wrench"]["force"].any()     # never in contact
    which = np.full(len(frames["t"]), -1)
    for i, x in enumerate((home, a, b)):
        which[np.all(frames["x"] == x, axis=1)] = i
    assert np.all(which >= 0), frames["x"][which < 0][:3]                 # every frame is a nominal, exactly
    assert np.all(np.diff(which) >= 0) and set(which) == {0, 1, 2}        # home, then A, then B
    first_a, first_b = frames["t"][np.argmax(which == 1)], frames["t"][np.argmax(which == 2)]
    assert 0.2 <= sent_a <= first_a < first_b and first_b >= sent_a + 0.4
    assert not frames["xdot"].any() and not frames["xddot"].any()
    assert np.abs(MODEL.ee_position(result.q[-1]) - b).max() < 1e-3
    nominal = [m for _, m in read_bag(result.bag, [topics.ADMITTANCE_REFERENCE_COMMAND])[
        topics.ADMITTANCE_REFERENCE_COMMAND]]
    assert [convert.cartesian_arrays(m, topics.FRAME0)[0].tolist() for m in nominal] == [a.tolist(), b.tolist()]
    logs = [m for _, m in read_bag(result.bag, [topics.ROSOUT])[topics.ROSOUT] if m.name == "rpp_admittance"]
    assert any(m.level == Log.WARN and "no nominal reference" in m.msg for m in logs), [m.msg for m in logs]


def test_a_scenario_whose_controller_does_not_follow_the_outer_loop_is_refused(rpp_harness):
    scenario = Scenario.load(SOFT).with_overrides(["rpp_controller.reference.topic_rate=0.0"])
    with pytest.raises(ValueError, match="topic_rate"):
        rpp_harness.run(scenario, duration=0.1)
    with pytest.raises(ValueError, match="the nodes this scenario runs"):
        Scenario.load("exp1_joint_pd_step").with_overrides(["rpp_admittance.k_pt=[1,1,1]"])


# --- live switching against the wall ------------------------------------------------------------

@dataclass
class _Switch:
    """Where the controller took a new law: the state index, the laws, and the torques there."""

    k: int
    old: str
    new: str
    step: np.ndarray           # |command k - command k-1|
    allowed: np.ndarray        # |tau_new(k) - tau_old(k)| + |tau_old(k) - command k-1|


def _run_switches(rpp_harness, scenario: Scenario, switches: list[tuple[float, str]],
                  duration: float) -> tuple[Any, list[_Switch], list[Any]]:
    """Run ``scenario``, switching ``controller`` live at the given sim times, and replay every
    command from the recorded states and wrenches: each must be the law in force at that state,
    its state (a force law's x_r, integral, x_F) seeded at the state it first answers and carried
    from state to state as the node does. Returns the result, where each switch took effect and
    the replayed law state after each state (None for a stateless law)."""
    from rpp_control.controller_node import controller_config, controller_model, parameter_specs
    from rpp_control.laws import RobotState
    from rpp_control.trajectory import in_space

    with rpp_harness.start(scenario, duration=duration) as live:
        for t, law in switches:
            live.spin_until_sim_time(t)
            (res,) = live.set_parameters("rpp_controller", controller=law)
            assert res.successful, res.reason
        result = live.finish()
    js, cmd, wrench = result.signals["joint_states"], result.signals["effort_command"], result.signals["contact_wrench"]
    assert len(js["t"]) == len(cmd["t"]) == len(wrench["t"]) == result.steps + 1
    assert np.allclose(cmd["t"], js["t"], atol=1e-9) and np.allclose(wrench["t"], js["t"], atol=1e-9)
    values = {s.name: s.default for s in parameter_specs()}
    values.update(scenario.node_parameters("rpp_controller"))
    model = controller_model(values)
    laws = [values["controller"], *(law for _, law in switches)]
    configs = {law: controller_config({**values, "controller": law}, model) for law in laws}

    def step(law: str, k: int, internal: Any, seed: bool) -> tuple[np.ndarray, Any]:
        cfg = configs[law]
        t = round(js["t"][k] * 1e9) * 1e-9                 # as the node has it: from the stamp in ns
        state = RobotState(t, js["position"][k], js["velocity"][k], wrench["force"][k])
        if seed:
            internal = cfg.law.initial_state(model, state, cfg.gains, cfg.options)
        out = cfg.law.compute(model, state, in_space(model, cfg.reference.sample(state.t), cfg.law.space),
                              cfg.gains, cfg.options, internal)
        return out.tau, out.internal

    found: list[_Switch] = []
    internals: list[Any] = []
    current, internal = 0, None
    for k in range(result.steps + 1):
        tau, new_internal = step(laws[current], k, internal, seed=k == 0)
        if not np.allclose(cmd["effort"][k], tau, rtol=0, atol=1e-9):
            assert current + 1 < len(laws), f"the command at t = {js['t'][k]:.4f} s is not {laws[current]}'s"
            old_tau = tau
            current += 1
            tau, new_internal = step(laws[current], k, None, seed=True)       # the new law, seeded here
            np.testing.assert_allclose(cmd["effort"][k], tau, rtol=0, atol=1e-9,
                                       err_msg=f"{laws[current]} at its switch-in, t = {js['t'][k]:.4f} s")
            found.append(_Switch(k, laws[current - 1], laws[current], np.abs(cmd["effort"][k] - cmd["effort"][k - 1]),
                                 np.abs(tau - old_tau) + np.abs(old_tau - cmd["effort"][k - 1])))
        internal = new_internal
        internals.append(internal)
    assert len(found) == len(switches)
    for (t, _), switch in zip(switches, found):
        assert t <= js["t"][switch.k] < t + 0.3, (t, js["t"][switch.k])
        assert np.all(switch.step <= switch.allowed + 1e-9), (switch.step, switch.allowed)
    return result, found, internals


def test_live_switching_between_interaction_and_motion_laws_against_the_wall_is_bumpless(rpp_harness):
    """Against the stiff wall: compliance (at rest in contact) -> impedance (reads h_e: its
    wrench subscription starts at the switch, and the writer's history gives it the wrench
    of the state being answered) -> operational PD (a motion law). Every command is what
    the law in force computes at that state with that state's h_e, so the torque steps by
    no more than the two laws differ at the same state (they rest at different points:
    their K_P differ)."""
    result, (first, _), _ = _run_switches(rpp_harness, Scenario.load("exp14_compliance_stiff_wall"),
                                       [(2.5, "impedance"), (3.3, "operational_pd")], 4.0)
    assert result.signals["contact_wrench"]["force"][first.k, 0] > 1.5                # in contact at the switch
    assert np.abs(np.diff(result.q[first.k - 200:first.k], axis=0)).max() < 1e-7    # at rest in contact before it


@pytest.mark.parametrize("name, first_law, new_law, t_switch, duration", [
    ("exp18_force_pi", "operational_pd", "force", 1.0, 2.0),
    ("exp20_parallel_pi", "compliance", "parallel", 2.0, 3.0)], ids=["operational_pd-to-force-pi",
                                                                      "compliance-to-parallel-pi"])
def test_switching_in_a_pi_force_law_against_the_wall_seeds_its_integrator(rpp_harness, name, first_law, new_law,
                                                                           t_switch, duration):
    """A motion or compliance law pushing into the wall (x_d = FK(0.1, -0.1, 0.1) beyond it),
    then the experiment's PI force law switched in live. The command at the switch is the new
    law's from that state with its seeded state (x_r = FK(q), a zero integral), every later one
    the law carried on from there (so its integral accumulates from the switch), and the
    torque steps by no more than the new law's command differs from the old one's at that
    state. The seeding is control-laws.md's (the integrator starts at zero): x_F then steps by
    K_F (f_d - h_e), the law's own proportional answer to the force error it meets (the
    laws' docstring, _ForceLaw); the published x_F says so."""
    scenario = Scenario.load(name).with_overrides([
        f"rpp_controller.controller={first_law}", "rpp_controller.reference.type=step",
        "rpp_controller.reference.space=operational", "rpp_controller.reference.points_space=joint",
        "rpp_controller.reference.q_final=[0.1, -0.1, 0.1]"])
    result, (switch,), internals = _run_switches(rpp_harness, scenario, [(t_switch, new_law)], duration)
    assert (switch.old, switch.new) == (first_law, new_law)
    gains = scenario.node_parameters("rpp_controller")
    f_d, k_f = gains[f"{new_law}.f_d"][0], gains[f"{new_law}.kf"][0]
    h_e = result.signals["contact_wrench"]["force"][switch.k, 0]
    assert h_e > 0.05                                                        # pushing into the wall
    # seeded at the switch: x_r = FK(q_k) (force; none for parallel), a zero integral, and x_F
    # = x_r + K_F (f_d - h_e): the P term's step; then the integral grows from zero
    seeded = internals[switch.k]
    x_r = MODEL.ee_position(result.q[switch.k]) if new_law == "force" else np.zeros(3)
    assert np.array_equal(seeded.integral, np.zeros(3)) and abs(seeded.t - result.t[switch.k]) < 1e-12
    assert abs(seeded.x_F[0] - (x_r[0] + k_f * (f_d - h_e))) < 1e-12 and np.array_equal(seeded.x_F[1:], x_r[1:])
    later = internals[switch.k + int(round(0.5 / (result.t[1] - result.t[0])))]
    assert 0.0 < abs(later.integral[0]) and abs(gains[f"{new_law}.ki"][0] * later.integral[0]) <= 0.25
    # the node published that same law state (x_F at 100 Hz) from the switch on
    state = result.signals["controller_state"]
    rows = np.searchsorted(result.t, state["t"] - 1e-9)
    assert len(rows) > 50 and rows[0] >= switch.k
    assert np.array_equal(state["position"], np.array([internals[k].x_F for k in rows]))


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


def _fresh_fraction_until(result, t: float) -> float:
    """The simulator's fresh fraction over its steps up to sim time ``t``: from the last status
    it published by then (the status counts fresh and stale command steps since the start)."""
    import json

    statuses = [json.loads(m.data) for _, m in read_bag(result.bag, [topics.SIM_STATUS])[topics.SIM_STATUS]]
    last = [s for s in statuses if "fresh_command_steps" in s and 0.0 < s["t"] <= t][-1]
    return last["fresh_command_steps"] / (last["fresh_command_steps"] + last["stale_command_steps"])


#: Inner impedance gains that tolerate a real-time loop's latency on a loaded machine (the
#: experiments' 100 rad/s axes, M_d = 0.1 with K_P = 1000, diverge when commands lag by tens of ms).
GENTLE_IMPEDANCE = ["rpp_controller.impedance.md=[1.0, 1.0, 1.0]", "rpp_controller.impedance.kp=[300.0, 300.0, 300.0]",
                    "rpp_controller.impedance.kd=[35.0, 35.0, 35.0]"]


def test_in_real_time_the_inner_loop_answers_at_once_and_holds_a_dead_outer_nodes_last_frame(rpp_harness):
    """16a in real time (inner gains GENTLE_IMPEDANCE), nodes as processes, the controller's
    reference.topic_sync left at auto: it learns from the simulator's status that the run is
    real time and answers each state at once with the latest compliant frame (waiting for each
    state's own frame missed nearly every deadline: 0.05 % fresh steps); its own info line on
    /rosout says so. Its fresh fraction is printed, not asserted: how many answers meet their
    deadline is the machine's timing, which bench/bench_realtime.py measures.
    At 2.5 s rpp_admittance is killed: the run goes on to its end (the harness's warning says
    so), commands keep coming, the controller holds the last frame it received, at rest
    (velocity and acceleration zeroed), and warns after reference.topic_timeout on /rosout."""
    from rcl_interfaces.msg import Log

    realtime, duration, t_kill = ["rpp_sim.mode=realtime", *GENTLE_IMPEDANCE], 4.0, 2.5
    scenario = Scenario.load(SOFT).with_overrides(realtime + ["rpp_controller.reference.topic_timeout=0.5"])
    with rpp_harness.start(scenario, duration=duration, processes=True) as live:
        live.spin_until_sim_time(t_kill)
        live.procs["rpp_admittance"].kill()
        result = live.finish()
    assert result.status["status"] == "done" and result.steps == 4000
    # the outer node's death: a warning of the run, not its end
    (warning,) = result.warnings
    assert warning.startswith(f"node rpp_admittance (publisher of {topics.CARTESIAN_REFERENCE_COMMAND}, which "
                              "rpp_controller waits for) was killed by SIGKILL") and "the run went on" in warning
    assert result.summary()["warnings"] == [warning]
    frames, used = result.signals["cartesian_reference"], result.signals["controller_reference"]
    t_last = frames["t"][-1]
    assert t_kill - 0.1 <= t_last <= t_kill + 0.2
    commands = result.signals["effort_command"]["t"]
    after = result.t > t_last + 0.1
    # commands keep coming to the end; how many of the steps get one is the machine's timing (one CI
    # run recorded 404 answers for 1400 steps after the kill, a fresh clone's run 1367)
    assert np.sum(commands > t_last + 0.1) >= 0.1 * np.sum(after) and commands[-1] >= duration - 0.05
    held = used["t"] > t_last + 0.1
    assert held.sum() > 100
    x_held = used["position"][held][0]
    assert all(np.array_equal(x, x_held) for x in used["position"][held])                     # one frame held
    # ... the outer loop's last: the frame the recorder got last or one a few of the frame's 1 ms
    # steps from it (the kill may come between the frame's delivery to the controller and to the
    # recorder, which gets the frames in batches: a killed node's last batch never goes out)
    x_last, x_step = frames["x"][-1], np.linalg.norm(frames["x"][-1] - frames["x"][-2])
    assert np.linalg.norm(x_held - x_last) <= (25 + batching.BATCH_SIZE) * x_step, (x_held, x_last, x_step)
    assert not used["velocity"][-1].any() and not used["effort"][-1].any()                     # at rest
    logs = [m for _, m in read_bag(result.bag, [topics.ROSOUT])[topics.ROSOUT] if m.name == "rpp_controller"]
    assert any(m.level == Log.INFO and "steps in real time: not waiting" in m.msg for m in logs)
    stale = [m for m in logs if m.level == Log.WARN and "holding the last one" in m.msg]
    assert len(stale) == 1 and topics.CARTESIAN_REFERENCE_COMMAND in stale[0].msg
    print(f"fresh fraction: until the kill {_fresh_fraction_until(result, t_kill):.4f}, "
          f"whole run {result.status['fresh_fraction']:.4f}")
