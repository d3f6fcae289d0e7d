"""The report's joint-space experiments 3, 4, 5, 6b, 8 and 8b over DDS with the launch-free
harness, each asserting the report's conclusion against a prediction computed here (transfer
functions, the analytic rest point), not against numbers copied from a run.

Runs are shared between tests through a module-scoped cache: each test asks for the runs it
needs through its own ``rpp_harness`` (function-scoped), and a run another test already made is
reused. Every run is lockstep, so it is deterministic whichever test makes it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import fsolve
from scipy.signal import lti, step

from rpp_control.results import RunResult
from rpp_control.scenario import Scenario
from rpp_sim.model import RppModel

DT = 1e-3
Q_STEP = np.array([0.3, -0.1, 0.1])              # experiments 1, 3, 5
PD_KP, PD_KD = np.array([400.0, 380.0, 250.0]), np.array([30.0, 40.0, 15.0])
ID_KP, ID_KD = np.array([600.0, 380.0, 250.0]), np.array([200.0, 40.0, 15.0])
LAST_WAYPOINT = np.array([0.1, -0.05, 0.0])      # experiment 6's quintic, from t = 5 s on
EXP6_LONG = "duration=7.0"                       # experiment 6 run as long as 6b and 8b


@pytest.fixture(scope="module")
def _run_cache() -> dict:
    return {}


@pytest.fixture
def run(rpp_harness, _run_cache):
    """run(name, *overrides) -> RunResult of that scenario, made once per module."""
    def get(name: str, *overrides: str) -> RunResult:
        key = (name, overrides)
        if key not in _run_cache:
            result = rpp_harness.run(Scenario.load(name).with_overrides(list(overrides)))
            assert result.status["status"] == "done", result.status
            assert len(result.q) == result.steps + 1       # every state recorded, t = 0 ... duration
            _run_cache[key] = result
        return _run_cache[key]
    return get


@pytest.fixture(scope="module")
def model() -> RppModel:
    return RppModel()


def _ref_t(result: RunResult) -> np.ndarray:
    """Time of the 100 Hz reference/error samples."""
    return result.signals["controller_reference"]["t"]


def _phasor(t: np.ndarray, y: np.ndarray, omega: float) -> complex:
    """Least-squares fit y ~ c + a sin(omega t) + b cos(omega t); returns a + j b, so that
    y's sinusoid is |p| sin(omega t + arg p)."""
    basis = np.column_stack([np.ones_like(t), np.sin(omega * t), np.cos(omega * t)])
    (_, a, b), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(a, b)


# --- experiment 3: g(q_d) instead of g(q) --------------------------------------------------------

def test_exp3_fixed_gravity_rests_at_q_d_with_a_different_transient(run, model):
    measured, fixed = run("exp1_joint_pd_step"), run("exp3_joint_pd_fixed_gravity")
    for result in (measured, fixed):
        assert np.abs(result.q[-1] - Q_STEP).max() < 1e-4        # both rest at q_d (Theorem 1)
        assert np.abs(result.error[-1]).max() < 1e-4
    first = measured.t < 1.0
    diff = np.abs(measured.q[first] - fixed.q[first]).max(axis=0)
    # g(q_d) - g(q) acts as an extra torque during the transient: theta1 and d3 (where gravity
    # acts) move differently; at most by about the largest torque difference over K_p (an
    # overdamped PD does not amplify a decaying load beyond its static deflection).
    g_gap = max(abs(model.gravity(Q_STEP)[0] - model.gravity(q)[0]) for q in measured.q[first])
    assert 2e-4 < diff[0] < g_gap / PD_KP[0]
    assert diff[2] > 1e-4
    assert diff[1] < 1e-12                                       # gravity never loads d2
    # and the difference is a transient only
    assert np.abs(measured.q[measured.t > 2.0] - fixed.q[fixed.t > 2.0]).max() < 1e-9


# --- experiment 4: tracking a sinusoid --------------------------------------------------------------

