"""Joint-space reference generators: step, sinusoid, square wave, cubic and quintic
through waypoints (the references of the report's experiments, section 5).

Each generator is a small immutable object whose :meth:`sample` maps time (s)
to a :class:`JointReference` (q_d, qdot_d, qddot_d). They are built and validated
from a plain mapping by :func:`make_reference`, the one place the controller
node's ``reference.*`` parameters are checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol

import numpy as np

Array = np.ndarray


@dataclass(frozen=True)
class JointReference:
    """Desired joint position, velocity and acceleration at one instant."""

    q: Array
    qdot: Array
    qddot: Array


class ReferenceGenerator(Protocol):
    def sample(self, t: float) -> JointReference: ...


@dataclass(frozen=True)
class Step:
    """q_d = q_initial before ``t_step``, q_final from then on (experiments 1-3)."""

    q_initial: Array
    q_final: Array
    t_step: float = 0.0

    def sample(self, t: float) -> JointReference:
        zero = np.zeros_like(self.q_final)
        return JointReference(self.q_final if t >= self.t_step else self.q_initial, zero, zero)


@dataclass(frozen=True)
class Sinusoid:
    """q_d = offset + amplitude sin(omega t) per joint (experiment 4), omega in rad/s."""

    offset: Array
    amplitude: Array
    omega: Array

    def sample(self, t: float) -> JointReference:
        s, c = np.sin(self.omega * t), np.cos(self.omega * t)
        return JointReference(self.offset + self.amplitude * s, self.amplitude * self.omega * c,
                              -self.amplitude * self.omega**2 * s)


@dataclass(frozen=True)
class SquareWave:
    """q_d = offset + amplitude sign(sin(omega t)) (a train of steps; zero derivatives)."""

    offset: Array
    amplitude: Array
    omega: Array

    def sample(self, t: float) -> JointReference:
        level = np.where(np.sin(self.omega * t) >= 0.0, 1.0, -1.0)
        zero = np.zeros_like(self.offset)
        return JointReference(self.offset + self.amplitude * level, zero, zero)


@dataclass(frozen=True)
class PolynomialThroughWaypoints:
    """Piecewise cubic (``order=3``) or quintic (``order=5``) through waypoints with zero
    velocity (and, for quintics, zero acceleration) at every waypoint, as MATLAB's
    ``cubicpolytraj``/``quinticpolytraj`` with default boundary conditions (experiments 6, 11).
    Before the first time the first waypoint is held, after the last the last one.
    """

    times: Array        # (m,)
    waypoints: Array    # (m, n)
    order: int = 5

    def sample(self, t: float) -> JointReference:
        times, pts = self.times, self.waypoints
        zero = np.zeros(pts.shape[1])
        if t <= times[0]:
            return JointReference(pts[0].copy(), zero, zero)
        if t >= times[-1]:
            return JointReference(pts[-1].copy(), zero, zero)
        k = int(np.searchsorted(times, t, side="right") - 1)
        duration = times[k + 1] - times[k]
        s = (t - times[k]) / duration
        if self.order == 3:
            shape, dshape, ddshape = 3 * s**2 - 2 * s**3, 6 * s - 6 * s**2, 6 - 12 * s
        else:
            shape = 10 * s**3 - 15 * s**4 + 6 * s**5
            dshape = 30 * s**2 - 60 * s**3 + 30 * s**4
            ddshape = 60 * s - 180 * s**2 + 120 * s**3
        delta = pts[k + 1] - pts[k]
        return JointReference(pts[k] + delta * shape, delta * dshape / duration, delta * ddshape / duration**2)


REFERENCE_TYPES = ("step", "sinusoid", "square", "cubic", "quintic", "topic")


def _vector(cfg: Mapping[str, Any], key: str, n: int, default: float | None = None) -> Array:
    value = cfg.get(key)
    if value is None or (hasattr(value, "__len__") and len(value) == 0):  # type: ignore[arg-type]
        if default is None:
            raise ValueError(f"reference.{key} is required")
        return np.full(n, float(default))
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape != (n,):
        raise ValueError(f"reference.{key} must have {n} values (one per joint), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"reference.{key} must be finite, got {arr.tolist()}")
    return arr


def make_reference(cfg: Mapping[str, Any], n: int,
                   q_min: Array | None = None, q_max: Array | None = None) -> ReferenceGenerator | None:
    """Build the generator described by ``cfg`` (the ``reference.*`` parameters without
    their prefix) for ``n`` joints; ``None`` for ``type: topic`` (references arrive on a
    topic). Raises ValueError naming the offending key. Positions outside
    [q_min, q_max] are rejected: the reference must be a reachable configuration.
    """
    kind = str(cfg.get("type", "step"))
    if kind not in REFERENCE_TYPES:
        raise ValueError(f"reference.type must be one of {REFERENCE_TYPES}, got {kind!r}")
    if kind == "topic":
        return None
    gen: ReferenceGenerator
    if kind == "step":
        gen = Step(_vector(cfg, "q_initial", n, 0.0), _vector(cfg, "q_final", n), float(cfg.get("t_step", 0.0)))
        extremes = [gen.q_initial, gen.q_final]
    elif kind in ("sinusoid", "square"):
        offset, amplitude = _vector(cfg, "offset", n, 0.0), _vector(cfg, "amplitude", n)
        omega = _vector(cfg, "omega", n)
        if np.any(omega < 0):
            raise ValueError("reference.omega must be >= 0 (rad/s)")
        gen = (Sinusoid if kind == "sinusoid" else SquareWave)(offset, amplitude, omega)
        extremes = [offset + np.abs(amplitude), offset - np.abs(amplitude)]
    else:
        times = np.asarray(cfg.get("times", []), dtype=float).reshape(-1)
        flat = np.asarray(cfg.get("waypoints", []), dtype=float).reshape(-1)
        if times.size < 2:
            raise ValueError("reference.times needs at least two waypoint times")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise ValueError(f"reference.times must be finite and strictly increasing, got {times.tolist()}")
        if flat.size != times.size * n or not np.all(np.isfinite(flat)):
            raise ValueError(f"reference.waypoints must be {times.size} x {n} finite values "
                             f"(one row of {n} joint values per time, flattened), got {flat.size}")
        gen = PolynomialThroughWaypoints(times, flat.reshape(times.size, n), 3 if kind == "cubic" else 5)
        extremes = list(gen.waypoints)
    if q_min is not None and q_max is not None:
        for q in extremes:
            if np.any(q < q_min - 1e-12) or np.any(q > q_max + 1e-12):
                raise ValueError(f"reference reaches {np.round(q, 6).tolist()}, outside the joint limits "
                                 f"[{q_min.tolist()}, {q_max.tolist()}]")
    return gen
