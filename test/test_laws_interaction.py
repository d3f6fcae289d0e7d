"""Unit tests of the interaction laws (report 5.5-5.9: compliance, impedance, force control
with an inner position loop, parallel force/position) and of the admittance outer loop's
core (5.7, :mod:`rpp_control.admittance`).

Three kinds of check:

* algebra at seeded random states within the joint limits (25 each): each law's torque
  equals its equation as the report writes it, built here from the model's primitives
  (B, C, g, FK, J_A, Jdot_A) with explicit matrices and J_A^-1, not through the law's
  ``task_space_torque``; and the plant with contact under that torque
  (``model.forward_dynamics`` with tau_ext = -J_A^T h_e) obeys the law's closed-loop equation;
* rest points against a spring wall (``rpp_sim.simulator.Simulation``, a wall normal to x
  at 0.6, dt = 1 ms, from q = 0) against the analytic formulas of
  shared/reference/control-laws.md, recomputed here from the gains (and checked to
  reproduce the report's printed numbers);
* the force laws' state (seeding, time steps, anti-windup) and the admittance integrator
  (closed-form step response, steady state, validation).

No DDS. The wall runs are pure Python, ~0.1-0.15 s of wall-clock per simulated second;
the whole file takes ~15 s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rpp_control.admittance import (AdmittanceGains, AdmittanceState, admittance_acceleration, admittance_step,
                                    compliant_frame)
from rpp_control.laws import LAWS, ForceLoopState, RobotState
from rpp_control.trajectory import CartesianReference
from rpp_sim.model import RppModel
from rpp_sim.simulator import SimConfig, Simulation, Wall

MODEL = RppModel()
Q_MIN, Q_MAX = np.array([-3.14, -0.4, -0.15]), np.array([3.14, 0.0, 0.15])
N_STATES = 25
TOL = 1e-10
ZERO = np.zeros(3)
X_WALL = 0.6
#: The report's x_d of experiments 13-15, 19-20: FK(0.1, -0.1, 0.1) = (0.64675, 0.06489, 0.36).
X_D = MODEL.ee_position(np.array([0.1, -0.1, 0.1])).copy()
DT = 1e-3


def _gains(law, overrides=None, **options):
    """Gains as the node builds them: law.prepare(model, {g.name: g.default}, options)."""
    opts = {o.name: o.default for o in law.options}
    opts.update(options)
    values = {g.name: g.default for g in law.gains}
    values.update(overrides or {})
    return law.prepare(MODEL, values, opts), opts


def _states(seed: int, n: int = N_STATES):
    """(q, qdot, h_e, rng): q uniform within the joint limits, qdot ~ N(0, 1), h_e ~ N(0, 5 N)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.uniform(Q_MIN, Q_MAX), rng.normal(size=3), rng.normal(scale=5.0, size=3), rng


def _random_ref(rng, q) -> CartesianReference:
    return CartesianReference(MODEL.ee_position(q) + rng.normal(scale=0.05, size=3), rng.normal(size=3),
                              rng.normal(size=3))


def _mass_gains(rng) -> dict[str, np.ndarray]:
    return {"md": rng.uniform(0.05, 2.0, 3), "kp": rng.uniform(50.0, 1000.0, 3), "kd": rng.uniform(5.0, 200.0, 3)}


def _force_gains(rng) -> dict[str, np.ndarray]:
    return {**_mass_gains(rng), "f_d": rng.normal(scale=2.0, size=3), "kf": rng.uniform(0.0, 0.05, 3),
            "ki": rng.uniform(0.0, 0.5, 3), "integral_limit": rng.uniform(0.05, 0.3, 3)}


def _primitives(q, qdot):
    """B, n = C qdot + g, J_A, Jdot_A qdot, x, xdot from the model's separate primitives."""
    jac = MODEL.analytical_jacobian(q)
    n = MODEL.coriolis(q, qdot) @ qdot + MODEL.gravity(q)
    return (MODEL.inertia(q), n, jac, MODEL.analytical_jacobian_dot(q, qdot) @ qdot, MODEL.ee_position(q).copy(),
            jac @ qdot)


def _plant_xdd(q, qdot, tau, h_e):
    """The end-effector acceleration of the plant in contact: B qdd + C qd + g = tau - J_A^T h_e."""
    jac = MODEL.analytical_jacobian(q)
    qdd = MODEL.forward_dynamics(q, qdot, tau, tau_ext=-jac.T @ h_e, with_friction=False)
    return jac @ qdd + MODEL.analytical_jacobian_dot(q, qdot) @ qdot


def _random_force_state(rng, law, state, gains, options):
    """A law state at time state.t - 1 ms with a random integral inside the anti-windup clamp."""
    seeded = law.initial_state(MODEL, state, gains, options)
    bound = np.where(gains["ki"] > 0, gains["integral_limit"] / np.maximum(gains["ki"], 1e-300), 10.0)
    integral = rng.uniform(-1.0, 1.0, 3) * np.minimum(bound, 10.0) * 0.9
    return ForceLoopState(state.t - DT, seeded.x_r, integral, seeded.x_F)


# --- 1. torques = the report's equations --------------------------------------------------------

def test_compliance_torque_is_gravity_plus_ja_transpose_pd():
    """tau = g(q) + J_A^T (K_P x_tilde - K_D J_A qdot) (report 5.5), blind to h_e (needs_wrench
    False, and a random h_e in the state changes nothing); error x_d - x, xdot_d - xdot. 1e-10."""
    law = LAWS["compliance"]
    assert law.space == "operational" and not law.needs_wrench
    for q, qdot, h_e, rng in _states(101):
        kp, kd = rng.uniform(10.0, 500.0, 3), rng.uniform(1.0, 50.0, 3)
        gains, options = _gains(law, {"kp": kp, "kd": kd})
        ref = _random_ref(rng, q)
        out = law.compute(MODEL, RobotState(0.0, q, qdot, h_e), ref, gains, options, None)
        _, _, jac, _, x, xdot = _primitives(q, qdot)
        expected = MODEL.gravity(q) + jac.T @ (np.diag(kp) @ (ref.x - x) - np.diag(kd) @ jac @ qdot)
        np.testing.assert_allclose(out.tau, expected, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.error, ref.x - x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error_dot, ref.xdot - xdot, rtol=0, atol=1e-12)
        blind = law.compute(MODEL, RobotState(0.0, q, qdot), ref, gains, options, None)
        np.testing.assert_array_equal(blind.tau, out.tau)