def test_exp4_pd_lags_a_sinusoid_as_its_transfer_function_says(run, model):
    result = run("exp4_joint_pd_sinusoid")
    scenario = Scenario.load("exp4_joint_pd_sinusoid").node_parameters("rpp_controller")
    offset, amp = np.array(scenario["reference.offset"]), np.array(scenario["reference.amplitude"])
    omega = float(scenario["reference.omega"][0])
    s = 1j * omega
    b = np.diag(model.inertia(offset))                          # B_22, B_33 constant; B_11 at d3 = 0
    # Per joint, with g(q) cancelling gravity and Theorem 1's D term: B_ii qdd = K_p e - K_d qdot,
    # e = q_d - q, so Q / Q_d = K_p / (B_ii s^2 + K_d s + K_p) and E / Q_d = 1 - Q / Q_d.
    assert scenario["joint_pd.damping"] == "velocity"
    den = b * s**2 + PD_KD * s + PD_KP
    e_pred = amp * np.abs((b * s**2 + PD_KD * s) / den)
    lag_pred = -np.angle(PD_KP / den)
    t_ref = _ref_t(result)
    last = t_ref >= t_ref[-1] - 2 * np.pi / omega                # the last period, transient gone
    last_q = result.t >= t_ref[-1] - 2 * np.pi / omega
    e_max = np.abs(result.error[last]).max(axis=0)
    # the error stays bounded away from zero on every joint (theta1 and d3 are only nearly
    # decoupled, and their small B_ii make the 1 ms step matter: hence the margin)
    assert np.all(e_max > 0.5 * e_pred), (e_max, e_pred)
    e_amp = np.array([abs(_phasor(t_ref[last], result.error[last, j], omega)) for j in range(3)])
    assert abs(e_amp[1] / e_pred[1] - 1) < 0.03, (e_amp[1], e_pred[1])   # d2: exactly linear, decoupled
    # the same loop in discrete time, as the simulator integrates it (semi-implicit Euler, the
    # torque held over each 1 ms step): v+ = v + dt/B (K_p q_d - K_p q - K_d v), q+ = q + dt v+
    z = np.exp(s * DT)
    g_disc = (DT**2 * z / b[1]) * PD_KP[1] / (
        (z - 1) * (z - 1 + DT * PD_KD[1] / b[1]) + DT**2 * z * PD_KP[1] / b[1])
    assert abs(e_amp[1] / (amp[1] * abs(1 - g_disc)) - 1) < 1e-3
    # q lags q_d on every joint; on d2 by the predicted phase
    lag = np.array([np.angle(_phasor(t_ref[last], result.q_d[last, j], omega)
                             / _phasor(result.t[last_q], result.q[last_q, j], omega)) for j in range(3)])
    assert np.all(lag > 0), lag
    assert abs(lag[1] / lag_pred[1] - 1) < 0.05, (lag[1], lag_pred[1])


# --- experiment 5: sinusoidal input disturbance ------------------------------------------------------

def test_exp5_disturbance_leaves_a_30_rad_s_oscillation_of_the_predicted_amplitude(run, model):
    clean, disturbed = run("exp1_joint_pd_step"), run("exp5_joint_pd_disturbance")
    sim = Scenario.load("exp5_joint_pd_disturbance").node_parameters("rpp_sim")
    d_amp, omega = np.array(sim["disturbance.amplitude"]), float(sim["disturbance.omega"])
    # the plant gets command + disturbance: effort (applied over the step before each state)
    expected = disturbed.command[:-1] + d_amp * np.sin(omega * disturbed.t[:-1, None])
    assert np.abs(disturbed.effort[1:] - expected).max() < 1e-12
    t_ref = _ref_t(disturbed)
    settled = t_ref >= 2.0                      # slowest PD pole about -15 /s: the step has died out
    amp_dist = np.array([abs(_phasor(t_ref[settled], disturbed.error[settled, j], omega)) for j in range(3)])
    amp_clean = np.array([abs(_phasor(t_ref[settled], clean.error[settled, j], omega)) for j in range(3)])
    # Linearised at q_d (g(q) cancels gravity, C qdot is second order): B_ii qdd + K_d qd + K_p q = d.
    pred = d_amp / np.abs(np.diag(model.inertia(Q_STEP)) * (1j * omega) ** 2 + PD_KD * 1j * omega + PD_KP)
    assert np.all(amp_clean < 1e-12)                            # exp1 has no 30 rad/s component
    assert np.all(np.abs(amp_dist / pred - 1) < 0.05), (amp_dist, pred)   # d2 exactly linear; all three
    diff = np.abs(disturbed.error[settled] - clean.error[settled]).max(axis=0)
    assert np.all(diff > 0.9 * pred)                            # the disturbed error differs from exp1's
    assert np.abs(disturbed.error[-1]).max() < 2 * pred.max()   # and only by that oscillation


