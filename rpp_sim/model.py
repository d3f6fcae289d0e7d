"""Kinematics and dynamics of the RPP arm (and the 1-DoF link), computed by Pinocchio.

The report's HW1-HW5 (sections 2-4.5) as functions of the state: forward and
inverse kinematics, Jacobians, B(q), C(q, qdot), g(q), friction, energies,
inverse dynamics (RNEA), forward dynamics (ABA) and the operational-space model.

Pinocchio's Model/Data split is kept: an :class:`ArmModel` owns one immutable
``pin.Model`` and one ``pin.Data`` workspace, so every user (simulator,
controller, test) builds its own instance; instances are not thread-safe.
Conventions: joint order (theta1, d2, d3); the operational space is the position
of the end effector in frame 0, where the report presents all its results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
import pinocchio as pin

from .description import JOINT_NAMES, Link1DofParameters, RppParameters, link1dof_urdf, rpp_urdf

Array = np.ndarray


class IKError(ValueError):
    """An inverse-kinematics target that is unreachable or outside the joint limits."""


FRAMES = ("0", "b")


def _check_frame(frame: str) -> str:
    if frame not in FRAMES:
        raise ValueError(f"frame must be '0' (DH frame 0) or 'b' (base frame), got {frame!r}")
    return frame


#: Pinocchio's order of a body's 10 inertial parameters (``Inertia.toDynamicParameters``).
_INERTIAL_SUFFIXES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")


def _qr_pivoted(a: Array) -> tuple[Array, Array]:
    """R and the permutation of A P = Q R (Householder QR with column pivoting, numpy only).

    A tall A is first reduced to its square R factor (same column relations, same norms).
    """
    r = np.array(np.linalg.qr(a, mode="r") if a.shape[0] > a.shape[1] else a, dtype=float)
    m, n = r.shape
    perm = np.arange(n)
    for k in range(min(m, n)):
        norms = np.einsum("ij,ij->j", r[k:, k:], r[k:, k:])
        # Among (numerically) equal norms take the first column: ties are common (identical
        # columns of different bodies) and this keeps the choice deterministic and readable.
        j = k + int(np.flatnonzero(norms >= norms.max() * (1.0 - 1e-9))[0])
        r[:, [k, j]] = r[:, [j, k]]
        perm[[k, j]] = perm[[j, k]]
        x = r[k:, k]
        alpha = -math.copysign(float(np.linalg.norm(x)), float(x[0]))
        v = x.copy()
        v[0] -= alpha
        nv = float(np.linalg.norm(v))
        if nv == 0.0:
            continue
        v /= nv
        r[k:, k:] -= 2.0 * np.outer(v, v @ r[k:, k:])
    return np.triu(r[:n] if m >= n else r), perm


@dataclass(frozen=True)
class BaseParameters:
    """The identifiable (base) parameters beta = matrix @ pi of a regressor (report 5.10).

    ``Y(q, qd, qd_r, qdd_r) @ pi == regressor(Y) @ beta`` at every state: each beta_k is
    one independent parameter plus the dependent ones regrouped onto it.
    """

    names: tuple[str, ...]
    """The names of the full pi."""
    independent: tuple[int, ...]
    """Columns of Y (entries of pi) kept: one per base parameter."""
    matrix: Array
    """(r, p) map from pi to beta."""
    values: Array
    """beta of the model that computed it."""
    unidentifiable: tuple[str, ...]
    """Parameters whose regressor column is zero: they appear in no combination."""

    @property
    def rank(self) -> int:
        return len(self.independent)

    def of(self, pi: Array) -> Array:
        """beta = matrix @ pi for another parameter vector."""
        return self.matrix @ np.asarray(pi, dtype=float)

    def regressor(self, y: Array) -> Array:
        """Y_base: the independent columns of a full regressor Y."""
        return y[:, list(self.independent)]

    def combinations(self, digits: int = 6) -> list[str]:
        """Each beta_k as text, e.g. ``link2.m + link3.m``."""
        out = []
        for row in self.matrix:
            terms = []
            for j in np.flatnonzero(row):
                c = float(row[j])
                mag = "" if abs(abs(c) - 1.0) < 1e-12 else f"{abs(c):.{digits}g} "
                sign = "-" if c < 0 else "+"
                terms.append((sign, mag + self.names[j]))
            text = ("-" if terms[0][0] == "-" else "") + terms[0][1]
            out.append(text + "".join(f" {sg} {t}" for sg, t in terms[1:]))
        return out


class ArmModel:
    """Joint-space dynamics of a fixed-base arm described by a URDF string.

    Model (section 4.3): ``B(q) qdd + C(q, qd) qd + F_v qd + F_s sign(qd) + g(q) = tau - J^T h_e``.
    Friction coefficients are the URDF's joint ``damping`` (F_v) and ``friction`` (F_s).
    """

    def __init__(self, urdf: str, joint_names: tuple[str, ...]) -> None:
        self.urdf = urdf
        self.model: pin.Model = pin.buildModelFromXML(urdf)
        names = tuple(self.model.names[1:])
        if names != tuple(joint_names):
            raise ValueError(f"URDF joints {names} do not match the expected {tuple(joint_names)}")
        self.data: pin.Data = self.model.createData()
        self.joint_names = tuple(joint_names)
        self.nq = self.model.nq
        self.fv: Array = np.array(self.model.damping, dtype=float)
        self.fs: Array = np.array(self.model.friction, dtype=float)
        self.q_min: Array = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_max: Array = np.array(self.model.upperPositionLimit, dtype=float)
        self._zero = np.zeros(self.nq)
        self._eye = np.eye(self.nq)

    # --- joint-space dynamics (sections 4.2-4.4) -------------------------------
    def inertia(self, q: Array) -> Array:
        """B(q), the joint-space inertia matrix (CRBA), symmetric positive definite."""
        pin.crba(self.model, self.data, q)
        m = self.data.M
        return np.triu(m) + np.triu(m, 1).T

    def coriolis(self, q: Array, qdot: Array) -> Array:
        """C(q, qd) built from the Christoffel symbols of B, so that Bdot - 2C is skew-symmetric."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qdot).copy()

    def gravity(self, q: Array) -> Array:
        """g(q) = dU/dq, the generalized gravity torques."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def nonlinear_effects(self, q: Array, qdot: Array) -> Array:
        """n(q, qd) = C(q, qd) qd + g(q) (without friction)."""
        return pin.nonLinearEffects(self.model, self.data, q, qdot).copy()

    def friction(self, qdot: Array) -> Array:
        """F_v qd + F_s sign(qd), the friction torques of section 4.3."""
        return self.fv * qdot + self.fs * np.sign(qdot)

    def inverse_dynamics(self, q: Array, qdot: Array, qddot: Array) -> Array:
        """tau = B qdd + C qd + g (RNEA, section 4.4), without friction or contact."""
        return pin.rnea(self.model, self.data, q, qdot, qddot).copy()

    def forward_dynamics(self, q: Array, qdot: Array, tau: Array, *, tau_ext: Array | None = None,
                         with_friction: bool = True) -> Array:
        """qdd from the full model (ABA): B qdd = tau + tau_ext - C qd - g - friction.

        ``tau_ext`` is the joint torque of external forces, e.g. ``-J^T h_e`` of contact.
        """
        total = np.asarray(tau, dtype=float)
        if tau_ext is not None:
            total = total + tau_ext
        if with_friction:
            total = total - self.friction(qdot)
        return pin.aba(self.model, self.data, q, qdot, total).copy()

    def kinetic_energy(self, q: Array, qdot: Array) -> float:
        """T = 1/2 qd^T B(q) qd (section 4.2)."""
        return float(pin.computeKineticEnergy(self.model, self.data, q, qdot))

    def potential_energy(self, q: Array) -> float:
        """U = -sum m_i g0^T p_li, heights measured from the base frame b's origin."""
        return float(pin.computePotentialEnergy(self.model, self.data, q))

    # --- linear parametrization (report 5.10, adaptive control) ----------------
    def dynamic_parameter_names(self, friction: bool = True) -> tuple[str, ...]:
        """Names of pi (report 5.10): per body, Pinocchio's 10 inertial parameters
        ``<body>.m, .mcx, .mcy, .mcz, .Ixx, .Ixy, .Iyy, .Ixz, .Iyz, .Izz`` (first moment and
        inertia about the joint frame's origin, in that frame), then ``fv_<joint>`` if ``friction``."""
        names = [f"{body}.{s}" for body in self._body_names for s in _INERTIAL_SUFFIXES]
        if friction:
            names += [f"fv_{j}" for j in self.joint_names]
        return tuple(names)

    def dynamic_parameters(self, friction: bool = True) -> Array:
        """This model's own pi (report 5.10), so that Y(q, qd, qd, qdd) pi = tau_RNEA + F_v qd
        (viscous friction only: Coulomb friction F_s sign(qd) is not linear in a regressor)."""
        inertial = [self.model.inertias[i].toDynamicParameters() for i in range(1, self.model.njoints)]
        return np.concatenate(inertial + ([self.fv] if friction else []))

    def slotine_li_regressor(self, q: Array, qdot: Array, qdot_r: Array, qdd_r: Array,
                             friction: bool = True) -> Array:
        """Y (nq x p) of Slotine-Li (report 5.10): Y pi = B(q) qdd_r + C(q, qd) qd_r + g(q) [+ F_v qd_r].

        C is the Christoffel matrix, for which C(q, a) b = C(q, b) a, so from Pinocchio's
        RNEA regressor: Y = Y_rnea(q, 0, qdd_r) + [Y_rnea(q, qd + qd_r, 0) - Y_rnea(q, qd - qd_r, 0)] / 4.
        Y depends on the kinematics only, not on the masses and inertias.
        """
        m, d, z = self.model, self.data, self._zero
        # Each call returns a fresh array (a copy of data.jointTorqueRegressor): safe to update in
        # place. For nq = 1 the binding returns it 1-D (a 1 x p Eigen row): reshape (a view).
        y = pin.computeJointTorqueRegressor(m, d, q, qdot + qdot_r, z).reshape(self.nq, -1)
        y -= pin.computeJointTorqueRegressor(m, d, q, qdot - qdot_r, z)
        y *= 0.25
        y += pin.computeJointTorqueRegressor(m, d, q, z, qdd_r)
        return np.concatenate((y, self._eye * qdot_r), axis=1) if friction else y

    def base_parameters(self, friction: bool = True, samples: int = 200, seed: int = 0) -> "BaseParameters":
        """The identifiable combinations beta = pi_1 + K pi_2 of pi (report 5.10), with
        Y pi = Y[:, independent] beta for every state.

        Y is stacked at ``samples`` seeded random states (q within the joint limits clipped to +-pi, qd,
        qd_r, qdd_r ~ N(0, 1)); QR with column pivoting, W P = Q [R11 R12], gives the rank r,
        the independent columns (the first r pivots) and K = R11^-1 R12 (|K| < 1e-10 zeroed).
        """
        rng = np.random.default_rng(seed)
        lo = np.maximum(self.q_min, -math.pi)
        hi = np.minimum(self.q_max, math.pi)
        rows = []
        for _ in range(samples):
            q = rng.uniform(lo, hi)
            qdot, qdot_r, qdd_r = rng.normal(size=(3, self.nq))
            rows.append(self.slotine_li_regressor(q, qdot, qdot_r, qdd_r, friction))
        w = np.vstack(rows)
        names = self.dynamic_parameter_names(friction)
        r, perm = _qr_pivoted(w)
        diag = np.abs(np.diag(r))
        tol = max(w.shape) * np.finfo(float).eps * (diag[0] if diag.size else 0.0)
        rank = int(np.sum(diag > tol))
        k = np.linalg.solve(r[:rank, :rank], r[:rank, rank:])
        k[np.abs(k) < 1e-10] = 0.0
        # Keep the independent columns, and the regrouped ones, in the natural order of pi.
        order = np.argsort(perm[:rank])
        independent = perm[:rank][order]
        dependent = perm[rank:]
        k = k[order]
        matrix = np.zeros((rank, len(names)))
        matrix[np.arange(rank), independent] = 1.0
        matrix[:, dependent] = k
        col_norm = np.linalg.norm(w, axis=0)
        absent = tuple(names[j] for j in sorted(dependent) if col_norm[j] <= tol)
        return BaseParameters(names=names, independent=tuple(int(j) for j in independent),
                              matrix=matrix, values=matrix @ self.dynamic_parameters(friction),
                              unidentifiable=absent)

    @property
    def _body_names(self) -> tuple[str, ...]:
        """The name of the body moved by each joint (its first BODY frame), for parameter names."""
        names = []
        for i in range(1, self.model.njoints):
            body = next((f.name for f in self.model.frames if f.type == pin.FrameType.BODY
                         and f.parentJoint == i and self.model.frames[f.parentFrame].type == pin.FrameType.JOINT),
                        self.model.names[i])
            names.append(body)
        return tuple(names)

    def check_state(self, q: Array, qdot: Array | None = None) -> None:
        """Raise ValueError unless q (and qdot) are finite vectors of the right size."""
        for name, v in (("q", q), ("qdot", qdot)):
            if v is None:
                continue
            v = np.asarray(v)
            if v.shape != (self.nq,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be {self.nq} finite numbers, got {v!r}")


class RppModel(ArmModel):
    """The RPP arm: :class:`ArmModel` plus its kinematics (sections 2-3) and the
    operational-space model of section 4.5."""

    def __init__(self, params: RppParameters | None = None) -> None:
        self.params = params or RppParameters()
        super().__init__(rpp_urdf(self.params), JOINT_NAMES)
        self.frame_ids = {f.name: i for i, f in enumerate(self.model.frames)}
        self._ee = self.frame_ids["ee"]
        self._frame0 = self.frame_ids["frame0"]
        # H_0^b is constant (a fixed joint): read it once from the model at any q.
        pin.framesForwardKinematics(self.model, self.data, np.zeros(3))
        self.H_b0: Array = self.data.oMf[self._frame0].homogeneous.copy()
        self.R_b0: Array = self.H_b0[:3, :3].copy()

    @classmethod
    def from_yaml(cls, path: str | None = None) -> "RppModel":
        return cls(RppParameters.from_yaml(path))

    # --- kinematics (sections 2, 3) -------------------------------------------
    def frame_pose(self, q: Array, frame: str = "ee", relative_to: str = "base_link") -> Array:
        """4x4 homogeneous transform of a named frame (``frame0``, ``frame1``..``frame3``,
        ``link1``..``link3``, ``ee``) in ``base_link`` (frame b) or ``frame0``."""
        pin.framesForwardKinematics(self.model, self.data, q)
        h = self.data.oMf[self.frame_ids[frame]].homogeneous
        if relative_to == "base_link":
            return h.copy()
        if relative_to == "frame0":
            return np.linalg.solve(self.H_b0, h)
        raise ValueError(f"relative_to must be 'base_link' or 'frame0', got {relative_to!r}")

    def fk(self, q: Array, frame: str = "0") -> Array:
        """H_e^b (``frame='b'``) or H_e^0 (``frame='0'``) of section 2.1."""
        return self.frame_pose(q, "ee", "frame0" if _check_frame(frame) == "0" else "base_link")

    def ee_position(self, q: Array) -> Array:
        """x = p_e^0: the operational-space position of the end effector in frame 0."""
        return self.fk(q, "0")[:3, 3]

    def ik(self, p: Array, frame: str = "0", branch: int = 1, check_limits: bool = True) -> Array:
        """The report's closed inverse kinematics (section 2.2) of an end-effector position.

        ``p`` is p_e^0 (``frame='0'``) or p_e^b (``frame='b'``). ``branch=+1`` takes
        l1 + l3 + d3 = +sqrt(x^2 + y^2) (in frame 0), ``-1`` the negative root, which
        flips theta1 by pi and always needs d3 < -(l1 + l3) - so it is never within
        this arm's limits. Raises :class:`IKError` naming the target and the violated limit.
        """
        p = np.asarray(p, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise IKError(f"IK target must be 3 finite numbers, got {p!r}")
        if branch not in (1, -1):
            raise IKError(f"branch must be +1 or -1, got {branch!r}")
        p0 = self.R_b0.T @ (p - self.H_b0[:3, 3]) if _check_frame(frame) == "b" else p
        x, y, z = p0
        radius = math.hypot(x, y)
        if radius == 0.0:
            raise IKError(f"IK target {p.tolist()} (frame {frame}) lies on joint 1's axis: theta1 is undefined")
        theta1 = math.atan2(branch * y, branch * x)
        d2 = z - self.params.l2
        d3 = branch * radius - self.params.l1 - self.params.l3
        q = np.array([theta1, d2, d3])
        if check_limits:
            for i, name in enumerate(self.joint_names):
                if not (self.q_min[i] - 1e-12 <= q[i] <= self.q_max[i] + 1e-12):
                    raise IKError(
                        f"IK target {p.tolist()} (frame {frame}, branch {branch:+d}) needs {name} = {q[i]:.6g}, "
                        f"outside its limits [{self.q_min[i]:g}, {self.q_max[i]:g}]")
        return q

    def geometric_jacobian(self, q: Array, frame: str = "0") -> Array:
        """6x3 geometric Jacobian [J_P; J_O] of the end effector, expressed in frame 0 or b (section 3.1)."""
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        j_b = pin.getFrameJacobian(self.model, self.data, self._ee, pin.LOCAL_WORLD_ALIGNED)
        if _check_frame(frame) == "b":
            return j_b.copy()
        rot = self.R_b0.T
        return np.vstack([rot @ j_b[:3], rot @ j_b[3:]])

    def analytical_jacobian(self, q: Array) -> Array:
        """J_A = dx/dq, 3x3, for the position task space in frame 0 (section 3.2).

        det J_A = l1 + l3 + d3 > 0 on the whole joint range: never singular.
        """
        return self.geometric_jacobian(q, "0")[:3]

    def analytical_jacobian_dot(self, q: Array, qdot: Array) -> Array:
        """d/dt J_A(q), so that xdd = J_A qdd + Jdot_A qd."""
        pin.computeJointJacobiansTimeVariation(self.model, self.data, q, qdot)
        pin.updateFramePlacements(self.model, self.data)
        dj_b = pin.getFrameJacobianTimeVariation(self.model, self.data, self._ee, pin.LOCAL_WORLD_ALIGNED)
        return self.R_b0.T @ dj_b[:3]

    def ee_velocity(self, q: Array, qdot: Array) -> Array:
        """xdot = J_A(q) qd in frame 0."""
        return self.analytical_jacobian(q) @ qdot

    # --- operational space (section 4.5) --------------------------------------
    def operational_space(self, q: Array, qdot: Array) -> tuple[Array, Array, Array]:
        """(B_A, C_A xdot, g_A) of section 4.5 for the 3-D position task space:
        B_A = J_A^-T B J_A^-1, C_A xdot = J_A^-T C qd - B_A Jdot_A qd, g_A = J_A^-T g."""
        j = self.analytical_jacobian(q)
        j_inv = np.linalg.inv(j)
        b_a = j_inv.T @ self.inertia(q) @ j_inv
        c_a_xdot = j_inv.T @ (self.coriolis(q, qdot) @ qdot) - b_a @ (self.analytical_jacobian_dot(q, qdot) @ qdot)
        g_a = j_inv.T @ self.gravity(q)
        return b_a, c_a_xdot, g_a


class Link1DofModel(ArmModel):
    """The 1-DoF link under gravity of the adaptive experiment (section 5.10)."""

    def __init__(self, params: Link1DofParameters | None = None) -> None:
        self.params = params or Link1DofParameters()
        super().__init__(link1dof_urdf(self.params), ("q",))

    # --- the report's closed-form parametrization (section 5.10) ---------------
    def dynamic_parameter_names(self, friction: bool = True) -> tuple[str, ...]:
        """("I", "F", "G") of I qdd + F qd + G sin q = tau (report 5.10); ("I", "G") without friction."""
        return ("I", "F", "G") if friction else ("I", "G")

    def dynamic_parameters(self, friction: bool = True) -> Array:
        """pi = (I, F, G) (report 5.10): I about the joint axis, F = the URDF damping, G = m g d."""
        i, g = self.params.inertia, self.params.gravity_coefficient
        return np.array([i, float(self.fv[0]), g] if friction else [i, g])

    def slotine_li_regressor(self, q: Array, qdot: Array, qdot_r: Array, qdd_r: Array,
                             friction: bool = True) -> Array:
        """Y = [qdd_r, qd_r, sin q] (report 5.10; [qdd_r, sin q] without friction): C = 0 and
        g(q) = G sin q, the link hanging at q = 0."""
        s = math.sin(q[0])
        return np.array([[qdd_r[0], qdot_r[0], s]] if friction else [[qdd_r[0], s]])


#: The robots a node can be built for (parameter ``robot``): the RPP arm and the 1-DoF link.
ROBOTS = ("rpp", "link1dof")


def load_model(robot: str = "rpp", parameters_file: str | None = None,
               mass_scale: "tuple[float, ...] | list[float] | None" = None) -> ArmModel:
    """The model of ``robot`` from its parameter YAML (empty/None: the one in ``config/``),
    with the link masses scaled by ``mass_scale`` (one factor per link) when given: the
    simulator builds the true model, a controller possibly a wrong one (report 5.2.1)."""
    if robot == "rpp":
        params = RppParameters.from_yaml(parameters_file or None)
        # (with_mass_scale validates the length at run time; cast only quiets the static type.)
        return RppModel(params if mass_scale is None
                        else params.with_mass_scale(cast("tuple[float, float, float]", mass_scale)))
    if robot == "link1dof":
        link = Link1DofParameters.from_yaml(parameters_file or None)
        return Link1DofModel(link if mass_scale is None
                             else link.with_mass_scale(cast("tuple[float, ...]", mass_scale)))
    raise ValueError(f"robot must be one of {ROBOTS}, got {robot!r}")
