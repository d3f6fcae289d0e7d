"""Reference generators: step, sinusoid, square wave, cubic and quintic through
waypoints (the references of the report's experiments, section 5), in joint space
or in the operational space (end-effector position in frame 0).

Each generator is a small immutable object whose :meth:`sample` maps time (s) to a
:class:`JointReference` (q_d, qdot_d, qddot_d) or, for ``space="operational"``, a
:class:`CartesianReference` (x_d, xdot_d, xddot_d in frame 0). They are built and
validated from a plain mapping by :func:`make_reference`, the one place the
controller node's ``reference.*`` parameters are checked; :func:`in_space` maps a
sample between the spaces (FK and its derivatives one way, the closed IK the other),
so that any law can follow any reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Protocol, Union

import numpy as np

if TYPE_CHECKING:
    from rpp_sim.model import ArmModel, RppModel

Array = np.ndarray

SPACES = ("joint", "operational")


@dataclass(frozen=True)
class JointReference:
    """Desired joint position, velocity and acceleration at one instant."""

    q: Array
    qdot: Array
    qddot: Array


@dataclass(frozen=True)
class CartesianReference:
    """Desired end-effector position, velocity and acceleration in frame 0 at one instant (m, m/s, m/s^2)."""

    x: Array
    xdot: Array
    xddot: Array


Reference = Union[JointReference, CartesianReference]


def _point(space: str, p: Array, v: Array, a: Array) -> Reference:
    return JointReference(p, v, a) if space == "joint" else CartesianReference(p, v, a)


class ReferenceGenerator(Protocol):
    @property
    def space(self) -> str: ...

    def sample(self, t: float) -> Reference: ...


@dataclass(frozen=True)
class Step:
    """q_d = q_initial before ``t_step``, q_final from then on (experiments 1-3)."""

    q_initial: Array
    q_final: Array
    t_step: float = 0.0
    space: str = "joint"

    def sample(self, t: float) -> Reference:
        zero = np.zeros_like(self.q_final)
        return _point(self.space, self.q_final if t >= self.t_step else self.q_initial, zero, zero)


@dataclass(frozen=True)
class Sinusoid:
    """q_d = offset + amplitude sin(omega t) per axis (experiment 4), omega in rad/s."""

    offset: Array
    amplitude: Array
    omega: Array
    space: str = "joint"

    def sample(self, t: float) -> Reference:
        s, c = np.sin(self.omega * t), np.cos(self.omega * t)
        return _point(self.space, self.offset + self.amplitude * s, self.amplitude * self.omega * c,
                      -self.amplitude * self.omega**2 * s)


@dataclass(frozen=True)
class SquareWave:
    """q_d = offset + amplitude sign(sin(omega t)) (a train of steps; zero derivatives)."""

    offset: Array
    amplitude: Array
    omega: Array
    space: str = "joint"

    def sample(self, t: float) -> Reference:
        level = np.where(np.sin(self.omega * t) >= 0.0, 1.0, -1.0)
        zero = np.zeros_like(self.offset)
        return _point(self.space, self.offset + self.amplitude * level, zero, zero)


@dataclass(frozen=True)
class SquareAcceleration:
    """qdd_d = amplitude sign(cos(omega t)): a square wave on the acceleration (the report's
    second adaptive reference, section 5.10), integrated in closed form. The velocity is a
    zero-mean triangle wave and q_d = offset + a smooth periodic swing in
    [offset, offset + amplitude T^2 / 16] (T = 2 pi / omega), starting at rest at the offset."""

    offset: Array
    amplitude: Array
    omega: Array
    space: str = "joint"

    def sample(self, t: float) -> Reference:
        with np.errstate(divide="ignore", invalid="ignore"):
            period = np.where(self.omega > 0, 2.0 * np.pi / self.omega, np.inf)
            tau = np.where(np.isfinite(period), np.mod(t, period), t)
        a, quarter = self.amplitude, period / 4.0
        rising, falling = tau < quarter, tau < 3.0 * quarter
        acc = np.where(rising | ~falling, a, -a)
        vel = np.where(rising, a * tau, np.where(falling, a * (period / 2.0 - tau), a * (tau - period)))
        mid = a * period**2 / 32.0 + a * ((period / 2.0) * (tau - quarter) - (tau**2 - quarter**2) / 2.0)
        pos = np.where(rising, a * tau**2 / 2.0, np.where(falling, mid, a * (tau - period) ** 2 / 2.0))
        return _point(self.space, self.offset + np.nan_to_num(pos), np.nan_to_num(vel), acc)


@dataclass(frozen=True)
class PolynomialThroughWaypoints:
    """Piecewise cubic (``order=3``) or quintic (``order=5``) through waypoints with zero
    velocity (and, for quintics, zero acceleration) at every waypoint, as MATLAB's
    ``cubicpolytraj``/``quinticpolytraj`` with default boundary conditions (experiments 6, 11).
    Before the first time the first waypoint is held, after the last the last one.
    Every axis shares the shape function, so in the operational space each segment is a
    straight line between its waypoints.
    """

    times: Array        # (m,)
    waypoints: Array    # (m, n)
    order: int = 5
    space: str = "joint"

    def sample(self, t: float) -> Reference:
        times, pts = self.times, self.waypoints
        zero = np.zeros(pts.shape[1])
        if t <= times[0]:
            return _point(self.space, pts[0].copy(), zero, zero)
        if t >= times[-1]:
            return _point(self.space, pts[-1].copy(), zero, zero)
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
        return _point(self.space, pts[k] + delta * shape, delta * dshape / duration, delta * ddshape / duration**2)


class ValuesOutOfStep(ValueError):
    """Values that are wrong only together, e.g. ``reference.times`` and ``reference.waypoints``
    of different lengths: ``names`` are the parameters that must change together. Changed one
    at a time (``ros2 param set``, ``ros2 param load``), a node keeps the previous values in
    force and waits for the matching one (see ``rpp_msgs_py.params.PendingChange``)."""

    def __init__(self, message: str, names: tuple[str, ...]) -> None:
        super().__init__(message)
        self.names = names


REFERENCE_TYPES = ("step", "sinusoid", "square", "square_acceleration", "cubic", "quintic", "topic")
#: How the position values of a reference (q_initial, q_final, waypoints) are given: in the
#: reference's own space, as joint values (mapped by FK: the report's experiment 11), or as
#: frame-0 positions (mapped by the closed IK).
POINTS_SPACES = ("same", "joint", "operational")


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
        raise ValueError(f"reference.{key} must have {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"reference.{key} must be finite, got {arr.tolist()}")
    return arr


def _rpp(model: "ArmModel | None", why: str) -> "RppModel":
    from rpp_sim.model import RppModel

    if not isinstance(model, RppModel):
        raise ValueError(f"{why} needs the RPP arm's kinematics (robot: rpp)")
    return model


def check_reachable(model: "RppModel", points: Array, what: str = "reference") -> None:
    """Raise ValueError unless every frame-0 position in ``points`` (N x 3) has a closed-IK
    solution within the joint limits (report 2.2): the workspace is the cylinder shell
    l1 + l3 + d3 = sqrt(x^2 + y^2), z = l2 + d2, with theta1 = atan2(y, x). Names the first
    offending point and the joint limit it violates."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    prm = model.params
    radius = np.hypot(p[:, 0], p[:, 1])
    q = np.column_stack([np.arctan2(p[:, 1], p[:, 0]), p[:, 2] - prm.l2, radius - prm.l1 - prm.l3])
    bad = (radius == 0.0) | np.any(q < model.q_min - 1e-12, axis=1) | np.any(q > model.q_max + 1e-12, axis=1)
    if not bad.any():
        return
    k = int(np.argmax(bad))
    if radius[k] == 0.0:
        raise ValueError(f"{what} reaches x = {np.round(p[k], 6).tolist()} (frame 0), on joint 1's axis: outside the workspace")
    j = int(np.argmax((q[k] < model.q_min - 1e-12) | (q[k] > model.q_max + 1e-12)))
    raise ValueError(f"{what} reaches x = {np.round(p[k], 6).tolist()} (frame 0), which needs "
                     f"{model.joint_names[j]} = {q[k, j]:.6g}, outside its limits "
                     f"[{model.q_min[j]:g}, {model.q_max[j]:g}]: outside the workspace")


