"""The contact environment: a plane normal to any frame-0 axis, on either side.

Force law at hand-made states, statics of a PD pushing into a wall on each axis, stiff
contact at the 1 ms step (linearly implicit beyond half the explicit bound, unchanged
below it), validation; the last test runs a real SimNode and sets the wall's
parameters over DDS through its parameter services."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from rpp_sim.model import RppModel
from rpp_sim.sim_node import SimNode
from rpp_sim.simulator import SimConfig, Simulation, Wall
from test_nodes import _spin

MODEL = RppModel()
AXIS = {"x": 0, "y": 1, "z": 2}
SIGN = {"above": 1.0, "below": -1.0}
KP, KD = 200.0, 20.0          # operational-space PD + gravity compensation, N/m and N s/m


# --- the force law ---------------------------------------------------------------
@pytest.mark.parametrize("axis", Wall.AXES)
@pytest.mark.parametrize("side", Wall.SIDES)
def test_force_law_per_axis_and_side(axis, side):
    """Zero outside and on the plane, K p along +axis ("above") or -axis ("below")
    inside, K p + D pdot with damping, never negative (damping pulling out clips to 0)."""
    i, s = AXIS[axis], SIGN[side]
    k, d, position = 300.0, 40.0, 0.3
    wall = Wall(True, axis=axis, position=position, side=side, stiffness=k, damping=d)
    e = np.eye(3)[i]
    rng = np.random.default_rng(3)
    tangent = (np.eye(3) - np.outer(e, e)) @ rng.uniform(-1, 1, 3)   # irrelevant components
    vt = (np.eye(3) - np.outer(e, e)) @ rng.uniform(-1, 1, 3)

    def at(depth, rate):
        """The state ``depth`` m inside (negative: outside), moving inwards at ``rate``."""
        return wall.force(tangent + (position + s * depth) * e, vt + s * rate * e)

    assert np.array_equal(wall.normal, s * e)
    assert wall.penetration(tangent + (position + s * 0.02) * e) == pytest.approx(0.02, abs=1e-15)
    for depth, rate in ((-0.01, 0.0), (-0.01, 5.0), (0.0, 0.0), (0.0, 3.0)):
        assert np.array_equal(at(depth, rate), np.zeros(3))                     # outside or on it: nothing
    assert np.abs(at(0.02, 0.0) - s * k * 0.02 * e).max() < 1e-12              # K p, pushing into the environment
    assert np.abs(at(0.02, 0.1) - s * (k * 0.02 + d * 0.1) * e).max() < 1e-12  # + D pdot moving in
    assert np.abs(at(0.02, -0.1) - s * (k * 0.02 - d * 0.1) * e).max() < 1e-12  # - D |pdot| moving out
    assert np.array_equal(at(0.02, -1.0), np.zeros(3))                          # it never pulls
    assert np.array_equal(Wall(False, axis=axis, side=side, position=position).force(
        tangent + (position + s * 0.02) * e, np.zeros(3)), np.zeros(3))         # disabled


# --- statics against a wall on each axis ------------------------------------------
def _push(sim: Simulation, x_d: np.ndarray) -> np.ndarray:
    """tau = g(q) + J_A^T (K_P (x_d - x) - K_D xdot), the operational PD pushing towards x_d."""
    q, qdot = sim.q, sim.qdot
    j = MODEL.analytical_jacobian(q)
    return MODEL.gravity(q) + j.T @ (KP * (x_d - MODEL.ee_position(q)) - KD * (j @ qdot))


def _energy(sim: Simulation, x_d: np.ndarray) -> float:
    """The PD's Lyapunov function with the wall's spring: T + K_P |x_d - x|^2 / 2 + K p^2 / 2."""
    x = MODEL.ee_position(sim.q)
    wall = sim.config.wall
    p = max(wall.penetration(x), 0.0)
    return MODEL.kinetic_energy(sim.q, sim.qdot) + 0.5 * KP * float((x_d - x) @ (x_d - x)) + 0.5 * wall.stiffness * p * p


def _rest_prediction(wall: Wall, x_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, h_e) at rest, from the statics alone: J_A^T h_e = tau - g = J_A^T K_P (x_d - x) with
    J_A invertible gives h_e = K_P (x_d - x); h_e is along the normal, so x = x_d tangentially
    and K_P (x_d,i - x_i) = K (x_i - position) along the axis, for either side (s^2 = 1)."""
    i = AXIS[wall.axis]
    x = x_d.copy()
    x[i] = (KP * x_d[i] + wall.stiffness * wall.position) / (KP + wall.stiffness)
    return x, KP * (x_d - x)


