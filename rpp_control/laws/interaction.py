"""Interaction control (report 5.5-5.9): compliance, impedance, force control with an
inner position loop, parallel force/position control. The admittance scheme (5.7) is
the impedance law below tracking the compliant frame of :mod:`rpp_control.admittance`.

All four laws work in the operational space (the end-effector position x in frame 0,
J_A the 3x3 analytical Jacobian, invertible within the joint limits) and, except
compliance, read the contact force h_e: the force the end effector exerts on the
environment, frame 0, so that the plant is B qdd + C qd + g = tau - J_A^T h_e. The three
resolved-acceleration laws add J_A^T h_e to cancel it (:func:`.operational.task_space_torque`):
with an exact model, the end effector then obeys xdd = xdd_command, whatever the contact.

Gains are diagonal, one value per frame-0 axis: M_d (md, kg), K_P (kp, N/m), K_D (kd,
N s/m), and for the force laws the set-point f_d (N), K_F (kf, m/N), K_I (ki, m/(N s)).
``damping: ratio`` replaces K_D by 2 zeta sqrt(M_d K_P) per axis (ros2_controllers'
admittance convention: a stiffness change keeps the damping ratio), for the laws with an
M_d: impedance, force, parallel (compliance has none: :class:`ComplianceControl`).

Sampling. At control (and integration) step h each axis of the resolved-acceleration laws
is the semi-implicit Euler map of M_d xdd + K_D xd + k_eff x = ..., stable only if
h K_D / M_d + h^2 k_eff / (2 M_d) < 2 (Jury test), k_eff = K_P plus the stiffness the
contact adds through h_e (K for impedance, K_P K_F K for the force laws). Experiment 17/18's
x axis (M_d = 0.1, K_D = 200) has h K_D / M_d = 2 at 1 ms: unstable at 1 kHz; fine at 2 kHz
or with K_D = 100 (the report's own y-axis value). The rest points do not depend on M_d,
K_P, K_D.

Rest points (control-laws.md, "Interaction control"; wall normal to x at x_w, stiffness K):

* compliance, impedance: K_P (x_d - x) = h_e, so x = (K_P x_d + K x_w) / (K_P + K) along
  the normal, x = x_d along free axes;
* force, P: x = (x_r + K_F f_d + K_F K x_w) / (1 + K_F K); PI: f_e = f_d, x = x_w + f_d / K;
* parallel, P: x = (x_d + K_F f_d + K_F K x_w) / (1 + K_F K); PI: f_e = f_d, x = x_w + f_d / K;
  free axes at x_d.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from rpp_sim.model import ArmModel, RppModel

from ..trajectory import CartesianReference
from .base import ControlLaw, GainSpec, LawOutput, OptionSpec, RobotState
from .operational import OperationalPDGravity, task_space_torque

Array = np.ndarray

#: The published names of x_F, the position the force laws' inner loop tracks.
X_F_NAMES = ("x_F.x", "x_F.y", "x_F.z")


# --- damping by ratio (shared by impedance, force, parallel) ------------------------------------

DAMPING_OPTION = OptionSpec("damping", "gains", ("gains", "ratio"),
                            "gains: K_D as given; ratio: K_D = 2 zeta sqrt(M_d K_P) per axis")


def damping_ratio_gain(md: tuple[float, ...], kp: tuple[float, ...], kd: tuple[float, ...]) -> GainSpec:
    """The ``zeta`` gain, its default the damping ratio of the law's default gains,
    zeta = K_D / (2 sqrt(M_d K_P)), so that ``damping: ratio`` alone changes nothing."""
    zeta = tuple(d / (2.0 * float(np.sqrt(m * k))) for m, k, d in zip(md, kp, kd))
    return GainSpec("zeta", zeta, description="damping ratio zeta per frame-0 axis (damping: ratio): "
                    "K_D = 2 zeta sqrt(M_d K_P)")


def damped(gains: dict[str, Array], options: Mapping[str, Any]) -> dict[str, Array]:
    """Replace kd by 2 zeta sqrt(md kp) per axis when ``damping`` is ``ratio`` (else as given)."""
    if options.get("damping") == "ratio":
        gains["kd"] = 2.0 * gains["zeta"] * np.sqrt(gains["md"] * gains["kp"])
    return gains


def _check_mass(law: str, md: Array) -> None:
    if not np.all(np.isfinite(md)) or np.any(md <= 0.0):
        raise ValueError(f"{law}.md must be > 0 on every axis (M_d is inverted), got {md.tolist()}")


def _mass_law_gains(md: tuple[float, ...], kp: tuple[float, ...], kd: tuple[float, ...]) -> tuple[GainSpec, ...]:
    return (GainSpec("md", md, minimum=1e-6, description="M_d, apparent mass per frame-0 axis, kg"),
            GainSpec("kp", kp, description="K_P, stiffness per frame-0 axis, N/m"),
            GainSpec("kd", kd, description="K_D, damping per frame-0 axis, N s/m (damping: gains)"),
            damping_ratio_gain(md, kp, kd))


_FORCE_GAINS = (
    GainSpec("f_d", (0.0, 0.0, 0.0), minimum=-1e6, description="f_d, desired contact force (exerted on the "
             "environment) per frame-0 axis, N"),
    GainSpec("kf", (0.0, 0.0, 0.0), description="K_F, proportional force gain (compliance) per frame-0 axis, m/N"),
    GainSpec("ki", (0.0, 0.0, 0.0), description="K_I, integral force gain per frame-0 axis, m/(N s); 0: P law"),
    GainSpec("integral_limit", (0.25, 0.25, 0.25), description="anti-windup: |K_I integral| <= this per "
             "frame-0 axis, m"),
)


class _MassDamperLaw(ControlLaw):
    """What impedance, force and parallel share: M_d, K_P, K_D (or zeta), the resolved
    acceleration inner loop, and the contact force."""

    space = "operational"
    needs_wrench = True
    options = (DAMPING_OPTION,)

    def prepare(self, model: ArmModel, gains: Mapping[str, Any], options: Mapping[str, Any]) -> dict[str, Array]:
        out = super().prepare(model, gains, options)
        _check_mass(self.name, out["md"])
        return damped(out, options)


# --- 5.5 compliance ------------------------------------------------------------------------------

class ComplianceControl(OperationalPDGravity):
    """Compliance control (report 5.5, experiments 13/14): the operational-space PD with
    gravity compensation of 5.3, with the soft gains of the report,

        tau = g(q) + J_A^T (K_P x_tilde - K_D J_A qdot),   x_tilde = x_d - x.

    K_P is an active stiffness between the end effector and x_d. It does not read h_e:
    the contact force acts through the plant only. At rest K_P x_tilde = h_e: against a
    wall of stiffness K at x_w along x, x = (K_P x_d + K x_w) / (K_P + K), f = K (x - x_w);
    free axes at x_d. (The report's J_Ad with the orientation error is J_A here: the task
    is position only.) ``gravity_compensation`` as for ``operational_pd``; the report's law
    is the default, ``measured`` (g(q)).

    No ``damping: ratio`` here: K_D = 2 zeta sqrt(M K_P) needs a mass, and compliance has no
    M_d; the mass its K_P and K_D act on is the arm's own B_A(q) = J_A^-T B J_A^-1, which varies
    with the configuration (along x from m3 up), so a ratio would set a K_D that changes with
    q, or one right at one pose only. K_D is given raw, as in the report (control-laws.md,
    "Gains users expect": the ratio is for the laws with an apparent mass, M_d or M_t).
    """

    name = "compliance"
    gains = (
        GainSpec("kp", (50.0, 80.0, 100.0), description="K_P, active stiffness per frame-0 axis, N/m"),
        GainSpec("kd", (2.0, 10.0, 30.0), description="K_D per frame-0 axis, N s/m"),
    )
    needs_wrench = False


# --- 5.6 impedance (and the inner loop of 5.7 admittance) ---------------------------------------

class ImpedanceControl(_MassDamperLaw):
    """Impedance control (report 5.6, experiment 15; the inner loop of admittance control,
    5.7, with the compliant frame x_t as its x_d):

        u = B(q) y + n(q, qdot) + J_A^T h_e,
        y = J_A^-1 M_d^-1 (M_d xdd_d + K_D xdot_tilde + K_P x_tilde - M_d Jdot_A qdot - h_e),

    i.e. the resolved acceleration xdd_d + M_d^-1 (K_D xdot_tilde + K_P x_tilde - h_e). With
    an exact model each frame-0 axis obeys M_d xdd~ + K_D xd~ + K_P x~ = h_e (the 3-D form of
    the report's equation: with a position-only task and a fixed frame 0 the report's b-dot
    rotation terms vanish). At rest K_P (x_d - x) = h_e, as compliance: against a wall of
    stiffness K at x_w, x = (K_P x_d + K x_w) / (K_P + K); free axes at x_d.
    """

    name = "impedance"
    gains = _mass_law_gains((1.0, 0.1, 1.0), (300.0, 1000.0, 300.0), (30.0, 30.0, 14.0))

    def compute(self, model: RppModel, state: RobotState, ref: CartesianReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: Any) -> LawOutput:
        q, qdot = state.q, state.qdot
        h_e = np.asarray(state.h_e, dtype=float)
        jac = model.analytical_jacobian(q)
        xdot = jac @ qdot
        x_tilde, xdot_tilde = ref.x - model.ee_position(q), ref.xdot - xdot
        xdd_command = ref.xddot + (gains["kd"] * xdot_tilde + gains["kp"] * x_tilde - h_e) / gains["md"]
        return LawOutput(task_space_torque(model, q, qdot, xdd_command, h_e, jac=jac), x_tilde, xdot_tilde)


# --- 5.8, 5.9: the force laws --------------------------------------------------------------------

@dataclass(frozen=True)
class ForceLoopState:
    """The state of a force law: the time of its last update t (s), its reference position
    x_r (the force law: the end-effector position at switch-in; None for the parallel law,
    whose reference is x_d), the force-error integral per frame-0 axis (N s), and x_F, the
    position its inner loop tracked at t (m, published)."""

    t: float
    x_r: Array | None
    integral: Array
    x_F: Array


def _integral_bound(gains: Mapping[str, Array]) -> Array:
    """The largest |integral| per axis: integral_limit / K_I where K_I > 0, unbounded where K_I = 0."""
    ki = gains["ki"]
    positive = ki > 0.0
    return np.where(positive, gains["integral_limit"] / np.where(positive, ki, 1.0), np.inf)


def _clamped(integral: Array, gains: Mapping[str, Array]) -> Array:
    bound = _integral_bound(gains)
    return np.clip(integral, -bound, bound)


def _integrated(integral: Array, force_error: Array, dt: float, gains: Mapping[str, Array]) -> Array:
    """integral + dt (f_d - f_e) along the axes with K_I > 0 (elsewhere it holds, so a P axis
    accumulates nothing a later K_I would release), then clamped so |K_I integral| <= limit."""
    grown = np.where(gains["ki"] > 0.0, integral + dt * force_error, integral)
    return _clamped(grown, gains)


class _ForceLaw(_MassDamperLaw):
    """The force loop shared by :class:`ForceControl` and :class:`ParallelForcePositionControl`.

    The force loop's integral is the law's state (:class:`ForceLoopState`), seeded at zero
    at switch-in and integrated by explicit Euler over dt = max(t - t_last, 0) (0 at
    switch-in and after a reset: a time going backwards integrates nothing). The torque at
    a state uses the integral *before* that state's update (accumulated up to the previous
    state), as the adaptive law does with its estimate; the update then adds dt (f_d - f_e).
    Anti-windup by conditional clamping: the integral is limited so that
    |K_I integral| <= integral_limit per axis (with K_I = 0 there is nothing to clamp, and
    the integral of that axis holds still); the clamp uses the current gains, also on the
    integral a state is computed with, so a raised K_I never releases more than the limit.
    The state survives gain changes (f_d, K_F, K_I, ...: nothing re-seeds it); only a
    switch-in seeds it afresh. ``published_state``: x_F (``x_F.x``, ``x_F.y``, ``x_F.z``),
    the position the inner loop tracks.

    Seeding at switch-in, a choice: the integral starts at zero (control-laws.md: "x_r is the
    end-effector position when the law is switched in", "the integrator starting at zero"), so
    x_F opens at x_r + K_F (f_d - h_e) (force) or K_F (f_d - h_e) (parallel), a step of
    K_F (f_d - h_e) from x when the contact force is not already f_d. That step is intended: it
    is the law's proportional answer to the force error it meets, the same a P law (K_I = 0)
    gives and the same each experiment (17-20) opens with, so the torque at the switch is
    exactly what the new law commands at that state, never more (bumpless in the issue's
    sense). Seeding the integral with -K_F (f_d - h_e) / K_I instead, to start at x_F = x, would
    (a) be possible on PI axes only, (b) change the PI transients of experiments 18 and 20 away
    from the report's, and not reach far: experiment 18 would need K_I integral = -0.7 m, beyond
    its 0.25 m clamp, and (c) not help the parallel law, whose inner loop tracks x_d + x_F, away
    from x whatever the integral. With f_d = h_e at switch-in x_F = x exactly.
    """

    reseed_on = ()

    def _x_r(self, x: Array) -> Array | None:
        raise NotImplementedError

    def _x_f(self, x_r: Array | None, force_error: Array, integral: Array, gains: Mapping[str, Array]) -> Array:
        x_f = gains["kf"] * force_error + gains["ki"] * integral
        return x_f if x_r is None else x_r + x_f

    def initial_state(self, model: ArmModel, state: RobotState, gains: Mapping[str, Array],
                      options: Mapping[str, Any]) -> ForceLoopState:
        assert isinstance(model, RppModel)
        x_r = self._x_r(model.ee_position(state.q).copy())
        zero = np.zeros(3)
        x_f = self._x_f(x_r, gains["f_d"] - np.asarray(state.h_e, dtype=float), zero, gains)
        return ForceLoopState(state.t, x_r, zero, x_f)

    def published_state(self, model: ArmModel, options: Mapping[str, Any],
                        internal: ForceLoopState) -> tuple[tuple[str, ...], Array]:
        return X_F_NAMES, internal.x_F

    def _inner_loop(self, ref: CartesianReference, x: Array, xdot: Array, x_f: Array,
                    gains: Mapping[str, Any]) -> tuple[Array, Array, Array]:
        """(the commanded end-effector acceleration, the published error, its rate)."""
        raise NotImplementedError

    def compute(self, model: RppModel, state: RobotState, ref: CartesianReference,  # type: ignore[override]
                gains: Mapping[str, Any], options: Mapping[str, Any], internal: ForceLoopState) -> LawOutput:
        q, qdot = state.q, state.qdot
        h_e, x_f, new = self._step(state, gains, internal)
        jac = model.analytical_jacobian(q)
        xdot = jac @ qdot
        xdd_command, error, error_dot = self._inner_loop(ref, model.ee_position(q), xdot, x_f, gains)
        return LawOutput(task_space_torque(model, q, qdot, xdd_command, h_e, jac=jac), error, error_dot, new)

    def _step(self, state: RobotState, gains: Mapping[str, Any],
              internal: ForceLoopState) -> tuple[Array, Array, ForceLoopState]:
        """(h_e, x_F at this state, the state after this state's update)."""
        h_e = np.asarray(state.h_e, dtype=float)
        force_error = gains["f_d"] - h_e
        integral = _clamped(internal.integral, gains)
        x_f = self._x_f(internal.x_r, force_error, integral, gains)
        dt = max(state.t - internal.t, 0.0)      # 0 at switch-in and after a reset
        return h_e, x_f, ForceLoopState(state.t, internal.x_r, _integrated(integral, force_error, dt, gains), x_f)


class ForceControl(_ForceLaw):
    """Force control with an inner position loop (report 5.8, experiments 17 (P) and 18 (PI)):

        u = B(q) y + n(q, qdot) + J_A^T h_e,
        y = J_A^-1 M_d^-1 (-K_D xdot + K_P (x_F - x) - M_d Jdot_A qdot),
        x_F = x_r + K_F (f_d - f_e) + K_I integral (f_d - f_e) dt,   f_e = h_e,

    so that each frame-0 axis obeys M_d xdd + K_D xd = K_P (x_F - x) and x -> x_F at rest.
    K_I = 0 is the P law of experiment 17, K_I > 0 the PI law of experiment 18.

    **Departure from the report**: its x_F = C_F (f_d - f_e) has x_r = 0, which pulls every
    axis without a force set-point to the origin of frame 0, outside the joint limits. Here
    x_r is the end-effector position when the law is switched in (bumpless: with f_d = f_e
    and no integral, x_F = x; the free axes hold their position).

    At rest against a wall of stiffness K at x_w along x: P, x = (x_r + K_F f_d + K_F K x_w) /
    (1 + K_F K) and a force error f_d - f_e = (f_d - K (x_r - x_w)) / (1 + K_F K); PI,
    f_e = f_d exactly and x = x_w + f_d / K. Published error: x_F - x and -xdot. The default
    inner gains are the report's; along x they need a step below 1 ms (module docstring,
    "Sampling").

    The force loop (integral, anti-windup, published x_F): :class:`_ForceLaw`.
    """

    name = "force"
    gains = (*_mass_law_gains((0.1, 0.1, 1.0), (800.0, 800.0, 500.0), (200.0, 100.0, 50.0)), *_FORCE_GAINS)

    def _x_r(self, x: Array) -> Array | None:
        return x

    def _inner_loop(self, ref: CartesianReference, x: Array, xdot: Array, x_f: Array,
                    gains: Mapping[str, Any]) -> tuple[Array, Array, Array]:
        error = x_f - x
        return (gains["kp"] * error - gains["kd"] * xdot) / gains["md"], error, -xdot


class ParallelForcePositionControl(_ForceLaw):
    """Parallel force/position control (report 5.9, experiments 19 (P) and 20 (PI)):

        u = B(q) y + n(q, qdot) + J_A^T h_e,
        y = J_A^-1 M_d^-1 (M_d xdd_d + K_D (xdot_d - xdot) + K_P (x_F + x_d - x) - M_d Jdot_A qdot),
        x_F = K_F (f_d - f_e) + K_I integral (f_d - f_e) dt,   f_e = h_e,

    (the report's -K_D xdot + K_P (x_F + x_tilde), plus M_d xdd_d + K_D xdot_d for a moving
    x_d), so that each frame-0 axis obeys M_d xdd~ + K_D xd~ + K_P x~ = -K_P x_F with
    x~ = x_d - x, and x = x_d + x_F at rest. The integrator starts at zero at switch-in.

    At rest against a wall of stiffness K at x_w along x: P, x = (x_d + K_F f_d + K_F K x_w) /
    (1 + K_F K); PI, f_e = f_d exactly and x = x_w + f_d / K (the force wins along the
    constrained direction); free axes (no contact, f_d = 0) at x_d. Published error:
    x_d - x and xdot_d - xdot.

    The force loop (integral, anti-windup, published x_F): :class:`_ForceLaw`.
    """

    name = "parallel"
    gains = (*_mass_law_gains((0.1, 1.0, 1.0), (200.0, 800.0, 500.0), (80.0, 120.0, 50.0)), *_FORCE_GAINS)

    def _x_r(self, x: Array) -> Array | None:
        return None

    def _inner_loop(self, ref: CartesianReference, x: Array, xdot: Array, x_f: Array,
                    gains: Mapping[str, Any]) -> tuple[Array, Array, Array]:
        x_tilde, xdot_tilde = ref.x - x, ref.xdot - xdot
        return ref.xddot + (gains["kd"] * xdot_tilde + gains["kp"] * (x_f + x_tilde)) / gains["md"], x_tilde, xdot_tilde
