"""The report's operational-space and adaptive experiments (9, 10, 10b, 11, 12) and the
whole-arm adaptive scenario over DDS in the harness, each asserting its conclusion
against a result computed here independently; live switching between motion laws."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest
from scipy.optimize import fsolve

from rpp_control.controller_node import (ControllerConfig, controller_config, controller_model, parameter_specs,
                                        reference_generator)
from rpp_control.laws import AdaptiveState, RobotState
from rpp_control.scenario import Scenario
from rpp_control.trajectory import check_reachable, in_space
from rpp_msgs_py import topics
from rpp_msgs_py.bag_reader import read_bag
from rpp_sim.model import Link1DofModel, RppModel

MODEL = RppModel()
X_D9 = MODEL.ee_position(np.array([0.1, -0.1, 0.0]))       # experiment 9's target, FK(0.1, -0.1, 0)


def _x(q: np.ndarray) -> np.ndarray:
    """End-effector positions (frame 0) of joint positions, one row each."""
    return np.array([MODEL.ee_position(row) for row in np.atleast_2d(q)])


def _values(scenario: Scenario, **changes) -> dict:
    values = {s.name: s.default for s in parameter_specs()}
    values.update(scenario.node_parameters("rpp_controller"))
    values.update(changes)
    return values


def test_exp9_operational_pd_reaches_x_d_on_every_axis(rpp_harness):
    result = rpp_harness.run(Scenario.load("exp9_operational_pd_gravity"))
    assert result.status["status"] == "done" and result.steps == 4000
    assert np.abs(_x(result.q[-1])[0] - X_D9).max() < 1e-4
    assert np.abs(result.error[-1]).max() < 1e-4                  # the published error is frame-0 x_d - x
    assert result.signals["controller_error"]["t"].size == 401          # 100 Hz, t = 0 ... 4 s


def _rest_without_gravity(kp: np.ndarray) -> np.ndarray:
    """q at rest under operational PD without g: J_A(q)^T K_P (x_d - x(q)) = g(q)."""
    def residual(q):
        return MODEL.analytical_jacobian(q).T @ (kp * (X_D9 - MODEL.ee_position(q))) - MODEL.gravity(q)
    q = fsolve(residual, np.array([0.1, -0.1, 0.0]), xtol=1e-12)
    assert np.abs(residual(q)).max() < 1e-9
    return q


def _sag_force(q: np.ndarray, compensation: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Along frame-0 y (up), the end-effector force J_A^-T (g(q) - g_comp) of the gravity an
    operational PD leaves uncompensated, at each row of q: what makes the arm sag."""
    return np.array([np.linalg.solve(MODEL.analytical_jacobian(row).T, MODEL.gravity(row) - compensation(row))[1]
                     for row in q])


