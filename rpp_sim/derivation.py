"""Independent re-derivation of the RPP arm's kinematics and dynamics, numpy only.

Written from the report's DH table and formulas (sections 2-4.4), without
Pinocchio and without :mod:`rpp_sim.model`, so that the two can be cross-checked:
DH transforms and their products (2.1), the closed forms of H_e^b, H_e^0 (2.1) and
J_b, J_0 (3.1), the Lagrangian model B, C, g and the energies (4.1-4.3), and the
recursive Newton-Euler algorithm (4.4, Siciliano et al. section 7.5).

Conventions: q = (theta1, d2, d3); vectors are expressed in DH frame 0 unless a
name says otherwise (``com_positions_local`` gives p_li^i in frame i); gravity
g0 = (0, -g, 0) in frame 0 (y0 = z_b points up). Derivatives of B and U are
taken by complex-step differentiation, d f/dq_k = Im f(q + i h e_k) / h, which has
no subtractive cancellation and is exact to rounding: the functions on that path
(dh_fk, com_positions, partial_jacobians, inertia, potential_energy) accept complex q.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .description import RppParameters

Array = np.ndarray

#: Joint types in the order (theta1, d2, d3): True for revolute.
REVOLUTE: tuple[bool, bool, bool] = (True, False, False)

_COMPLEX_STEP = 1e-30


# --- kinematics (sections 2.1, 3.1) ---------------------------------------------
def dh_transform(d: complex, theta: complex, a: float, alpha: float) -> Array:
    """H_i^{i-1} of one DH row (section 2.1): Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def dh_rows(params: RppParameters, q: Array) -> list[tuple[complex, complex, float, float]]:
    """The DH table (d, theta, a, alpha) of section 2.1 at q, rows b-0, 0-1, 1-2, 2-3
    (with robot.md's fix of the typos: d = l2 + d2 and l3 + d3)."""
    theta1, d2, d3 = q
    half_pi = math.pi / 2.0
    return [
        (params.l0, 0.0, 0.0, half_pi),
        (0.0, theta1, params.l1, 0.0),
        (params.l2 + d2, -half_pi, 0.0, -half_pi),
        (params.l3 + d3, half_pi, 0.0, 0.0),
    ]


@dataclass(frozen=True)
class DhFk:
    """Forward kinematics as DH products (section 2.1).

    ``H_b0`` is H_0^b; ``H_0i[i]`` is H_i^0 for i = 0..3 (H_0^0 = I); frame e = frame 3,
    so ``H_e0`` = H_3^0 and ``H_eb`` = H_0^b H_3^0.
    """

    H_b0: Array
    H_0i: tuple[Array, Array, Array, Array]
    H_e0: Array
    H_eb: Array


def dh_fk(params: RppParameters, q: Array) -> DhFk:
    """H_0^b, the partial products H_i^0 = H_1^0 ... H_i^{i-1}, H_e^0 and H_e^b (section 2.1)."""
    transforms = [dh_transform(*row) for row in dh_rows(params, q)]
    H_0i = [np.eye(4, dtype=transforms[1].dtype)]
    for h in transforms[1:]:
        H_0i.append(H_0i[-1] @ h)
    H_b0 = transforms[0]
    return DhFk(H_b0=H_b0, H_0i=(H_0i[0], H_0i[1], H_0i[2], H_0i[3]), H_e0=H_0i[3], H_eb=H_b0 @ H_0i[3])


def report_H_eb(params: RppParameters, q: Array) -> Array:
    """The report's closed form of H_e^b(q) (section 2.1)."""
    theta1, d2, d3 = q
    c1, s1 = math.cos(theta1), math.sin(theta1)
    reach = params.l1 + params.l3 + d3
    return np.array([
        [0.0, -s1, c1, c1 * reach],
        [1.0, 0.0, 0.0, -params.l2 - d2],
        [0.0, c1, s1, s1 * reach + params.l0],
        [0.0, 0.0, 0.0, 1.0],
    ])