def test_impedance_torque_is_the_reports_u():
    """u = B y + n + J_A^T h_e, y = J_A^-1 M_d^-1 (M_d xdd_d + K_D xdot~ + K_P x~ - M_d Jdot_A qdot - h_e)
    (report 5.6), with M_d, K_P, K_D diagonal matrices and J_A^-1 explicit. 25 states, random
    gains and h_e; 1e-10."""
    law = LAWS["impedance"]
    assert law.space == "operational" and law.needs_wrench
    for q, qdot, h_e, rng in _states(102):
        g = _mass_gains(rng)
        gains, options = _gains(law, g)
        ref = _random_ref(rng, q)
        out = law.compute(MODEL, RobotState(0.0, q, qdot, h_e), ref, gains, options, None)
        b, n, jac, jdqd, x, xdot = _primitives(q, qdot)
        md, kp, kd = np.diag(g["md"]), np.diag(g["kp"]), np.diag(g["kd"])
        y = np.linalg.inv(jac) @ np.linalg.inv(md) @ (md @ ref.xddot + kd @ (ref.xdot - xdot) + kp @ (ref.x - x)
                                                      - md @ jdqd - h_e)
        np.testing.assert_allclose(out.tau, b @ y + n + jac.T @ h_e, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.error, ref.x - x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error_dot, ref.xdot - xdot, rtol=0, atol=1e-12)


