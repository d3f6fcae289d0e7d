"""rpp_sim simulates either robot of the report: the RPP arm or the 1-DoF link under
gravity of the adaptive experiment (section 5.10), I qdd + F qd + G sin q = tau.

The first tests need no DDS (the Simulation core and the parameter table's checks);
then a real SimNode runs the link in lockstep with a hand-written PD node, and the harness
refuses a scenario whose controller models another robot than the simulated one."""

from __future__ import annotations

import json

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from rpp_control.scenario import Scenario
from rpp_msgs_py import convert, topics
from rpp_sim.model import ROBOTS, Link1DofModel, RppModel, load_model
from rpp_sim.sim_node import PER_JOINT, SimNode, parameter_specs, sim_config
from rpp_sim.simulator import Disturbance, SimConfig, Simulation, Wall
from test_nodes import _spin

LINK = load_model("link1dof")
G = LINK.params.gravity_coefficient          # m g d = 1.962 N m
Q0 = 0.5


def _energy(sim: Simulation) -> float:
    return sim.model.kinetic_energy(sim.q, sim.qdot) + sim.model.potential_energy(sim.q)


def _values(given: dict | None = None) -> dict:
    """Parameter values as the node's build sees them: each spec's default, or the given
    value, coerced by the spec."""
    given = given or {}
    return {s.name: s.coerce(given.get(s.name, s.default)) for s in parameter_specs()}


def test_the_link_model_is_the_report_equation():
    assert isinstance(LINK, Link1DofModel) and LINK.joint_names == ("q",) and LINK.nq == 1
    assert G == pytest.approx(1.962) and np.allclose(LINK.fv, [0.2])
    assert np.allclose(LINK.gravity(np.array([Q0])), [G * np.sin(Q0)], atol=1e-12)


def test_link_swings_and_its_energy_decays_through_viscous_friction():
    """Zero torque from q0 = 0.5: the link swings through the bottom and back; the total
    energy never rises (beyond integration error) and ends lower after 2 s."""
    sim = Simulation(LINK, SimConfig.at_rest(1, q0=(Q0,)))
    energy, q = [_energy(sim)], [sim.q[0]]
    for _ in range(2000):
        sim.step(np.zeros(1))
        energy.append(_energy(sim))
        q.append(sim.q[0])
    energy, q = np.array(energy), np.array(q)
    assert sim.t == pytest.approx(2.0)
    assert q.min() < -0.1 and np.count_nonzero(np.diff(np.sign(q))) >= 2     # it swings, both ways
    assert np.diff(energy).max() <= 1e-6                                     # non-increasing
    assert energy[-1] < energy[0] - 0.1                                      # F qd^2 took most of it
    assert energy[0] == pytest.approx(-G * np.cos(Q0))                       # from the model: U = -G cos q


def test_link_held_by_its_gravity_torque_stays_at_rest():
    sim = Simulation(LINK, SimConfig.at_rest(1, q0=(Q0,)))
    tau = LINK.gravity(np.array([Q0]))
    assert tau[0] == pytest.approx(G * np.sin(Q0), abs=1e-12)
    for _ in range(1000):
        sim.step(tau)
    assert sim.t == pytest.approx(1.0) and abs(sim.q[0] - Q0) < 1e-9


def test_link_simulation_never_needs_kinematics():
    """Without a wall the contact wrench is zeros(3) for any robot; a wall on the link is
    refused naming wall.enabled and the robot."""
    sim = Simulation(LINK)       # default config: zeros, one per joint
    assert np.array_equal(sim.contact_wrench(), np.zeros(3))
    sim.step(np.zeros(1))
    assert np.array_equal(sim.contact_wrench(), np.zeros(3))
    with pytest.raises(ValueError, match="wall.enabled.*link1dof"):
        SimConfig.at_rest(1, wall=Wall(enabled=True)).validate(LINK)
    SimConfig(wall=Wall(enabled=True)).validate(RppModel())      # the arm has one


def test_robot_parameter_spec():
    spec = {s.name: s for s in parameter_specs()}["robot"]
    assert spec.kind == "str" and spec.default == "rpp" and spec.read_only and spec.choices == ROBOTS
    assert spec.coerce("link1dof") == "link1dof"
    with pytest.raises(ValueError, match="robot.*must be one of"):
        spec.coerce("scara")


def test_per_joint_parameters_default_to_zeros_one_per_joint():
    """... except torque_limit, whose empty default is the URDF's effort limits."""
    specs = {s.name: s for s in parameter_specs()}
    for name in PER_JOINT:
        assert specs[name].length is None and specs[name].default == []
        assert "empty" in specs[name].descriptor().description
        assert specs[name].coerce([0.1]) == [0.1] and specs[name].coerce([1, 2, 3]) == [1.0, 2.0, 3.0]
    rpp = RppModel()
    assert sim_config(_values(), rpp).validate(rpp) == SimConfig(torque_limit=(20.0, 20.0, 10.0))   # effort_max
    link = sim_config(_values({"q0": [Q0]}), LINK).validate(LINK)
    assert link == SimConfig(q0=(Q0,), qdot0=(0.0,), torque_limit=(10.0,), disturbance=Disturbance(amplitude=(0.0,)))
    assert link == SimConfig.at_rest(1, q0=(Q0,), torque_limit=(10.0,))


