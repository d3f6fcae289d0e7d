"""Pure core: laws, trajectories and the simulator step, without DDS."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rpp_control.laws import LAWS, RobotState
from rpp_control.trajectory import JointReference, make_reference
from rpp_sim.model import RppModel
from rpp_sim.simulator import Disturbance, SimConfig, Simulation, Wall

MODEL = RppModel()
Q = np.array([0.3, -0.1, 0.1])


def _defaults(law, model=MODEL):
    options = {o.name: o.default for o in law.options}
    return law.prepare(model, {g.name: g.default for g in law.gains}, options), options


def test_core_modules_import_without_rclpy():
    code = ("import sys; sys.modules['rclpy'] = None\n"
            "import rpp_sim.description, rpp_sim.model, rpp_sim.simulator, rpp_sim.derivation\n"
            "import rpp_control.laws, rpp_control.laws.joint, rpp_control.laws.operational, rpp_control.laws.adaptive\n"
            "import rpp_control.laws.interaction, rpp_control.admittance\n"
            "import rpp_control.trajectory, rpp_control.scenario\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("mode, expected", [("measured", MODEL.gravity(Q)), ("desired", MODEL.gravity(Q + 0.01)),
                                            ("none", np.zeros(3))])
def test_pd_gravity_compensation_modes(mode, expected):
    law = LAWS["joint_pd"]
    gains, options = _defaults(law)
    ref = JointReference(Q + np.array([0.01, 0.0, 0.0]), np.zeros(3), np.zeros(3))
    if mode == "desired":
        ref = JointReference(Q + 0.01, np.zeros(3), np.zeros(3))
    out = law.compute(MODEL, RobotState(0.0, Q, np.zeros(3)), ref, gains, {**options, "gravity_compensation": mode}, None)
    assert np.allclose(out.tau - gains["kp"] * (ref.q - Q), expected, atol=1e-12)


def test_inverse_dynamics_on_the_reference_is_the_model_inverse_dynamics():
    law = LAWS["inverse_dynamics"]
    gains, options = _defaults(law)
    qdot, qddot = np.array([0.2, -0.1, 0.3]), np.array([1.0, 0.5, -2.0])
    out = law.compute(MODEL, RobotState(0.0, Q, qdot), JointReference(Q, qdot, qddot), gains, options, None)
    assert np.allclose(out.tau, MODEL.inverse_dynamics(Q, qdot, qddot), atol=1e-12)
    no_g = law.compute(MODEL, RobotState(0.0, Q, qdot), JointReference(Q, qdot, qddot), gains,
                       {**options, "use_gravity": False}, None)
    assert np.allclose(out.tau - no_g.tau, MODEL.gravity(Q), atol=1e-12)


def test_inverse_dynamics_gives_the_chosen_second_order_error_dynamics():
    """With an exact model, q_tilde'' + Kd q_tilde' + Kp q_tilde = 0: a 1 cm start error on
    d3 with wn = 20 rad/s, zeta = 1 decays as (1 + wn t) e^(-wn t)."""
    wn = 20.0
    law, sim = LAWS["inverse_dynamics"], Simulation(RppModel(), SimConfig(q0=(0.0, -0.1, 0.09)))
    gains = {"kp": np.full(3, wn**2), "kd": np.full(3, 2 * wn)}
    ref = make_reference({"type": "step", "q_initial": [0.0, -0.1, 0.1], "q_final": [0.0, -0.1, 0.1]}, 3)
    _, options = _defaults(law)
    for _ in range(200):
        out = law.compute(MODEL, RobotState(sim.t, sim.q, sim.qdot), ref.sample(sim.t), gains, options, None)
        sim.step(out.tau)
    t = sim.t
    assert abs((0.1 - sim.q[2]) - 0.01 * (1 + wn * t) * np.exp(-wn * t)) < 2e-5


def test_quintic_passes_waypoints_with_zero_velocity_and_acceleration():
    ref = make_reference({"type": "quintic", "times": [0, 3, 5], "waypoints": [0, 0, 0, .3, -.1, .1, .1, -.05, 0]}, 3)
    for t, q in ((0.0, [0, 0, 0]), (3.0, [.3, -.1, .1]), (5.0, [.1, -.05, 0]), (7.0, [.1, -.05, 0])):
        s = ref.sample(t)
        assert np.allclose(s.q, q) and np.allclose(s.qdot, 0) and np.allclose(s.qddot, 0, atol=1e-12)
    # velocity is the derivative of position, acceleration of velocity
    h, t = 1e-6, 1.3
    assert np.allclose((ref.sample(t + h).q - ref.sample(t - h).q) / (2 * h), ref.sample(t).qdot, atol=1e-7)
    assert np.allclose((ref.sample(t + h).qdot - ref.sample(t - h).qdot) / (2 * h), ref.sample(t).qddot, atol=1e-5)
    cubic = make_reference({"type": "cubic", "times": [0, 2], "waypoints": [0, 0, 0, .2, 0, 0]}, 3)
    assert np.isclose(cubic.sample(1.0).q[0], 0.1) and np.allclose(cubic.sample(2.0).qdot, 0)


def test_sinusoid_and_square_wave():
    sine = make_reference({"type": "sinusoid", "amplitude": [0.1, 0, 0], "omega": [1.0, 1, 1]}, 3)
    s = sine.sample(np.pi / 2)
    assert np.allclose(s.q, [0.1, 0, 0]) and np.allclose(s.qddot, [-0.1, 0, 0])
    square = make_reference({"type": "square", "amplitude": [0.1, 0, 0], "omega": [np.pi, 1, 1]}, 3)
    assert square.sample(0.5).q[0] == 0.1 and square.sample(1.5).q[0] == -0.1


@pytest.mark.parametrize("cfg, message", [
    ({"type": "ramp"}, "reference.type must be one of"),
    ({"type": "step", "q_final": [0.1, 0.2]}, "must have 3 values"),
    ({"type": "step", "q_final": [0.1, 0.0, float("nan")]}, "must be finite"),
    ({"type": "step", "q_final": [0.1, 0.5, 0.0]}, "outside the joint limits"),
    ({"type": "quintic", "times": [0, 2, 1], "waypoints": [0] * 9}, "strictly increasing"),
    ({"type": "cubic", "times": [0, 1], "waypoints": [0] * 5}, "must be 2 x 3"),
])
def test_bad_references_are_rejected(cfg, message):
    with pytest.raises(ValueError, match=message):
        make_reference(cfg, 3, MODEL.q_min, MODEL.q_max)


def test_wall_pushes_back_only_beyond_it_and_at_rest_balances_a_constant_push():
    wall = Wall(enabled=True, position=0.6, stiffness=200.0)
    assert not wall.force(np.array([0.59, 0, 0]), np.zeros(3)).any()
    assert np.allclose(wall.force(np.array([0.61, 0, 0]), np.zeros(3)), [2.0, 0, 0])
    # Push with 1 N along x through J^T while compensating gravity: rest at 5 mm penetration.
    sim = Simulation(RppModel(), SimConfig(q0=(0.0, -0.1, 0.0),
                                           wall=Wall(True, position=0.6, stiffness=200.0, damping=5.0)))
    for _ in range(4000):
        j = sim.model.analytical_jacobian(sim.q)
        sim.step(sim.model.gravity(sim.q) + j.T @ np.array([1.0, 0, 0]) - 2.0 * sim.qdot)
    assert abs(sim.model.ee_position(sim.q)[0] - 0.605) < 1e-4
    assert np.allclose(sim.contact_wrench(), [1.0, 0, 0], atol=1e-3)


def test_torque_saturation_disturbance_and_joint_stops():
    sim = Simulation(RppModel(), SimConfig(torque_limit=(5.0, 0.0, 0.0)))
    assert np.allclose(sim.step(np.array([50.0, 50.0, 0.0])), [5.0, 50.0, 0.0])
    noisy = [Simulation(RppModel(), SimConfig(disturbance=Disturbance("noise", (0.1, 0.1, 0.1), seed=7)))
             for _ in range(2)]
    assert np.array_equal(noisy[0].step(np.zeros(3)), noisy[1].step(np.zeros(3)))
    assert np.abs(noisy[0].step(np.zeros(3))).max() > 0
    falling = Simulation(RppModel())
    for _ in range(3000):   # no torque: d3 slides to its stop, theta1 swings down to its limit region
        falling.step(np.zeros(3))
    assert np.all(falling.q >= falling.model.q_min) and np.all(falling.q <= falling.model.q_max)


@pytest.mark.parametrize("tau", [np.array([0.0, np.nan, 0.0]), np.zeros(2), np.array([np.inf, 0, 0])])
def test_simulation_refuses_a_malformed_torque(tau):
    sim = Simulation(RppModel())
    with pytest.raises(ValueError, match="3 finite numbers"):
        sim.step(tau)
    assert sim.step_count == 0


@pytest.mark.parametrize("config, message", [
    (SimConfig(dt=0.0), "dt must be"), (SimConfig(q0=(0.0, 0.1, 0.0)), "outside the joint limits"),
    (SimConfig(torque_limit=(-1.0, 0.0, 0.0)), "torque_limit"),
    (SimConfig(disturbance=Disturbance("chaos")), "disturbance.kind"),
])
def test_bad_sim_configs_are_rejected(config, message):
    with pytest.raises(ValueError, match=message):
        Simulation(RppModel(), config)


def test_the_core_type_checks():
    """mypy over the rclpy-free core (style: types on public functions, checked)."""
    core = ["rpp_sim/description.py", "rpp_sim/model.py", "rpp_sim/simulator.py", "rpp_sim/derivation.py",
            "rpp_control/laws", "rpp_control/admittance.py", "rpp_control/trajectory.py", "rpp_control/scenario.py"]
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-m", "mypy", "--ignore-missing-imports", "--no-error-summary", *core],
                         capture_output=True, text=True, cwd=root, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