def test_force_torque_is_the_reports_inner_loop_on_x_f():
    """u = B y + n + J_A^T h_e, y = J_A^-1 M_d^-1 (-K_D xdot + K_P (x_F - x) - M_d Jdot_A qdot),
    x_F = x_r + K_F (f_d - h_e) + K_I integral (the integral of the law's state: the torque
    uses it before this state's update) (report 5.8). The reference x_d plays no part.
    Error x_F - x, -xdot; the new state carries x_F. 25 states; 1e-10."""
    law = LAWS["force"]
    assert law.space == "operational" and law.needs_wrench
    for q, qdot, h_e, rng in _states(103):
        g = _force_gains(rng)
        gains, options = _gains(law, g)
        state = RobotState(1.0, q, qdot, h_e)
        internal = _random_force_state(rng, law, state, gains, options)
        out = law.compute(MODEL, state, _random_ref(rng, q), gains, options, internal)
        b, n, jac, jdqd, x, xdot = _primitives(q, qdot)
        np.testing.assert_array_equal(internal.x_r, x)            # seeded at this q
        x_f = x + g["kf"] * (g["f_d"] - h_e) + g["ki"] * internal.integral
        md, kp, kd = np.diag(g["md"]), np.diag(g["kp"]), np.diag(g["kd"])
        y = np.linalg.inv(jac) @ np.linalg.inv(md) @ (-kd @ xdot + kp @ (x_f - x) - md @ jdqd)
        np.testing.assert_allclose(out.tau, b @ y + n + jac.T @ h_e, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.internal.x_F, x_f, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error, x_f - x, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(out.error_dot, -xdot)


def test_parallel_torque_is_the_reports_inner_loop_on_x_f_plus_x_tilde():
    """u = B y + n + J_A^T h_e, y = J_A^-1 M_d^-1 (M_d xdd_d + K_D (xdot_d - xdot) + K_P (x_F + x_d - x)
    - M_d Jdot_A qdot), x_F = K_F (f_d - h_e) + K_I integral (report 5.9, with the moving-x_d
    terms). Error x_d - x, xdot_d - xdot. 25 states; 1e-10."""
    law = LAWS["parallel"]
    assert law.space == "operational" and law.needs_wrench
    for q, qdot, h_e, rng in _states(104):
        g = _force_gains(rng)
        gains, options = _gains(law, g)
        state = RobotState(1.0, q, qdot, h_e)
        internal = _random_force_state(rng, law, state, gains, options)
        assert internal.x_r is None
        ref = _random_ref(rng, q)
        out = law.compute(MODEL, state, ref, gains, options, internal)
        b, n, jac, jdqd, x, xdot = _primitives(q, qdot)
        x_f = g["kf"] * (g["f_d"] - h_e) + g["ki"] * internal.integral
        md, kp, kd = np.diag(g["md"]), np.diag(g["kp"]), np.diag(g["kd"])
        y = np.linalg.inv(jac) @ np.linalg.inv(md) @ (md @ ref.xddot + kd @ (ref.xdot - xdot)
                                                      + kp @ (x_f + ref.x - x) - md @ jdqd)
        np.testing.assert_allclose(out.tau, b @ y + n + jac.T @ h_e, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.internal.x_F, x_f, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error, ref.x - x, rtol=0, atol=1e-14)
        np.testing.assert_allclose(out.error_dot, ref.xdot - xdot, rtol=0, atol=1e-12)


# --- 2. closed-loop algebra with contact ---------------------------------------------------------

def test_impedance_closed_loop_is_the_target_impedance_with_contact():
    """The plant in contact under the impedance torque: M_d xdd~ + K_D xd~ + K_P x~ = h_e per
    axis (x~ = x_d - x). 25 states, random gains and h_e; 1e-9 N (terms up to ~1e2 N)."""
    law = LAWS["impedance"]
    for q, qdot, h_e, rng in _states(201):
        g = _mass_gains(rng)
        gains, options = _gains(law, g)
        ref = _random_ref(rng, q)
        out = law.compute(MODEL, RobotState(0.0, q, qdot, h_e), ref, gains, options, None)
        xdd = _plant_xdd(q, qdot, out.tau, h_e)
        x, xdot = MODEL.ee_position(q), MODEL.analytical_jacobian(q) @ qdot
        lhs = g["md"] * (ref.xddot - xdd) + g["kd"] * (ref.xdot - xdot) + g["kp"] * (ref.x - x)
        np.testing.assert_allclose(lhs, h_e, rtol=0, atol=1e-9)


def test_force_closed_loop_tracks_x_f_with_contact():
    """Force law: M_d xdd + K_D xd = K_P (x_F - x), x_F the one the law's new state carries.
    25 states; 1e-9."""
    law = LAWS["force"]
    for q, qdot, h_e, rng in _states(202):
        g = _force_gains(rng)
        gains, options = _gains(law, g)
        state = RobotState(1.0, q, qdot, h_e)
        out = law.compute(MODEL, state, _random_ref(rng, q), gains, options,
                          _random_force_state(rng, law, state, gains, options))
        xdd = _plant_xdd(q, qdot, out.tau, h_e)
        x, xdot = MODEL.ee_position(q), MODEL.analytical_jacobian(q) @ qdot
        np.testing.assert_allclose(g["md"] * xdd + g["kd"] * xdot, g["kp"] * (out.internal.x_F - x),
                                   rtol=0, atol=1e-9)


def test_parallel_closed_loop_with_contact():
    """Parallel law: M_d xdd~ + K_D xd~ + K_P x~ = -K_P x_F per axis (x~ = x_d - x), so that
    x = x_d + x_F at rest. 25 states; 1e-9."""
    law = LAWS["parallel"]
    for q, qdot, h_e, rng in _states(203):
        g = _force_gains(rng)
        gains, options = _gains(law, g)
        state = RobotState(1.0, q, qdot, h_e)
        ref = _random_ref(rng, q)
        out = law.compute(MODEL, state, ref, gains, options, _random_force_state(rng, law, state, gains, options))
        xdd = _plant_xdd(q, qdot, out.tau, h_e)
        x, xdot = MODEL.ee_position(q), MODEL.analytical_jacobian(q) @ qdot
        lhs = g["md"] * (ref.xddot - xdd) + g["kd"] * (ref.xdot - xdot) + g["kp"] * (ref.x - x)
        np.testing.assert_allclose(lhs, -g["kp"] * out.internal.x_F, rtol=0, atol=1e-9)


# --- 3. rest points against a spring wall (control-laws.md) --------------------------------------

def _wall(stiffness: float) -> Wall:
    """The report's environment: the plane normal to frame-0 x at 0.6, the end effector pushing
    towards +x, stiffness K, no damping."""
    return Wall(enabled=True, axis="x", position=X_WALL, side="above", stiffness=stiffness)


def _run(name, stiffness, overrides, duration, x_d=X_D, dt=DT, wall=True, q0=(0.0, 0.0, 0.0)):
    """Closed loop from q0 (default 0) at rest: the law at every state RobotState(t, q, qdot, h_e) of the
    simulator, a constant x_d. Returns (t, x, f_x, internals) per state, the last at ``duration``."""
    law = LAWS[name]
    gains, options = _gains(law, overrides)
    sim = Simulation(MODEL, SimConfig(dt=dt, q0=q0, wall=_wall(stiffness) if wall else Wall()))
    ref = CartesianReference(np.asarray(x_d, dtype=float), ZERO, ZERO)
    internal = None
    ts, xs, fs, internals = [], [], [], []
    steps = int(round(duration / dt))
    for k in range(steps + 1):
        state = RobotState(sim.t, sim.q.copy(), sim.qdot.copy(), sim.contact_wrench())
        if k == 0:
            internal = law.initial_state(MODEL, state, gains, options)
        out = law.compute(MODEL, state, ref, gains, options, internal)
        internal = out.internal
        ts.append(sim.t)
        xs.append(MODEL.ee_position(sim.q).copy())
        fs.append(state.h_e[0])
        internals.append(internal)
        if k < steps:
            sim.step(out.tau)
    return np.array(ts), np.array(xs), np.array(fs), internals


def _settling_time(t, values, target, tol) -> float:
    """The first time from which |value - target| <= tol holds to the end."""
    outside = np.nonzero(np.abs(values - target) > tol)[0]
    return 0.0 if outside.size == 0 else float(t[min(outside[-1] + 1, len(t) - 1)])


def _assert_rest(t, xs, fs, x_normal, free, stiffness, force_tol=None, label=""):
    """x along the normal within 1e-4 m of the formula, the free axes (y, z) within 1e-4 m of
    ``free``, the force K (x - x_w) (or within ``force_tol`` of the formula's), at rest (the
    last 0.2 s move < 1e-5 m)."""
    x_end = xs[-1]
    assert abs(x_end[0] - x_normal) < 1e-4, f"{label}: x = {x_end[0]:.6f}, predicted {x_normal:.6f}"
    np.testing.assert_allclose(x_end[1:], free, rtol=0, atol=1e-4, err_msg=label)
    f_pred = stiffness * (x_normal - X_WALL)
    assert abs(fs[-1] - f_pred) < (force_tol if force_tol is not None else stiffness * 1e-4 + 1e-9), \
        f"{label}: f = {fs[-1]:.6f} N, predicted {f_pred:.6f} N"
    assert np.abs(xs[-200:] - x_end).max() < 1e-5, f"{label}: not at rest"
    return _settling_time(t, xs[:, 0], x_normal, 1e-4)


@pytest.mark.parametrize("stiffness, report_x, report_f", [(5.0, 0.642502, 0.2125), (200.0, 0.609351, 1.870)])
def test_compliance_rest_point_against_the_wall(stiffness, report_x, report_f):
    """Experiments 13/14 (files' gains kp (50, 80, 100), kd (2, 10, 30)): at rest K_P x~ = h_e,
    x = (K_P x_d + K x_w) / (K_P + K) along x, free axes at x_d. 4 s (settles within 1e-4 m
    in ~1.8 s, the z axis last: K_D = 30 on link 2's mass)."""
    gains, _ = _gains(LAWS["compliance"])
    kp = gains["kp"][0]
    x_pred = (kp * X_D[0] + stiffness * X_WALL) / (kp + stiffness)
    assert abs(x_pred - report_x) < 5e-7 and abs(stiffness * (x_pred - X_WALL) - report_f) < 5e-4   # the report's
    t, xs, fs, _ = _run("compliance", stiffness, {}, 4.0)
    _assert_rest(t, xs, fs, x_pred, X_D[1:], stiffness, label=f"compliance K={stiffness}")


@pytest.mark.parametrize("stiffness, report_x, report_f", [(5.0, 0.645986, 0.2299), (200.0, 0.628052, 5.610)])
def test_impedance_rest_point_against_the_wall(stiffness, report_x, report_f):
    """Experiment 15 (md (1, 0.1, 1), kp (300, 1000, 300), kd (30, 30, 14)): the same balance as
    compliance with K_P = 300 along x. 4 s (settles within 1e-4 m in ~0.9 s)."""
    gains, _ = _gains(LAWS["impedance"])
    kp = gains["kp"][0]
    x_pred = (kp * X_D[0] + stiffness * X_WALL) / (kp + stiffness)
    assert abs(x_pred - report_x) < 5e-7 and abs(stiffness * (x_pred - X_WALL) - report_f) < 5e-4
    t, xs, fs, _ = _run("impedance", stiffness, {}, 4.0)
    _assert_rest(t, xs, fs, x_pred, X_D[1:], stiffness, label=f"impedance K={stiffness}")


#: Experiments 17/18 at dt = 1 ms: the report's inner loop along x (M_d = 0.1, K_D = 200) has
#: h K_D / M_d = 2, the stability limit of the sampled velocity loop (v -> (1 - h K_D / M_d) v),
#: see test_report_force_gains_need_a_finer_step; these runs use K_D = 100 along x (the
#: report's own y-axis gains). The rest point does not depend on M_d, K_P, K_D.
FORCE_KD_1MS = [100.0, 100.0, 50.0]
X0 = MODEL.ee_position(np.zeros(3)).copy()          # (0.55, 0, 0.46): x_r of the force law


def _force_p_prediction(stiffness=2.0, f_d=0.07, kf=10.0) -> float:
    return (X0[0] + kf * f_d + kf * stiffness * X_WALL) / (1.0 + kf * stiffness)


def test_force_p_rest_point_leaves_a_force_error():
    """Experiment 17: x_r = FK(0) = 0.55, K = 2, f_d = 0.07 N, K_F = 10 along x: at rest
    x = (x_r + K_F f_d + K_F K x_w) / (1 + K_F K) = 0.630952, f = 0.06190 N < f_d; the free
    axes hold x_r (y = 0, z = 0.46). 4 s (settles within 1e-4 m in ~0.04 s)."""
    x_pred = _force_p_prediction()
    assert abs(x_pred - 0.630952) < 5e-7 and abs(2.0 * (x_pred - X_WALL) - 0.06190) < 5e-6
    t, xs, fs, internals = _run("force", 2.0, {"kd": FORCE_KD_1MS, "f_d": [0.07, 0, 0], "kf": [10, 0, 0]}, 4.0)
    np.testing.assert_array_equal(internals[0].x_r, X0)
    _assert_rest(t, xs, fs, x_pred, X0[1:], 2.0, label="force P")
    np.testing.assert_allclose(internals[-1].x_F, xs[-1], rtol=0, atol=1e-6)     # x -> x_F at rest
    assert 0.07 - fs[-1] > 0.008                                                   # the P law's force error


def test_force_pi_rest_point_reaches_the_force():
    """Experiment 18 (K_I = 15 along x): f_e = f_d = 0.07 N within 1 %, x = x_w + f_d / K = 0.635,
    free axes at x_r. 4 s (force within 1 % after ~1.6 s, x within 1e-4 m after ~2.5 s)."""
    x_pred = X_WALL + 0.07 / 2.0
    assert abs(x_pred - 0.635) < 1e-12
    t, xs, fs, _ = _run("force", 2.0, {"kd": FORCE_KD_1MS, "f_d": [0.07, 0, 0], "kf": [10, 0, 0],
                                       "ki": [15, 0, 0]}, 4.0)
    _assert_rest(t, xs, fs, x_pred, X0[1:], 2.0, force_tol=0.01 * 0.07, label="force PI")
    assert _settling_time(t, fs, 0.07, 0.01 * 0.07) < 2.0


def test_report_force_gains_need_a_finer_step():
    """The report's exact experiment-17 gains (kd = 200 along x, M_d = 0.1): at dt = 1 ms the
    discrete inner loop's velocity factor 1 - dt K_D / M_d is -1 and the contact spring tips it
    over (eigenvalue -1.09): a period-2 oscillation that grows until the simulator stops it as
    diverged (|qdot| of d3 beyond its bound). At dt = 0.5 ms (factor 0) the same gains settle on
    the formula's rest point (within 1e-4 m after ~0.09 s). Both 1 s."""
    from rpp_sim.simulator import DivergenceError

    over = {"f_d": [0.07, 0, 0], "kf": [10, 0, 0]}
    with pytest.raises(DivergenceError, match="d3"):
        _run("force", 2.0, over, 1.0)
    t, xs, fs, _ = _run("force", 2.0, over, 1.0, dt=5e-4)
    _assert_rest(t, xs, fs, _force_p_prediction(), X0[1:], 2.0, label="force P, report gains, dt 0.5 ms")


def test_parallel_p_rest_point_trades_force_and_position():
    """Experiment 19 (K = 5, f_d = 0.1 N, K_F = 4 along x, x_d = FK(0.1, -0.1, 0.1)): at rest
    x = x_d + x_F, x = (x_d + K_F f_d + K_F K x_w) / (1 + K_F K) = 0.621274, f = 0.1064 N; y, z
    at x_d. 4 s (x within 1e-4 m after ~0.15 s, y after ~0.9 s)."""
    x_pred = (X_D[0] + 4.0 * 0.1 + 4.0 * 5.0 * X_WALL) / (1.0 + 4.0 * 5.0)
    assert abs(x_pred - 0.621274) < 5e-7 and abs(5.0 * (x_pred - X_WALL) - 0.1064) < 5e-5
    t, xs, fs, internals = _run("parallel", 5.0, {"f_d": [0.1, 0, 0], "kf": [4, 0, 0]}, 4.0)
    _assert_rest(t, xs, fs, x_pred, X_D[1:], 5.0, label="parallel P")
    np.testing.assert_allclose(xs[-1], X_D + internals[-1].x_F, rtol=0, atol=1e-6)   # x = x_d + x_F


def test_parallel_pi_rest_point_force_wins_along_the_normal():
    """Experiment 20 (K_I = 2 along x): f_e = f_d = 0.1 N within 1 %, x = x_w + f_d / K = 0.62,
    y = 0.06489, z = 0.36 (x_d). The slow mode is K_I K / (1 + K_F K) = 0.48 /s: x within
    1e-4 m only after ~6.1 s (force within 1 % after ~4.7 s), so 8 s, longer than the report's run."""
    x_pred = X_WALL + 0.1 / 5.0
    assert abs(x_pred - 0.62) < 1e-12 and abs(X_D[1] - 0.06489) < 5e-6 and abs(X_D[2] - 0.36) < 1e-12
    t, xs, fs, _ = _run("parallel", 5.0, {"f_d": [0.1, 0, 0], "kf": [4, 0, 0], "ki": [2, 0, 0]}, 8.0)
    settle = _assert_rest(t, xs, fs, x_pred, X_D[1:], 5.0, force_tol=0.01 * 0.1, label="parallel PI")
    assert 4.0 < settle < 7.5
    assert _settling_time(t, fs, 0.1, 0.001) < 6.0


def test_admittance_outer_loop_with_the_impedance_inner_loop():
    """Experiment 16 (outer M_t = K_Pt = 1, K_Dt = (2, 1, 2); inner impedance md (0.1, 1, 1),
    kp (1000, 400, 100), kd (30, 20, 14)), a step to x_d = FK(0, -0.1, 0.1) = (0.65, 0, 0.36):
    with 1/K_eff = 1/K_Pt + 1/K_P, x = (K_eff x_d + K x_w) / (K_eff + K) = 0.608326, f = 0.04163 N
    (K = 5). The outer mode decays as exp(-K_Dt / (2 M_t) t) = exp(-t): x within 1e-4 m after
    ~6.1 s, so 9 s. The updates as the admittance node makes them: step to t, then the frame."""
    x_d = MODEL.ee_position(np.array([0.0, -0.1, 0.1])).copy()
    law = LAWS["impedance"]
    gains, options = _gains(law, {"md": [0.1, 1, 1], "kp": [1000, 400, 100], "kd": [30, 20, 14]})
    outer = AdmittanceGains()
    k_eff = 1.0 / (1.0 / outer.k_pt[0] + 1.0 / gains["kp"][0])
    x_pred = (k_eff * x_d[0] + 5.0 * X_WALL) / (k_eff + 5.0)
    assert abs(x_pred - 0.608326) < 5e-7 and abs(5.0 * (x_pred - X_WALL) - 0.04163) < 5e-6
    sim = Simulation(MODEL, SimConfig(wall=_wall(5.0)))
    nominal = CartesianReference(x_d, ZERO, ZERO)
    admittance = AdmittanceState.at_rest(0.0)
    ts, xs, fs = [], [], []
    for k in range(9001):
        state = RobotState(sim.t, sim.q.copy(), sim.qdot.copy(), sim.contact_wrench())
        admittance = admittance_step(outer, admittance, state.t, state.h_e)
        out = law.compute(MODEL, state, compliant_frame(nominal, admittance, outer, state.h_e), gains, options, None)
        ts.append(sim.t)
        xs.append(MODEL.ee_position(sim.q).copy())
        fs.append(state.h_e[0])
        if k < 9000:
            sim.step(out.tau)
    _assert_rest(np.array(ts), np.array(xs), np.array(fs), x_pred, x_d[1:], 5.0, label="admittance K=5")
    np.testing.assert_allclose(admittance.z[0], fs[-1] / outer.k_pt[0], rtol=1e-3)   # z = h_e / K_Pt


# --- 4. the force laws' state --------------------------------------------------------------------

def test_anti_windup_bounds_the_integral_and_x_f_without_contact():
    """No wall (start q = (0.3, -0.2, 0), inside the workspace by more than the excursion), so
    f_e = 0 and f_d - f_e never vanishes: the PI force law's integral grows
    until |K_I integral| = integral_limit and stays there, on every axis (the limit is reached
    after ~limit / (K_I |f_d|) = 0.02-0.05 s); x_F stays within x_r + K_F f_d +- integral_limit
    at every state (1e-12), ends on its edge, and the end effector follows it (1e-4 m). 2 s."""
    f_d, kf, ki, limit = [0.1, -0.1, 0.1], [0.1, 0.1, 0.1], [15.0, 10.0, 20.0], [0.03, 0.03, 0.02]
    over = {"kd": FORCE_KD_1MS, "f_d": f_d, "kf": kf, "ki": ki, "integral_limit": limit}
    t, xs, fs, internals = _run("force", 0.0, over, 2.0, wall=False, q0=(0.3, -0.2, 0.0))
    assert not fs.any()
    x_r = internals[0].x_r
    centre = x_r + np.multiply(kf, f_d)
    for s in internals:
        assert np.all(np.abs(np.multiply(ki, s.integral)) <= np.array(limit) + 1e-15)
        assert np.all(np.abs(s.x_F - centre) <= np.array(limit) + 1e-12)
    edge = centre + np.sign(f_d) * np.array(limit)
    np.testing.assert_allclose(internals[-1].x_F, edge, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.multiply(ki, internals[-1].integral), np.sign(f_d) * np.array(limit),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(xs[-1], edge, rtol=0, atol=1e-4)


def test_integral_clamp_follows_the_current_gains_and_p_axes_hold():
    """The clamp acts with the gains of the state being computed: a K_I raised 100-fold never
    releases more than integral_limit of x_F; an axis with K_I = 0 does not integrate (its
    integral holds, here 0, so a K_I switched on later starts from nothing)."""
    law = LAWS["force"]
    q = np.array([0.2, -0.2, 0.05])
    gains, options = _gains(law, {"f_d": [1.0, 1.0, 1.0], "ki": [10.0, 0.0, 10.0], "integral_limit": [0.1] * 3})
    state = RobotState(0.0, q, ZERO)
    internal = law.initial_state(MODEL, state, gains, options)
    for k in range(1, 101):                     # 0.1 s of a 1 N error: K_I integral reaches 0.1 m at 0.01 s
        internal = law.compute(MODEL, RobotState(k * DT, q, ZERO), None, gains, options, internal).internal
    np.testing.assert_allclose(internal.integral, [0.01, 0.0, 0.01], rtol=0, atol=1e-15)
    raised, _ = _gains(law, {"f_d": [1.0, 1.0, 1.0], "ki": [1000.0, 0.0, 10.0], "integral_limit": [0.1] * 3})
    out = law.compute(MODEL, RobotState(0.101, q, ZERO), None, raised, options, internal)
    x = MODEL.ee_position(q)
    np.testing.assert_allclose(out.internal.x_F - x, [0.1, 0.0, 0.1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["force", "parallel"])
def test_initial_state_is_bumpless_and_time_going_backwards_integrates_nothing(name):
    """initial_state: t = state.t, x_r = FK(q) (force; None for parallel), zero integral,
    x_F = x_r + K_F (f_d - h_e) (parallel: K_F (f_d - h_e)). The first compute at the same t
    integrates nothing (dt = 0); one 2 ms later adds exactly 2 ms (f_d - h_e) (K_I > 0 axes);
    a state earlier than the last (a simulator reset) integrates nothing and restarts the
    clock there. Force law at rest with f_d = h_e: x_F = x and tau = g(q) + J_A^T h_e (holds
    the arm where it is switched in). 25 states."""
    law = LAWS[name]
    for q, _, h_e, rng in _states(401):
        g = _force_gains(rng)
        g["ki"][0] = 0.0                             # one P axis
        gains, options = _gains(law, g)
        t0 = float(rng.uniform(0.0, 10.0))
        state = RobotState(t0, q, ZERO, h_e)
        seeded = law.initial_state(MODEL, state, gains, options)
        x = MODEL.ee_position(q)
        assert seeded.t == t0
        np.testing.assert_array_equal(seeded.integral, ZERO)
        if name == "force":
            np.testing.assert_array_equal(seeded.x_r, x)
            np.testing.assert_allclose(seeded.x_F, x + g["kf"] * (g["f_d"] - h_e), rtol=0, atol=1e-15)
        else:
            assert seeded.x_r is None
            np.testing.assert_allclose(seeded.x_F, g["kf"] * (g["f_d"] - h_e), rtol=0, atol=1e-15)
        names, values = law.published_state(MODEL, options, seeded)
        assert names == ("x_F.x", "x_F.y", "x_F.z")
        np.testing.assert_array_equal(values, seeded.x_F)
        ref = _random_ref(rng, q)
        first = law.compute(MODEL, state, ref, gains, options, seeded).internal
        np.testing.assert_array_equal(first.integral, ZERO)
        later = law.compute(MODEL, RobotState(t0 + 2e-3, q, ZERO, h_e), ref, gains, options, first).internal
        expected = np.where(g["ki"] > 0, 2e-3 * (g["f_d"] - h_e), 0.0)
        expected = np.clip(expected, -g["integral_limit"] / np.maximum(g["ki"], 1e-300),
                           g["integral_limit"] / np.maximum(g["ki"], 1e-300))
        np.testing.assert_allclose(later.integral, expected, rtol=1e-9, atol=1e-15)
        back = law.compute(MODEL, RobotState(t0 - 1.0, q, ZERO, h_e), ref, gains, options, later).internal
        np.testing.assert_array_equal(back.integral, later.integral)
        assert back.t == t0 - 1.0
        if name == "force":
            hold, hold_opts = _gains(law, {**g, "f_d": h_e})
            out = law.compute(MODEL, state, ref, hold, hold_opts, law.initial_state(MODEL, state, hold, hold_opts))
            np.testing.assert_allclose(out.internal.x_F, x, rtol=0, atol=1e-15)
            jac = MODEL.analytical_jacobian(q)
            np.testing.assert_allclose(out.tau, MODEL.gravity(q) + jac.T @ h_e, rtol=0, atol=TOL)
    assert LAWS["force"].reseed_on == () and LAWS["parallel"].reseed_on == ()


# --- 5. damping by ratio ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["impedance", "force", "parallel"])
def test_damping_ratio_sets_kd_and_the_default_zeta_reproduces_the_default_kd(name):
    """``damping: ratio``: kd = 2 zeta sqrt(md kp) per axis (random zeta, md, kp; the kd given is
    ignored), and the torque is that of ``damping: gains`` with that kd (1e-10). The default
    zeta reproduces the default kd (1e-12 relative) under both options."""
    law = LAWS[name]
    rng = np.random.default_rng(501)
    for _ in range(N_STATES):
        g = {"md": rng.uniform(0.05, 2.0, 3), "kp": rng.uniform(50, 1000, 3), "zeta": rng.uniform(0.2, 3.0, 3),
             "kd": rng.uniform(1.0, 5.0, 3)}
        ratio, opts_r = _gains(law, g, damping="ratio")
        kd = 2.0 * g["zeta"] * np.sqrt(g["md"] * g["kp"])
        np.testing.assert_allclose(ratio["kd"], kd, rtol=1e-14, atol=0)
        raw, opts_g = _gains(law, {**g, "kd": kd}, damping="gains")
        np.testing.assert_array_equal(raw["kd"], kd)
        q = rng.uniform(Q_MIN, Q_MAX)
        state = RobotState(0.0, q, rng.normal(size=3), rng.normal(size=3))
        ref = _random_ref(rng, q)
        internal = law.initial_state(MODEL, state, ratio, opts_r)
        np.testing.assert_allclose(law.compute(MODEL, state, ref, ratio, opts_r, internal).tau,
                                   law.compute(MODEL, state, ref, raw, opts_g, internal).tau, rtol=0, atol=TOL)
    spec = {s.name: np.array(s.default) for s in law.gains}
    np.testing.assert_allclose(2.0 * spec["zeta"] * np.sqrt(spec["md"] * spec["kp"]), spec["kd"], rtol=1e-12, atol=0)
    by_ratio, _ = _gains(law, damping="ratio")
    by_gains, _ = _gains(law, damping="gains")
    np.testing.assert_allclose(by_ratio["kd"], spec["kd"], rtol=1e-12, atol=0)
    np.testing.assert_array_equal(by_gains["kd"], spec["kd"])


@pytest.mark.parametrize("name", ["impedance", "force", "parallel"])
def test_apparent_mass_must_be_positive(name):
    law = LAWS[name]
    with pytest.raises(ValueError, match=rf"{name}\.md must be > 0"):
        _gains(law, {"md": [0.1, 0.0, 1.0]})
    with pytest.raises(ValueError, match=rf"{name}\.kp must have 3 values"):
        _gains(law, {"kp": [1.0, 2.0]})


def test_interaction_law_specs():
    """Names, spaces, the report's default gains, negative force set-points allowed."""
    expected = {"compliance": {"kp": (50, 80, 100), "kd": (2, 10, 30)},
                "impedance": {"md": (1, 0.1, 1), "kp": (300, 1000, 300), "kd": (30, 30, 14)},
                "force": {"md": (0.1, 0.1, 1), "kp": (800, 800, 500), "kd": (200, 100, 50)},
                "parallel": {"md": (0.1, 1, 1), "kp": (200, 800, 500), "kd": (80, 120, 50)}}
    for name, defaults in expected.items():
        law = LAWS[name]
        assert law.name == name and law.space == "operational"
        specs = {g.name: g for g in law.gains}
        for gain, value in defaults.items():
            assert specs[gain].default == tuple(float(v) for v in value) and specs[gain].per == "axis"
        if name in ("force", "parallel"):
            assert specs["f_d"].minimum <= -1e6 and specs["f_d"].default == (0.0, 0.0, 0.0)
            for gain, value in (("kf", 0.0), ("ki", 0.0), ("integral_limit", 0.25)):
                assert specs[gain].default == (value,) * 3 and specs[gain].minimum == 0.0
        if name != "compliance":
            assert {o.name: o.choices for o in law.options}["damping"] == ("gains", "ratio")
    for name in ("compliance", "impedance"):
        assert LAWS[name].published_state(MODEL, {}, None) is None


# --- 6. the admittance outer loop (report 5.7) ------------------------------------------------------

def _second_order_step(m, kd, kp, h, t):
    """z(t) of m zdd + kd zd + kp z = h from rest, closed form (under-, critically, over-damped)."""
    wn, zeta, z_inf = math.sqrt(kp / m), kd / (2.0 * math.sqrt(m * kp)), h / kp
    if abs(zeta - 1.0) < 1e-12:
        return z_inf * (1.0 - (1.0 + wn * t) * np.exp(-wn * t))
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta**2)
        return z_inf * (1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta * wn / wd * np.sin(wd * t)))
    s1, s2 = -wn * (zeta - math.sqrt(zeta**2 - 1.0)), -wn * (zeta + math.sqrt(zeta**2 - 1.0))
    return z_inf * (1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))