@pytest.mark.parametrize("name, value, robot, message", [
    ("q0", [0.1, 0.2], "link1dof", r"q0 must have 1 value \(one per joint of link1dof: \['q'\]\), got \[0.1, 0.2\]"),
    ("qdot0", [0.0, 0.0, 0.0], "link1dof", r"qdot0 must have 1 value \(one per joint of link1dof"),
    ("torque_limit", [1.0], "rpp", r"torque_limit must have 3 values \(one per joint of rpp: "
                                   r"\['theta1', 'd2', 'd3'\]\)"),
    ("disturbance.amplitude", [0.1, 0.1], "link1dof", r"disturbance.amplitude must have 1 value"),
], ids=["q0", "qdot0", "torque_limit", "disturbance.amplitude"])
def test_per_joint_parameters_of_the_wrong_length_are_rejected(name, value, robot, message):
    model = load_model(robot)
    with pytest.raises(ValueError, match=message):
        sim_config(_values({name: value}), model).validate(model)


def test_link1dof_in_lockstep_over_dds(ros_context):
    """A real SimNode simulating the link and a tiny PD node with gravity compensation,
    tau = G sin q + kp (q_d - q) - kd qdot, answering each /joint_states in lockstep.

    The gain kd is the critical damping of I s^2 + (F + kd) s + kp, 2 sqrt(I kp) - F = 4.27:
    with kd = 10 the loop is overdamped (zeta = 2.3), its slow pole at -5.16 rad/s leaving
    1.8e-3 rad of the 0.3 rad step after 1 s; critically damped, 4e-9 rad."""
    context, _ = ros_context
    kp, q_d = 50.0, 0.3
    kd = 2.0 * np.sqrt(LINK.params.inertia * kp) - LINK.params.viscous
    sim = SimNode(context=context, parameter_overrides=[Parameter("robot", value="link1dof"),
                                                        Parameter("duration", value=1.0)])
    assert sim.model.joint_names == ("q",)
    peer = Node("link_pd_controller", context=context)
    pub = peer.create_publisher(JointState, topics.EFFORT_COMMAND, topics.STREAM_QOS)
    states: list[JointState] = []
    poses: list[object] = []
    status: list[dict] = []
    description: list[str] = []

    def answer(msg: JointState) -> None:
        states.append(msg)
        q, qdot = msg.position[0], msg.velocity[0]
        cmd = convert.joint_state(["q"], 0.0, effort=[G * np.sin(q) + kp * (q_d - q) - kd * qdot])
        cmd.header.stamp = msg.header.stamp
        pub.publish(cmd)

    peer.create_subscription(JointState, topics.JOINT_STATES, answer, topics.STREAM_QOS)
    peer.create_subscription(PoseStamped, topics.EE_POSE, poses.append, topics.STREAM_QOS)
    peer.create_subscription(String, topics.SIM_STATUS, lambda m: status.append(json.loads(m.data)),
                             topics.LATCHED_QOS)
    peer.create_subscription(String, topics.ROBOT_DESCRIPTION, lambda m: description.append(m.data),
                             topics.LATCHED_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer)
    try:
        _spin(executor, lambda: status and status[-1]["status"] in ("done", "failed") and description, timeout=60.0)
        assert status[-1]["status"] == "done" and status[-1]["steps"] == 1000, status[-1]
        assert len(states) == 1001 and sim.dropped_commands == 0     # t = 0 ... 1 s: the last is the end state
        assert convert.time_ns(states[-1].header.stamp) == 1_000_000_000
        for msg in states:
            assert list(msg.name) == ["q"] and len(msg.position) == len(msg.velocity) == len(msg.effort) == 1
        assert abs(states[-1].position[0] - q_d) < 1e-3 and abs(sim.sim.q[0] - q_d) < 1e-3
        assert '<robot name="link1dof">' in description[0] and 'joint name="q"' in description[0]
        # No pose for the link, but the publisher exists (the harness waits on the recorder reading it).
        assert poses == [] and peer.count_publishers(topics.EE_POSE) == 1

        # The wall needs the arm's kinematics: a live change is refused, naming it and the robot.
        (result,) = sim.set_parameters([Parameter("wall.enabled", value=True)])
        assert not result.successful and "wall.enabled" in result.reason and "link1dof" in result.reason
        assert sim.params.values["wall.enabled"] is False
        (result,) = sim.set_parameters([Parameter("q0", value=[0.1, 0.2])])
        assert not result.successful and "q0 must have 1 value" in result.reason
        (result,) = sim.set_parameters([Parameter("q0", value=[0.1])])
        assert result.successful and sim.sim.config.q0 == (0.1,)
    finally:
        executor.shutdown(timeout_sec=0)
        sim.destroy_node()
        peer.destroy_node()

    # At start: a q0 of the wrong length, or the wall, fails the node's construction clearly.
    with pytest.raises(ValueError, match=r"q0 must have 1 value \(one per joint of link1dof: \['q'\]\)"):
        SimNode(context=context, parameter_overrides=[Parameter("robot", value="link1dof"),
                                                      Parameter("q0", value=[0.1, 0.2, 0.3])])
    with pytest.raises(ValueError, match="wall.enabled.*link1dof"):
        SimNode(context=context, parameter_overrides=[Parameter("robot", value="link1dof"),
                                                      Parameter("wall.enabled", value=True)])


@pytest.mark.parametrize("name, override, sim_robot, controller_robot", [
    ("exp12a_adaptive_link_cubic", "rpp_controller.robot=rpp", "link1dof", "rpp"),
    ("exp1_joint_pd_step", "rpp_controller.robot=link1dof", "rpp", "link1dof"),
])
def test_harness_refuses_a_controller_modelling_another_robot(rpp_harness, name, override, sim_robot,
                                                              controller_robot):
    """A scenario whose controller models another robot than the one simulated is refused
    by the harness before anything starts: ValueError naming both, and no bag written."""
    scenario = Scenario.load(name).with_overrides([override])
    with pytest.raises(ValueError, match=rf"rpp_sim.robot '{sim_robot}' and rpp_controller.robot "
                                         rf"'{controller_robot}' differ"):
        rpp_harness.run(scenario)
    assert list(rpp_harness.workdir.glob("*.mcap")) == []
