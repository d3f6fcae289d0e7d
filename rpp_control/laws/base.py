"""What every control law is: a :class:`ControlLaw` with its gains and options as
specs, a state seeded at switch-in, and a pure ``compute``. No rclpy, no clock, no logging.

A law names its gains (:class:`GainSpec`, one value per axis of its space, or per
dynamic parameter) and options (:class:`OptionSpec`); the controller node declares one
ROS parameter per gain and option (``<law>.<name>``) from these specs, validates them
with :meth:`ControlLaw.prepare` against its model, and calls :meth:`ControlLaw.compute`
every state. Laws live by family: :mod:`.joint` (report 5.1-5.2), :mod:`.operational`
(5.3-5.4), :mod:`.interaction` (5.5, 5.6, 5.8, 5.9), :mod:`.adaptive` (5.10); the README's
"Adding a control law" writes one and tests it against the simulated arm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from rpp_sim.model import ArmModel

from ..trajectory import Reference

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
    """A gain: name, default values, the smallest value allowed, and what it has one value
    per: ``axis`` (each joint, or each frame-0 axis for an operational-space law) or
    ``parameter`` (each dynamic parameter of an adaptive law). A single value applies to
    all; an empty default means "from the model" where the law says so."""

    name: str
    default: tuple[float, ...]
    minimum: float = 0.0
    description: str = ""
    per: str = "axis"


@dataclass(frozen=True)
class OptionSpec:
    """A discrete option of a law (a string choice or a bool)."""

    name: str
    default: str | bool
    choices: tuple[str, ...] = ()
    description: str = ""


def per_axis(name: str, values: Any, n: int) -> Array:
    """``values`` as n floats (a single value is broadcast), or ValueError naming ``name``."""
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size == 1:
        return np.full(n, float(arr[0]))
    if arr.size != n:
        raise ValueError(f"{name} must have {n} values (or one for all), got {arr.size}")
    return arr


class ControlLaw:
    """Base class: subclasses set ``name``, ``space``, ``gains``, ``options`` and implement ``compute``."""

    name: ClassVar[str]
    space: ClassVar[str] = "joint"          # "joint" or "operational": what error/reference mean
    needs_wrench: ClassVar[bool] = False    # whether compute reads state.h_e
    gains: ClassVar[tuple[GainSpec, ...]] = ()
    options: ClassVar[tuple[OptionSpec, ...]] = ()
    #: Gains and options whose change re-seeds the law's state (as a switch-in does).
    reseed_on: ClassVar[tuple[str, ...]] = ()

    def axes(self, model: ArmModel) -> int:
        """How many values a per-axis gain has: the joints, or the 3 axes of frame 0."""
        return model.nq if self.space == "joint" else 3

    def prepare(self, model: ArmModel, gains: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Array]:
        """The gains as arrays of the right size for ``model``, or ValueError naming the
        parameter (``<law>.<gain>``). Runs when parameters are set, never per step."""
        if self.space == "operational":
            from rpp_sim.model import RppModel

            if not isinstance(model, RppModel):
                raise ValueError(f"controller '{self.name}' is an operational-space law: it needs the RPP arm "
                                 "(robot: rpp)")
        return {g.name: per_axis(f"{self.name}.{g.name}", gains[g.name], self.axes(model))
                for g in self.gains if g.per == "axis"}

    def initial_state(self, model: ArmModel, state: RobotState, gains: Mapping[str, Array],
                      options: Mapping[str, Any]) -> Any:
        """The law's own state when it is switched in, seeded from the measurement."""
        return None

    def published_state(self, model: ArmModel, options: Mapping[str, Any],
                        internal: Any) -> tuple[tuple[str, ...], Array] | None:
        """Names and values of the law's own state worth a bag (an adaptive estimate, a force
        law's x_F), published on /rpp/controller/state; None for a law without one."""
        return None

    def compute(self, model: ArmModel, state: RobotState, ref: Reference,
                gains: Mapping[str, Array], options: Mapping[str, Any], internal: Any) -> LawOutput:
        """Torques for ``state`` tracking ``ref`` (a reference in the law's ``space``)."""
        raise NotImplementedError


# Natural frequency and damping ratio as an alternative to raw K_P, K_D (report 5.2.3:
# with exact linearisation each axis is q~'' + K_D q~' + K_P q~ = 0, so K_P = omega_n^2 and
# K_D = 2 zeta omega_n). Shared by the inverse-dynamics laws of both spaces.
def tuning_gains(kp: tuple[float, ...], kd: tuple[float, ...]) -> tuple[GainSpec, GainSpec]:
    """omega_n and zeta, with defaults equal to the law's default K_P and K_D."""
    omega_n = tuple(float(np.sqrt(k)) for k in kp)
    zeta = tuple(d / (2.0 * w) for d, w in zip(kd, omega_n))
    return (GainSpec("omega_n", omega_n, description="natural frequency omega_n, rad/s (tuning: natural_frequency)"),
            GainSpec("zeta", zeta, description="damping ratio zeta (tuning: natural_frequency)"))


TUNING_OPTION = OptionSpec("tuning", "gains", ("gains", "natural_frequency"),
                           "gains: K_P and K_D as given; natural_frequency: K_P = omega_n^2, K_D = 2 zeta omega_n")


def tuned(gains: dict[str, Array], options: Mapping[str, Any]) -> dict[str, Array]:
    """Replace kp, kd by omega_n^2 and 2 zeta omega_n when ``tuning`` is ``natural_frequency``."""
    if options.get("tuning") == "natural_frequency":
        gains["kp"], gains["kd"] = gains["omega_n"] ** 2, 2.0 * gains["zeta"] * gains["omega_n"]
    return gains