def _segment_points(a: Array, b: Array) -> Array:
    """The points of the straight segment a-b (frame 0) that decide whether all of it is
    reachable (:func:`check_reachable` on them is exact for the whole segment): z and the
    largest radius are extreme at its ends, the smallest radius (the workspace's inner hole)
    at its point closest to joint 1's axis, and theta1 = atan2(y, x), monotonic along a line
    that misses the axis, is extreme at its ends unless the segment crosses the half-plane
    y = 0, x < 0, where theta1 = +-pi (past the joint-1 limits): that crossing is added."""
    d = b - a
    dxy = float(d[:2] @ d[:2])
    s = float(np.clip(-(a[:2] @ d[:2]) / dxy, 0.0, 1.0)) if dxy > 0 else 0.0
    points = [a, b, a + s * d]
    if min(a[1], b[1]) < 0.0 < max(a[1], b[1]):
        cross = a + a[1] / (a[1] - b[1]) * d
        if cross[0] < 0.0:
            points.append(np.array([cross[0], 0.0, cross[2]]))
    return np.array(points)


def _corners(lo: Array, hi: Array) -> Array:
    """The 8 corners of the axis-aligned box [lo, hi] (frame 0)."""
    return np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), axis=-1).reshape(-1, 3)


def _box_points(lo: Array, hi: Array) -> Array:
    """The points of the axis-aligned box [lo, hi] (frame 0) that decide whether all of it is
    reachable: the 8 corners (the extremes of z, of the largest radius and, for a box away
    from the half-plane y = 0, x < 0, of theta1), the point closest to joint 1's axis (the
    smallest radius: the inner hole) and, for a box meeting that half-plane, a point on it
    (theta1 = pi)."""
    nearest = np.array([np.clip(0.0, lo[0], hi[0]), np.clip(0.0, lo[1], hi[1]), lo[2]])
    points = [_corners(lo, hi), nearest[None, :]]
    if lo[0] < 0.0 and lo[1] <= 0.0 <= hi[1]:
        points.append(np.array([[lo[0], 0.0, lo[2]]]))
    return np.vstack(points)


