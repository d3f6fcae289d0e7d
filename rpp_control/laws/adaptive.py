"""Adaptive control (report 5.10, Slotine-Li), for the 1-DoF link of the report and, with
Pinocchio's joint-torque regressor, for the whole RPP arm (beyond the report).

The model supplies the regressor: Y(q, qdot, qdot_r, qdd_r) pi = B qdd_r + C(q, qdot) qdot_r
+ g [+ F_v qdot_r] (:meth:`~rpp_sim.model.ArmModel.slotine_li_regressor`); the law adapts
its estimate pi_hat of the dynamic parameters pi, its state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from rpp_sim.model import ArmModel

from ..trajectory import JointReference
from .base import ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState, per_axis

Array = np.ndarray


@dataclass(frozen=True)
class AdaptiveState:
    """The estimate pi_hat and the time it was last updated (s): the law integrates
    pi_hat' = Gamma Y^T sigma over the time between the states it answers."""

    t: float
    pi_hat: Array


class SlotineLiAdaptive(ControlLaw):
    """Slotine-Li adaptive control (section 5.10): with q_tilde = q_d - q,
    qdot_r = qdot_d + Lambda q_tilde, qdd_r = qdd_d + Lambda qdot_tilde and
    sigma = qdot_r - qdot = qdot_tilde + Lambda q_tilde,

        tau = Y(q, qdot, qdot_r, qdd_r) pi_hat + K_D sigma,   pi_hat' = Gamma Y^T sigma.

    pi_hat is seeded at switch-in from ``pi_initial`` (empty: the controller's own model,
    so a wrong ``model_mass_scale`` is a wrong initial estimate) and survives gain
    changes; a change of ``pi_initial`` or ``friction`` re-seeds it. ``friction`` adds the
    viscous coefficients F_v to pi. The tracking error goes to zero with any reference;
    pi_hat converges to pi only with a persistently exciting one, and on the arm only its
    identifiable combinations are determined (``rpp model --base-parameters``).
    """

    name = "adaptive"
    gains = (
        GainSpec("kd", (30.0, 40.0, 15.0), description="K_D on sigma, N m s/rad and N s/m"),
        GainSpec("lambda", (20.0, 20.0, 20.0), description="Lambda, 1/s: sigma = qdot_tilde + Lambda q_tilde"),
        GainSpec("gamma", (5.0,), description="Gamma = K_pi^-1, adaptation gain per dynamic parameter "
                 "(diagonal)", per="parameter"),
        GainSpec("pi_initial", (), minimum=-1e9, description="initial estimate of the dynamic parameters "
                 "(empty: the controller's own model)", per="parameter"),
    )
    options = (OptionSpec("friction", True, description="estimate the viscous friction F_v as well"),)
    reseed_on = ("pi_initial", "friction")

    def prepare(self, model: ArmModel, gains: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Any]:
        out = super().prepare(model, gains, options)
        p = len(model.dynamic_parameter_names(options["friction"]))
        out["gamma"] = per_axis(f"{self.name}.gamma", gains["gamma"], p)
        pi_initial = np.asarray(gains["pi_initial"], dtype=float).reshape(-1)
        if pi_initial.size == 0:
            pi_initial = model.dynamic_parameters(options["friction"])
        elif pi_initial.size != p:
            raise ValueError(f"{self.name}.pi_initial must have {p} values (the dynamic parameters "
                             f"{list(model.dynamic_parameter_names(options['friction']))}) or none, got {pi_initial.size}")
        out["pi_initial"] = pi_initial
        return out

    def initial_state(self, model: ArmModel, state: RobotState, gains: Mapping[str, Array],
                      options: Mapping[str, Any]) -> AdaptiveState:
        return AdaptiveState(state.t, np.array(gains["pi_initial"], dtype=float))

    def published_state(self, model: ArmModel, options: Mapping[str, Any],
                 internal: AdaptiveState) -> tuple[tuple[str, ...], Array]:
        return tuple(model.dynamic_parameter_names(options["friction"])), internal.pi_hat

    def compute(self, model: ArmModel, state: RobotState, ref: JointReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: AdaptiveState) -> LawOutput:
        q_tilde, qdot_tilde = ref.q - state.q, ref.qdot - state.qdot
        lam = gains["lambda"]
        sigma = qdot_tilde + lam * q_tilde
        y = model.slotine_li_regressor(state.q, state.qdot, ref.qdot + lam * q_tilde, ref.qddot + lam * qdot_tilde,
                                       options["friction"])
        tau = y @ internal.pi_hat + gains["kd"] * sigma
        dt = max(state.t - internal.t, 0.0)      # 0 at switch-in and after a reset
        pi_hat = internal.pi_hat + dt * gains["gamma"] * (y.T @ sigma)
        return LawOutput(tau, q_tilde, qdot_tilde, AdaptiveState(state.t, pi_hat))
