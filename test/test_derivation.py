"""Tests of rpp_sim.derivation: the numpy re-derivation against the report's printed
formulas, against itself (Lagrange vs. Newton-Euler, section 4.4's identities) and
against Pinocchio (rpp_sim.model), on seeded random states inside the joint limits.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from rpp_sim import derivation as d
from rpp_sim.description import RppParameters
from rpp_sim.model import RppModel

N_STATES = 50
TOL = 1e-9  # the brief's agreement bound; measured differences are below 1e-14


@pytest.fixture(scope="module")
def model() -> RppModel:
    return RppModel.from_yaml()


@pytest.fixture(scope="module")
def params(model: RppModel) -> RppParameters:
    return model.params


def random_states(seed: int, params: RppParameters, n: int = N_STATES):
    """(q, qd, qdd) with q inside the joint limits and qd, qdd of order 1 in SI units."""
    rng = np.random.default_rng(seed)
    return zip(rng.uniform(params.q_min, params.q_max, size=(n, 3)), rng.normal(size=(n, 3)),
               rng.normal(size=(n, 3)))


def test_derivation_imports_neither_pinocchio_nor_the_model() -> None:
    code = ("import sys; sys.modules['pinocchio'] = None; import rpp_sim.derivation; "
            "assert 'rpp_sim.model' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


# --- kinematics (sections 2.1, 3.1) -------------------------------------------------
def test_dh_product_equals_report_closed_forms(params: RppParameters) -> None:
    for q, _, _ in random_states(1, params, 300):
        fk = d.dh_fk(params, q)
        np.testing.assert_allclose(fk.H_eb, d.report_H_eb(params, q), rtol=0, atol=1e-15)
        np.testing.assert_allclose(fk.H_e0, d.report_H_e0(params, q), rtol=0, atol=1e-15)
        np.testing.assert_allclose(fk.H_b0 @ fk.H_e0, fk.H_eb, rtol=0, atol=0)
        for H in fk.H_0i:
            np.testing.assert_allclose(H[:3, :3].T @ H[:3, :3], np.eye(3), rtol=0, atol=1e-15)


def test_report_jacobians_are_the_geometric_jacobian_of_the_dh_chain(params: RppParameters) -> None:
    """J_0 column j: z_{j-1} x (p_e - p_{j-1}), z_{j-1} (revolute) or z_{j-1}, 0 (prismatic)."""
    for q, _, _ in random_states(2, params):
        fk = d.dh_fk(params, q)
        p_e = fk.H_e0[:3, 3]
        columns = []
        for j, revolute in enumerate(d.REVOLUTE):
            z, p = fk.H_0i[j][:3, 2], fk.H_0i[j][:3, 3]
            columns.append(np.concatenate([np.cross(z, p_e - p), z] if revolute else [z, np.zeros(3)]))
        J_0 = np.column_stack(columns)
        np.testing.assert_allclose(J_0, d.report_J_0(params, q), rtol=0, atol=1e-15)
        R_b0 = fk.H_b0[:3, :3]
        np.testing.assert_allclose(np.vstack([R_b0 @ J_0[:3], R_b0 @ J_0[3:]]), d.report_J_b(params, q),
                                   rtol=0, atol=1e-15)


# --- Lagrangian ingredients (section 4.2) -------------------------------------------
def test_partial_jacobians_equal_report_and_derivatives_of_com(params: RppParameters) -> None:
    l1, l3 = params.l1, params.l3
    J_O = np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]])
    for q, _, _ in random_states(3, params):
        s1, c1, d3 = math.sin(q[0]), math.cos(q[0]), q[2]
        report_J_P = [
            np.array([[-l1 * s1 / 2, 0, 0], [l1 * c1 / 2, 0, 0], [0, 0, 0]]),
            np.array([[-l1 * s1, 0, 0], [l1 * c1, 0, 0], [0, 1, 0]]),
            np.array([[-s1 * (l1 + l3 / 2 + d3), 0, c1], [c1 * (l1 + l3 / 2 + d3), 0, s1], [0, 1, 0]]),
        ]
        jacobians = d.partial_jacobians(params, q)
        dp_dq = d.complex_step(lambda qc: np.stack(d.com_positions(params, qc)), q)  # [k, i, :]
        for i, (J_P_i, J_O_i) in enumerate(jacobians):
            np.testing.assert_allclose(J_P_i, report_J_P[i], rtol=0, atol=1e-15)
            np.testing.assert_allclose(J_O_i, J_O, rtol=0, atol=1e-15)
            np.testing.assert_allclose(J_P_i, dp_dq[:, i, :].T, rtol=0, atol=1e-15)


def test_com_and_inertia_tensors_match_the_urdf_bodies(model: RppModel, params: RppParameters) -> None:
    """p_li and R_i^0 I_li^i R_i^0T in frame 0 agree with the URDF's links (description.link_inertials)."""
    for q, _, _ in random_states(4, params, 20):
        H_0i = d.dh_fk(params, q).H_0i
        for i, ((_, com, I_body), p_li, I_i) in enumerate(
                zip(params.link_inertials(), d.com_positions(params, q), d.link_inertia_tensors(params)), start=1):
            H_body = model.frame_pose(q, f"link{i}", "frame0")
            np.testing.assert_allclose(H_body[:3, :3] @ com + H_body[:3, 3], p_li, rtol=0, atol=1e-15)
            R_body, R_i = H_body[:3, :3], H_0i[i][:3, :3]
            np.testing.assert_allclose(R_body @ I_body @ R_body.T, R_i @ I_i @ R_i.T, rtol=0, atol=1e-15)


