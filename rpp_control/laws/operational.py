"""Motion control in the operational space (report 5.3, 5.4): the end-effector position
x in frame 0, J_A the 3x3 analytical Jacobian (never singular within the joint limits:
det J_A = l1 + l3 + d3 > 0, so J_A^-1 replaces the report's pinv)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from rpp_sim.model import RppModel

from ..trajectory import CartesianReference
from .base import TUNING_OPTION, ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState, tuned, tuning_gains

Array = np.ndarray


def task_space_torque(model: RppModel, q: Array, qdot: Array, xdd_command: Array, h_e: Array | None = None, *,
                      jac: Array | None = None) -> Array:
    """The resolved-acceleration torque that makes the end effector accelerate at
    ``xdd_command`` (frame 0): tau = B(q) J_A^-1 (xdd_command - Jdot_A qdot) + n(q, qdot),
    plus J_A^T h_e when the contact force h_e is given (it cancels the plant's -J_A^T h_e,
    so that with an exact model xdd = xdd_command even in contact). Section 5.4, and the
    inner loop of every interaction law of 5.6-5.9. ``jac``: J_A(q), if the caller has it.
    """
    if jac is None:
        jac = model.analytical_jacobian(q)
    a = xdd_command - model.analytical_jacobian_dot(q, qdot) @ qdot
    tau = model.inertia(q) @ np.linalg.solve(jac, a) + model.nonlinear_effects(q, qdot)
    if h_e is not None:
        tau = tau + jac.T @ np.asarray(h_e, dtype=float)
    return tau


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
        xdd_command = ref.xddot + gains["kd"] * xdot_tilde + gains["kp"] * x_tilde
        return LawOutput(task_space_torque(model, q, qdot, xdd_command, jac=jac), x_tilde, xdot_tilde)
