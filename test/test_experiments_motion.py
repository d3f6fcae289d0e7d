"""The report's operational-space and adaptive experiments (9, 10, 10b, 11, 12) and the
whole-arm adaptive scenario over DDS in the harness, each asserting its conclusion
against a result computed here independently; live switching between motion laws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import fsolve

from rpp_control.controller_node import controller_config, controller_model, parameter_specs
from rpp_control.laws import RobotState
from rpp_control.scenario import Scenario
from rpp_control.trajectory import in_space, make_reference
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


def test_exp10_and_10b_rest_points_and_transients(rpp_harness):
    """10 (no g) settles where J_A^T K_P x~ = g(q), solved here; 10b (g at the desired pose)
    rests at x_d like 9, by a different transient whose integrated error lies between 9's and 10's."""
    runs = {name: rpp_harness.run(Scenario.load(name)) for name in (
        "exp9_operational_pd_gravity", "exp10_operational_pd_no_gravity", "exp10b_operational_pd_desired_gravity")}
    r9, r10, r10b = runs.values()
    q_rest = _rest_without_gravity(np.full(3, 700.0))
    assert np.abs(r10.q[-1] - q_rest).max() < 1e-6
    offset = X_D9 - _x(q_rest)[0]
    assert offset[1] > 0.01            # y of frame 0 is up: the arm sags by about 1.9 cm
    assert np.abs(_x(r10.q[-1])[0] - X_D9 - (-offset)).max() < 1e-6
    assert np.abs(_x(r10b.q[-1])[0] - X_D9).max() < 1e-4
    assert np.abs(r10b.q[:1000] - r9.q[:1000]).max() > 1e-6      # a different transient
    iae = {name: np.linalg.norm(X_D9 - _x(r.q), axis=1).sum() * 1e-3 for name, r in runs.items()}
    assert iae["exp9_operational_pd_gravity"] < iae["exp10b_operational_pd_desired_gravity"] \
        < iae["exp10_operational_pd_no_gravity"]


def _cartesian_reference(scenario: Scenario):
    values = _values(scenario)
    return make_reference({k: values[f"reference.{k}"] for k in ("type", "space", "points_space", "times",
                                                                  "waypoints")}, 3, MODEL.q_min, MODEL.q_max,
                          model=MODEL)


def test_exp11_operational_inverse_dynamics_tracks_the_cartesian_quintic(rpp_harness):
    scenario = Scenario.load("exp11_operational_inverse_dynamics")
    result = rpp_harness.run(scenario)
    reference = _cartesian_reference(scenario)
    x_d = np.array([reference.sample(t).x for t in result.t])
    x_tilde = x_d - _x(result.q)
    assert np.abs(x_tilde).max(axis=0).max() < 1e-3            # the same order as experiment 6 in joint space
    # it is the FK of the joint waypoints it passes: at t = 2 s, FK(0, -0.1, 0.1)
    k = int(np.argmin(np.abs(result.t - 2.0)))
    assert np.allclose(x_d[k], MODEL.ee_position(np.array([0.0, -0.1, 0.1])), atol=1e-12)


def test_exp11_error_obeys_its_second_order_dynamics_from_an_initial_error(rpp_harness):
    """With the exact model each frame-0 axis obeys x~'' + K_D x~' + K_P x~ = 0: from q0 =
    (0, -0.01, 0.01) (x~(0) = (-0.01, 0, 0.01), at rest) the error follows the closed-form
    underdamped response (K_P = 700, K_D = 50 on x and z: zeta = 0.945), to within the
    sampling of a 1 ms zero-order-hold loop."""
    scenario = Scenario.load("exp11_operational_inverse_dynamics").with_overrides(["rpp_sim.q0=[0.0, -0.01, 0.01]"])
    result = rpp_harness.run(scenario, duration=1.0)
    reference = _cartesian_reference(scenario)
    x_tilde = np.array([reference.sample(t).x for t in result.t]) - _x(result.q)
    kp, kd = np.array([700.0, 900.0, 700.0]), np.array([50.0, 70.0, 50.0])
    e0 = x_tilde[0]
    assert np.allclose(e0, [-0.01, 0.0, 0.01], atol=1e-12)
    t = result.t
    for axis in (0, 2):
        wn = np.sqrt(kp[axis])
        zeta = kd[axis] / (2 * wn)
        wd = wn * np.sqrt(1 - zeta**2)
        closed = e0[axis] * np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t))
        assert np.abs(x_tilde[:, axis] - closed).max() < 0.02 * abs(e0[axis])
        assert abs(x_tilde[100, axis]) > 0.1 * abs(e0[axis])        # it did start from the error
    assert np.abs(x_tilde[:, 1]).max() < 1e-6                      # no error on y: none starts there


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
    from rpp_msgs_py.bag import read_bag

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


def _law_torque(values: dict, model, t: float, q, qdot, internal=None):
    cfg = controller_config(values, model)
    ref = in_space(model, cfg.reference.sample(t), cfg.law.space)
    return cfg.law.compute(model, RobotState(t, q, qdot), ref, cfg.gains, cfg.options, internal).tau


@pytest.mark.parametrize("scenario_name, t_switch, new_law, max_step", [
    # exact linearisation in either space: both command about B qdd_d + n on the same reference
    ("exp6_inverse_dynamics_quintic", 1.5, "operational_inverse_dynamics", 0.02),
    # joint space -> operational space PD mid-transient (t = 0.2 s of experiment 1's step)
    ("exp1_joint_pd_step", 0.2, "operational_pd", None),
])
def test_live_switch_between_motion_laws_is_bumpless(rpp_harness, scenario_name, t_switch, new_law, max_step):
    """Switch mid-motion through the parameter service: every command is what the law in
    force computes at the state it answers (the joint reference mapped to frame 0 by FK
    for an operational-space law), so the torque steps by no more than the difference of
    the two laws at the same state."""
    scenario = Scenario.load(scenario_name)
    with rpp_harness.start(scenario, duration=t_switch + 0.5) as live:
        live.spin_until_sim_time(t_switch)
        (res,) = live.set_parameters("rpp_controller", controller=new_law)
        assert res.successful, res.reason
        result = live.finish()
    js, cmd = result.signals["joint_states"], result.signals["effort_command"]
    old_values, new_values = _values(scenario), _values(scenario, controller=new_law)
    model = controller_model(old_values)

    def torques(values, k):
        return _law_torque(values, model, js["t"][k], js["position"][k], js["velocity"][k])

    k_switch = next(k for k in range(len(cmd["t"])) if not np.allclose(cmd["effort"][k], torques(old_values, k),
                                                                       atol=1e-9))
    assert t_switch <= js["t"][k_switch] < t_switch + 0.3
    for k in range(k_switch, len(cmd["t"]), 7):
        assert np.allclose(cmd["effort"][k], torques(new_values, k), atol=1e-9)
    step = np.abs(cmd["effort"][k_switch] - cmd["effort"][k_switch - 1])
    law_gap = np.abs(torques(new_values, k_switch) - torques(old_values, k_switch))
    motion = np.abs(torques(old_values, k_switch) - cmd["effort"][k_switch - 1])
    assert np.all(step <= law_gap + motion + 1e-9)
    if max_step is not None:
        assert step.max() < max_step * np.abs(cmd["effort"]).max()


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