#: (axis, position, side, x_d): a target beyond each wall, reachable, from q = 0 (x = (0.55, 0, 0.46)).
WALLS = [
    ("x", 0.6, "above", (0.64675, 0.06489, 0.36)),    # the report's wall and x_d = FK(0.1, -0.1, 0.1)
    ("x", 0.5, "below", (0.45, 0.05, 0.40)),
    ("y", 0.1, "above", (0.50, 0.15, 0.46)),          # a ceiling (y0 is vertical, up)
    ("y", -0.1, "below", (0.50, -0.15, 0.40)),        # a floor
    ("z", 0.3, "below", (0.55, 0.0, 0.25)),           # through d2
    ("z", 0.42, "above", (0.55, 0.02, 0.45)),         # the arm starts 4 cm inside this one
]


@pytest.mark.parametrize("axis,position,side,x_d", WALLS)
@pytest.mark.parametrize("stiffness,damping", [(200.0, 0.0), (1e4, 5.0)])
def test_pushing_into_a_wall_on_each_axis_rests_at_the_statics(axis, position, side, x_d, stiffness, damping):
    x_d = np.array(x_d)
    wall = Wall(True, axis=axis, position=position, side=side, stiffness=stiffness, damping=damping)
    sim = Simulation(MODEL, SimConfig(wall=wall))
    contact = 0
    for _ in range(4000):
        sim.step(_push(sim, x_d))
        contact += bool(sim.contact_wrench().any())
    x, h_e = MODEL.ee_position(sim.q), sim.contact_wrench()
    x_rest, h_rest = _rest_prediction(wall, x_d)
    assert contact > 3500 and wall.penetration(x) > 0
    assert np.abs(sim.qdot).max() < 1e-6                                         # at rest
    assert np.abs(x - x_rest).max() < 1e-6                                       # the spring's penetration
    assert np.abs(h_e - h_rest).max() < 1e-6                                     # the predicted force
    assert np.abs(h_e - KP * (x_d - x)).max() < 1e-6                             # = the pushing force
    assert h_e @ wall.normal > 0 and np.abs(h_e - (h_e @ wall.normal) * wall.normal).max() == 0.0


# --- stiff contact at the 1 ms step ------------------------------------------------
def test_the_stability_bound_is_set_by_the_smallest_operational_space_mass():
    """m_eff = 1 / (n^T B_A^-1 n) over the workspace: at least m3 along x and y (reached at
    theta1 = 0 and pi/2: link 3 alone, through d3), m2 + m3 along z (through d2). The
    explicit bound c = (K dt^2 + 2 D dt) / m_eff < 4 at dt = 1 ms: K < 1.62e5 N/m, D < 81 N s/m."""
    p = MODEL.params
    grid = [np.array([t, d2, d3]) for t in np.linspace(-3.14, 3.14, 63) for d2 in (-0.4, -0.2, 0.0)
            for d3 in (-0.15, 0.0, 0.15)]
    for axis, m_min, at in (("x", p.m3, 0.0), ("y", p.m3, np.pi / 2), ("z", p.m2 + p.m3, 0.0)):
        n = np.eye(3)[AXIS[axis]]
        m_eff = [1.0 / (n @ np.linalg.solve(MODEL.operational_space(q, np.zeros(3))[0], n)) for q in grid]
        assert min(m_eff) >= m_min - 1e-12
        b_a = MODEL.operational_space(np.array([at, -0.2, 0.0]), np.zeros(3))[0]
        assert 1.0 / (n @ np.linalg.solve(b_a, n)) == pytest.approx(m_min, rel=1e-9)
    wall, dt = Wall(True, stiffness=4 * p.m3 / 1e-6), 1e-3
    assert wall.stiffness == pytest.approx(1.62e5) and wall.stability_number(dt, 1 / p.m3) == pytest.approx(4.0)
    assert Wall(True, damping=81.0, stiffness=0.0).stability_number(dt, 1 / p.m3) == pytest.approx(4.0)
    # Explicit (theta = 0) up to half the bound; linearly implicit beyond.
    assert Wall(True, stiffness=8.1e4).implicit_fraction(dt, 1 / p.m3) == 0.0
    assert Wall(True, stiffness=8.2e4).implicit_fraction(dt, 1 / p.m3) > 0.0