def _admittance_run(gains, h_e, duration, dt=DT):
    state = AdmittanceState.at_rest(0.0)
    zs = [state.z]
    for k in range(1, int(round(duration / dt)) + 1):
        state = admittance_step(gains, state, k * dt, h_e)
        zs.append(state.z)
    return np.arange(len(zs)) * dt, np.array(zs), state


@pytest.mark.parametrize("gains", [AdmittanceGains(),
                                   AdmittanceGains((2.0, 0.5, 3.0), (1.0, 6.0, 0.5), (5.0, 2.0, 1.0))],
                         ids=["experiment16", "mixed"])
def test_admittance_step_response_matches_the_second_order_closed_form(gains):
    """A constant h_e from rest: z(t) per axis vs the closed-form response of
    M_t zdd + K_Dt zd + K_Pt z = h_e (experiment 16: zeta = 1, 0.5, 1; mixed: 0.16, 3.0, 0.14).
    Semi-implicit Euler is first order: at dt = 1 ms the worst error is 8e-4 of h_e / K_Pt
    (asserted 2e-3), and halving dt halves it (ratio in [0.4, 0.6])."""
    h_e = np.array([1.0, -0.5, 2.0])
    t, zs, _ = _admittance_run(gains, h_e, 10.0)
    _, zs_half, _ = _admittance_run(gains, h_e, 10.0, dt=DT / 2)
    for i in range(3):
        scale = abs(h_e[i] / gains.k_pt[i])
        exact = _second_order_step(gains.m_t[i], gains.k_dt[i], gains.k_pt[i], h_e[i], t)
        err = np.abs(zs[:, i] - exact).max()
        assert err < 2e-3 * scale, f"axis {i}: {err / scale:.2e} of the final value"
        t_half = np.arange(len(zs_half)) * DT / 2
        exact_half = _second_order_step(gains.m_t[i], gains.k_dt[i], gains.k_pt[i], h_e[i], t_half)
        assert 0.4 < np.abs(zs_half[:, i] - exact_half).max() / err < 0.6


