"""The simulated arm: fixed-step integration of the full model of section 4.3,
B qdd + C qd + F_v qd + F_s sign(qd) + g = tau - J^T h_e, with joint limits as
stops, torque saturation (counted), a seeded input disturbance and the contact
environment of the interaction experiments (a spring-damper wall: a plane normal to
one frame-0 axis, :class:`Wall`).

Divergence detection (as mujoco_ros2_control checks its state): a step whose
acceleration or velocity is not finite (nor then the position), or whose |qdot|
exceeds :data:`DIVERGENCE_VELOCITY_FACTOR` times the URDF velocity limit of that joint
(rad/s for a revolute joint, m/s for a prismatic one), raises :class:`DivergenceError`
and leaves the state as it was: a diverged state is never committed, so never published.

Plain numpy + Pinocchio (through :class:`~rpp_sim.model.ArmModel`): the ROS node
in :mod:`rpp_sim.sim_node` only converts messages and calls :meth:`Simulation.step`.
Any arm model works (the RPP arm, the 1-DoF link of section 5.10): only the wall needs
end-effector kinematics, i.e. an :class:`~rpp_sim.model.RppModel`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .model import ArmModel, RppModel

Array = np.ndarray

#: The runaway bound on |qdot|, per joint: this many times the joint's URDF velocity limit
#: (the arm's nominal 10 rad/s, 10 m/s give 100 rad/s on theta1 and 100 m/s on d2, d3; the
#: 1-DoF link's 100 rad/s gives 1000 rad/s). The report's experiments stay below 3.5 rad/s
#: and 1.6 m/s on the arm and 17 rad/s on the link: only a diverging integration gets there.
DIVERGENCE_VELOCITY_FACTOR = 10.0


class DivergenceError(RuntimeError):
    """A step would have produced a non-finite or runaway state; the state was left as
    it was. ``joint``, ``quantity`` (``qddot`` or ``qdot``), ``value`` and
    ``t`` (s, the sim time of the state the step started from) say where."""

    def __init__(self, message: str, *, joint: str, quantity: str, value: float, t: float) -> None:
        super().__init__(message)
        self.joint, self.quantity, self.value, self.t = joint, quantity, value, t


def effort_limits(model: ArmModel) -> Array:
    """The URDF's ``<limit effort>`` per joint (N m for a revolute joint, N for a prismatic one)."""
    return np.array(model.model.effortLimit, dtype=float)


def velocity_limits(model: ArmModel) -> Array:
    """The URDF's ``<limit velocity>`` per joint (rad/s for a revolute joint, m/s for a prismatic one)."""
    return np.array(model.model.velocityLimit, dtype=float)


def _joint_unit(model: ArmModel, i: int, derivative: str = "") -> str:
    """The unit of joint i's coordinate (rad or m), with ``derivative`` appended ("/s")."""
    kind = model.model.joints[i + 1].shortname()
    return ("m" if "JointModelP" in kind else "rad") + derivative


