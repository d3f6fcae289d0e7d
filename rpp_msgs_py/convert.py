"""Conversions between numpy arrays and the standard ROS messages of the graph.

Incoming messages are checked here (names, sizes, finiteness): a malformed command
raises :class:`MessageError` with the reason, so it never reaches the dynamics.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, WrenchStamped
from geometry_msgs.msg import Transform, Twist
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

Array = np.ndarray


class MessageError(ValueError):
    """A message that cannot be used, with the reason."""


def sim_time_ns(t: float) -> int:
    """Sim time (s) in integer nanoseconds, rounded: the stamps of the graph."""
    return int(round(t * 1e9))


def time_msg(t: float) -> Time:
    """Sim time (s) as a builtin_interfaces/Time, rounded to the nanosecond."""
    ns = sim_time_ns(t)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def time_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def joint_state(names: Sequence[str], t: float, position: Array | None = None, velocity: Array | None = None,
                effort: Array | None = None, frame_id: str = "") -> JointState:
    """A JointState stamped with sim time ``t``; absent fields stay empty, as the message allows."""
    msg = JointState()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    if position is not None:
        msg.position = np.asarray(position, dtype=float).tolist()
    if velocity is not None:
        msg.velocity = np.asarray(velocity, dtype=float).tolist()
    if effort is not None:
        msg.effort = np.asarray(effort, dtype=float).tolist()
    return msg


def _field(msg: JointState, field: str, names: Sequence[str], required: bool) -> Array | None:
    values = np.asarray(getattr(msg, field), dtype=float)
    if values.size == 0 and not required:
        return None
    if values.size != len(names):
        raise MessageError(f"{field} has {values.size} values for {len(names)} joints {list(names)}")
    if not np.all(np.isfinite(values)):
        raise MessageError(f"{field} is not finite: {values.tolist()}")
    return values


def joint_arrays(msg: JointState, names: Sequence[str], fields: Sequence[str] = ("position", "velocity"),
                 optional: Sequence[str] = ()) -> dict[str, Array | None]:
    """Check a JointState against the expected joint ``names`` (same names, same order)
    and return the requested fields as arrays. Raises MessageError with the reason."""
    if list(msg.name) != list(names):
        raise MessageError(f"joint names {list(msg.name)} do not match the expected {list(names)}")
    out = {f: _field(msg, f, names, True) for f in fields}
    out.update({f: _field(msg, f, names, False) for f in optional})
    return out


def cartesian_reference(t: float, x: Array, xdot: Array | None = None, xddot: Array | None = None,
                        frame_id: str = "frame0", point_name: str = "ee") -> MultiDOFJointTrajectory:
    """A Cartesian reference (x_d, xdot_d, xddot_d of the end effector, frame ``frame_id``)
    as a one-point trajectory_msgs/MultiDOFJointTrajectory: translation, linear velocity and
    linear acceleration of ``point_name``, the standard message for Cartesian targets."""
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    msg.joint_names = [point_name]
    point = MultiDOFJointTrajectoryPoint()
    transform, velocity, acceleration = Transform(), Twist(), Twist()
    tr = transform.translation
    tr.x, tr.y, tr.z = (float(v) for v in x)
    transform.rotation.w = 1.0
    if xdot is not None:
        velocity.linear.x, velocity.linear.y, velocity.linear.z = (float(v) for v in xdot)
    if xddot is not None:
        acceleration.linear.x, acceleration.linear.y, acceleration.linear.z = (float(v) for v in xddot)
    point.transforms, point.velocities, point.accelerations = [transform], [velocity], [acceleration]
    msg.points = [point]
    return msg


def cartesian_arrays(msg: MultiDOFJointTrajectory, frame_id: str) -> tuple[Array, Array, Array]:
    """(x, xdot, xddot) of the first point of a Cartesian reference in ``frame_id`` (an empty
    frame is taken to mean it); velocity and acceleration may be absent (zero). Raises
    MessageError with the reason."""
    if msg.header.frame_id not in ("", frame_id):
        raise MessageError(f"frame '{msg.header.frame_id}' is not {frame_id}")
    if not msg.points or not msg.points[0].transforms:
        raise MessageError("no point with a transform")
    point = msg.points[0]
    t = point.transforms[0].translation
    out = [np.array([t.x, t.y, t.z])]
    for twists in (point.velocities, point.accelerations):
        v = twists[0].linear if twists else None
        out.append(np.zeros(3) if v is None else np.array([v.x, v.y, v.z]))
    if not all(np.all(np.isfinite(a)) for a in out):
        raise MessageError(f"not finite: {[a.tolist() for a in out]}")
    return out[0], out[1], out[2]


def wrench_force(msg: WrenchStamped) -> Array:
    f = msg.wrench.force
    return np.array([f.x, f.y, f.z])


def pose(t: float, homogeneous: Array, frame_id: str) -> PoseStamped:
    """A PoseStamped from a 4x4 homogeneous transform (quaternion from its rotation)."""
    msg = PoseStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    p = msg.pose.position
    p.x, p.y, p.z = (float(v) for v in homogeneous[:3, 3])
    x, y, z, w = rotation_to_quaternion(homogeneous[:3, :3])
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = x, y, z, w
    return msg


def rotation_to_quaternion(r: Array) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, w >= 0 (Shepperd's method)."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4.0)
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = s / 4.0
        v[j] = (r[j, i] + r[i, j]) / s
        v[k] = (r[k, i] + r[i, k]) / s
        q = (v[0], v[1], v[2], (r[k, j] - r[j, k]) / s)
    if q[3] < 0:
        q = tuple(-c for c in q)
    return tuple(float(c) for c in q)  # type: ignore[return-value]