def test_exp10_and_10b_rest_points_and_transients(rpp_harness):
    """10 (no g) settles where J_A^T K_P x~ = g(q), solved here, and publishes that error in
    frame-0 axes; 10b (g at the desired pose) rests at x_d like 9, and sags strictly between 9
    and 10: each run's sag below 9's trajectory is the uncompensated gravity, as an end-effector
    force f_y = [J_A^-T (g(q) - g_comp)]_y, over the stiffness K_P. For 10 that is g(q) itself
    (13.2 N: 1.9 cm, the rest offset); for 10b only g(q) - g(q_d), largest at the start
    (0.066 N) and gone at x_d, so its peak sag is within a factor of 4 of f_y / K_P and at
    least 100x below 10's (the force ratio is about 200)."""
    runs = {name: rpp_harness.run(Scenario.load(name)) for name in (
        "exp9_operational_pd_gravity", "exp10_operational_pd_no_gravity", "exp10b_operational_pd_desired_gravity")}
    r9, r10, r10b = runs.values()
    kp = np.full(3, 700.0)
    q_rest = _rest_without_gravity(kp)
    assert np.abs(r10.q[-1] - q_rest).max() < 1e-6
    offset = X_D9 - _x(q_rest)[0]
    assert offset[1] > 0.01            # y of frame 0 is up: the arm sags by about 1.9 cm
    assert np.abs(_x(r10.q[-1])[0] - X_D9 - (-offset)).max() < 1e-6
    # The published error of 10 is x_d - x along frame-0 axes, in the controller's frame 0.
    errors = [msg for _, msg in read_bag(r10.bag, [topics.CONTROLLER_ERROR])[topics.CONTROLLER_ERROR]]
    assert len(errors) == 401
    assert all(list(m.name) == ["x", "y", "z"] and m.header.frame_id == topics.FRAME0 == "frame0" for m in errors)
    assert np.abs(np.array(errors[-1].position) - offset).max() < 1e-6
    assert np.abs(np.array(errors[-1].velocity)).max() < 1e-9            # at rest
    assert np.abs(_x(r10b.q[-1])[0] - X_D9).max() < 1e-4
    # 10b between 9 and 10: the sag along y below experiment 9's trajectory.
    y9 = _x(r9.q)[:, 1]
    sag = {name: (y9 - _x(r.q)[:, 1]).max() for name, r in runs.items()}
    q_d = MODEL.ik(X_D9, check_limits=False)
    f10 = np.abs(_sag_force(r10.q, np.zeros_like)).max()
    f10b = np.abs(_sag_force(r10b.q, lambda q: MODEL.gravity(q_d))).max()
    assert f10 > 150 * f10b
    assert 0.9 < sag["exp10_operational_pd_no_gravity"] / (f10 / kp[1]) < 1.1
    assert 0.25 < sag["exp10b_operational_pd_desired_gravity"] / (f10b / kp[1]) < 4.0
    assert sag["exp10b_operational_pd_desired_gravity"] < sag["exp10_operational_pd_no_gravity"] / 100


def _tracking_error(result, scenario: Scenario) -> np.ndarray:
    """The run's tracking error at every state, in its reference's own space, from the
    scenario's reference generator (not the published error): q_d - q for a joint
    reference, x_d - FK(q) for a Cartesian one."""
    reference = reference_generator(_values(scenario), MODEL)
    samples = [reference.sample(t) for t in result.t]
    if reference.space == "joint":
        return np.array([s.q for s in samples]) - result.q
    return np.array([s.x for s in samples]) - _x(result.q)


def test_exp11_operational_inverse_dynamics_tracks_the_cartesian_quintic(rpp_harness):
    """Experiment 11 tracks its Cartesian quintic within 1e-3 m, the same order as experiment 6
    in joint space (its own error, rad and m, within a factor of 10 and below 1e-3 too)."""
    scenario = Scenario.load("exp11_operational_inverse_dynamics")
    result = rpp_harness.run(scenario)
    exp6 = Scenario.load("exp6_inverse_dynamics_quintic")
    joint = rpp_harness.run(exp6)
    worst11 = np.abs(_tracking_error(result, scenario)).max()
    worst6 = np.abs(_tracking_error(joint, exp6)).max()
    assert worst11 < 1e-3 and worst6 < 1e-3
    assert 0.1 < worst11 / worst6 < 10, (worst11, worst6)
    # it is the FK of the joint waypoints it passes: at t = 2 s, FK(0, -0.1, 0.1)
    reference = reference_generator(_values(scenario), MODEL)
    np.testing.assert_allclose(reference.sample(2.0).x, MODEL.ee_position(np.array([0.0, -0.1, 0.1])), rtol=0,
                               atol=1e-12)