@dataclass(frozen=True)
class Wall:
    """The environment of the interaction experiments: the plane normal to frame-0 axis
    ``axis`` at ``position`` (m), filling the half-space on ``side``: "above" (axis
    coordinate > position; it pushes the end effector back towards lower values) or
    "below" (the mirror). While the end effector is inside, by the penetration
    p = x_axis - position ("above") or position - x_axis ("below"), it exerts on the
    environment h_e = max(K p + D pdot, 0) n, n = +e_axis ("above") or -e_axis ("below"),
    with K = ``stiffness`` (N/m) and D = ``damping`` (N s/m): it pushes, never pulls.
    The report's wall is axis x, position 0.6, "above". Frame 0's y axis is vertical (up).

    Stability at the step dt. The simulator's semi-implicit Euler applies the force of the
    state at the start of each step (explicit). Along the normal the contact is a mass
    m_eff on a spring-damper, m_eff = 1 / (n^T B_A^-1 n) = 1 / (u^T B^-1 u), u = J_A^T n,
    and that scheme is stable while c = (K dt^2 + 2 D dt) / m_eff < 4. The smallest m_eff
    over the workspace (B_A from ``operational_space``): m3 = 0.0405 kg along x (theta1 = 0
    or pi: the wall pushes on link 3 alone through d3) and along y (theta1 = +-pi/2);
    m2 + m3 = 1.1583 kg along z (through d2). At dt = 1 ms the explicit contact is thus
    stable up to K = 4 m_eff / dt^2 = 1.62e5 N/m (D = 0) or D = 2 m_eff / dt = 81 N s/m
    (K = 0) along x and y, 4.63e6 N/m or 2317 N s/m along z: the stiffness range
    (up to 1e7 N/m) goes beyond that. So the step treats the spring and damper linearly
    implicitly, by the fraction theta = max(0, 1 - 2 / c) of c at the current state
    (:meth:`implicit_fraction`, :meth:`step_force`): up to half the explicit bound
    (c <= 2: K <= 8.1e4 N/m along x, y at 1 ms; the report's K = 200 gives c = 0.005)
    theta = 0 and the step is the explicit one, bit for bit; beyond, the stiffer the
    wall the more implicit, and the contact is stable for any K, D >= 0 (the 1-D map's
    spectral radius stays < 1 for c > 2 and K > 0, and at rest the force is K p exactly)."""

    enabled: bool = False
    axis: str = "x"
    position: float = 0.6
    side: str = "above"
    stiffness: float = 200.0
    damping: float = 0.0

    AXES = ("x", "y", "z")
    SIDES = ("above", "below")

    @property
    def normal(self) -> Array:
        """n (3,): the unit vector of h_e in frame 0, +e_axis ("above") or -e_axis ("below")."""
        n = np.zeros(3)
        n[self.AXES.index(self.axis)] = 1.0 if self.side == "above" else -1.0
        return n

    def penetration(self, x: Array) -> float:
        """How far the end effector at ``x`` (frame 0) is inside the environment, m
        (<= 0: outside, no contact)."""
        coordinate = float(x[self.AXES.index(self.axis)])
        return coordinate - self.position if self.side == "above" else self.position - coordinate

    def force(self, x: Array, xdot: Array) -> Array:
        """h_e (3,): the force the end effector at (x, xdot) exerts on the environment, in frame 0."""
        penetration = self.penetration(x)
        if not self.enabled or penetration <= 0.0:
            return np.zeros(3)
        n = self.normal
        return n * max(self.stiffness * penetration + self.damping * float(n @ xdot), 0.0)

    def stability_number(self, dt: float, mobility: float) -> float:
        """c = (K dt^2 + 2 D dt) / m_eff, ``mobility`` = 1 / m_eff = u^T B^-1 u along the
        normal: the explicit contact is stable for c < 4."""
        return (self.stiffness * dt * dt + 2.0 * self.damping * dt) * mobility

    def implicit_fraction(self, dt: float, mobility: float) -> float:
        """theta in [0, 1): 0 (explicit) up to half the explicit bound, c <= 2; 1 - 2 / c beyond."""
        c = self.stability_number(dt, mobility)
        return 0.0 if c <= 2.0 else 1.0 - 2.0 / c

    def step_force(self, x: Array, xdot: Array, dt: float, mobility: float, free_rate: float) -> Array:
        """The h_e applied over a step of ``dt`` from (x, xdot): the force of the state
        (:meth:`force`) blended with the force at the end of the step by ``implicit_fraction``,
        f = K (p + theta dt pdot') + D (theta pdot' + (1 - theta) pdot), pdot' = free_rate -
        dt mobility f the normal velocity at the end of the step (``free_rate`` is that
        velocity without contact, J_A^T n . qdot'), solved for f (linear), then clipped at
        0 (it pushes, never pulls). Contact is decided at the start of the step."""
        theta = self.implicit_fraction(dt, mobility)
        penetration = self.penetration(x)
        if theta == 0.0 or not self.enabled or penetration <= 0.0:
            return self.force(x, xdot)
        n = self.normal
        k, d = self.stiffness, self.damping
        gain = theta * (k * dt + d)
        f = (k * penetration + (1.0 - theta) * d * float(n @ xdot) + gain * free_rate) / (1.0 + gain * dt * mobility)
        return n * max(f, 0.0)