# --- experiment 6b: torque saturation ---------------------------------------------------------------

def _settling_time(result: RunResult, target: np.ndarray, band: float) -> float:
    """The last time any joint is farther than ``band`` from ``target``."""
    outside = np.nonzero(np.abs(result.q - target).max(axis=1) > band)[0]
    return float(result.t[outside[-1]]) if len(outside) else 0.0


def test_exp6b_saturation_overshoots_and_settles_later(run):
    free, sat = run("exp6_inverse_dynamics_quintic", EXP6_LONG), run("exp6b_inverse_dynamics_saturation")
    limit = np.array(Scenario.load("exp6b_inverse_dynamics_saturation").node_parameters("rpp_sim")["torque_limit"])
    assert np.all(limit == limit[0])                            # identical on every joint
    assert np.abs(free.command).max() > limit[0]                # experiment 6 needs more than that
    assert np.all(np.abs(sat.effort) <= limit + 1e-12)          # the actuators never exceed it
    assert np.abs(sat.command).max() > limit[0]                 # while the law asks for more
    assert np.array_equal(sat.effort[1:], np.clip(sat.command[:-1], -limit, limit))
    err_free, err_sat = np.abs(free.error).max(axis=0), np.abs(sat.error).max(axis=0)
    assert err_sat[0] > 1e-2 and err_sat[0] > 100 * err_free[0]     # theta1 (the gravity-loaded joint)
    # overshoot past the last waypoint on theta1's way down from 0.3 to 0.1 rad (t >= 3 s)
    down_free, down_sat = free.t >= 3.0, sat.t >= 3.0
    over_free = max(0.0, (LAST_WAYPOINT[0] - free.q[down_free, 0]).max())
    over_sat = (LAST_WAYPOINT[0] - sat.q[down_sat, 0]).max()
    assert over_free < 1e-5 and over_sat > 1e-3
    # settling into a 1e-4 band around the last waypoint: before t = 5 s without saturation,
    # well after it with, and within the run (both at rest at the waypoint by 7 s)
    assert _settling_time(free, LAST_WAYPOINT, 1e-4) <= 5.0
    assert 5.5 < _settling_time(sat, LAST_WAYPOINT, 1e-4) < sat.t[-1]
    for result in (free, sat):
        assert np.abs(result.q[-1] - LAST_WAYPOINT).max() < 1e-4


# --- experiment 8: no gravity in n(q, qdot) ------------------------------------------------------------