def _second_order_response(e0: float, kp: float, kd: float, t: np.ndarray) -> np.ndarray:
    """e(t) of e'' + kd e' + kp e = 0 from e(0) = e0, e'(0) = 0, in closed form: with the roots
    l1, l2 of s^2 + kd s + kp (complex when underdamped), e0 (l1 e^(l2 t) - l2 e^(l1 t)) / (l1 - l2)."""
    l1, l2 = np.roots([1.0, kd, kp]).astype(complex)
    return (e0 * (l1 * np.exp(l2 * t) - l2 * np.exp(l1 * t)) / (l1 - l2)).real


def test_exp11_error_obeys_its_second_order_dynamics_from_an_initial_error(rpp_harness):
    """With the exact model each frame-0 axis obeys x~'' + K_D x~' + K_P x~ = 0: from q0 =
    (0.02, -0.01, 0.01), at rest and reachable, x~(0) = FK(0) - FK(q0) = (-0.0099, -0.0112, 0.01)
    is non-zero on every axis, and each axis follows its own closed-form response (K_P =
    (700, 900, 700), K_D = (50, 70, 50): x and z underdamped, zeta = 0.945, y overdamped,
    zeta = 1.17) to within 2 % of its initial error, the sampling of a 1 ms zero-order-hold loop."""
    q0 = np.array([0.02, -0.01, 0.01])
    check_reachable(MODEL, MODEL.ee_position(q0)[None, :])
    scenario = Scenario.load("exp11_operational_inverse_dynamics").with_overrides(
        [f"rpp_sim.q0={q0.tolist()}"])
    result = rpp_harness.run(scenario, duration=1.0)
    x_tilde = _tracking_error(result, scenario)
    values = _values(scenario)
    kp, kd = (np.asarray(values[f"operational_inverse_dynamics.{g}"]) for g in ("kp", "kd"))
    assert kp.tolist() == [700.0, 900.0, 700.0] and kd.tolist() == [50.0, 70.0, 50.0]
    e0 = x_tilde[0]
    np.testing.assert_allclose(e0, MODEL.ee_position(np.zeros(3)) - MODEL.ee_position(q0), rtol=0, atol=1e-12)
    assert np.all(np.abs(e0) > 0.009)
    for axis in range(3):
        closed = _second_order_response(e0[axis], kp[axis], kd[axis], result.t)
        assert np.abs(x_tilde[:, axis] - closed).max() < 0.02 * abs(e0[axis]), axis
        assert abs(x_tilde[100, axis]) > 0.1 * abs(e0[axis])        # it did start from the error


LINK_TRUE = np.array([0.1, 0.2, 1.962])


@pytest.mark.parametrize("name", ["exp12a_adaptive_link_cubic", "exp12b_adaptive_link_square_acceleration",
                                  "exp12c_adaptive_link_sinusoid"])
def test_exp12_adaptive_link_tracks_every_reference(rpp_harness, name):
    result = rpp_harness.run(Scenario.load(name))
    assert result.status["status"] == "done" and result.steps == 6000
    assert result.q.shape == (6001, 1)                              # the link: one joint, named q; t = 0 ... 6 s
    t_err = result.signals["controller_error"]["t"]
    assert np.abs(result.error[t_err >= 3.0]).max() < 1e-2          # rad, after 3 s
    estimate = result.signals["controller_state"]
    assert estimate["position"].shape == (601, 3)                    # pi_hat in the bag at 100 Hz, t = 0 ... 6 s
    assert np.allclose(estimate["position"][0], 0.0)                 # from the zero initial estimate
    if name == "exp12a_adaptive_link_cubic":                         # persistently exciting: pi_hat -> pi
        assert np.all(np.abs(estimate["position"][-1] / LINK_TRUE - 1) < 0.05), estimate["position"][-1]