@dataclass(frozen=True)
class Disturbance:
    """An input torque added to the command: ``sinusoid`` amplitude sin(omega t) per joint,
    or zero-mean Gaussian ``noise`` of standard deviation ``amplitude`` (seeded)."""

    kind: str = "none"
    amplitude: tuple[float, ...] = (0.0, 0.0, 0.0)
    omega: float = 30.0
    seed: int = 0

    KINDS = ("none", "sinusoid", "noise")


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines a simulation run, in SI units. The per-joint defaults are
    the RPP arm's (3 joints); :meth:`at_rest` gives them for any number of joints."""

    dt: float = 1e-3
    q0: tuple[float, ...] = (0.0, 0.0, 0.0)
    qdot0: tuple[float, ...] = (0.0, 0.0, 0.0)
    #: per joint, |tau| <= limit; 0 = no saturation. (Explicit here; the node's empty
    #: default stands for the URDF's effort limits, :func:`effort_limits`.)
    torque_limit: tuple[float, ...] = (0.0, 0.0, 0.0)
    wall: Wall = field(default_factory=Wall)
    disturbance: Disturbance = field(default_factory=Disturbance)

    @classmethod
    def at_rest(cls, nq: int, **changes: Any) -> "SimConfig":
        """The defaults for an arm of ``nq`` joints: q0, qdot0, torque limits (none) and
        disturbance amplitudes all zero, one per joint; ``changes`` override fields."""
        zeros = (0.0,) * nq
        defaults: dict[str, Any] = {"q0": zeros, "qdot0": zeros, "torque_limit": zeros,
                                    "disturbance": Disturbance(amplitude=zeros)}
        return cls(**{**defaults, **changes})

    def validate(self, model: ArmModel) -> "SimConfig":
        """Return self, or raise ValueError naming the first bad field. The per-joint
        fields are checked against the model's joints here, and only here."""
        n = model.nq
        robot = robot_name(model)
        if not (np.isfinite(self.dt) and 0.0 < self.dt <= 0.1):
            raise ValueError(f"dt must be in (0, 0.1] s, got {self.dt}")
        d = self.disturbance
        for name, value in (("q0", self.q0), ("qdot0", self.qdot0), ("torque_limit", self.torque_limit),
                            ("disturbance.amplitude", d.amplitude)):
            v = np.asarray(value, dtype=float)
            if v.shape != (n,):
                raise ValueError(f"{name} must have {n} value{'' if n == 1 else 's'} (one per joint of {robot}: "
                                 f"{list(model.joint_names)}), got {list(value)}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be finite numbers, got {v.tolist()}")
        q0 = np.asarray(self.q0)
        if np.any(q0 < model.q_min) or np.any(q0 > model.q_max):
            raise ValueError(f"q0 = {list(self.q0)} is outside the joint limits "
                             f"[{model.q_min.tolist()}, {model.q_max.tolist()}]")
        if np.any(np.asarray(self.torque_limit) < 0):
            raise ValueError("torque_limit must be >= 0 (0 disables saturation)")
        w = self.wall
        if w.axis not in Wall.AXES:
            raise ValueError(f"wall.axis must be one of {Wall.AXES} (frame 0), got {w.axis!r}")
        if w.side not in Wall.SIDES:
            raise ValueError(f"wall.side must be one of {Wall.SIDES}, got {w.side!r}")
        if not np.isfinite(w.position):
            raise ValueError(f"wall.position must be a finite number (m), got {w.position}")
        for parameter, number in (("wall.stiffness", w.stiffness), ("wall.damping", w.damping)):
            if not (np.isfinite(number) and number >= 0):
                raise ValueError(f"{parameter} must be finite and >= 0, got {number}")
        if w.enabled and not isinstance(model, RppModel):
            raise ValueError(f"wall.enabled: the contact wall needs the end-effector kinematics of the RPP arm; "
                             f"robot {robot} has none (set wall.enabled: false)")
        if d.kind not in Disturbance.KINDS:
            raise ValueError(f"disturbance.kind must be one of {Disturbance.KINDS}, got {d.kind!r}")
        if np.any(np.asarray(d.amplitude, dtype=float) < 0):
            raise ValueError("disturbance.amplitude must be >= 0")
        if not (np.isfinite(d.omega) and d.omega >= 0):
            raise ValueError("disturbance.omega must be finite and >= 0 (rad/s)")
        return self


def robot_name(model: ArmModel) -> str:
    """The robot's name, as its URDF gives it (``rpp``, ``link1dof``)."""
    return str(model.model.name)