def test_the_one_dimensional_contact_map_is_stable_beyond_the_explicit_bound():
    """m xdd = -K x - D xdot stepped as the simulator does: v' = v + dt f / m with
    f = K (x + theta dt v') + D (theta v' + (1 - theta) v), x' = x + dt v'. Explicit
    (theta = 0) it is stable only for c = a + 2 b < 4 (a = K dt^2 / m, b = D dt / m);
    with the wall's theta its spectral radius is < 1 for every c > 2 (and <= 1 below,
    = 1 only undamped: the explicit oscillator keeps its energy; or without a spring,
    K = 0, where the position is neutral)."""
    def radius(a, b, theta):
        s = 1 + theta * (a + b)
        beta = 1 - (1 - theta) * b
        return max(abs(np.linalg.eigvals(np.array([[1 - a / s, beta / s], [-a / s, beta / s]]))))

    m, dt = 0.0405, 1e-3
    for k in np.concatenate([[0.0], np.logspace(0, 7.5, 40)]):
        for d in np.concatenate([[0.0], np.logspace(-1, 5.5, 30)]):
            a, b = k * dt * dt / m, d * dt / m
            if a + b == 0:
                continue
            theta = Wall(True, stiffness=k, damping=d).implicit_fraction(dt, 1 / m)
            assert theta == (0.0 if a + 2 * b <= 2 else pytest.approx(1 - 2 / (a + 2 * b)))
            r = radius(a, b, theta)
            assert r < 1 - 1e-9 if k > 0 and (d > 0 or a + 2 * b > 2) else r <= 1 + 1e-12
            if a + 2 * b > 4.01:
                assert radius(a, b, 0.0) > 1      # the explicit step would diverge


@pytest.mark.parametrize("stiffness,damping", [(200.0, 0.0), (1e3, 0.0), (1e4, 0.0), (1e5, 0.0), (1e6, 0.0),
                                               (1e7, 0.0), (1e4, 100.0), (1e7, 1e5)])
def test_stiff_contact_stays_stable_at_the_1ms_step(stiffness, damping):
    """A PD pushing into the x wall from q = 0 for 2 s, along the direction of least
    operational-space mass (theta1 = 0: link 3 alone). Up to the top of the parameters'
    ranges (K = 1e7 N/m, D = 1e5 N s/m, far beyond the explicit bound c < 4) the energy
    (kinetic + the PD's spring + the wall's) never exceeds its initial value (a stiff wall's
    spring energy jumps in the step contact begins, then the step dissipates it) and the
    arm rests at the statics' penetration."""
    x_d = np.array([0.65, 0.0, 0.46])
    wall = Wall(True, axis="x", position=0.6, side="above", stiffness=stiffness, damping=damping)
    sim = Simulation(MODEL, SimConfig(wall=wall))
    energy = [_energy(sim, x_d)]
    c_max = 0.0
    for _ in range(2000):
        if wall.penetration(MODEL.ee_position(sim.q)) > 0:
            u = MODEL.analytical_jacobian(sim.q).T @ wall.normal
            c_max = max(c_max, wall.stability_number(sim.config.dt, u @ np.linalg.solve(MODEL.inertia(sim.q), u)))
        sim.step(_push(sim, x_d))
        energy.append(_energy(sim, x_d))
    energy_arr = np.array(energy)
    assert np.all(np.isfinite(sim.q)) and np.all(np.isfinite(energy_arr))
    assert energy_arr.max() <= energy_arr[0] * (1 + 1e-9)
    x_rest, h_rest = _rest_prediction(wall, x_d)
    penetration = wall.penetration(MODEL.ee_position(sim.q))
    assert abs(penetration - (x_rest[0] - 0.6)) < 1e-9        # 1e-7 m of penetration at K = 1e7
    assert np.abs(sim.contact_wrench() - h_rest).max() < 1e-6 and np.abs(sim.qdot).max() < 1e-6
    assert c_max == pytest.approx((stiffness * 1e-6 + 2e-3 * damping) / MODEL.params.m3, rel=1e-9)
    if stiffness >= 1e6:
        assert c_max > 4.0        # the explicit step would be unstable here