def report_H_e0(params: RppParameters, q: Array) -> Array:
    """The report's closed form of H_e^0(q) (section 2.1)."""
    theta1, d2, d3 = q
    c1, s1 = math.cos(theta1), math.sin(theta1)
    reach = params.l1 + params.l3 + d3
    return np.array([
        [0.0, -s1, c1, c1 * reach],
        [0.0, c1, s1, s1 * reach],
        [-1.0, 0.0, 0.0, params.l2 + d2],
        [0.0, 0.0, 0.0, 1.0],
    ])


def report_J_b(params: RppParameters, q: Array) -> Array:
    """The report's 6x3 geometric Jacobian [J_P; J_O] in frame b (section 3.1)."""
    theta1, _, d3 = q
    c1, s1 = math.cos(theta1), math.sin(theta1)
    reach = params.l1 + params.l3 + d3
    return np.array([
        [-s1 * reach, 0.0, c1],
        [0.0, -1.0, 0.0],
        [c1 * reach, 0.0, s1],
        [0.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
    ])


def report_J_0(params: RppParameters, q: Array) -> Array:
    """The report's 6x3 geometric Jacobian [J_P; J_O] in frame 0 (section 3.1)."""
    theta1, _, d3 = q
    c1, s1 = math.cos(theta1), math.sin(theta1)
    reach = params.l1 + params.l3 + d3
    return np.array([
        [-s1 * reach, 0.0, c1],
        [c1 * reach, 0.0, s1],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
    ])


# --- inertial data (section 4, robot.md) ----------------------------------------
def com_positions_local(params: RppParameters) -> tuple[Array, Array, Array]:
    """p_li^i, the centre of mass of link i in DH frame i (section 4):
    (-l1/2, 0, 0), (0, l2/2, 0), (0, 0, -l3/2)."""
    return (
        np.array([-params.l1 / 2.0, 0.0, 0.0]),
        np.array([0.0, params.l2 / 2.0, 0.0]),
        np.array([0.0, 0.0, -params.l3 / 2.0]),
    )


def link_inertia_tensors(params: RppParameters) -> tuple[Array, Array, Array]:
    """I_li^i, the inertia tensor of link i about its centre of mass, in DH frame i.

    Solids of robot.md (the report's printed cylinder formula of section 4.2 is
    garbled): link 1 a cylinder with its axis along x1; link 2 a square beam along
    joint 2's axis z1 = -y2; link 3 a square beam along z3.
    """
    m1, m2, m3 = params.m1, params.m2, params.m3
    cyl_axial = m1 * params.r1**2 / 2.0
    cyl_trans = m1 * (3.0 * params.r1**2 + params.l1**2) / 12.0
    beam2_axial = m2 * 2.0 * params.b2**2 / 12.0
    beam2_trans = m2 * (params.b2**2 + params.l2**2) / 12.0
    beam3_axial = m3 * 2.0 * params.b3**2 / 12.0
    beam3_trans = m3 * (params.b3**2 + params.l3**2) / 12.0
    return (
        np.diag([cyl_axial, cyl_trans, cyl_trans]),
        np.diag([beam2_trans, beam2_axial, beam2_trans]),
        np.diag([beam3_trans, beam3_trans, beam3_axial]),
    )


def _masses(params: RppParameters) -> tuple[float, float, float]:
    return (params.m1, params.m2, params.m3)


def gravity_vector_0(params: RppParameters) -> Array:
    """g0 = (0, -g, 0): gravity in frame 0 (section 4.1)."""
    return np.array([0.0, -params.g, 0.0])


def com_positions(params: RppParameters, q: Array) -> list[Array]:
    """p_li = R_i^0 p_li^i + o_i^0, the centres of mass in frame 0 (section 4)."""
    H_0i = dh_fk(params, q).H_0i
    return [H_0i[i][:3, :3] @ p + H_0i[i][:3, 3] for i, p in enumerate(com_positions_local(params), start=1)]


def partial_jacobians(params: RppParameters, q: Array) -> list[tuple[Array, Array]]:
    """(J_P^{li}, J_O^{li}) of each link in frame 0 (section 4.2): column j is
    z_{j-1} x (p_li - p_{j-1}), z_{j-1} for a revolute joint, z_{j-1}, 0 for a
    prismatic one, and zero for j > i."""
    H_0i = dh_fk(params, q).H_0i
    jacobians = []
    for i, p_li in enumerate(com_positions(params, q), start=1):
        dtype = np.result_type(p_li, float)
        J_P = np.zeros((3, 3), dtype=dtype)
        J_O = np.zeros((3, 3), dtype=dtype)
        for j in range(i):
            z = H_0i[j][:3, 2]
            if REVOLUTE[j]:
                J_P[:, j] = np.cross(z, p_li - H_0i[j][:3, 3])
                J_O[:, j] = z
            else:
                J_P[:, j] = z
        jacobians.append((J_P, J_O))
    return jacobians


# --- Lagrangian model (sections 4.1-4.3) -----------------------------------------
def inertia(params: RppParameters, q: Array) -> Array:
    """B(q) = sum_i m_li J_P^{li T} J_P^{li} + J_O^{li T} R_i I_li^i R_i^T J_O^{li} (section 4.2)."""
    H_0i = dh_fk(params, q).H_0i
    B = np.zeros((3, 3), dtype=np.result_type(H_0i[1], float))
    for i, (m, I_i, (J_P, J_O)) in enumerate(
            zip(_masses(params), link_inertia_tensors(params), partial_jacobians(params, q)), start=1):
        R = H_0i[i][:3, :3]
        B = B + m * J_P.T @ J_P + J_O.T @ R @ I_i @ R.T @ J_O
    return B


def complex_step(f: Callable[[Array], Any], q: Array) -> Array:
    """[df/dq_k]_k by complex step: exact to rounding for f analytic in q."""
    q = np.asarray(q, dtype=float)
    columns = []
    for k in range(q.size):
        qc = q.astype(complex)
        qc[k] += 1j * _COMPLEX_STEP
        columns.append(np.imag(f(qc)) / _COMPLEX_STEP)
    return np.stack(columns)


def inertia_derivatives(params: RppParameters, q: Array) -> Array:
    """dB[k] = dB/dq_k (3x3x3), by complex-step differentiation of :func:`inertia`."""
    return complex_step(lambda qc: inertia(params, qc), q)


def christoffel(params: RppParameters, q: Array) -> Array:
    """c_ijk = 1/2 (db_ij/dq_k + db_ik/dq_j - db_jk/dq_i), Christoffel symbols of the
    first kind (section 4.3), indexed [i, j, k]."""
    dB = inertia_derivatives(params, q)  # dB[k, i, j] = d b_ij / d q_k
    return 0.5 * (np.einsum("kij->ijk", dB) + np.einsum("jik->ijk", dB) - dB)


def coriolis(params: RppParameters, q: Array, qd: Array) -> Array:
    """C(q, qd) with c_ij = sum_k c_ijk qd_k (section 4.3, eq. 1); Bdot - 2C is skew."""
    return christoffel(params, q) @ np.asarray(qd, dtype=float)


def potential_energy(params: RppParameters, q: Array) -> float | complex:
    """U = -sum_i m_li g0^T p_li, heights relative to frame 0 (section 4.1)."""
    g0 = gravity_vector_0(params)
    return -sum(m * g0 @ p for m, p in zip(_masses(params), com_positions(params, q)))


def report_potential_energy(params: RppParameters, q: Array) -> float:
    """The report's closed form (section 4.1):
    U = g s1 (l1 m1 + 2 l1 m2 + 2 l1 m3 + l3 m3 + 2 d3 m3) / 2."""
    theta1, _, d3 = q
    p = params
    return p.g * math.sin(theta1) * (p.l1 * p.m1 + 2 * p.l1 * p.m2 + 2 * p.l1 * p.m3 + p.l3 * p.m3
                                     + 2 * d3 * p.m3) / 2.0


def gravity(params: RppParameters, q: Array) -> Array:
    """g(q) = dU/dq (section 4.3), by complex-step differentiation of U."""
    return complex_step(lambda qc: potential_energy(params, qc), q)


def kinetic_energy(params: RppParameters, q: Array, qd: Array) -> float:
    """T = 1/2 qd^T B(q) qd (section 4.2)."""
    qd = np.asarray(qd, dtype=float)
    return float(0.5 * qd @ inertia(params, q) @ qd)


def inverse_dynamics(params: RppParameters, q: Array, qd: Array, qdd: Array) -> Array:
    """tau = B(q) qdd + C(q, qd) qd + g(q) (section 4.3), from the Lagrangian terms."""
    return inertia(params, q) @ qdd + coriolis(params, q, qd) @ qd + gravity(params, q)


# --- recursive Newton-Euler (section 4.4) -----------------------------------------
def ne(params: RppParameters, q: Array, qd: Array, qdd: Array, g0: Array) -> Array:
    """tau = NE(q, qd, qdd, g0): Siciliano's recursive Newton-Euler in the current frames.

    Forward recursion (links 1..3) of omega_i, omegadot_i, pdd_i, pdd_Ci; backward
    recursion of f_i, mu_i (force and moment of link i-1 on link i, about o_{i-1});
    tau_i = mu_i^T z_{i-1} (revolute) or f_i^T z_{i-1} (prismatic). ``g0`` is gravity
    in frame 0: g = NE(q, 0, 0, g0), C qd = NE(q, qd, 0, 0), B e_i = NE(q, 0, e_i, 0).
    """
    q, qd, qdd, g0 = (np.asarray(v, dtype=float) for v in (q, qd, qdd, g0))
    z = np.array([0.0, 0.0, 1.0])
    transforms = [dh_transform(*row) for row in dh_rows(params, q)[1:]]  # H_i^{i-1}, i = 1..3
    rotations = [h[:3, :3] for h in transforms]  # R_i^{i-1}
    r_prev = [R.T @ h[:3, 3] for R, h in zip(rotations, transforms)]  # r_{i-1,i}^i
    r_com = com_positions_local(params)  # r_{i,Ci}^i
    inertias = link_inertia_tensors(params)
    masses = _masses(params)

    omega, omegad, pdd = np.zeros(3), np.zeros(3), -g0
    omegas, omegads, pdd_cs = [], [], []
    for i in range(3):
        R_T = rotations[i].T
        if REVOLUTE[i]:
            omega_i = R_T @ (omega + qd[i] * z)
            omegad_i = R_T @ (omegad + qdd[i] * z + qd[i] * np.cross(omega, z))
            pdd_i = (R_T @ pdd + np.cross(omegad_i, r_prev[i])
                     + np.cross(omega_i, np.cross(omega_i, r_prev[i])))
        else:
            omega_i = R_T @ omega
            omegad_i = R_T @ omegad
            pdd_i = (R_T @ (pdd + qdd[i] * z) + 2.0 * qd[i] * np.cross(omega_i, R_T @ z)
                     + np.cross(omegad_i, r_prev[i]) + np.cross(omega_i, np.cross(omega_i, r_prev[i])))
        omegas.append(omega_i)
        omegads.append(omegad_i)
        pdd_cs.append(pdd_i + np.cross(omegad_i, r_com[i]) + np.cross(omega_i, np.cross(omega_i, r_com[i])))
        omega, omegad, pdd = omega_i, omegad_i, pdd_i

    tau = np.zeros(3)
    f_next, mu_next, R_next = np.zeros(3), np.zeros(3), np.eye(3)  # f_4, mu_4 = 0 (no contact)
    for i in reversed(range(3)):
        f_i = R_next @ f_next + masses[i] * pdd_cs[i]
        mu_i = (-np.cross(f_i, r_prev[i] + r_com[i]) + R_next @ mu_next + np.cross(R_next @ f_next, r_com[i])
                + inertias[i] @ omegads[i] + np.cross(omegas[i], inertias[i] @ omegas[i]))
        z_prev = rotations[i].T @ z  # z_{i-1} in frame i
        tau[i] = (mu_i if REVOLUTE[i] else f_i) @ z_prev
        f_next, mu_next, R_next = f_i, mu_i, rotations[i]
    return tau