def test_admittance_steady_state_is_h_e_over_k_pt():
    """Constant h_e for 60 s (the slowest mode, experiment 16's y axis, decays as exp(-t/2)):
    z = h_e / K_Pt (1e-9 relative; the integrator's fixed point is exact), zdot = 0, and the
    compliant frame sits at x_d - h_e / K_Pt with zero velocity and acceleration."""
    gains = AdmittanceGains()
    h_e = np.array([0.3, -1.2, 2.5])
    _, _, state = _admittance_run(gains, h_e, 60.0)
    np.testing.assert_allclose(state.z, h_e / np.array(gains.k_pt), rtol=1e-9, atol=0)
    np.testing.assert_allclose(state.zdot, ZERO, rtol=0, atol=1e-10)
    ref = CartesianReference(X_D, ZERO, ZERO)
    frame = compliant_frame(ref, state, gains, h_e)
    np.testing.assert_allclose(frame.x, X_D - h_e / np.array(gains.k_pt), rtol=0, atol=1e-9)
    np.testing.assert_allclose(frame.xdot, ZERO, rtol=0, atol=1e-10)
    np.testing.assert_allclose(frame.xddot, ZERO, rtol=0, atol=1e-9)


def test_a_larger_virtual_mass_rises_slower():
    """Same K_Pt = 1 and damping ratio 1, M_t = 0.25, 1, 4, 16: the time to reach half of
    h_e / K_Pt grows with M_t (as sqrt(M_t): 1.68 / omega_n, within 2 %)."""
    rise = []
    for m in (0.25, 1.0, 4.0, 16.0):
        gains = AdmittanceGains.from_values(m, k_pt=1.0, zeta_t=1.0)
        t, zs, _ = _admittance_run(gains, np.ones(3), 30.0)
        rise.append(t[np.argmax(zs[:, 0] >= 0.5)])
        np.testing.assert_allclose(rise[-1], 1.6783 * math.sqrt(m), rtol=0.02)
    assert all(a < b for a, b in zip(rise, rise[1:]))


