"""Motion control in the operational space (report 5.3, 5.4): the end-effector position
x in frame 0, J_A the 3x3 analytical Jacobian (never singular within the joint limits:
det J_A = l1 + l3 + d3 > 0, so J_A^-1 replaces the report's pinv)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from rpp_sim.model import RppModel

from ..trajectory import CartesianReference
from .base import TUNING_OPTION, ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState, tuned, tuning_gains


class OperationalPDGravity(ControlLaw):
    """Operational-space PD with gravity compensation (section 5.3):
    tau = g(.) + J_A^T K_P x_tilde - J_A^T K_D J_A qdot, x_tilde = x_d - x.

    ``gravity_compensation``: ``measured`` g(q) (x -> x_d exactly), ``desired`` g(q_d) with
    q_d = IK(x_d) (section 5.3, fixed compensation), ``none`` (section 5.3.1: at rest
    J_A^T K_P (x_d - x) = g(q), an offset). The D term damps the measured end-effector
    velocity, as the report's regulation law does.
    """

    name = "operational_pd"
    space = "operational"
    gains = (
        GainSpec("kp", (700.0, 700.0, 700.0), description="K_P per frame-0 axis, N/m"),
        GainSpec("kd", (50.0, 50.0, 50.0), description="K_D per frame-0 axis, N s/m"),
    )
    options = (OptionSpec("gravity_compensation", "measured", ("measured", "desired", "none"),
                          "which g the law adds: g(q), g(IK(x_d)) or nothing"),)

    def compute(self, model: RppModel, state: RobotState, ref: CartesianReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: Any) -> LawOutput:
        jac = model.analytical_jacobian(state.q)
        xdot = jac @ state.qdot
        x_tilde = ref.x - model.ee_position(state.q)
        tau = jac.T @ (gains["kp"] * x_tilde - gains["kd"] * xdot)
        mode = options["gravity_compensation"]
        if mode == "measured":
            tau = tau + model.gravity(state.q)
        elif mode == "desired":
            tau = tau + model.gravity(model.ik(ref.x, check_limits=False))
        return LawOutput(tau, x_tilde, ref.xdot - xdot)


class OperationalInverseDynamics(ControlLaw):
    """Operational-space inverse dynamics (section 5.4): tau = B(q) y + n(q, qdot) with
    y = J_A^-1 (xdd_d + K_D xdot_tilde + K_P x_tilde - Jdot_A qdot). With an exact model
    each frame-0 axis obeys x~'' + K_D x~' + K_P x~ = 0. ``tuning: natural_frequency``
    sets K_P = omega_n^2, K_D = 2 zeta omega_n per axis.
    """

    name = "operational_inverse_dynamics"
    space = "operational"
    gains = (
        GainSpec("kp", (700.0, 900.0, 700.0), description="K_P per frame-0 axis, 1/s^2"),
        GainSpec("kd", (50.0, 70.0, 50.0), description="K_D per frame-0 axis, 1/s"),
        *tuning_gains((700.0, 900.0, 700.0), (50.0, 70.0, 50.0)),
    )
    options = (TUNING_OPTION,)

    def prepare(self, model: Any, gains: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Any]:
        return tuned(super().prepare(model, gains, options), options)

    def compute(self, model: RppModel, state: RobotState, ref: CartesianReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: Any) -> LawOutput:
        q, qdot = state.q, state.qdot
        jac = model.analytical_jacobian(q)
        xdot = jac @ qdot
        x_tilde, xdot_tilde = ref.x - model.ee_position(q), ref.xdot - xdot
        a = ref.xddot + gains["kd"] * xdot_tilde + gains["kp"] * x_tilde - model.analytical_jacobian_dot(q, qdot) @ qdot
        tau = model.inertia(q) @ np.linalg.solve(jac, a) + model.nonlinear_effects(q, qdot)
        return LawOutput(tau, x_tilde, xdot_tilde)