def test_exp12_estimate_names_and_the_link_model(rpp_harness):
    """The estimate topic names the parameters (I, F, G), and the link's regressor with the
    true parameters reproduces the torque the simulator applied (so the estimate targets
    the simulated plant)."""
    from rpp_msgs_py import topics
    from rpp_msgs_py.bag_reader import read_bag

    result = rpp_harness.run(Scenario.load("exp12a_adaptive_link_cubic"), duration=0.5)
    (_, first), *_ = read_bag(result.bag, [topics.CONTROLLER_STATE])[topics.CONTROLLER_STATE]
    assert list(first.name) == ["I", "F", "G"]
    link = Link1DofModel()
    q, qdot, effort = result.q, result.qdot, result.effort
    qdd = np.diff(qdot, axis=0) / 1e-3           # semi-implicit Euler: qdot_{k+1} = qdot_k + dt qdd_k
    predicted = np.array([link.slotine_li_regressor(q[k], qdot[k], qdot[k], qdd[k]) @ LINK_TRUE
                          for k in range(len(qdd))])
    assert np.abs(predicted - effort[1:]).max() < 1e-9


def _prediction_error(result, model: RppModel) -> tuple[np.ndarray, np.ndarray]:
    """|Y(q, qdot, qdot, qdd) pi_hat - tau| at each estimate's stamp, with the estimate and
    the applied torque of that step (qdd from the semi-implicit Euler step), and the same
    with the true parameters (a check of the check)."""
    est = result.signals["controller_state"]
    true_pi = model.dynamic_parameters(True)
    steps = np.rint(est["t"] / 1e-3).astype(int)
    steps = steps[steps < len(result.t) - 1]
    errors, check = [], []
    for i, k in enumerate(steps):
        q, qdot = result.q[k], result.qdot[k]
        y = model.slotine_li_regressor(q, qdot, qdot, (result.qdot[k + 1] - qdot) / 1e-3, True)
        errors.append(np.abs(y @ est["position"][i] - result.effort[k + 1]).max())
        check.append(np.abs(y @ true_pi - result.effort[k + 1]).max())
    return np.array(errors), np.array(check)


def test_adaptive_arm_beats_the_wrong_model_inverse_dynamics(rpp_harness):
    """From experiment 7's wrong masses, adaptive control on experiment 6's trajectory ends
    with a tracking error at least 10x below experiment 7's, and its torque prediction
    error shrinks over the run."""
    adaptive = rpp_harness.run(Scenario.load("adaptive_arm_wrong_model"))
    wrong = rpp_harness.run(Scenario.load("exp7_inverse_dynamics_wrong_masses"))
    assert adaptive.status["status"] == "done" and adaptive.steps == 5000
    t_a, t_w = adaptive.signals["controller_error"]["t"], wrong.signals["controller_error"]["t"]
    end_a = np.abs(adaptive.error[t_a >= 4.5]).max()
    end_w = np.abs(wrong.error[t_w >= 4.5]).max()
    assert end_a < end_w / 10, (end_a, end_w)
    errors, check = _prediction_error(adaptive, MODEL)
    assert check.max() < 1e-9                                        # the true model predicts the plant
    assert errors[-50:].mean() < errors[:50].mean() / 5, (errors[:50].mean(), errors[-50:].mean())
    names = adaptive.signals["controller_state"]["position"].shape[1]
    assert names == 33                                               # 10 inertial per link + F_v


def _law_torque(cfg: ControllerConfig, model, t: float, q, qdot, internal=None) -> np.ndarray:
    """What the law of ``cfg`` commands at the state (t, q, qdot), following cfg's reference
    mapped to the law's space (as the node does)."""
    ref = in_space(model, cfg.reference.sample(t), cfg.law.space)
    return cfg.law.compute(model, RobotState(t, q, qdot), ref, cfg.gains, cfg.options, internal).tau


def _run_switching(rpp_harness, scenario: Scenario, t_switch: float, new_law: str):
    """Run ``scenario`` for t_switch + 0.5 s, switching ``controller`` to ``new_law`` through the
    parameter service at t_switch; its joint states and commands (command k answers state k)."""
    with rpp_harness.start(scenario, duration=t_switch + 0.5) as live:
        live.spin_until_sim_time(t_switch)
        (res,) = live.set_parameters("rpp_controller", controller=new_law)
        assert res.successful, res.reason
        result = live.finish()
    js, cmd = result.signals["joint_states"], result.signals["effort_command"]
    assert np.array_equal(cmd["t"], js["t"][:len(cmd["t"])])
    return result, js, cmd