def test_zero_force_leaves_the_compliant_frame_on_the_reference_exactly():
    """h_e = 0 from rest: z, zdot stay exactly 0 and x_t, xdot_t, xdd_t are x_d, xdot_d, xdd_d
    bit for bit, along a moving reference; time going backwards integrates nothing."""
    gains = AdmittanceGains()
    state = AdmittanceState.at_rest(1.0)
    rng = np.random.default_rng(601)
    for k in range(1, 2001):
        state = admittance_step(gains, state, 1.0 + k * DT, ZERO)
        ref = CartesianReference(*rng.normal(size=(3, 3)))
        frame = compliant_frame(ref, state, gains, ZERO)
        np.testing.assert_array_equal(frame.x, ref.x)
        np.testing.assert_array_equal(frame.xdot, ref.xdot)
        np.testing.assert_array_equal(frame.xddot, ref.xddot)
    pushed = admittance_step(gains, state, state.t + DT, np.ones(3))
    back = admittance_step(gains, pushed, 0.5, np.ones(3) * 100.0)
    np.testing.assert_array_equal(back.z, pushed.z)
    np.testing.assert_array_equal(back.zdot, pushed.zdot)
    assert back.t == 0.5


def test_compliant_frame_is_x_d_minus_z():
    """x_t = x_d - z, xdot_t = xdot_d - zdot, xdd_t = xdd_d - zdd with zdd = M_t^-1 (h_e - K_Dt zdot
    - K_Pt z) at that state: 25 random states, gains and forces; 1e-14."""
    rng = np.random.default_rng(602)
    for _ in range(N_STATES):
        gains = AdmittanceGains(tuple(rng.uniform(0.1, 5, 3)), tuple(rng.uniform(0, 5, 3)), tuple(rng.uniform(0, 5, 3)))
        state = AdmittanceState(0.0, rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1)
        ref, h_e = CartesianReference(*rng.normal(size=(3, 3))), rng.normal(size=3)
        frame = compliant_frame(ref, state, gains, h_e)
        zdd = (h_e - np.array(gains.k_dt) * state.zdot - np.array(gains.k_pt) * state.z) / np.array(gains.m_t)
        np.testing.assert_allclose(admittance_acceleration(gains, state, h_e), zdd, rtol=0, atol=1e-14)
        np.testing.assert_allclose(frame.x, ref.x - state.z, rtol=0, atol=1e-14)
        np.testing.assert_allclose(frame.xdot, ref.xdot - state.zdot, rtol=0, atol=1e-14)
        np.testing.assert_allclose(frame.xddot, ref.xddot - zdd, rtol=0, atol=1e-14)


