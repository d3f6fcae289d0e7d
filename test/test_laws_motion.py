"""Unit tests of the operational-space and adaptive laws (report 5.3, 5.4, 5.10) and of the
operational-space references they follow: each law's equation checked at seeded random
states within the joint limits, against a value built here from the model's primitives
(B, C, g, FK, J_A, Jdot_A, forward dynamics), not from the law's own code path.

No DDS, no simulator (the plant of the inverse-dynamics check is ``model.forward_dynamics``).
Tolerances are absolute unless a relative one is stated, and given at each test; torques
are of order 10-100 N m / N here (gravity of the arm, gains of hundreds times errors of
tenths), so 1e-10 is ~1e-12 relative:
a few hundred ulps, room for the different order of the sums, nothing more.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from rpp_control.laws import LAWS, AdaptiveState, RobotState
from rpp_control.trajectory import (CartesianReference, JointReference, SquareAcceleration, check_reachable, in_space,
                                    make_reference)
from rpp_sim.description import Link1DofParameters, RppParameters
from rpp_sim.model import ArmModel, Link1DofModel, RppModel

MODEL = RppModel()
#: The arm with viscous friction, so that the F_v qdot_r term of the adaptive law is not zero.
MODEL_FV = RppModel(RppParameters(fv=(0.3, 0.5, 0.2)))
LINK = Link1DofModel()
Q_MIN, Q_MAX = np.array([-3.14, -0.4, -0.15]), np.array([3.14, 0.0, 0.15])
N_STATES = 25
TOL = 1e-10


def _gains(law, model: ArmModel = MODEL, overrides=None, **options):
    """Gains as the node builds them: law.prepare(model, {g.name: g.default}, options)."""
    opts = {o.name: o.default for o in law.options}
    opts.update(options)
    values = {g.name: g.default for g in law.gains}
    values.update(overrides or {})
    return law.prepare(model, values, opts), opts


def _random_q(rng) -> np.ndarray:
    return rng.uniform(Q_MIN, Q_MAX)


def _states(seed: int, n: int = N_STATES):
    """(q, qdot) with q uniform within the joint limits, qdot ~ N(0, 1)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield _random_q(rng), rng.normal(size=3), rng


# --- 1, 2: operational PD + gravity compensation (report 5.3) -------------------------------

@pytest.mark.parametrize("mode", ["measured", "desired", "none"])
def test_operational_pd_is_g_plus_ja_transpose_pd(mode):
    """tau = g(.) + J_A^T (K_P (x_d - x) - K_D J_A qdot), g(q) / g(IK(x_d)) / nothing;
    error = x_d - x, error_dot = xdot_d - J_A qdot. 25 states, random gains; 1e-10."""
    law = LAWS["operational_pd"]
    for q, qdot, rng in _states(1):
        kp, kd = rng.uniform(50.0, 1000.0, 3), rng.uniform(5.0, 100.0, 3)
        gains, options = _gains(law, overrides={"kp": kp, "kd": kd}, gravity_compensation=mode)
        q_d = _random_q(rng)                      # x_d reachable: its IK is q_d
        x_d, xdot_d = MODEL.ee_position(q_d).copy(), rng.normal(size=3)
        ref = CartesianReference(x_d, xdot_d, rng.normal(size=3))
        out = law.compute(MODEL, RobotState(0.0, q, qdot), ref, gains, options, None)

        jac, x = MODEL.analytical_jacobian(q), MODEL.ee_position(q)
        g = {"measured": MODEL.gravity(q), "desired": MODEL.gravity(q_d), "none": np.zeros(3)}[mode]
        expected = g + jac.T @ (kp * (x_d - x) - kd * (jac @ qdot))
        np.testing.assert_allclose(out.tau, expected, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.error, x_d - x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error_dot, xdot_d - jac @ qdot, rtol=0, atol=1e-12)


def test_operational_pd_at_rest_on_the_target_is_exactly_gravity():
    """x = x_d, qdot = 0: tau = g(q) bit for bit (measured), g(IK(x)) = g(q) to 1e-10
    (desired), 0 (none). And without compensation the rest point is offset: with
    x_d = x + K_P^-1 J_A^-T g(q) the law's tau = J_A^T K_P (x_d - x) balances gravity,
    tau = g(q) (report 5.3.1), to 1e-10."""
    law = LAWS["operational_pd"]
    zero = np.zeros(3)
    for q, _, _ in _states(2):
        ref = CartesianReference(MODEL.ee_position(q).copy(), zero, zero)
        state = RobotState(0.0, q, zero)
        gains, options = _gains(law, gravity_compensation="measured")
        out = law.compute(MODEL, state, ref, gains, options, None)
        np.testing.assert_array_equal(out.tau, MODEL.gravity(q))
        np.testing.assert_array_equal(out.error, zero)
        gains, options = _gains(law, gravity_compensation="desired")
        np.testing.assert_allclose(law.compute(MODEL, state, ref, gains, options, None).tau, MODEL.gravity(q),
                                   rtol=0, atol=TOL)
        gains, options = _gains(law, gravity_compensation="none")
        np.testing.assert_array_equal(law.compute(MODEL, state, ref, gains, options, None).tau, zero)
        offset = np.linalg.solve(MODEL.analytical_jacobian(q).T, MODEL.gravity(q)) / gains["kp"]
        rest = CartesianReference(MODEL.ee_position(q) + offset, zero, zero)
        np.testing.assert_allclose(law.compute(MODEL, state, rest, gains, options, None).tau, MODEL.gravity(q),
                                   rtol=0, atol=TOL)


