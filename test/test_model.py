"""Tests of rpp_sim.model (Pinocchio) and rpp_sim.description against the report.

Kinematics against the report's closed forms and the DH product (sections 2-3),
physical properties of the dynamic model (4.2-4.3), energy conservation and
dissipation of the forward dynamics, the operational-space model (4.5) and the
1-DoF link of the adaptive experiment (5.10). Random states are seeded and drawn
inside the joint limits.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from rpp_sim import derivation
from rpp_sim.description import (Link1DofParameters, RppParameters, config_dir, link1dof_urdf,
                                 rpp_urdf)
from rpp_sim.model import IKError, Link1DofModel, RppModel

N_FK = 300
N_STATES = 50


@pytest.fixture(scope="module")
def model() -> RppModel:
    return RppModel.from_yaml()


def random_q(rng: np.random.Generator, model: RppModel, n: int) -> np.ndarray:
    return rng.uniform(model.q_min, model.q_max, size=(n, 3))


def random_states(seed: int, model: RppModel, n: int = N_STATES):
    """(q, qd, qdd) with q inside the limits and qd, qdd of order 1 in SI units."""
    rng = np.random.default_rng(seed)
    return zip(random_q(rng, model, n), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)))


# --- description and configuration ------------------------------------------------
def test_checked_in_urdfs_match_the_generator() -> None:
    assert (config_dir() / "rpp.urdf").read_text() == rpp_urdf(RppParameters.from_yaml())
    assert (config_dir() / "link1dof.urdf").read_text() == link1dof_urdf(Link1DofParameters.from_yaml())


def test_yaml_numbers_are_robot_md() -> None:
    p = RppParameters.from_yaml()
    robot_md = dict(l0=0.40, l1=0.40, r1=0.02, l2=0.46, b2=0.03, l3=0.15, b3=0.01,
                    m1=1.3565, m2=1.1178, m3=0.0405, g=9.81)
    assert {k: getattr(p, k) for k in robot_md} == robot_md
    assert p.q_min == (-3.14, -0.40, -0.15) and p.q_max == (3.14, 0.00, 0.15)
    # Each mass is aluminium density x volume (m1 computed with pi = 3.14 in the original).
    rho = 2700.0
    assert p.m2 == pytest.approx(rho * p.b2**2 * p.l2, rel=1e-12)
    assert p.m3 == pytest.approx(rho * p.b3**2 * p.l3, rel=1e-12)
    assert p.m1 == pytest.approx(rho * 3.14 * p.r1**2 * p.l1, abs=5e-5)
    link = Link1DofParameters.from_yaml()
    assert (link.inertia, link.viscous, link.gravity_coefficient) == pytest.approx((0.1, 0.2, 1.962), abs=1e-15)


def test_mass_scaled_variant_scales_b_and_g_linearly(model: RppModel) -> None:
    """Experiment 7's variant: B and g are linear in the link masses (inertias scale too)."""
    p = model.params
    scaled = RppModel(p.with_mass_scale((2, 1, 2)))
    only1, only3 = RppModel(p.with_mass_scale((2, 1, 1))), RppModel(p.with_mass_scale((1, 1, 2)))
    doubled = RppModel(p.with_mass_scale((2, 2, 2)))
    for q, _, _ in random_states(11, model, 20):
        for f in ("inertia", "gravity"):
            base = getattr(model, f)(q)
            expected = getattr(only1, f)(q) + getattr(only3, f)(q) - base
            np.testing.assert_allclose(getattr(scaled, f)(q), expected, rtol=0, atol=1e-12)
            np.testing.assert_allclose(getattr(doubled, f)(q), 2.0 * base, rtol=0, atol=1e-12)
        B = scaled.inertia(q)
        assert B[1, 1] == pytest.approx(p.m2 + 2 * p.m3, abs=1e-13)
        assert B[2, 2] == pytest.approx(2 * p.m3, abs=1e-13)
        assert abs(scaled.gravity(q)[0]) > abs(model.gravity(q)[0])