def _switch_index(cmd: dict, old_torque, t_switch: float) -> int:
    """The first command that is not the old law's at the state it answers: the switch,
    within 0.3 s of sim time after it was asked for."""
    k = next(k for k in range(len(cmd["t"])) if not np.allclose(cmd["effort"][k], old_torque(k), rtol=0, atol=1e-9))
    assert t_switch <= cmd["t"][k] < t_switch + 0.3
    return k


def _assert_bumpless(effort: np.ndarray, k: int, tau_old: np.ndarray, tau_new: np.ndarray) -> np.ndarray:
    """At the switch k the command is the new law's at state k (1e-9), and it steps from the
    previous command by no more than the new law itself differs from the old at that state,
    |tau_new(x_k) - tau_old(x_k)|, plus the old law's own change over one step (slack: twice
    its largest one-step change over the 20 commands before): nothing the switch adds, no
    re-initialised state, no stale state answered. Returns the step |tau_k - tau_(k-1)|."""
    np.testing.assert_allclose(effort[k], tau_new, rtol=0, atol=1e-9)
    step = np.abs(effort[k] - effort[k - 1])
    gap = np.abs(tau_new - tau_old)
    slack = 2.0 * np.abs(np.diff(effort[k - 21:k], axis=0)).max(axis=0)
    assert np.all(step <= gap + slack + 1e-9), (step, gap, slack)
    return step


@pytest.mark.parametrize("scenario_name, t_switch, new_law, max_step", [
    # joint -> operational, exact linearisation in either space: both command about B qdd_d + n
    # (measured: a step of 4e-4 of the largest command)
    ("exp6_inverse_dynamics_quintic", 1.5, "operational_inverse_dynamics", 0.005),
    # joint -> operational space PD mid-transient (t = 0.2 s of experiment 1's step): the two PD
    # laws weigh the same error differently (measured: 1.2e-2)
    ("exp1_joint_pd_step", 0.2, "operational_pd", 0.05),
    # operational -> joint, exact linearisation: the Cartesian quintic mapped to the joints by IK
    # (measured: 4e-5)
    ("exp11_operational_inverse_dynamics", 1.0, "inverse_dynamics", 0.001),
])
def test_live_switch_between_motion_laws_is_bumpless(rpp_harness, scenario_name, t_switch, new_law, max_step):
    """Switch mid-motion through the parameter service: every command is what the law in
    force computes at the state it answers (the reference mapped to the law's space), the
    torque step at the switch is no larger than what the new law itself commands from the
    same state relative to the old one (:func:`_assert_bumpless`), and below ``max_step``
    times the run's largest command."""
    scenario = Scenario.load(scenario_name)
    result, js, cmd = _run_switching(rpp_harness, scenario, t_switch, new_law)
    model = controller_model(_values(scenario))
    old, new = (controller_config(v, model) for v in (_values(scenario), _values(scenario, controller=new_law)))

    def torque(cfg, k):
        return _law_torque(cfg, model, js["t"][k], js["position"][k], js["velocity"][k])

    k_switch = _switch_index(cmd, lambda k: torque(old, k), t_switch)
    for k in range(k_switch, len(cmd["t"]), 7):
        np.testing.assert_allclose(cmd["effort"][k], torque(new, k), rtol=0, atol=1e-9)
    step = _assert_bumpless(cmd["effort"], k_switch, torque(old, k_switch), torque(new, k_switch))
    assert step.max() < max_step * np.abs(cmd["effort"]).max(), (step, np.abs(cmd["effort"]).max())