# --- 3, 4: operational inverse dynamics (report 5.4) and natural-frequency tuning -------------

def test_operational_inverse_dynamics_imposes_the_cartesian_error_dynamics():
    """With the exact model and no friction, the plant's end-effector acceleration
    J_A qdd + Jdot_A qdot under the law's tau equals xdd_d + K_D xdot_tilde + K_P x_tilde
    (so x~'' + K_D x~' + K_P x~ = 0). 25 states, references within ~5 cm of the arm,
    random gains; 1e-10 m/s^2 (the terms reach ~3e2 m/s^2: K_P up to 1000 times 5 cm; the
    observed worst is ~6e-14)."""
    law = LAWS["operational_inverse_dynamics"]
    for q, qdot, rng in _states(3):
        kp, kd = rng.uniform(100.0, 1000.0, 3), rng.uniform(10.0, 100.0, 3)
        gains, options = _gains(law, overrides={"kp": kp, "kd": kd})
        x = MODEL.ee_position(q).copy()
        ref = CartesianReference(x + rng.normal(scale=0.05, size=3), rng.normal(size=3), rng.normal(size=3))
        out = law.compute(MODEL, RobotState(0.0, q, qdot), ref, gains, options, None)

        qdd = MODEL.forward_dynamics(q, qdot, out.tau, with_friction=False)
        jac = MODEL.analytical_jacobian(q)
        xdd = jac @ qdd + MODEL.analytical_jacobian_dot(q, qdot) @ qdot
        commanded = ref.xddot + kd * (ref.xdot - jac @ qdot) + kp * (ref.x - x)
        np.testing.assert_allclose(xdd, commanded, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.error, ref.x - x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error_dot, ref.xdot - jac @ qdot, rtol=0, atol=1e-12)


def _joint_ref(rng):
    return JointReference(_random_q(rng), rng.normal(size=3), rng.normal(size=3))


def _cartesian_ref(rng, q):
    return CartesianReference(MODEL.ee_position(q) + rng.normal(scale=0.05, size=3), rng.normal(size=3),
                              rng.normal(size=3))


@pytest.mark.parametrize("name", ["inverse_dynamics", "operational_inverse_dynamics"])
def test_natural_frequency_tuning_is_kp_omega_squared_kd_two_zeta_omega(name):
    """``tuning: natural_frequency`` with (omega_n, zeta) gives the torque of ``tuning: gains``
    with K_P = omega_n^2, K_D = 2 zeta omega_n (the kp/kd values given are then ignored):
    25 states, random omega_n in [5, 40], zeta in [0.3, 2]; 1e-10. ``tuning: gains`` ignores
    omega_n/zeta."""
    law = LAWS[name]
    make = _joint_ref if law.space == "joint" else None
    for q, qdot, rng in _states(4):
        omega_n, zeta = rng.uniform(5.0, 40.0, 3), rng.uniform(0.3, 2.0, 3)
        junk = {"kp": rng.uniform(1.0, 10.0, 3), "kd": rng.uniform(1.0, 10.0, 3)}
        natural, opts_n = _gains(law, overrides={**junk, "omega_n": omega_n, "zeta": zeta},
                                 tuning="natural_frequency")
        raw, opts_g = _gains(law, overrides={"kp": omega_n**2, "kd": 2.0 * zeta * omega_n,
                                             "omega_n": rng.uniform(1, 2, 3), "zeta": rng.uniform(1, 2, 3)},
                             tuning="gains")
        ref = make(rng) if make else _cartesian_ref(rng, q)
        state = RobotState(0.0, q, qdot)
        tau_n = law.compute(MODEL, state, ref, natural, opts_n, None).tau
        tau_g = law.compute(MODEL, state, ref, raw, opts_g, None).tau
        np.testing.assert_allclose(tau_n, tau_g, rtol=0, atol=TOL)
        # and the junk kp/kd really would have changed the torque: the option is what selects
        junk_tau = law.compute(MODEL, state, ref, _gains(law, overrides=junk, tuning="gains")[0], opts_g, None).tau
        assert np.abs(junk_tau - tau_g).max() > 1e-3