@pytest.mark.parametrize("stiffness", [5.0, 200.0])
@pytest.mark.parametrize("damping", [0.0, 5.0])
def test_soft_contact_is_the_explicit_step_bit_for_bit(stiffness, damping):
    """Below half the explicit bound the step is the explicit one: a 4 s contact run equals,
    bit for bit, semi-implicit Euler with h_e = Wall.force of the state."""
    x_d = np.array([0.64675, 0.06489, 0.36])
    wall = Wall(True, position=0.6, stiffness=stiffness, damping=damping)
    sim = Simulation(MODEL, SimConfig(wall=wall))
    q, qdot = np.zeros(3), np.zeros(3)
    contact = 0
    for _ in range(4000):
        tau = _push(sim, x_d)
        h_e = wall.force(MODEL.ee_position(q), MODEL.ee_velocity(q, qdot))
        contact += bool(h_e.any())
        qddot = MODEL.forward_dynamics(q, qdot, tau,
                                       tau_ext=-MODEL.analytical_jacobian(q).T @ h_e if h_e.any() else None)
        qdot = qdot + 1e-3 * qddot
        q = q + 1e-3 * qdot
        sim.step(tau)
        assert np.array_equal(sim.q, q) and np.array_equal(sim.qdot, qdot)
    assert contact > 3500


# --- validation --------------------------------------------------------------------
@pytest.mark.parametrize("changes,message", [
    ({"axis": "w"}, r"wall.axis must be one of \('x', 'y', 'z'\)"),
    ({"side": "left"}, r"wall.side must be one of \('above', 'below'\)"),
    ({"position": float("nan")}, "wall.position must be a finite number"),
    ({"position": float("inf")}, "wall.position must be a finite number"),
    ({"stiffness": -1.0}, "wall.stiffness must be finite and >= 0"),
    ({"stiffness": float("nan")}, "wall.stiffness must be finite and >= 0"),
    ({"damping": -0.5}, "wall.damping must be finite and >= 0"),
])
def test_bad_walls_are_rejected_naming_the_parameter(changes, message):
    with pytest.raises(ValueError, match=message):
        SimConfig(wall=Wall(True, **changes)).validate(MODEL)
    SimConfig(wall=Wall(True, axis="z", position=-1.0, side="below", stiffness=0.0, damping=0.0)).validate(MODEL)