def _operational_path(gen: ReferenceGenerator) -> Array:
    """Positions of an operational-space reference that decide, exactly, whether all it
    passes through is reachable: a step's two values, for each polynomial segment (a
    straight line) :func:`_segment_points`, a square wave's corners (the only values it
    takes), and for a sinusoid and a square-acceleration swing, which fill their box,
    :func:`_box_points`."""
    if isinstance(gen, Step):
        return np.array([gen.q_initial, gen.q_final])
    if isinstance(gen, PolynomialThroughWaypoints):
        return np.vstack([_segment_points(a, b) for a, b in zip(gen.waypoints[:-1], gen.waypoints[1:])])
    if isinstance(gen, SquareAcceleration):
        swing = gen.amplitude * (2.0 * np.pi / np.maximum(gen.omega, 1e-9)) ** 2 / 16.0
        return _box_points(np.minimum(gen.offset, gen.offset + swing), np.maximum(gen.offset, gen.offset + swing))
    assert isinstance(gen, (Sinusoid, SquareWave))
    lo, hi = gen.offset - np.abs(gen.amplitude), gen.offset + np.abs(gen.amplitude)
    return _corners(lo, hi) if isinstance(gen, SquareWave) else _box_points(lo, hi)


def make_reference(cfg: Mapping[str, Any], n: int, q_min: Array | None = None, q_max: Array | None = None,
                   model: "ArmModel | None" = None) -> ReferenceGenerator | None:
    """Build the generator described by ``cfg`` (the ``reference.*`` parameters without
    their prefix) for ``n`` joints; ``None`` for ``type: topic`` (references arrive on a
    topic). Raises ValueError naming the offending key.

    ``space`` (joint, operational) is where the reference is interpolated; ``points_space``
    how its positions are given (see :data:`POINTS_SPACES`). A joint-space reference must
    stay within [q_min, q_max]; an operational one within the workspace of ``model`` (the
    RPP arm), checked along its whole path: the reference must be reachable, here and not
    mid-run.
    """
    kind = str(cfg.get("type", "step"))
    if kind not in REFERENCE_TYPES:
        raise ValueError(f"reference.type must be one of {REFERENCE_TYPES}, got {kind!r}")
    space, points_space = str(cfg.get("space", "joint")), str(cfg.get("points_space", "same"))
    if space not in SPACES:
        raise ValueError(f"reference.space must be one of {SPACES}, got {space!r}")
    if points_space not in POINTS_SPACES:
        raise ValueError(f"reference.points_space must be one of {POINTS_SPACES}, got {points_space!r}")
    points_space = space if points_space == "same" else points_space
    rpp = _rpp(model, "an operational-space reference") if "operational" in (space, points_space) else None
    if kind == "topic":
        return None
    periodic: dict[str, type[Sinusoid] | type[SquareWave] | type[SquareAcceleration]] = {
        "sinusoid": Sinusoid, "square": SquareWave, "square_acceleration": SquareAcceleration}
    if points_space != space and kind in periodic:
        raise ValueError("reference.points_space: a periodic reference is given in its own space "
                         f"(points_space 'same' or '{space}')")
    dim = n if points_space == "joint" else 3

    def position(p: Array, key: str) -> Array:
        """A position given in points_space, checked there, mapped to the reference's space."""
        if points_space == "joint" and q_min is not None and q_max is not None:
            if np.any(p < q_min - 1e-12) or np.any(p > q_max + 1e-12):
                raise ValueError(f"reference.{key} reaches {np.round(p, 6).tolist()}, outside the joint limits "
                                 f"[{q_min.tolist()}, {q_max.tolist()}]")
        if points_space == space:
            return p
        assert rpp is not None
        if space == "operational":
            return rpp.ee_position(p).copy()
        check_reachable(rpp, p[None, :], f"reference.{key}")
        return rpp.ik(p, check_limits=False)

    gen: ReferenceGenerator
    if kind == "step":
        t_step, q_final = float(cfg.get("t_step", 0.0)), position(_vector(cfg, "q_final", dim, 0.0), "q_final")
        # With t_step = 0 the initial value is never used (and its default, zero, is no frame-0 position).
        q_initial = position(_vector(cfg, "q_initial", dim, 0.0), "q_initial") if t_step > 0 else q_final
        gen = Step(q_initial, q_final, t_step, space)
    elif kind in periodic:
        offset, amplitude = _vector(cfg, "offset", dim, 0.0), _vector(cfg, "amplitude", dim, 0.0)
        omega = _vector(cfg, "omega", dim, 1.0)
        if np.any(omega < 0):
            raise ValueError("reference.omega must be >= 0 (rad/s)")
        gen = periodic[kind](offset, amplitude, omega, space)
        if kind == "square_acceleration":     # the swing: offset to offset + A T^2 / 16
            with np.errstate(divide="ignore"):
                swing = np.where(omega > 0, amplitude * (2.0 * np.pi / omega) ** 2 / 16.0, np.inf * amplitude)
            extremes = [offset, offset + np.nan_to_num(swing, nan=0.0)]
        else:
            extremes = [offset + np.abs(amplitude), offset - np.abs(amplitude)]
        if space == "joint":
            for p in extremes:
                position(p, "offset/amplitude")
    else:
        times = np.asarray(cfg.get("times", []), dtype=float).reshape(-1)
        flat = np.asarray(cfg.get("waypoints", []), dtype=float).reshape(-1)
        if times.size < 2:
            raise ValueError("reference.times needs at least two waypoint times")
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise ValueError(f"reference.times must be finite and strictly increasing, got {times.tolist()}")
        shape = (f"reference.waypoints must be {times.size} x {dim} finite values "
                 f"(one row of {dim} values per time, flattened), got {flat.size}")
        if not np.all(np.isfinite(flat)) or flat.size % dim or flat.size < 2 * dim:
            raise ValueError(shape)
        if flat.size != times.size * dim:    # rows for other times: changed live, the node waits for the match
            raise ValuesOutOfStep(shape, ("reference.times", "reference.waypoints"))
        rows = [position(p, f"waypoints[{i}]") for i, p in enumerate(flat.reshape(times.size, dim))]
        gen = PolynomialThroughWaypoints(times, np.array(rows), 3 if kind == "cubic" else 5, space)
    if space == "operational":
        assert rpp is not None
        check_reachable(rpp, _operational_path(gen))
    return gen


