"""Joint-space motion control (report 5.1, 5.2): PD with gravity compensation and
inverse dynamics."""

from __future__ import annotations

from typing import Any, Mapping

from rpp_sim.model import ArmModel

from ..trajectory import JointReference
from .base import TUNING_OPTION, ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState, tuned, tuning_gains


class JointPDGravity(ControlLaw):
    """Joint-space PD with gravity compensation (section 5.1, Theorem 1):
    tau = g(.) + K_p (q_d - q) + K_d (qdot_d - qdot).

    ``gravity_compensation``: ``measured`` g(q) (Theorem 1 as implemented in fig. 1),
    ``desired`` g(q_d) (fixed, section 5.1.2), ``none`` (section 5.1.1: a steady-state
    offset where K_p (q_d - q) = g(q)). ``damping``: ``velocity_error`` damps
    qdot_d - qdot (the default: on a moving reference it follows the reference's velocity);
    ``velocity`` damps -K_d qdot, Theorem 1's regulation law, which on a moving reference
    lags it (the report's experiment 4). With a constant q_d the two are the same.
    """

    name = "joint_pd"
    gains = (
        GainSpec("kp", (400.0, 380.0, 250.0), description="K_p, N m/rad and N/m"),
        GainSpec("kd", (30.0, 40.0, 15.0), description="K_d, N m s/rad and N s/m"),
    )
    options = (OptionSpec("gravity_compensation", "measured", ("measured", "desired", "none"),
                          "which g the law adds: g(q), g(q_d) or nothing"),
               OptionSpec("damping", "velocity_error", ("velocity_error", "velocity"),
                          "D term on qdot_d - qdot, or on -qdot (Theorem 1)"))

    def compute(self, model: ArmModel, state: RobotState, ref: JointReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: Any) -> LawOutput:
        q_tilde = ref.q - state.q
        qdot_tilde = ref.qdot - state.qdot
        damped = qdot_tilde if options["damping"] == "velocity_error" else -state.qdot
        tau = gains["kp"] * q_tilde + gains["kd"] * damped
        mode = options["gravity_compensation"]
        if mode == "measured":
            tau = tau + model.gravity(state.q)
        elif mode == "desired":
            tau = tau + model.gravity(ref.q)
        return LawOutput(tau, q_tilde, qdot_tilde)


class JointInverseDynamics(ControlLaw):
    """Joint-space inverse dynamics (section 5.2): tau = B(q) y + n(q, qdot) with
    y = qddot_d + K_d (qdot_d - qdot) + K_p (q_d - q), which leaves the decoupled error
    dynamics q_tilde'' + K_d q_tilde' + K_p q_tilde = 0 when the model is exact.

    ``use_inertia``/``use_coriolis``/``use_gravity`` drop B (replaced by I), C qdot or g
    from the law, for the experiments of sections 5.2.2 and 5.2.3. ``tuning:
    natural_frequency`` sets K_p = omega_n^2, K_d = 2 zeta omega_n (section 5.2.3).
    """

    name = "inverse_dynamics"
    gains = (
        GainSpec("kp", (600.0, 380.0, 250.0), description="K_p = omega_n^2, 1/s^2"),
        GainSpec("kd", (200.0, 40.0, 15.0), description="K_d = 2 zeta omega_n, 1/s"),
        *tuning_gains((600.0, 380.0, 250.0), (200.0, 40.0, 15.0)),
    )
    options = (
        OptionSpec("use_inertia", True, description="multiply y by B(q) (else by the identity)"),
        OptionSpec("use_coriolis", True, description="add C(q, qdot) qdot"),
        OptionSpec("use_gravity", True, description="add g(q)"),
        TUNING_OPTION,
    )

    def prepare(self, model: ArmModel, gains: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Any]:
        return tuned(super().prepare(model, gains, options), options)

    def compute(self, model: ArmModel, state: RobotState, ref: JointReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: Any) -> LawOutput:
        q_tilde = ref.q - state.q
        qdot_tilde = ref.qdot - state.qdot
        y = ref.qddot + gains["kd"] * qdot_tilde + gains["kp"] * q_tilde
        tau = model.inertia(state.q) @ y if options["use_inertia"] else y.copy()
        if options["use_coriolis"]:
            tau = tau + model.coriolis(state.q, state.qdot) @ state.qdot
        if options["use_gravity"]:
            tau = tau + model.gravity(state.q)
        return LawOutput(tau, q_tilde, qdot_tilde)