def test_inertia_is_the_hand_derived_diagonal(params: RppParameters) -> None:
    """B = diag(b11(d3), m2 + m3, m3): every J_P^{li} has orthogonal columns (section 4.2)."""
    p = params
    rotor = (p.m1 * (3 * p.r1**2 + p.l1**2) / 12 + p.m2 * p.b2**2 / 6 + p.m3 * (p.b3**2 + p.l3**2) / 12)
    for q, _, _ in random_states(5, params):
        reach3 = p.l1 + p.l3 / 2 + q[2]
        b11 = p.m1 * p.l1**2 / 4 + p.m2 * p.l1**2 + p.m3 * reach3**2 + rotor
        np.testing.assert_allclose(d.inertia(params, q), np.diag([b11, p.m2 + p.m3, p.m3]), rtol=0, atol=1e-15)
        dB = np.zeros((3, 3, 3))
        dB[2, 0, 0] = 2 * p.m3 * reach3
        np.testing.assert_allclose(d.inertia_derivatives(params, q), dB, rtol=0, atol=1e-15)


def test_christoffel_symbols_symmetric_and_bdot_minus_2c_skew(params: RppParameters) -> None:
    for q, qd, _ in random_states(6, params):
        c = d.christoffel(params, q)
        np.testing.assert_allclose(c, np.transpose(c, (0, 2, 1)), rtol=0, atol=1e-15)
        B_dot = np.einsum("kij,k->ij", d.inertia_derivatives(params, q), qd)
        N = B_dot - 2 * d.coriolis(params, q, qd)
        np.testing.assert_allclose(N, -N.T, rtol=0, atol=1e-15)


def test_energies_and_gravity(params: RppParameters) -> None:
    g0 = d.gravity_vector_0(params)
    for q, qd, _ in random_states(7, params):
        assert d.potential_energy(params, q) == pytest.approx(d.report_potential_energy(params, q), abs=1e-14)
        assert d.kinetic_energy(params, q, qd) > 0 and d.kinetic_energy(params, q, np.zeros(3)) == 0
        g_from_jacobians = -sum(m * J_P.T @ g0 for m, (J_P, _) in
                                zip((params.m1, params.m2, params.m3), d.partial_jacobians(params, q)))
        g = d.gravity(params, q)
        np.testing.assert_allclose(g, g_from_jacobians, rtol=0, atol=1e-14)
        assert g[1] == 0.0


# --- Newton-Euler (section 4.4) ------------------------------------------------------
def test_ne_identities(params: RppParameters) -> None:
    g0, zero = d.gravity_vector_0(params), np.zeros(3)
    for q, qd, qdd in random_states(8, params):
        B, C, g = d.inertia(params, q), d.coriolis(params, q, qd), d.gravity(params, q)
        np.testing.assert_allclose(d.ne(params, q, zero, zero, g0), g, rtol=0, atol=1e-13)
        np.testing.assert_allclose(d.ne(params, q, qd, zero, zero), C @ qd, rtol=0, atol=1e-13)
        for i, e_i in enumerate(np.eye(3)):
            np.testing.assert_allclose(d.ne(params, q, zero, e_i, zero), B[:, i], rtol=0, atol=1e-13)
        np.testing.assert_allclose(d.ne(params, q, zero, qd, zero), B @ qd, rtol=0, atol=1e-13)
        np.testing.assert_allclose(d.ne(params, q, qd, qdd, g0), d.inverse_dynamics(params, q, qd, qdd),
                                   rtol=0, atol=1e-13)


def test_ne_gravity_in_any_direction(params: RppParameters) -> None:
    """NE(q, 0, 0, g0) = -sum m_li J_P^{li T} g0 for any g0, not only the report's."""
    rng = np.random.default_rng(9)
    for q, _, _ in random_states(9, params, 20):
        g0 = rng.normal(size=3) * params.g
        expected = -sum(m * J_P.T @ g0 for m, (J_P, _) in
                        zip((params.m1, params.m2, params.m3), d.partial_jacobians(params, q)))
        np.testing.assert_allclose(d.ne(params, q, np.zeros(3), np.zeros(3), g0), expected, rtol=0, atol=1e-13)


# --- against Pinocchio -------------------------------------------------------------
@pytest.mark.parametrize("mass_scale", [(1, 1, 1), (2, 1, 2)])
def test_lagrange_and_ne_agree_with_pinocchio(params: RppParameters, mass_scale) -> None:
    p = params.with_mass_scale(mass_scale)
    pin_model = RppModel(p)
    g0 = d.gravity_vector_0(p)
    for q, qd, qdd in random_states(10, p):
        np.testing.assert_allclose(d.inertia(p, q), pin_model.inertia(q), rtol=0, atol=TOL)
        np.testing.assert_allclose(d.coriolis(p, q, qd), pin_model.coriolis(q, qd), rtol=0, atol=TOL)
        np.testing.assert_allclose(d.gravity(p, q), pin_model.gravity(q), rtol=0, atol=TOL)
        tau = pin_model.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(d.inverse_dynamics(p, q, qd, qdd), tau, rtol=0, atol=TOL)
        np.testing.assert_allclose(d.ne(p, q, qd, qdd, g0), tau, rtol=0, atol=TOL)


def test_energies_agree_with_pinocchio(model: RppModel, params: RppParameters) -> None:
    """Pinocchio measures heights from frame b, the report from frame 0: U differs by g l0 sum m."""
    offset = params.g * params.l0 * (params.m1 + params.m2 + params.m3)
    for q, qd, _ in random_states(11, params):
        assert model.kinetic_energy(q, qd) == pytest.approx(d.kinetic_energy(params, q, qd), abs=TOL)
        assert model.potential_energy(q) - d.potential_energy(params, q) == pytest.approx(offset, abs=TOL)