def in_space(model: "ArmModel", ref: Reference, space: str) -> Reference:
    """``ref`` expressed in ``space``: a joint reference maps to frame 0 by FK,
    xdot = J_A qdot, xdd = J_A qdd + Jdot_A qdot; a Cartesian one to the joints by the
    closed IK (section 2.2), qdot = J_A^-1 xdot, qdd = J_A^-1 (xdd - Jdot_A qdot)."""
    if space == "joint" and isinstance(ref, JointReference):
        return ref
    if space == "operational" and isinstance(ref, CartesianReference):
        return ref
    rpp = _rpp(model, "mapping a reference between joint and operational space")
    if isinstance(ref, JointReference):
        jac = rpp.analytical_jacobian(ref.q)
        return CartesianReference(rpp.ee_position(ref.q).copy(), jac @ ref.qdot,
                                  jac @ ref.qddot + rpp.analytical_jacobian_dot(ref.q, ref.qdot) @ ref.qdot)
    q = rpp.ik(ref.x, check_limits=False)
    jac = rpp.analytical_jacobian(q)
    qdot = np.linalg.solve(jac, ref.xdot)
    return JointReference(q, qdot, np.linalg.solve(jac, ref.xddot - rpp.analytical_jacobian_dot(q, qdot) @ qdot))