def test_live_switch_into_adaptive_seeds_pi_hat_from_its_initial_estimate(rpp_harness):
    """Switching into ``adaptive`` mid-run on the arm (experiment 6's inverse dynamics, at 1.5 s)
    seeds pi_hat from ``adaptive.pi_initial`` (here 1.25 x the model's inertial parameters and
    F_v = 0.05, not the model's own) at the state of the switch: the first estimate published
    after it (one per state: state_publish_rate 0) is stamped with that state and equals
    pi_initial; the command there is Slotine-Li's with that estimate, bumpless; from then on each
    command uses the estimate published with the state before, and pi_hat adapts."""
    pi_initial = np.concatenate([1.25 * MODEL.dynamic_parameters(False), np.full(3, 0.05)])
    scenario = Scenario.load("exp6_inverse_dynamics_quintic").with_overrides(
        [f"rpp_controller.adaptive.pi_initial={pi_initial.tolist()}", "rpp_controller.state_publish_rate=0"])
    t_switch = 1.5
    result, js, cmd = _run_switching(rpp_harness, scenario, t_switch, "adaptive")
    model = controller_model(_values(scenario))
    old, new = (controller_config(v, model) for v in (_values(scenario), _values(scenario, controller="adaptive")))
    assert np.abs(new.gains["pi_initial"] - model.dynamic_parameters(True)).max() > 0.01    # not the model's own

    def torque(cfg, k, internal=None):
        return _law_torque(cfg, model, js["t"][k], js["position"][k], js["velocity"][k], internal)

    k_switch = _switch_index(cmd, lambda k: torque(old, k), t_switch)
    est = result.signals["controller_state"]            # inverse dynamics publishes none: from the switch on
    assert np.array_equal(est["t"], js["t"][k_switch:k_switch + len(est["t"])])
    np.testing.assert_array_equal(est["position"][0], pi_initial)
    seeded = AdaptiveState(js["t"][k_switch], pi_initial)
    _assert_bumpless(cmd["effort"], k_switch, torque(old, k_switch), torque(new, k_switch, seeded))
    for i in (1, 2, 100, len(est["t"]) - 1):
        k = k_switch + i
        if k < len(cmd["t"]):
            previous = AdaptiveState(est["t"][i - 1], est["position"][i - 1])
            np.testing.assert_allclose(cmd["effort"][k], torque(new, k, previous), rtol=0, atol=1e-9)
    assert np.abs(est["position"][-1] - pi_initial).max() > 1e-3                       # it adapts


def test_unreachable_cartesian_targets_are_rejected_when_set(rpp_harness):
    """Over the parameter service, on experiment 11's Cartesian quintic: positions outside
    the workspace, joint waypoints outside the limits, and valid joint waypoints whose
    straight Cartesian segment cuts through the hole of the workspace (theta1 from -1.5 to
    1.5 rad: the chord passes 4 cm from joint 1's axis) are all refused with the reason;
    the run goes on with the old reference."""
    scenario = Scenario.load("exp11_operational_inverse_dynamics")
    old = scenario.node_parameters("rpp_controller")["reference.waypoints"]
    with rpp_harness.start(scenario, duration=0.5) as live:
        live.spin_until_sim_time(0.1)
        for change, reason in (
                ({"reference.points_space": "same"}, "outside the workspace"),     # joint values read as x
                ({"reference.waypoints": [0.0, 0.0, 0.0, 0.0, -0.1, 0.3, 0.1, 0.0, 0.0]}, "outside the joint limits"),
                ({"reference.waypoints": [0.0, 0.0, 0.0, 1.5, 0.0, 0.0, -1.5, 0.0, 0.0]}, "outside the workspace")):
            (res,) = live.set_parameters("rpp_controller", **change)
            assert not res.successful and reason in res.reason, (change, res.reason)
        assert live.get_parameters("rpp_controller", "reference.waypoints", "reference.points_space") == [old, "joint"]
        result = live.finish()
    assert np.abs(result.error).max() < 1e-3 and result.steps == 500