def test_admittance_gains_defaults_and_damping_ratio():
    """Experiment 16's defaults; one value broadcasts; zeta_t gives K_Dt = 2 zeta_t sqrt(M_t K_Pt)
    (and overrides a k_dt given with it, as the node passes both)."""
    g = AdmittanceGains()
    assert (g.m_t, g.k_dt, g.k_pt) == ((1.0, 1.0, 1.0), (2.0, 1.0, 2.0), (1.0, 1.0, 1.0))
    assert AdmittanceGains.from_values() == g
    assert AdmittanceGains.from_values(2.0, 3.0, 4.0) == AdmittanceGains((2.0,) * 3, (3.0,) * 3, (4.0,) * 3)
    r = AdmittanceGains.from_values([1.0, 4.0, 2.0], [9.0, 9.0, 9.0], [1.0, 1.0, 8.0], zeta_t=[1.0, 0.5, 0.25])
    np.testing.assert_allclose(r.k_dt, [2.0, 2.0, 2.0], rtol=1e-15)
    np.testing.assert_allclose(r.zeta_t, [1.0, 0.5, 0.25], rtol=1e-15)
    np.testing.assert_allclose(g.zeta_t, [1.0, 0.5, 1.0], rtol=1e-15)


@pytest.mark.parametrize("kwargs, field", [
    ({"m_t": 0.0}, "m_t"), ({"m_t": [1.0, -1.0, 1.0]}, "m_t"), ({"m_t": [1.0, 1.0]}, "m_t"),
    ({"k_dt": -0.1}, "k_dt"), ({"k_dt": [1.0, float("nan"), 1.0]}, "k_dt"),
    ({"k_pt": [1.0, 1.0, -2.0]}, "k_pt"), ({"k_pt": float("inf")}, "k_pt"), ({"k_pt": [1, 2, 3, 4]}, "k_pt"),
    ({"zeta_t": -0.5}, "zeta_t"), ({"zeta_t": [1.0, float("nan"), 1.0]}, "zeta_t"),
    ({"zeta_t": 1.0, "m_t": 0.0}, "m_t"),
])
def test_invalid_admittance_gains_are_rejected_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"^{field} "):
        AdmittanceGains.from_values(**kwargs)
    if "zeta_t" not in kwargs:                     # the constructor validates the same
        with pytest.raises(ValueError, match=rf"^{field} "):
            AdmittanceGains(**kwargs)