@pytest.mark.parametrize("name", ["inverse_dynamics", "operational_inverse_dynamics"])
def test_default_omega_n_and_zeta_reproduce_the_default_kp_kd(name):
    """omega_n^2 = K_P and 2 zeta omega_n = K_D for the defaults, to 1e-12 relative, both
    from the specs and from prepare under each tuning."""
    law = LAWS[name]
    spec = {g.name: np.array(g.default) for g in law.gains}
    np.testing.assert_allclose(spec["omega_n"] ** 2, spec["kp"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(2.0 * spec["zeta"] * spec["omega_n"], spec["kd"], rtol=1e-12, atol=0)
    natural, _ = _gains(law, tuning="natural_frequency")
    raw, _ = _gains(law, tuning="gains")
    for k in ("kp", "kd"):
        np.testing.assert_allclose(natural[k], raw[k], rtol=1e-12, atol=0)
        np.testing.assert_array_equal(raw[k], spec[k])


# --- 5: Slotine-Li adaptive law on the RPP arm (report 5.10, beyond the report) ----------------

def _regressor_by_columns(model: ArmModel, q, qdot, qdot_r, qdd_r, friction: bool) -> np.ndarray:
    """Y built without Pinocchio's regressor: B(pi) qdd_r + C(pi; q, qdot) qdot_r + g(pi) is
    linear in pi, so column k is its value at pi_0 + e_k minus its value at pi_0 (pi_0 the
    model's own, so that every body keeps a mass). Friction columns: diag(qdot_r)."""
    pi0 = model.dynamic_parameters(False)
    work = pin.Model(model.model)             # a copy: the model under test is left alone
    data = work.createData()

    def torque(pi: np.ndarray) -> np.ndarray:
        for i in range(1, work.njoints):
            work.inertias[i] = pin.Inertia.FromDynamicParameters(pi[10 * (i - 1):10 * i])
        pin.crba(work, data, q)
        b = np.triu(data.M) + np.triu(data.M, 1).T
        return b @ qdd_r + pin.computeCoriolisMatrix(work, data, q, qdot) @ qdot_r \
            + pin.computeGeneralizedGravity(work, data, q)

    base = torque(pi0)
    cols = [torque(pi0 + np.eye(pi0.size)[k]) - base for k in range(pi0.size)]
    y = np.column_stack(cols)
    return np.hstack([y, np.diag(qdot_r)]) if friction else y


def _adaptive_case(rng, model: ArmModel, friction: bool):
    """Random gains (gamma one value per parameter), a random reference and state."""
    p = len(model.dynamic_parameter_names(friction))
    kd, lam = rng.uniform(5.0, 50.0, model.nq), rng.uniform(5.0, 40.0, model.nq)
    gamma = rng.uniform(0.1, 10.0, p)
    gains, options = _gains(LAWS["adaptive"], model, {"kd": kd, "lambda": lam, "gamma": gamma}, friction=friction)
    return gains, options, kd, lam, gamma


@pytest.mark.parametrize("friction", [True, False])
def test_adaptive_torque_with_the_true_parameters_is_the_slotine_li_law(friction):
    """pi_hat = the model's own pi (empty pi_initial): tau = B qdd_r + C(q, qdot) qdot_r + g
    (+ F_v qdot_r with ``friction``) + K_D sigma, qdot_r = qdot_d + Lambda q~,
    qdd_r = qdd_d + Lambda qdot~, sigma = qdot~ + Lambda q~; error q~, qdot~. On the arm
    with F_v = (0.3, 0.5, 0.2); 25 states; 1e-10."""
    law, model = LAWS["adaptive"], MODEL_FV
    for q, qdot, rng in _states(5):
        gains, options, kd, lam, _ = _adaptive_case(rng, model, friction)
        np.testing.assert_array_equal(gains["pi_initial"], model.dynamic_parameters(friction))
        ref = _joint_ref(rng)
        state = RobotState(2.0, q, qdot)
        internal = law.initial_state(model, state, gains, options)
        out = law.compute(model, state, ref, gains, options, internal)

        q_t, qd_t = ref.q - q, ref.qdot - qdot
        qdot_r, qdd_r, sigma = ref.qdot + lam * q_t, ref.qddot + lam * qd_t, qd_t + lam * q_t
        expected = model.inertia(q) @ qdd_r + model.coriolis(q, qdot) @ qdot_r + model.gravity(q) + kd * sigma
        if friction:
            expected = expected + model.fv * qdot_r
        np.testing.assert_allclose(out.tau, expected, rtol=0, atol=TOL)
        np.testing.assert_array_equal(out.error, q_t)
        np.testing.assert_array_equal(out.error_dot, qd_t)


@pytest.mark.parametrize("friction", [True, False])
def test_adaptive_update_is_dt_gamma_y_transpose_sigma(friction):
    """Switch-in at t0 (first compute at the seed's time): pi_hat unchanged (exactly). The next
    compute, at t0 + dt, returns pi_hat + dt Gamma Y^T sigma with Y and sigma of the state it
    answers (the law's convention), Y built here column by column (no Pinocchio regressor);
    its torque uses the estimate before the update. 25 state pairs, dt = 1e-3; 1e-10
    (+ 1e-12 relative on the update, whose entries reach ~1e2)."""
    law, model, dt = LAWS["adaptive"], MODEL_FV, 1e-3
    for q0, qdot0, rng in _states(6):
        gains, options, kd, lam, gamma = _adaptive_case(rng, model, friction)
        t0 = float(rng.uniform(0.0, 10.0))
        seed_state = RobotState(t0, q0, qdot0)
        internal = law.initial_state(model, seed_state, gains, options)
        assert isinstance(internal, AdaptiveState) and internal.t == t0
        first = law.compute(model, seed_state, _joint_ref(rng), gains, options, internal)
        np.testing.assert_array_equal(first.internal.pi_hat, gains["pi_initial"])
        assert first.internal.t == t0

        q1, qdot1 = np.clip(q0 + dt * qdot0, Q_MIN, Q_MAX), qdot0 + rng.normal(scale=1e-2, size=3)
        ref = _joint_ref(rng)
        second = law.compute(model, RobotState(t0 + dt, q1, qdot1), ref, gains, options, first.internal)
        q_t, qd_t = ref.q - q1, ref.qdot - qdot1
        qdot_r, qdd_r, sigma = ref.qdot + lam * q_t, ref.qddot + lam * qd_t, qd_t + lam * q_t
        y = _regressor_by_columns(model, q1, qdot1, qdot_r, qdd_r, friction)
        update = second.internal.pi_hat - first.internal.pi_hat
        # |update| reaches ~1e2 (sigma ~ Lambda q~ ~ 1e2): 1e-10 absolute plus 1e-12 relative
        np.testing.assert_allclose(update, dt * gamma * (y.T @ sigma), rtol=1e-12, atol=TOL)
        assert np.abs(update).max() > 1e-6        # a real update, not a vacuous zero
        assert second.internal.t == t0 + dt
        np.testing.assert_allclose(second.tau, y @ first.internal.pi_hat + kd * sigma, rtol=0, atol=TOL)


def test_adaptive_time_going_backwards_gives_no_update_and_restarts_the_clock():
    """A state older than the estimate (a sim reset): pi_hat unchanged (exactly) and its time
    becomes the state's, so the following step integrates from the reset time (1e-10
    absolute + 1e-10 relative: pi_hat - pi_hat_old loses digits of pi_hat ~ 1)."""
    law, model = LAWS["adaptive"], MODEL_FV
    for q, qdot, rng in _states(7):
        gains, options, _, lam, gamma = _adaptive_case(rng, model, True)
        pi_hat = model.dynamic_parameters(True) * rng.uniform(0.5, 1.5, 33)
        before = AdaptiveState(5.0, pi_hat)
        reset = law.compute(model, RobotState(0.25, q, qdot), _joint_ref(rng), gains, options, before)
        np.testing.assert_array_equal(reset.internal.pi_hat, pi_hat)
        assert reset.internal.t == 0.25
        ref = _joint_ref(rng)
        after = law.compute(model, RobotState(0.26, q, qdot), ref, gains, options, reset.internal)
        q_t, qd_t = ref.q - q, ref.qdot - qdot
        sigma = qd_t + lam * q_t
        y = model.slotine_li_regressor(q, qdot, ref.qdot + lam * q_t, ref.qddot + lam * qd_t, True)
        np.testing.assert_allclose(after.internal.pi_hat - pi_hat, (0.26 - 0.25) * gamma * (y.T @ sigma),
                                   rtol=1e-10, atol=TOL)


@pytest.mark.parametrize("friction", [True, False])
def test_adaptive_estimate_names_the_model_parameters(friction):
    """published_state() = (model.dynamic_parameter_names(friction), pi_hat), for both models."""
    law = LAWS["adaptive"]
    rng = np.random.default_rng(8)
    for model, extra in ((MODEL_FV, {}), (LINK, {"kd": [1.2], "lambda": [40.0]})):
        gains, options = _gains(law, model, extra, friction=friction)
        pi_hat = rng.normal(size=len(model.dynamic_parameter_names(friction)))
        names, values = law.published_state(model, options, AdaptiveState(0.0, pi_hat))
        assert names == model.dynamic_parameter_names(friction)
        np.testing.assert_array_equal(values, pi_hat)
        seeded = law.initial_state(model, RobotState(0.0, np.zeros(model.nq), np.zeros(model.nq)), gains, options)
        names, values = law.published_state(model, options, seeded)
        assert len(names) == len(values) == {(MODEL_FV, True): 33, (MODEL_FV, False): 30,
                                             (LINK, True): 3, (LINK, False): 2}[(model, friction)]
        np.testing.assert_array_equal(values, model.dynamic_parameters(friction))


# --- 6: Slotine-Li on the 1-DoF link (the report's experiment) -------------------------------

@pytest.mark.parametrize("friction", [True, False])
def test_adaptive_on_the_link_is_y_pi_hat_plus_kd_sigma(friction):
    """Y = [qdd_r, qdot_r, sin q] ([qdd_r, sin q] without friction), tau = Y pi_hat + K_D sigma
    for a random pi_hat; with the true pi_hat this is also B qdd_r + F qdot_r + g(q) of the
    URDF model. 25 states, q in [-pi, pi]; 1e-10."""
    law = LAWS["adaptive"]
    rng = np.random.default_rng(9)
    for _ in range(N_STATES):
        kd, lam = rng.uniform(0.5, 5.0, 1), rng.uniform(5.0, 50.0, 1)
        pi_hat = rng.uniform(-1.0, 3.0, 3 if friction else 2)
        gains, options = _gains(law, LINK, {"kd": kd, "lambda": lam, "pi_initial": pi_hat}, friction=friction)
        q, qdot = rng.uniform(-math.pi, math.pi, 1), rng.normal(size=1)
        ref = JointReference(rng.uniform(-math.pi, math.pi, 1), rng.normal(size=1), rng.normal(size=1))
        state = RobotState(0.0, q, qdot)
        out = law.compute(LINK, state, ref, gains, options, law.initial_state(LINK, state, gains, options))
        q_t, qd_t = ref.q[0] - q[0], ref.qdot[0] - qdot[0]
        qdot_r, qdd_r, sigma = ref.qdot[0] + lam[0] * q_t, ref.qddot[0] + lam[0] * qd_t, qd_t + lam[0] * q_t
        y = np.array([qdd_r, qdot_r, math.sin(q[0])] if friction else [qdd_r, math.sin(q[0])])
        np.testing.assert_allclose(out.tau, [y @ pi_hat + kd[0] * sigma], rtol=0, atol=TOL)

        true, _ = _gains(law, LINK, {"kd": kd, "lambda": lam}, friction=friction)   # empty pi_initial
        tau_true = law.compute(LINK, state, ref, true, options, law.initial_state(LINK, state, true, options)).tau
        physics = LINK.inertia(q) @ [qdd_r] + LINK.gravity(q) + (LINK.fv * qdot_r if friction else 0.0)
        np.testing.assert_allclose(tau_true - kd * sigma, physics, rtol=0, atol=TOL)


@pytest.mark.parametrize("key, value, friction, message", [
    ("pi_initial", [0.1, 0.2], True, r"adaptive\.pi_initial must have 3 values"),
    ("pi_initial", [0.1, 0.2, 1.962], False, r"adaptive\.pi_initial must have 2 values"),
    ("pi_initial", [0.0] * 4, True, r"adaptive\.pi_initial must have 3 values"),
    ("gamma", [1.0, 1.0], True, r"adaptive\.gamma must have 3 values"),
    ("gamma", [1.0, 1.0, 1.0], False, r"adaptive\.gamma must have 2 values"),
])
def test_adaptive_prepare_rejects_wrong_lengths_on_the_link(key, value, friction, message):
    with pytest.raises(ValueError, match=message):
        _gains(LAWS["adaptive"], LINK, {"kd": [1.2], "lambda": [40.0], key: value}, friction=friction)


def test_adaptive_prepare_rejects_wrong_lengths_on_the_arm():
    law = LAWS["adaptive"]
    with pytest.raises(ValueError, match=r"adaptive\.pi_initial must have 33 values"):
        _gains(law, MODEL, {"pi_initial": [0.0] * 30})
    with pytest.raises(ValueError, match=r"adaptive\.gamma must have 30 values"):
        _gains(law, MODEL, {"gamma": [1.0] * 33}, friction=False)


def test_adaptive_empty_pi_initial_seeds_the_controller_models_own_parameters():
    """Empty pi_initial: (I, F, G) = (0.1, 0.2, 1.962) of the link; a controller model with
    model_mass_scale 2 (built as the node does) seeds (0.2, 0.2, 3.924) instead (1e-12)."""
    import rpp_control.controller_node as node

    law = LAWS["adaptive"]
    gains, options = _gains(law, LINK, {"kd": [1.2], "lambda": [40.0]})
    np.testing.assert_allclose(gains["pi_initial"], [0.1, 0.2, 1.962], rtol=0, atol=1e-12)
    seeded = law.initial_state(LINK, RobotState(0.0, np.zeros(1), np.zeros(1)), gains, options)
    np.testing.assert_array_equal(seeded.pi_hat, gains["pi_initial"])

    values = {s.name: s.default for s in node.parameter_specs()}
    values.update({"robot": "link1dof", "controller": "adaptive", "adaptive.kd": [1.2], "adaptive.lambda": [40.0],
                   "reference.type": "step", "reference.q_final": [0.5]})
    for scale, expected in (([], [0.1, 0.2, 1.962]), ([2.0], [0.2, 0.2, 3.924])):
        model = node.controller_model({**values, "model_mass_scale": scale})
        assert isinstance(model, Link1DofModel)
        config = node.controller_config({**values, "model_mass_scale": scale}, model)
        np.testing.assert_allclose(config.gains["pi_initial"], expected, rtol=0, atol=1e-12)
    scaled = Link1DofModel(Link1DofParameters().with_mass_scale((2.0,)))
    assert not np.allclose(_gains(law, scaled, {"kd": [1.2], "lambda": [40.0]})[0]["pi_initial"], gains["pi_initial"])
    # the arm too: a mass-scaled controller model seeds a different pi
    arm_scaled = RppModel(RppParameters().with_mass_scale((1.5, 1.0, 1.0)))
    assert not np.allclose(_gains(law, arm_scaled)[0]["pi_initial"], _gains(law, MODEL)[0]["pi_initial"])


# --- 7: operational-space laws need the arm --------------------------------------------------

@pytest.mark.parametrize("name", ["operational_pd", "operational_inverse_dynamics"])
def test_operational_laws_are_refused_on_the_link(name):
    law = LAWS[name]
    with pytest.raises(ValueError, match=rf"'{name}' is an operational-space law: it needs the RPP arm"):
        _gains(law, LINK)
    assert set(_gains(law, MODEL)[0]) >= {"kp", "kd"}      # and accepted on the arm


# --- 8: references in the operational space --------------------------------------------------

def test_in_space_joint_to_operational_to_joint_round_trip():
    """q, qdot, qdd -> (FK, J_A qdot, J_A qdd + Jdot_A qdot) -> closed IK back: 1e-10."""
    for q, qdot, rng in _states(10):
        ref = JointReference(q, qdot, rng.normal(size=3))
        cart = in_space(MODEL, ref, "operational")
        assert isinstance(cart, CartesianReference)
        back = in_space(MODEL, cart, "joint")
        assert isinstance(back, JointReference)
        for got, want in ((back.q, q), (back.qdot, qdot), (back.qddot, ref.qddot)):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
        assert in_space(MODEL, cart, "operational") is cart and in_space(MODEL, ref, "joint") is ref


def test_in_space_of_a_joint_quintic_differentiates_fk_along_it():
    """Along a joint quintic through random waypoints: xdot of in_space = central difference
    of FK(q_d(t)) (h = 1e-6: truncation ~h^2 x''' ~ 1e-11, roundoff ~eps |x| / h ~ 1e-10;
    observed worst 6e-10, asserted 1e-8), xdd = central difference of that xdot (observed
    4e-9, asserted 1e-7) and = the second difference of FK (H = 1e-4: roundoff ~eps |x| / H^2
    ~ 1e-8, truncation ~H^2 x'''' / 12; observed 2e-6, asserted 2e-5). 30 times, at least
    1 ms away from the knots."""
    rng = np.random.default_rng(11)
    times = [0.0, 1.5, 3.0, 4.0]
    waypoints = np.array([_random_q(rng) for _ in times])
    ref = make_reference({"type": "quintic", "times": times, "waypoints": waypoints.ravel().tolist()}, 3,
                         MODEL.q_min, MODEL.q_max)
    h = 1e-6

    def fk(t):
        return MODEL.ee_position(ref.sample(t).q).copy()

    def xdot(t):
        return in_space(MODEL, ref.sample(t), "operational").xdot

    for k in range(30):
        seg = k % 3
        t = float(rng.uniform(times[seg] + 1e-3, times[seg + 1] - 1e-3))
        cart = in_space(MODEL, ref.sample(t), "operational")
        np.testing.assert_allclose(cart.x, fk(t), rtol=0, atol=1e-15)
        np.testing.assert_allclose(cart.xdot, (fk(t + h) - fk(t - h)) / (2 * h), rtol=0, atol=1e-8)
        np.testing.assert_allclose(cart.xddot, (xdot(t + h) - xdot(t - h)) / (2 * h), rtol=0, atol=1e-7)
        big = 1e-4                                   # and straight from FK: a second difference
        np.testing.assert_allclose(cart.xddot, (fk(t + big) - 2 * fk(t) + fk(t - big)) / big**2, rtol=0, atol=2e-5)


def test_cartesian_quintic_through_joint_waypoints_passes_their_fk_at_rest():
    """space: operational, points_space: joint: at each waypoint time x_d = FK(q_k) (1e-12),
    xdot_d = xdd_d = 0 (exactly), and between them a straight line (1e-12). Waypoints
    random with d3 >= 0 and |delta theta1| <= 0.5, so every chord stays in the workspace."""
    rng = np.random.default_rng(12)
    for _ in range(5):
        times = np.cumsum(rng.uniform(0.5, 2.0, 5)) - 0.5
        theta = rng.uniform(-2.5, 2.5) + rng.uniform(-0.25, 0.25, 5)
        wps = np.column_stack([theta, rng.uniform(-0.4, 0.0, 5), rng.uniform(0.0, 0.15, 5)])
        ref = make_reference({"type": "quintic", "space": "operational", "points_space": "joint",
                              "times": times.tolist(), "waypoints": wps.ravel().tolist()}, 3,
                             MODEL.q_min, MODEL.q_max, model=MODEL)
        for t, q in zip(times, wps):
            s = ref.sample(float(t))
            assert isinstance(s, CartesianReference)
            np.testing.assert_allclose(s.x, MODEL.ee_position(q), rtol=0, atol=1e-12)
            np.testing.assert_array_equal(s.xdot, np.zeros(3))
            np.testing.assert_array_equal(s.xddot, np.zeros(3))
        a, b = MODEL.ee_position(wps[1]), MODEL.ee_position(wps[2])
        mid = ref.sample(float(times[1] + times[2]) / 2).x       # shape 1/2 at mid-time
        np.testing.assert_allclose(mid, (a + b) / 2, rtol=0, atol=1e-12)


@pytest.mark.parametrize("x, joint", [
    ((0.35, 0.0, 0.3), "d3"),                # radius 0.35 < l1 + l3 - 0.15 = 0.40
    ((0.0, -0.39, 0.3), "d3"),
    ((0.5, 0.5, 0.3), "d3"),                 # radius 0.707 > 0.70
    ((0.6, 0.0, 0.47), "d2"),                # z above l2 = 0.46
    ((0.0, 0.6, 0.05), "d2"),                # z below l2 - 0.4 = 0.06
    ((-0.6, 1e-4, 0.3), "theta1"),           # atan2 = 3.14143 > 3.14
])
def test_unreachable_cartesian_step_is_rejected(x, joint):
    cfg = {"type": "step", "space": "operational", "q_final": list(x)}
    with pytest.raises(ValueError, match=rf"needs {joint} = .*outside the workspace"):
        make_reference(cfg, 3, MODEL.q_min, MODEL.q_max, model=MODEL)


def test_reachable_cartesian_steps_are_accepted():
    for q, _, _ in _states(13):
        x = MODEL.ee_position(q)
        ref = make_reference({"type": "step", "space": "operational", "q_final": x.tolist()}, 3,
                             MODEL.q_min, MODEL.q_max, model=MODEL)
        np.testing.assert_allclose(ref.sample(0.0).x, x, rtol=0, atol=0)


def test_cartesian_quintic_whose_chord_cuts_the_inner_hole_is_rejected():
    """(0.5 cos 1.5, +-0.5 sin 1.5, 0.3): both ends reachable (radius 0.5, theta1 = +-1.5),
    the straight segment's midpoint at radius 0.035 is not (d3 = -0.515)."""
    a = [0.5 * math.cos(1.5), 0.5 * math.sin(1.5), 0.3]
    b = [0.5 * math.cos(1.5), -0.5 * math.sin(1.5), 0.3]
    check_reachable(MODEL, np.array([a, b]))            # the endpoints alone: fine
    with pytest.raises(ValueError, match="needs d3 = .*outside the workspace"):
        check_reachable(MODEL, np.array([(np.array(a) + b) / 2]))
    cfg = {"type": "quintic", "space": "operational", "times": [0.0, 2.0], "waypoints": a + b}
    with pytest.raises(ValueError, match="needs d3 = .*outside the workspace"):
        make_reference(cfg, 3, MODEL.q_min, MODEL.q_max, model=MODEL)
    # the same ends via a detour around the hole (chords spanning 0.75 rad at radius >= 0.5) pass
    via = [[0.55 * math.cos(th), 0.55 * math.sin(th), 0.3] for th in (0.75, 0.0, -0.75)]
    for kind in ("quintic", "cubic"):
        detour = {"type": kind, "space": "operational", "times": [0.0, 1.0, 2.0, 3.0, 4.0],
                  "waypoints": a + sum(via, []) + b}
        ref = make_reference(detour, 3, MODEL.q_min, MODEL.q_max, model=MODEL)
        np.testing.assert_allclose(ref.sample(4.0).x, b, rtol=0, atol=0)


def _grid(lo, hi, n: int = 9) -> np.ndarray:
    """An n x n x n grid over the box [lo, hi]: how the box of a periodic reference was sampled."""
    levels = np.linspace(0.0, 1.0, n)
    grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.asarray(lo) + grid * (np.asarray(hi) - np.asarray(lo))


def _chord(a, b, n: int = 200) -> np.ndarray:
    """n points along the segment a-b: how a polynomial segment was sampled."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(a) + s * (np.asarray(b) - np.asarray(a))


_OMEGA = [1.0, 1.3, 1.7]
#: References whose path leaves the workspace only between the points of a sampled check:
#: (reference.* values, the points such a check took, the joint the exact check names).
#: Inner radius l1 + l3 - 0.15 = 0.40; theta1 within +-3.14, so the half-plane y = 0, x < 0
#: (theta1 = pi) is outside.
_BETWEEN_SAMPLES = {
    # a face at y = 0.3999 whose x range (-0.0875 ... 0.1125) has grid levels at +-0.0125, not 0:
    # nearest grid point at radius 0.40010, the face itself at 0.3999
    "sinusoid face in the hole": (
        {"type": "sinusoid", "offset": [0.0125, 0.4999, 0.3], "amplitude": [0.1, 0.1, 0.05], "omega": _OMEGA},
        _grid([-0.0875, 0.3999, 0.25], [0.1125, 0.5999, 0.35]), "d3"),
    # behind joint 1's axis, y from -0.0875 to 0.1125: grid levels at y = +-0.0125 (theta1 = +-3.12),
    # the box crosses y = 0 (theta1 = pi)
    "sinusoid across theta1 = pi": (
        {"type": "sinusoid", "offset": [-0.55, 0.0125, 0.3], "amplitude": [0.05, 0.1, 0.05], "omega": _OMEGA},
        _grid([-0.6, -0.0875, 0.25], [-0.5, 0.1125, 0.35]), "theta1"),
    # the swing [offset, offset + A T^2 / 16] (T = 1 s): the box of the first case
    "square-acceleration face in the hole": (
        {"type": "square_acceleration", "offset": [-0.0875, 0.3999, 0.25], "amplitude": [3.2, 3.2, 1.6],
         "omega": [2 * math.pi] * 3},
        _grid([-0.0875, 0.3999, 0.25], [0.1125, 0.5999, 0.35]), "d3"),
    # a chord at y = 0.399999: its samples nearest x = 0 are at x = +-0.0015, radius 0.4000018
    "chord grazing the hole": (
        {"type": "quintic", "times": [0.0, 2.0], "waypoints": [-0.3, 0.399999, 0.3, 0.3, 0.399999, 0.3]},
        _chord([-0.3, 0.399999, 0.3], [0.3, 0.399999, 0.3]), "d3"),
    # a chord behind the axis from y = 0.3 to -0.3: its samples nearest y = 0 at theta1 = +-3.1383
    "chord across theta1 = pi": (
        {"type": "cubic", "times": [0.0, 2.0], "waypoints": [-0.45, 0.3, 0.3, -0.45, -0.3, 0.3]},
        _chord([-0.45, 0.3, 0.3], [-0.45, -0.3, 0.3]), "theta1"),
}


@pytest.mark.parametrize("name", list(_BETWEEN_SAMPLES))
def test_operational_path_leaving_the_workspace_between_samples_is_rejected(name):
    """A sinusoid's (or square-acceleration swing's) box and a polynomial's straight segment
    are checked exactly (closest approach to joint 1's axis, crossing of theta1 = pi), not on
    samples: each reference here passes a sampled check (9 x 9 x 9 grid, 200 points a segment)
    and is refused, naming the joint whose limit its path crosses."""
    cfg, samples, joint = _BETWEEN_SAMPLES[name]
    check_reachable(MODEL, samples)                      # what a sampled check saw: all reachable
    with pytest.raises(ValueError, match=rf"needs {joint} = .*outside the workspace"):
        make_reference({"space": "operational", **cfg}, 3, MODEL.q_min, MODEL.q_max, model=MODEL)


def test_operational_path_just_clear_of_the_hole_and_of_theta1_pi_is_accepted():
    """The exact check is not conservative: the boxes and segments above moved 1e-6 m clear
    of the inner radius, or to y >= 0.001 behind the axis (theta1 <= 3.13993 < 3.14), are accepted."""
    clear = [
        {"type": "sinusoid", "offset": [0.0125, 0.500001, 0.3], "amplitude": [0.1, 0.1, 0.05], "omega": _OMEGA},
        {"type": "sinusoid", "offset": [-0.55, 0.101, 0.3], "amplitude": [0.05, 0.1, 0.05], "omega": _OMEGA},
        {"type": "square_acceleration", "offset": [-0.0875, 0.400001, 0.25], "amplitude": [3.2, 3.2, 1.6],
         "omega": [2 * math.pi] * 3},
        {"type": "quintic", "times": [0.0, 2.0], "waypoints": [-0.3, 0.400001, 0.3, 0.3, 0.400001, 0.3]},
        {"type": "cubic", "times": [0.0, 2.0], "waypoints": [-0.45, 0.3, 0.3, -0.45, 0.001, 0.3]},
    ]
    for cfg in clear:
        make_reference({"space": "operational", **cfg}, 3, MODEL.q_min, MODEL.q_max, model=MODEL)


def test_square_acceleration_integrates_its_square_wave():
    """qdd = +-A (the sign of cos(omega t)); qdot and q are its integrals (central differences,
    h = 1e-6, away from the switching instants: 1e-7 on qdot, 1e-6 on qdd); q in
    [offset, offset + A T^2 / 16] (1e-12) reaching both ends; at rest at the offset at t = 0;
    periodic with T (1e-9). 400 random times over three periods."""
    offset, amplitude, omega = np.array([0.1, -0.3, -0.05]), np.array([2.0, 0.5, 0.3]), np.array([2.0, 3.0, 4.0])
    ref = make_reference({"type": "square_acceleration", "offset": offset.tolist(), "amplitude": amplitude.tolist(),
                          "omega": omega.tolist()}, 3, MODEL.q_min, MODEL.q_max)
    assert isinstance(ref, SquareAcceleration)
    period = 2 * np.pi / omega
    top = offset + amplitude * period**2 / 16
    s0 = ref.sample(0.0)
    np.testing.assert_array_equal(s0.q, offset)
    np.testing.assert_array_equal(s0.qdot, np.zeros(3))
    rng = np.random.default_rng(14)
    h = 1e-6
    qs = []
    for t in rng.uniform(0.0, 3 * period.max(), 400):
        s = ref.sample(float(t))
        qs.append(s.q)
        cos = np.cos(omega * t)
        np.testing.assert_array_equal(np.abs(s.qddot), amplitude)
        away = np.abs(np.mod(t + period / 4, period / 2) - period / 4) > 1e-4     # |t - switch| > 1e-4
        assert np.all(np.sign(s.qddot[away]) == np.sign(cos[away]))
        assert np.all(s.q >= offset - 1e-12) and np.all(s.q <= top + 1e-12)
        fd_v = (ref.sample(t + h).q - ref.sample(t - h).q) / (2 * h)
        fd_a = (ref.sample(t + h).qdot - ref.sample(t - h).qdot) / (2 * h)
        np.testing.assert_allclose(s.qdot[away], fd_v[away], rtol=0, atol=1e-7)
        np.testing.assert_allclose(s.qddot[away], fd_a[away], rtol=0, atol=1e-6)
        for k in range(3):                       # periodic per axis
            later = ref.sample(float(t + period[k]))
            np.testing.assert_allclose([later.q[k], later.qdot[k], later.qddot[k]],
                                       [s.q[k], s.qdot[k], s.qddot[k]], rtol=0, atol=1e-9)
    qs = np.array(qs)
    np.testing.assert_allclose(ref.sample(float(period[0]) / 2).q[0], top[0], rtol=0, atol=1e-12)
    assert np.all(qs.max(axis=0) > top - 1e-3) and np.all(qs.min(axis=0) < offset + 1e-3)


# --- 9: the node rejects an unreachable operational reference ----------------------------------

def test_controller_config_rejects_an_unreachable_operational_step():
    """controller: operational_pd, reference.space: operational, q_final outside the
    workspace: ValueError (what makes the node refuse the parameter live); a reachable one
    is accepted."""
    import rpp_control.controller_node as node

    values = {s.name: s.default for s in node.parameter_specs()}
    values.update({"controller": "operational_pd", "reference.type": "step", "reference.space": "operational"})
    model = node.controller_model(values)
    reachable = MODEL.ee_position(np.array([0.3, -0.1, 0.1])).tolist()
    config = node.controller_config({**values, "reference.q_final": reachable}, model)
    assert config.law.name == "operational_pd" and config.reference.space == "operational"
    for bad in ([0.3, 0.0, 0.3], [0.6, 0.0, 0.5], [0.8, 0.0, 0.3]):
        with pytest.raises(ValueError, match="outside the workspace"):
            node.controller_config({**values, "reference.q_final": bad}, model)
    with pytest.raises(ValueError, match="on joint 1's axis"):
        node.controller_config({**values, "reference.q_final": [0.0, 0.0, 0.3]}, model)
