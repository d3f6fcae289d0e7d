"""The simulated arm: fixed-step integration of the full model of section 4.3,
B qdd + C qd + F_v qd + F_s sign(qd) + g = tau - J^T h_e, with joint limits as
stops, optional torque saturation, a seeded input disturbance and the contact
environment of the interaction experiments (a spring-damper wall x0 = x_wall).

Plain numpy + Pinocchio (through :class:`~rpp_sim.model.ArmModel`): the ROS node
in :mod:`rpp_sim.sim_node` only converts messages and calls :meth:`Simulation.step`.
Any arm model works (the RPP arm, the 1-DoF link of section 5.10): only the wall needs
end-effector kinematics, i.e. an :class:`~rpp_sim.model.RppModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .model import ArmModel, RppModel

Array = np.ndarray


@dataclass(frozen=True)
class Wall:
    """The plane x0 = ``x_wall`` in frame 0, pushing back with ``stiffness`` (N/m) and
    ``damping`` (N s/m) while the end effector is beyond it (x > x_wall). It can push, never pull."""

    enabled: bool = False
    x_wall: float = 0.6
    stiffness: float = 200.0
    damping: float = 0.0

    def force(self, x: Array, xdot: Array) -> Array:
        """h_e (3,): the force the end effector exerts on the environment, in frame 0."""
        penetration = x[0] - self.x_wall
        if not self.enabled or penetration <= 0.0:
            return np.zeros(3)
        return np.array([max(self.stiffness * penetration + self.damping * xdot[0], 0.0), 0.0, 0.0])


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
    torque_limit: tuple[float, ...] = (0.0, 0.0, 0.0)   # per joint; 0 = no saturation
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
        if not (np.isfinite(w.x_wall) and w.stiffness >= 0 and w.damping >= 0):
            raise ValueError("wall needs a finite x_wall and stiffness, damping >= 0")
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
    first, then position with the new velocity - stable for the stiff PD gains and
    walls of the report at 1 ms). The state (``q``, ``qdot``, ``t``) changes only through
    :meth:`step` and :meth:`reset`."""

    def __init__(self, model: ArmModel, config: SimConfig | None = None) -> None:
        self.model = model
        self.configure(config or SimConfig.at_rest(model.nq))
        self.reset()

    def reset(self) -> None:
        """Back to q0, qdot0, t = 0, and the disturbance's seed."""
        self.q = np.array(self.config.q0, dtype=float)
        self.qdot = np.array(self.config.qdot0, dtype=float)
        self.step_count = 0
        self._rng = np.random.default_rng(self.config.disturbance.seed)
        self._h_e: Array | None = None     # h_e of the current state, computed once

    @property
    def t(self) -> float:
        """Sim time (s), exact multiples of dt (no accumulated rounding)."""
        return self.step_count * self.config.dt

    def configure(self, config: SimConfig) -> None:
        """Use ``config`` from the next step on, keeping the state (q0/qdot0 act at reset)."""
        self.config = config.validate(self.model)
        limit = np.asarray(self.config.torque_limit, dtype=float)
        self._tau_max = np.where(limit > 0, limit, np.inf)     # saturation bounds (inf: none)
        self._h_e = None

    def _kinematics(self) -> RppModel:
        """The model with end-effector kinematics (only the wall needs it; validate
        accepts a wall only for such a model)."""
        if not isinstance(self.model, RppModel):
            raise TypeError(f"robot {robot_name(self.model)} has no end-effector kinematics")
        return self.model

    def contact_wrench(self) -> Array:
        """h_e in frame 0 at the current state (a copy); zeros(3) without a wall."""
        if self._h_e is None:
            wall = self.config.wall
            if not wall.enabled:      # no environment: skip the kinematics (any robot)
                self._h_e = np.zeros(3)
            else:
                model = self._kinematics()
                self._h_e = wall.force(model.ee_position(self.q), model.ee_velocity(self.q, self.qdot))
        return self._h_e.copy()

    def actuator_torque(self, tau_command: Array) -> Array:
        """The torque the actuators apply: command + disturbance, saturated per joint."""
        tau = np.asarray(tau_command, dtype=float)
        d = self.config.disturbance
        if d.kind == "sinusoid":
            tau = tau + np.asarray(d.amplitude) * np.sin(d.omega * self.t)
        elif d.kind == "noise":
            tau = tau + np.asarray(d.amplitude) * self._rng.standard_normal(self.model.nq)
        return np.clip(tau, -self._tau_max, self._tau_max)

    def step(self, tau_command: Array) -> Array:
        """Advance one dt under ``tau_command`` (held constant over the step); return the
        torque actually applied. The command must be finite and of size nq."""
        tau_command = np.asarray(tau_command, dtype=float)
        if tau_command.shape != (self.model.nq,) or not np.isfinite(tau_command).all():
            raise ValueError(f"torque command must be {self.model.nq} finite numbers, got {tau_command!r}")
        tau = self.actuator_torque(tau_command)
        h_e = self.contact_wrench()
        tau_ext = -self._kinematics().analytical_jacobian(self.q).T @ h_e if h_e.any() else None
        qddot = self.model.forward_dynamics(self.q, self.qdot, tau, tau_ext=tau_ext)
        dt = self.config.dt
        self.qdot = self.qdot + dt * qddot
        self.q = self.q + dt * self.qdot
        # Joint limits as inelastic stops: clamp and cancel the velocity into the stop.
        low, high = self.q < self.model.q_min, self.q > self.model.q_max
        if low.any() or high.any():
            self.q = np.clip(self.q, self.model.q_min, self.model.q_max)
            self.qdot = np.where((low & (self.qdot < 0)) | (high & (self.qdot > 0)), 0.0, self.qdot)
        self.step_count += 1
        self._h_e = None
        return tau