# --- the node ------------------------------------------------------------------------
def test_sim_node_sets_the_wall_live_over_dds(ros_context):
    """A real SimNode, its parameters set by a peer through the parameter services: axis z
    and side below are taken by the running simulation; axis w and a negative stiffness
    are refused with reasons naming the parameter, and the old values stay."""
    context, _ = ros_context
    sim = SimNode(context=context, parameter_overrides=[Parameter("wall.enabled", value=True),
                                                        Parameter("wall.position", value=0.55)])
    peer = Node("wall_setter", context=context)
    client = AsyncParameterClient(peer, "rpp_sim")
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(sim)
    executor.add_node(peer)

    def call(future):
        _spin(executor, future.done)
        return future.result()

    try:
        _spin(executor, lambda: client.services_are_ready())
        assert sim.sim.config.wall == Wall(True, axis="x", position=0.55, side="above")
        descriptors = call(client.describe_parameters(["wall.axis", "wall.side", "wall.position"])).descriptors
        assert "one of: x, y, z" in descriptors[0].description
        assert "one of: above, below" in descriptors[1].description
        assert not descriptors[2].read_only and descriptors[2].floating_point_range[0].to_value == 10.0

        results = call(client.set_parameters([Parameter("wall.axis", value="z"),
                                              Parameter("wall.side", value="below")])).results
        assert all(r.successful for r in results), [r.reason for r in results]
        assert sim.sim.config.wall == Wall(True, axis="z", position=0.55, side="below")
        assert (sim.params.values["wall.axis"], sim.params.values["wall.side"]) == ("z", "below")

        (result,) = call(client.set_parameters([Parameter("wall.axis", value="w")])).results
        assert not result.successful and "wall.axis" in result.reason and "'w'" in result.reason
        (result,) = call(client.set_parameters([Parameter("wall.stiffness", value=-5.0)])).results
        assert not result.successful and "wall.stiffness" in result.reason and "-5.0" in result.reason
        assert sim.params.values["wall.axis"] == "z" and sim.params.values["wall.stiffness"] == 200.0
        assert sim.sim.config.wall == Wall(True, axis="z", position=0.55, side="below", stiffness=200.0)
        got = call(client.get_parameters(["wall.axis", "wall.side", "wall.stiffness"])).values
        assert (got[0].string_value, got[1].string_value, got[2].double_value) == ("z", "below", 200.0)
    finally:
        executor.shutdown(timeout_sec=0)
        peer.destroy_node()
        sim.destroy_node()


def test_a_live_stiffness_and_damping_change_moves_the_rest_over_dds(rpp_harness):
    """Experiment 15a (impedance against the x wall at 0.6, K = 5) over DDS; at 2 s, at rest,
    the wall is made stiff and damped through rpp_sim's parameter services (K = 200, D = 3).
    Every published h_e is the wall force of its state, K p + D pdot with the (K, D) in force:
    the old pair before the change, the new one from a state within 0.3 s of it on (the damping
    term visibly nonzero in the transient). The run rests at the impedance balance
    K_P (x_d - x) = K (x - x_w) of each K: 0.645986 before, 0.628052 after (control-laws.md;
    experiment 15b's number), 1e-4 m and 1e-3 of the force."""
    from rpp_control.scenario import Scenario

    scenario = Scenario.load("exp15a_impedance_soft_wall")
    with rpp_harness.start(scenario, duration=4.0) as live:
        live.spin_until_sim_time(2.0)
        results = live.set_parameters("rpp_sim", **{"wall.stiffness": 200.0, "wall.damping": 3.0})
        assert all(r.successful for r in results), [r.reason for r in results]
        result = live.finish()
    x = np.array([MODEL.ee_position(q) for q in result.q])
    v = np.array([MODEL.ee_velocity(q, qd) for q, qd in zip(result.q, result.qdot)])
    h = result.signals["contact_wrench"]["force"]
    assert np.allclose(result.signals["contact_wrench"]["t"], result.t, atol=1e-9)

    def wall_force(k: float, d: float) -> np.ndarray:
        p, pdot = x[:, 0] - 0.6, v[:, 0]
        return np.where(p > 0, np.maximum(k * p + d * pdot, 0.0), 0.0)

    old, new = np.abs(h[:, 0] - wall_force(5.0, 0.0)) < 1e-12, np.abs(h[:, 0] - wall_force(200.0, 3.0)) < 1e-12
    k_change = int(np.argmax(~old))
    assert 2.0 <= result.t[k_change] < 2.3
    assert old[:k_change].all() and new[k_change:].all() and not h[:, 1:].any()
    assert np.abs(3.0 * v[k_change:, 0]).max() > 1e-3            # the damping term acts in the transient
    kp, x_d = 300.0, MODEL.ee_position(np.array([0.1, -0.1, 0.1]))[0]
    for k, stiffness in ((k_change - 1, 5.0), (-1, 200.0)):
        rest = (kp * x_d + stiffness * 0.6) / (kp + stiffness)
        assert abs(x[k, 0] - rest) < 1e-4 and abs(h[k, 0] / (stiffness * (rest - 0.6)) - 1.0) < 1e-3, (k, x[k, 0])
    assert round((kp * x_d + 200.0 * 0.6) / (kp + 200.0), 6) == 0.628052