# --- direct kinematics (section 2.1) ----------------------------------------------
def test_fk_equals_report_closed_forms_and_dh_product(model: RppModel) -> None:
    p = model.params
    for q in random_q(np.random.default_rng(1), model, N_FK):
        dh = derivation.dh_fk(p, q)
        H_eb, H_e0 = model.fk(q, "b"), model.fk(q, "0")
        np.testing.assert_allclose(H_eb, derivation.report_H_eb(p, q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(H_e0, derivation.report_H_e0(p, q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(H_eb, dh.H_eb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(H_e0, dh.H_e0, rtol=0, atol=1e-12)
        for i in (1, 2, 3):
            np.testing.assert_allclose(model.frame_pose(q, f"frame{i}", "frame0"), dh.H_0i[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.ee_position(q), H_e0[:3, 3], rtol=0, atol=0)


def test_frame0_is_the_report_base_transform(model: RppModel) -> None:
    np.testing.assert_allclose(model.H_b0, derivation.dh_fk(model.params, np.zeros(3)).H_b0, rtol=0, atol=1e-15)
    assert model.H_b0[2, 3] == model.params.l0


# --- inverse kinematics (section 2.2) ----------------------------------------------
def test_ik_inverts_fk_in_both_frames(model: RppModel) -> None:
    for q in random_q(np.random.default_rng(2), model, N_FK):
        for frame in ("0", "b"):
            np.testing.assert_allclose(model.ik(model.fk(q, frame)[:3, 3], frame), q, rtol=0, atol=1e-12)


def test_ik_negative_branch_is_out_of_limits_but_satisfies_fk(model: RppModel) -> None:
    for q in random_q(np.random.default_rng(3), model, 100):
        p_0e = model.ee_position(q)
        with pytest.raises(IKError, match=r"branch -1\) needs .* outside its limits"):
            model.ik(p_0e, branch=-1)
        q_neg = model.ik(p_0e, branch=-1, check_limits=False)
        assert q_neg[2] < model.q_min[2]
        assert q_neg[2] == pytest.approx(-2 * (model.params.l1 + model.params.l3) - q[2], abs=1e-12)
        np.testing.assert_allclose(model.ee_position(q_neg), p_0e, rtol=0, atol=1e-12)


@pytest.mark.parametrize("target, joint, limits", [
    ((1.0, 0.0, 0.3), "d3", "[-0.15, 0.15]"),                   # too far out: d3 = 0.45
    ((0.3, 0.0, 0.3), "d3", "[-0.15, 0.15]"),                   # too close in: d3 = -0.25
    ((0.5, 0.0, 0.5), "d2", "[-0.4, 0]"),                       # above the stroke of d2
    ((0.5, 0.0, 0.0), "d2", "[-0.4, 0]"),                       # below it: d2 = -0.46
    ((-0.5, 0.5 * math.sin(-0.001), 0.3), "theta1", "[-3.14, 3.14]"),  # theta1 = -3.1406
])
def test_ik_out_of_limit_targets_name_target_and_limit(model: RppModel, target, joint, limits) -> None:
    message = rf"IK target {re.escape(str(list(map(float, target))))} .* needs {joint} = .*{re.escape(limits)}"
    with pytest.raises(IKError, match=message):
        model.ik(np.array(target))


def test_ik_rejects_targets_on_joint1_axis_and_malformed_input(model: RppModel) -> None:
    with pytest.raises(IKError, match=r"IK target \[0\.0, 0\.0, 0\.3\].*joint 1's axis"):
        model.ik(np.array([0.0, 0.0, 0.3]))
    with pytest.raises(IKError, match="3 finite numbers"):
        model.ik(np.array([np.nan, 0.0, 0.3]))
    with pytest.raises(IKError, match="branch"):
        model.ik(np.array([0.5, 0.0, 0.3]), branch=2)


# --- differential kinematics (section 3) ------------------------------------------
def test_geometric_jacobians_equal_report(model: RppModel) -> None:
    p = model.params
    for q in random_q(np.random.default_rng(4), model, N_FK):
        np.testing.assert_allclose(model.geometric_jacobian(q, "0"), derivation.report_J_0(p, q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.geometric_jacobian(q, "b"), derivation.report_J_b(p, q), rtol=0, atol=1e-12)


def test_analytical_jacobian_is_derivative_of_ee_position(model: RppModel) -> None:
    h = 1e-6
    for q in random_q(np.random.default_rng(5), model, N_STATES):
        fd = np.column_stack([(model.ee_position(q + h * e) - model.ee_position(q - h * e)) / (2 * h)
                              for e in np.eye(3)])
        np.testing.assert_allclose(model.analytical_jacobian(q), fd, rtol=0, atol=1e-9)
        det = np.linalg.det(model.analytical_jacobian(q))
        assert det == pytest.approx(model.params.l1 + model.params.l3 + q[2], abs=1e-12)
        assert det > 0


def test_jacobian_dot_is_derivative_of_jacobian_along_qd(model: RppModel) -> None:
    h = 1e-6
    for q, qd, _ in random_states(6, model):
        fd = (model.analytical_jacobian(q + h * qd) - model.analytical_jacobian(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(model.analytical_jacobian_dot(q, qd), fd, rtol=0, atol=1e-9)
        np.testing.assert_allclose(model.ee_velocity(q, qd), model.analytical_jacobian(q) @ qd, rtol=0, atol=0)


# --- properties of the dynamic model (sections 4.2-4.4) -----------------------------
def test_inertia_is_symmetric_positive_definite_and_diagonal(model: RppModel) -> None:
    for q, _, _ in random_states(7, model):
        B = model.inertia(q)
        np.testing.assert_array_equal(B, B.T)
        assert np.max(np.abs(B - np.diag(np.diag(B)))) < 1e-15
        assert np.min(np.linalg.eigvalsh(B)) >= model.params.m3 * (1 - 1e-12)  # b33 = m3 is the smallest


def test_kinetic_energy_nonnegative_and_zero_only_at_rest(model: RppModel) -> None:
    for q, qd, _ in random_states(8, model):
        assert model.kinetic_energy(q, np.zeros(3)) == 0.0
        T = model.kinetic_energy(q, qd)
        assert T == pytest.approx(0.5 * qd @ model.inertia(q) @ qd, rel=1e-12)
        assert T >= 0.5 * np.min(np.linalg.eigvalsh(model.inertia(q))) * (qd @ qd) * (1 - 1e-12) > 0


def test_bdot_minus_2c_is_skew_symmetric(model: RppModel) -> None:
    h = 1e-6
    for q, qd, _ in random_states(9, model):
        B_dot = (model.inertia(q + h * qd) - model.inertia(q - h * qd)) / (2 * h)
        N = B_dot - 2.0 * model.coriolis(q, qd)
        np.testing.assert_allclose(N + N.T, 0.0, rtol=0, atol=1e-9)


def test_rnea_identities_and_joint2_carries_no_gravity(model: RppModel) -> None:
    zero = np.zeros(3)
    for q, qd, qdd in random_states(10, model):
        g = model.gravity(q)
        assert abs(g[1]) < 1e-12
        np.testing.assert_allclose(model.inverse_dynamics(q, zero, zero), g, rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, zero) - g, model.coriolis(q, qd) @ qd,
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.nonlinear_effects(q, qd), model.coriolis(q, qd) @ qd + g, rtol=0, atol=1e-12)
        B = model.inertia(q)
        for i, e_i in enumerate(np.eye(3)):
            np.testing.assert_allclose(model.inverse_dynamics(q, zero, e_i) - g, B[:, i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), B @ qdd + model.coriolis(q, qd) @ qd + g,
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.forward_dynamics(q, qd, model.inverse_dynamics(q, qd, qdd)), qdd,
                                   rtol=0, atol=1e-10)


# --- energy along free motion ----------------------------------------------------
def _rk4(f, x: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """States x_0..x_steps of xdot = f(x) by classical Runge-Kutta."""
    xs = [x]
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return np.array(xs)


def _simulate(model: RppModel, q0: np.ndarray, qd0: np.ndarray, with_friction: bool,
              dt: float = 1e-4, duration: float = 1.0) -> np.ndarray:
    zero = np.zeros(3)

    def f(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], model.forward_dynamics(x[:3], x[3:], zero, with_friction=with_friction)])

    return _rk4(f, np.concatenate([q0, qd0]), dt, round(duration / dt))


def _energy(model: RppModel, x: np.ndarray) -> float:
    return model.kinetic_energy(x[:3], x[3:]) + model.potential_energy(x[:3])


# Measured: max |E(t) - E(0)| = 1.8e-13 J over 1 s with dt = 1e-4 (E = 12.1 J, of which
# 9.9 J pass between U and T); with dt = 1e-3 it is 3.5e-10 J, RK4's dt^4 truncation.
ENERGY_DRIFT_BOUND = 1e-11


def test_free_motion_conserves_energy(model: RppModel) -> None:
    """T + U is constant under ABA with zero torque. The dynamics enforce no joint limits:
    the arm falls and d3 slides out of its stroke, which changes nothing to conservation."""
    xs = _simulate(model, np.array([0.3, -0.2, 0.0]), np.array([1.0, 0.05, 0.2]), with_friction=False)
    energy = np.array([_energy(model, x) for x in xs[::100]])
    assert np.ptp(xs[:, 0]) > 0.5  # the arm really swings (theta1 range), so T and U exchange
    assert np.max(np.abs(energy - energy[0])) < ENERGY_DRIFT_BOUND


def test_viscous_friction_dissipates_energy_monotonically(model: RppModel) -> None:
    damped = RppModel(dataclasses.replace(model.params, fv=(0.05, 0.3, 0.2)))
    dt = 1e-4
    xs = _simulate(damped, np.array([0.3, -0.2, 0.0]), np.array([1.0, 0.05, 0.2]), with_friction=True, dt=dt)
    energy = np.array([_energy(damped, x) for x in xs])
    assert np.all(np.diff(energy) < 0)
    # dE/dt = -qd^T F_v qd: the energy lost equals the dissipated work (trapezoidal rule).
    power = np.einsum("ij,j,ij->i", xs[:, 3:], damped.fv, xs[:, 3:])
    work = dt * (power.sum() - 0.5 * (power[0] + power[-1]))
    assert energy[0] - energy[-1] == pytest.approx(work, rel=1e-6)


# --- operational space (section 4.5) -----------------------------------------------
def test_operational_space_model_reproduces_inverse_dynamics(model: RppModel) -> None:
    for q, qd, qdd in random_states(12, model):
        J = model.analytical_jacobian(q)
        xdd = J @ qdd + model.analytical_jacobian_dot(q, qd) @ qd
        B_A, C_A_xdot, g_A = model.operational_space(q, qd)
        np.testing.assert_allclose(B_A, B_A.T, rtol=0, atol=1e-12)
        tau = J.T @ (B_A @ xdd + C_A_xdot + g_A)
        np.testing.assert_allclose(tau, model.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-9)


# --- the 1-DoF link (section 5.10) ----------------------------------------------------
def test_link1dof_matches_closed_form() -> None:
    params = Link1DofParameters.from_yaml()
    link = Link1DofModel(params)
    G = params.mass * params.g * params.com_distance
    rng = np.random.default_rng(13)
    assert link.fv.tolist() == [0.2] and link.fs.tolist() == [0.0]
    for q, qd, qdd, tau in rng.uniform(-3, 3, size=(N_STATES, 4)):
        q_, qd_, qdd_ = np.array([q]), np.array([qd]), np.array([qdd])
        assert link.inertia(q_)[0, 0] == pytest.approx(0.1, abs=1e-15)
        assert link.gravity(q_)[0] == pytest.approx(G * math.sin(q), abs=1e-12)
        assert link.inverse_dynamics(q_, qd_, qdd_)[0] == pytest.approx(0.1 * qdd + G * math.sin(q), abs=1e-12)
        expected_qdd = (tau - 0.2 * qd - G * math.sin(q)) / 0.1
        assert link.forward_dynamics(q_, qd_, np.array([tau]))[0] == pytest.approx(expected_qdd, abs=1e-10)
        assert link.potential_energy(q_) == pytest.approx(-G * math.cos(q), abs=1e-12)