class Simulation:
    """The arm's state and its fixed-step integrator (semi-implicit Euler: velocity
    first, then position with the new velocity - stable for the stiff PD gains of the
    report at 1 ms; a stiff wall's spring and damper are treated linearly implicitly
    along its normal, see :class:`Wall`). The state (``q``, ``qdot``, ``t``) changes only
    through :meth:`step` and :meth:`reset`. ``saturated_steps`` counts the steps in which
    the saturation clipped the torque of at least one joint (since the last reset)."""

    def __init__(self, model: ArmModel, config: SimConfig | None = None) -> None:
        self.model = model
        limit = velocity_limits(model)
        #: |qdot| beyond this (per joint) is a runaway: DIVERGENCE_VELOCITY_FACTOR x the URDF's velocity limit.
        self.velocity_bound: Array = np.where(limit > 0, DIVERGENCE_VELOCITY_FACTOR * limit, np.inf)
        self.configure(config or SimConfig.at_rest(model.nq))
        self.reset()

    def reset(self) -> None:
        """Back to q0, qdot0, t = 0, and the disturbance's seed; the saturation count to 0."""
        self.q = np.array(self.config.q0, dtype=float)
        self.qdot = np.array(self.config.qdot0, dtype=float)
        self.step_count = 0
        self.saturated_steps = 0
        self.saturated = np.zeros(self.model.nq, dtype=bool)   # joints clipped over the last step
        self._rng = np.random.default_rng(self.config.disturbance.seed)
        self._h_e: Array | None = None     # h_e of the current state, computed once
        self._ee: tuple[Array, Array] | None = None     # (x, J_A) of the current state, computed once

    @property
    def t(self) -> float:
        """Sim time (s), exact multiples of dt (no accumulated rounding)."""
        return self.step_count * self.config.dt

    def configure(self, config: SimConfig) -> None:
        """Use ``config`` from the next step on, keeping the state (q0/qdot0 act at reset)."""
        self.config = config.validate(self.model)
        limit = np.asarray(self.config.torque_limit, dtype=float)
        self._tau_max = np.where(limit > 0, limit, np.inf)     # saturation bounds (inf: none)
        self._tau_min = -self._tau_max
        self._h_e = None
        self._ee = None

    def _kinematics(self) -> RppModel:
        """The model with end-effector kinematics (only the wall needs it; validate
        accepts a wall only for such a model)."""
        if not isinstance(self.model, RppModel):
            raise TypeError(f"robot {robot_name(self.model)} has no end-effector kinematics")
        return self.model

    def _end_effector(self) -> tuple[Array, Array]:
        """(x, J_A) of the current state, computed once (the wall's kinematics)."""
        if self._ee is None:
            model = self._kinematics()
            self._ee = (model.ee_position(self.q), model.analytical_jacobian(self.q))
        return self._ee

    def contact_wrench(self) -> Array:
        """h_e in frame 0 at the current state (a copy): :meth:`Wall.force` of the state;
        zeros(3) without a wall. (A stiff wall's step applies :meth:`Wall.step_force`,
        which differs from it only while the contact moves: at rest they are equal.)"""
        if self._h_e is None:
            wall = self.config.wall
            if not wall.enabled:      # no environment: skip the kinematics (any robot)
                self._h_e = np.zeros(3)
            else:
                x, j = self._end_effector()
                self._h_e = wall.force(x, j @ self.qdot)
        return self._h_e.copy()

    def _step_contact_force(self, tau: Array) -> Array:
        """The h_e applied over the coming step under ``tau``: the state's
        (:meth:`contact_wrench`), unless the wall is stiff for dt at this state
        (:meth:`Wall.implicit_fraction` > 0), then :meth:`Wall.step_force`."""
        h_e = self.contact_wrench()
        wall = self.config.wall
        if not wall.enabled:
            return h_e
        x, j = self._end_effector()
        if wall.penetration(x) <= 0.0:
            return h_e
        model, dt = self.model, self.config.dt
        u = j.T @ wall.normal                        # the normal's direction in joint space
        qddot_free = model.forward_dynamics(self.q, self.qdot, tau)
        # 1 / m_eff = u^T B^-1 u; forward dynamics is affine in the torque: B^-1 u is a difference.
        mobility = float(u @ (qddot_free - model.forward_dynamics(self.q, self.qdot, tau - u)))
        if wall.implicit_fraction(dt, mobility) == 0.0:
            return h_e                               # the explicit step
        return wall.step_force(x, j @ self.qdot, dt, mobility, float(u @ (self.qdot + dt * qddot_free)))

    def actuator_torque(self, tau_command: Array) -> Array:
        """The torque the actuators apply: command + disturbance, saturated per joint."""
        return np.minimum(np.maximum(self._input_torque(tau_command), self._tau_min), self._tau_max)

    def _input_torque(self, tau_command: Array) -> Array:
        """command + disturbance, before saturation (draws the noise of this step)."""
        tau = np.asarray(tau_command, dtype=float)
        d = self.config.disturbance
        if d.kind == "sinusoid":
            tau = tau + np.asarray(d.amplitude) * np.sin(d.omega * self.t)
        elif d.kind == "noise":
            tau = tau + np.asarray(d.amplitude) * self._rng.standard_normal(self.model.nq)
        return tau

    def _divergence(self, qddot: Array, qdot: Array) -> DivergenceError:
        """The DivergenceError of a step whose acceleration ``qddot`` gave ``qdot``: the
        first joint whose acceleration is not finite, else whose velocity is not finite or
        beyond the bound."""
        for quantity, values in (("qddot", qddot), ("qdot", qdot)):
            bad = ~np.isfinite(values)
            if quantity == "qdot":
                bad |= np.abs(values) > self.velocity_bound
            if bad.any():
                break
        i = int(np.flatnonzero(bad)[0])
        name, value, t = self.model.joint_names[i], float(values[i]), self.t
        unit = _joint_unit(self.model, i, "/s^2" if quantity == "qddot" else "/s")
        if np.isfinite(value):
            what = (f"|{quantity}| of {name} = {abs(value):.4g} {unit} is beyond the divergence bound "
                    f"{self.velocity_bound[i]:g} {unit} ({DIVERGENCE_VELOCITY_FACTOR:g} x its URDF velocity limit)")
        else:
            what = f"{quantity} of {name} is not finite ({value})"
        return DivergenceError(f"the simulation diverged: {what}, in the step from t = {t:.6g} s (the state was "
                               "not advanced)", joint=name, quantity=quantity, value=value, t=t)

    def step(self, tau_command: Array) -> Array:
        """Advance one dt under ``tau_command`` (held constant over the step); return the
        torque actually applied. The command must be finite and of size nq. A step that
        would diverge (:class:`DivergenceError`) leaves the state, time and counts as they were."""
        tau_command = np.asarray(tau_command, dtype=float)
        # The checks of the hot path on plain floats: numpy's any/all cost ~1.5 us each on a 3-vector.
        if tau_command.shape != (self.model.nq,) or not all(map(math.isfinite, tau_command.tolist())):
            raise ValueError(f"torque command must be {self.model.nq} finite numbers, got {tau_command!r}")
        noise = self.config.disturbance.kind == "noise"
        rng_state = self._rng.bit_generator.state if noise else None
        tau_in = self._input_torque(tau_command)
        tau = np.minimum(np.maximum(tau_in, self._tau_min), self._tau_max)    # np.clip, cheaper
        dt = self.config.dt
        h_e = self._step_contact_force(tau)
        tau_ext = -self._end_effector()[1].T @ h_e if any(h_e.tolist()) else None
        qddot = self.model.forward_dynamics(self.q, self.qdot, tau, tau_ext=tau_ext)
        qdot = self.qdot + dt * qddot
        # One comparison catches all: NaN compares False, inf and runaways exceed the bound
        # (q stays finite with a finite qdot).
        if False in (np.abs(qdot) <= self.velocity_bound).tolist():
            if rng_state is not None:
                self._rng.bit_generator.state = rng_state     # as if the step had not been tried
            raise self._divergence(qddot, qdot)
        q = self.q + dt * qdot
        # Joint limits as inelastic stops: clamp and cancel the velocity into the stop.
        low, high = q < self.model.q_min, q > self.model.q_max
        if True in low.tolist() or True in high.tolist():
            q = np.clip(q, self.model.q_min, self.model.q_max)
            qdot = np.where((low & (qdot < 0)) | (high & (qdot > 0)), 0.0, qdot)
        self.q, self.qdot = q, qdot
        self.saturated = tau != tau_in
        self.saturated_steps += True in self.saturated.tolist()
        self.step_count += 1
        self._h_e = self._ee = None
        return tau