def test_exp8_no_gravity_rests_where_b_kp_error_balances_gravity(run, model):
    exact, no_g = run("exp6_inverse_dynamics_quintic", EXP6_LONG), run("exp8_inverse_dynamics_no_gravity", EXP6_LONG)
    # At rest (qdot = 0, qdd_d = 0) tau = B(q) K_p (q_d - q) must hold g(q).
    q_rest = fsolve(lambda q: model.inertia(q) @ (ID_KP * (LAST_WAYPOINT - q)) - model.gravity(q),
                    LAST_WAYPOINT, xtol=1e-12)
    assert np.abs(model.inertia(q_rest) @ (ID_KP * (LAST_WAYPOINT - q_rest)) - model.gravity(q_rest)).max() < 1e-10
    offset = LAST_WAYPOINT - q_rest
    assert offset[0] > 1e-2 and offset[2] > 1e-3                # joints 1 and 3 sag
    assert abs(offset[1]) < 1e-12                               # joint 2 carries no gravity
    assert np.abs(no_g.q[-1] - q_rest)[[0, 2]].max() < 2e-6     # measured steady offset = analytic
    assert np.abs(no_g.error[-1] - offset)[[0, 2]].max() < 2e-6
    # joint 2 is not affected at all: its error is experiment 6's, and nil at rest
    assert np.abs(no_g.error[:, 1] - exact.error[:, 1]).max() < 1e-9
    assert abs(no_g.error[-1, 1]) < 1e-6


# --- experiment 8b: no C, no B ---------------------------------------------------------------------------

def test_exp8b_without_coriolis_same_rest_point_larger_tracking_error(run):
    exact, no_c = run("exp6_inverse_dynamics_quintic", EXP6_LONG), run("exp8b_inverse_dynamics_no_coriolis")
    assert np.abs(no_c.q[-1] - LAST_WAYPOINT).max() < 1e-4
    assert np.abs(no_c.q[-1] - exact.q[-1]).max() < 1e-6        # C qdot = 0 at rest: the same rest point
    moving = _ref_t(exact) <= 5.0
    err_exact = np.abs(exact.error[moving]).max(axis=0)
    err_no_c = np.abs(no_c.error[_ref_t(no_c) <= 5.0]).max(axis=0)
    assert np.all(err_no_c >= err_exact - 1e-12)
    assert (err_no_c / err_exact).max() > 5.0, (err_no_c, err_exact)   # d3 clearly


def test_exp8b_without_inertia_theta1_depends_on_d3_but_one_step_moves_one_joint(run, model):
    """The report expects a step on one joint to move the others once B(q) is cut. For this arm it
    does not: B(q) is diagonal and the law still cancels C qdot + g, so B qdd = y and a step on
    theta1 alone leaves d2 and d3 at rest, with or without B. What B decouples is the dynamics:
    without it qdd_1 = y_1 / B_11(d3), so theta1's response to the same step changes when d3
    moves too; with B it is identical."""
    name = "exp8b_inverse_dynamics_no_inertia"
    q0 = np.array(Scenario.load(name).node_parameters("rpp_sim")["q0"])
    alone = "rpp_controller.reference.q_final=[0.3, -0.1, 0.0]"
    with_b = "rpp_controller.inverse_dynamics.use_inertia=true"
    runs = {("both", False): run(name), ("alone", False): run(name, alone),
            ("both", True): run(name, with_b), ("alone", True): run(name, alone, with_b)}
    for use_b in (False, True):
        still = runs["alone", use_b].q[:, 1:] - q0[1:]
        assert np.abs(still).max() < 1e-9, use_b                # d2, d3 never move
    gap_with_b = np.abs(runs["both", True].q[:, 0] - runs["alone", True].q[:, 0]).max()
    gap_without_b = np.abs(runs["both", False].q[:, 0] - runs["alone", False].q[:, 0]).max()
    assert gap_with_b < 1e-9                                    # decoupled: theta1 ignores d3
    assert gap_without_b > 1000 * 1e-9                          # coupled through B_11(d3)
    # No more than the gap between theta1's step responses B_11 s^2 + K_d s + K_p with B_11 frozen
    # at d3 = 0 and at d3 = 0.1 (the run's B_11 moves between the two).
    t, theta1_step = np.arange(0.0, 3.0, 1e-4), 0.3
    b_low, b_high = (model.inertia(np.array([0.0, q0[1], d3]))[0, 0] for d3 in (0.0, 0.1))
    y_low, y_high = (step(lti([ID_KP[0]], [b, ID_KD[0], ID_KP[0]]), T=t)[1] for b in (b_low, b_high))
    assert gap_without_b < theta1_step * np.abs(y_low - y_high).max()
