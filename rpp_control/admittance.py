"""The outer loop of admittance control (report 5.7), as a pure core (no rclpy).

Admittance control keeps a stiff motion controller (the inner loop: here the impedance
law of :mod:`rpp_control.laws.interaction` with high gains) and makes the *reference*
compliant instead: the compliant frame x_t is generated from the nominal reference x_d
and the measured contact force by the mass-spring-damper, per frame-0 axis (diagonal
gains),

    M_t zdd + K_Dt zd + K_Pt z = h_e,   z = x_d - x_t,

h_e being the force the end effector exerts on the environment (frame 0). Pushing into
a wall (h_e along +x) makes z > 0, i.e. x_t backs off from x_d: at rest z = h_e / K_Pt.
This is what the report recommends whenever the robot has an embedded position or
velocity loop that cannot be bypassed (the inner loop faster than the outer one); the
outer loop runs at its own rate and publishes x_t, xdot_t, xdd_t as the inner loop's
reference. With the inner loop's K_P in series the stiffness seen by the wall is
1/K_eff = 1/K_Pt + 1/K_P (control-laws.md, "Admittance").

:func:`admittance_step` integrates z over one interval of time (semi-implicit Euler, as
the simulator); :func:`compliant_frame` turns a nominal reference into the compliant one.
z = zdot = 0 at the first update (:meth:`AdmittanceState.at_rest`): x_t = x_d until a
force appears.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .trajectory import CartesianReference

Array = np.ndarray
Vec3 = tuple[float, float, float]


def _vec3(name: str, values: Any) -> Vec3:
    """``values`` as 3 finite floats (a single value is broadcast), or ValueError naming ``name``."""
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(3, arr[0])
    if arr.size != 3:
        raise ValueError(f"{name} must have 3 values (one per frame-0 axis) or one for all, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite numbers, got {arr.tolist()}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class AdmittanceGains:
    """The diagonal gains of the outer loop (report 5.7), per frame-0 axis: the mass M_t
    (``m_t``, kg, > 0), damping K_Dt (``k_dt``, N s/m, >= 0) and stiffness K_Pt (``k_pt``, N/m,
    >= 0: 0 makes the compliant frame drift under a constant force instead of settling).
    Defaults: experiment 16 (M_t = (1, 1, 1), K_Dt = (2, 1, 2), K_Pt = (1, 1, 1)).

    The constructor validates and normalises (a single value is broadcast to the 3 axes)
    and raises ValueError naming the field; :meth:`from_values` also takes the damping as a
    ratio instead.
    """

    m_t: Vec3 = (1.0, 1.0, 1.0)
    k_dt: Vec3 = (2.0, 1.0, 2.0)
    k_pt: Vec3 = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name, minimum, strict in (("m_t", 0.0, True), ("k_dt", 0.0, False), ("k_pt", 0.0, False)):
            v = _vec3(name, getattr(self, name))
            if any((x <= minimum) if strict else (x < minimum) for x in v):
                raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum:g} on every axis, got {list(v)}")
            object.__setattr__(self, name, v)

    @classmethod
    def from_values(cls, m_t: Any = (1.0, 1.0, 1.0), k_dt: Any = None, k_pt: Any = (1.0, 1.0, 1.0),
                    zeta_t: Any = None) -> "AdmittanceGains":
        """Gains from plain values (sequences or one number each). The damping is ``k_dt``
        (None: experiment 16's), unless a ratio ``zeta_t`` (>= 0) is given: then
        K_Dt = 2 zeta_t sqrt(M_t K_Pt) per axis and ``k_dt`` is ignored (the ros2_controllers
        admittance convention: a stiffness change keeps the damping ratio). ValueError
        naming the field."""
        if zeta_t is None:
            return cls(_vec3("m_t", m_t), _vec3("k_dt", (2.0, 1.0, 2.0) if k_dt is None else k_dt), _vec3("k_pt", k_pt))
        zeta = np.array(_vec3("zeta_t", zeta_t))
        if np.any(zeta < 0.0):
            raise ValueError(f"zeta_t must be >= 0 on every axis, got {zeta.tolist()}")
        base = cls(_vec3("m_t", m_t), (0.0, 0.0, 0.0), _vec3("k_pt", k_pt))   # validates m_t, k_pt
        return cls(base.m_t, _vec3("k_dt", 2.0 * zeta * np.sqrt(np.array(base.m_t) * np.array(base.k_pt))), base.k_pt)

    @property
    def zeta_t(self) -> Array:
        """The damping ratio per axis, K_Dt / (2 sqrt(M_t K_Pt)) (inf where K_Pt = 0)."""
        with np.errstate(divide="ignore"):
            return np.array(self.k_dt) / (2.0 * np.sqrt(np.array(self.m_t) * np.array(self.k_pt)))


@dataclass(frozen=True)
class AdmittanceState:
    """The outer loop's state: the time of its last update t (s), z = x_d - x_t (m) and
    zdot (m/s), per frame-0 axis."""

    t: float
    z: Array
    zdot: Array

    @classmethod
    def at_rest(cls, t: float) -> "AdmittanceState":
        """The start: z = zdot = 0 at the first update (x_t = x_d, bumpless)."""
        return cls(float(t), np.zeros(3), np.zeros(3))


def admittance_acceleration(gains: AdmittanceGains, state: AdmittanceState, h_e: Array) -> Array:
    """zdd = M_t^-1 (h_e - K_Dt zdot - K_Pt z) at ``state`` (report 5.7)."""
    h = np.asarray(h_e, dtype=float).reshape(3)
    return (h - np.array(gains.k_dt) * state.zdot - np.array(gains.k_pt) * state.z) / np.array(gains.m_t)


def admittance_step(gains: AdmittanceGains, state: AdmittanceState, t: float, h_e: Array) -> AdmittanceState:
    """The state at time ``t``: M_t zdd + K_Dt zd + K_Pt z = h_e integrated from state.t to t
    with h_e held, by one semi-implicit Euler step (zdd from the current z, zdot; then
    zdot += dt zdd, z += dt zdot with the new zdot), dt = max(t - state.t, 0): a time going
    backwards (a simulator reset) integrates nothing and restarts the clock at t. Stable for
    dt sqrt(K_Pt / M_t) < 2 (undamped); the experiment's gains at 1 ms are far inside."""
    dt = max(float(t) - state.t, 0.0)
    zdd = admittance_acceleration(gains, state, h_e)
    zdot = state.zdot + dt * zdd
    return AdmittanceState(float(t), state.z + dt * zdot, zdot)


def compliant_frame(ref: CartesianReference, state: AdmittanceState, gains: AdmittanceGains,
                    h_e: Array) -> CartesianReference:
    """The compliant frame at ``state``: x_t = x_d - z, xdot_t = xdot_d - zdot,
    xdd_t = xdd_d - zdd (zdd of the admittance at this state and force h_e), the reference
    the inner motion loop tracks. With z = zdot = 0 and h_e = 0 it is ``ref`` exactly."""
    zdd = admittance_acceleration(gains, state, h_e)
    return CartesianReference(ref.x - state.z, ref.xdot - state.zdot, ref.xddot - zdd)