def test_adaptive_estimate_survives_gain_changes_and_reseeds_on_new_initial_estimates(rpp_harness):
    """pi_hat is the law's state: a live change of K_D or Gamma keeps it (no jump back to
    the initial estimate), a new pi_initial re-seeds it, as a switch-in does."""
    scenario = Scenario.load("exp12a_adaptive_link_cubic")
    seed = [0.05, 0.1, 1.0]
    with rpp_harness.start(scenario, duration=2.0) as live:
        live.spin_until_sim_time(0.8)
        (res,) = live.set_parameters("rpp_controller", **{"adaptive.kd": [2.0]})
        assert res.successful, res.reason
        live.spin_until_sim_time(1.2)
        (res,) = live.set_parameters("rpp_controller", **{"adaptive.gamma": [0.1, 0.4, 20.0]})
        assert res.successful, res.reason
        live.spin_until_sim_time(1.6)
        (res,) = live.set_parameters("rpp_controller", **{"adaptive.pi_initial": seed})
        assert res.successful, res.reason
        result = live.finish()
    est = result.signals["controller_state"]
    jumps = np.abs(np.diff(est["position"], axis=0)).max(axis=1)
    k = int(np.argmax(jumps)) + 1                              # the first estimate after the largest jump
    assert 1.6 <= est["t"][k] < 1.9                            # the re-seed, after 1.6 s
    assert np.abs(est["position"][k] - seed).max() < 0.02 * np.abs(est["position"][k - 1] - seed).max()
    # Across the gain changes (0.8 s, 1.2 s) the estimate moves on from where it was: every
    # step changes it by under 10 % of its distance from the zero initial estimate.
    norm = np.linalg.norm(est["position"], axis=1)
    window = (est["t"][1:] > 0.7) & (est["t"][1:] < 1.6)
    assert np.all(np.linalg.norm(np.diff(est["position"], axis=0), axis=1)[window] < 0.1 * norm[:-1][window])
    assert norm[int(np.argmin(np.abs(est["t"] - 0.8)))] > 0.5                 # it had adapted by then


def test_cartesian_references_from_the_topic(rpp_harness):
    """reference.type: topic with reference.space: operational follows
    /rpp/cartesian_reference_command (trajectory_msgs/MultiDOFJointTrajectory, frame0):
    before the first message the arm holds where it is; an unreachable target or another
    frame is dropped and the last valid one is kept."""
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from rpp_msgs_py import convert, topics

    scenario = Scenario.load("exp9_operational_pd_gravity").with_overrides(
        ["rpp_controller.reference.type=topic", "rpp_controller.reference.points_space=same"])
    target = MODEL.ee_position(np.array([-0.2, -0.15, 0.05]))
    with rpp_harness.start(scenario, duration=3.0) as live:
        pub = live.probe.create_publisher(MultiDOFJointTrajectory, topics.CARTESIAN_REFERENCE_COMMAND,
                                          topics.STREAM_QOS)
        live.spin_until_sim_time(0.5)
        pub.publish(convert.cartesian_reference(0.0, target))
        live.spin_until_sim_time(1.0)
        pub.publish(convert.cartesian_reference(0.0, [0.9, 0.0, 0.36]))              # outside the workspace
        pub.publish(convert.cartesian_reference(0.0, [0.6, 0.0, 0.36], frame_id="base_link"))   # wrong frame
        result = live.finish()
    x_ref = result.q_d                                 # the reference in the law's space: x_d in frame 0
    assert np.allclose(x_ref[0], MODEL.ee_position(np.zeros(3)), atol=1e-12)      # hold q0 = 0
    assert np.allclose(x_ref[-1], target, atol=1e-12)
    assert np.abs(_x(result.q[-1])[0] - target).max() < 1e-4
