"""Control laws of the report (section 5), as plain functions of (model, state,
reference, gains, law state). No rclpy, no clock, no logging.

Every law is a :class:`ControlLaw`: it names its gains (:class:`GainSpec`, one
value per axis) and options (:class:`OptionSpec`), seeds its own state from the
measured state when it is switched in (bumpless switching), and maps a
measurement to joint torques. The controller node declares one ROS parameter per
gain and option (``<law>.<name>``) from these specs and calls :meth:`ControlLaw.compute`;
adding an architecture means adding a class to :data:`LAWS`, not a node.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from rpp_sim.model import RppModel

from .trajectory import JointReference

Array = np.ndarray


@dataclass(frozen=True)
class RobotState:
    """A measurement: sim time t (s), q, qdot, and h_e (3,), the force the end
    effector exerts on the environment, in frame 0."""

    t: float
    q: Array
    qdot: Array
    h_e: Array = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class LawOutput:
    """The torques to command, the tracking error to publish (position and velocity
    parts, in the law's own space: joints or frame-0 axes), and the law's new state."""

    tau: Array
    error: Array
    error_dot: Array
    internal: Any = None


@dataclass(frozen=True)
class GainSpec:
    """A per-axis gain: name, default values, and the smallest value allowed."""

    name: str
    default: tuple[float, ...]
    minimum: float = 0.0
    description: str = ""


@dataclass(frozen=True)
class OptionSpec:
    """A discrete option of a law (a string choice or a bool)."""

    name: str
    default: str | bool
    choices: tuple[str, ...] = ()
    description: str = ""


class ControlLaw:
    """Base class: subclasses set ``name``, ``space``, ``gains``, ``options`` and implement ``compute``."""

    name: ClassVar[str]
    space: ClassVar[str] = "joint"          # "joint" or "operational": what error/reference mean
    needs_wrench: ClassVar[bool] = False    # whether compute reads state.h_e
    gains: ClassVar[tuple[GainSpec, ...]] = ()
    options: ClassVar[tuple[OptionSpec, ...]] = ()

    def initial_state(self, model: RppModel, state: RobotState) -> Any:
        """The law's own state when it is switched in, seeded from the measurement."""
        return None

    def compute(self, model: RppModel, state: RobotState, ref: JointReference,
                gains: Mapping[str, Array], options: Mapping[str, Any], internal: Any) -> LawOutput:
        raise NotImplementedError


class JointPDGravity(ControlLaw):
    """Joint-space PD with gravity compensation (section 5.1, Theorem 1):
    tau = g(.) + K_p (q_d - q) + K_d (qdot_d - qdot).

    ``gravity_compensation``: ``measured`` g(q) (Theorem 1 as implemented in fig. 1),
    ``desired`` g(q_d) (fixed, section 5.1.2), ``none`` (section 5.1.1: a steady-state
    offset where K_p (q_d - q) = g(q)). With a constant q_d, qdot_d = 0 and the D term is
    -K_d qdot exactly as in the theorem; on a moving reference it damps the velocity error.
    """

    name = "joint_pd"
    gains = (
        GainSpec("kp", (400.0, 380.0, 250.0), description="K_p, N m/rad and N/m"),
        GainSpec("kd", (30.0, 40.0, 15.0), description="K_d, N m s/rad and N s/m"),
    )
    options = (OptionSpec("gravity_compensation", "measured", ("measured", "desired", "none"),
                          "which g the law adds: g(q), g(q_d) or nothing"),)

    def compute(self, model, state, ref, gains, options, internal):
        q_tilde = ref.q - state.q
        qdot_tilde = ref.qdot - state.qdot
        tau = gains["kp"] * q_tilde + gains["kd"] * qdot_tilde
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
    from the law, for the experiments of sections 5.2.2 and 5.2.3.
    """

    name = "inverse_dynamics"
    gains = (
        GainSpec("kp", (600.0, 380.0, 250.0), description="K_p = omega_n^2, 1/s^2"),
        GainSpec("kd", (200.0, 40.0, 15.0), description="K_d = 2 zeta omega_n, 1/s"),
    )
    options = (
        OptionSpec("use_inertia", True, description="multiply y by B(q) (else by the identity)"),
        OptionSpec("use_coriolis", True, description="add C(q, qdot) qdot"),
        OptionSpec("use_gravity", True, description="add g(q)"),
    )

    def compute(self, model, state, ref, gains, options, internal):
        q_tilde = ref.q - state.q
        qdot_tilde = ref.qdot - state.qdot
        y = ref.qddot + gains["kd"] * qdot_tilde + gains["kp"] * q_tilde
        tau = model.inertia(state.q) @ y if options["use_inertia"] else y.copy()
        if options["use_coriolis"]:
            tau = tau + model.coriolis(state.q, state.qdot) @ state.qdot
        if options["use_gravity"]:
            tau = tau + model.gravity(state.q)
        return LawOutput(tau, q_tilde, qdot_tilde)


LAWS: dict[str, ControlLaw] = {law.name: law for law in (JointPDGravity(), JointInverseDynamics())}
