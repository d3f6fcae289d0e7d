"""``rpp_controller``: the controller node, one node for every control law.

Subscribes ``/joint_states`` (and ``/rpp/contact_wrench`` for laws that need h_e),
calls the law selected by the parameter ``controller`` (see :data:`~rpp_control.laws.LAWS`)
and publishes ``/rpp/effort_command`` stamped with the state it answers, plus the
reference it tracks and its error (``/rpp/controller/reference``, ``/rpp/controller/error``,
at ``state_publish_rate``, 100 Hz of sim time by default) so that bags show them. State and
command travel as CDR bytes (:mod:`rpp_msgs_py.cdr`); the node spins on
:class:`~rpp_msgs_py.executor.StreamExecutor`.

Parameters: ``controller`` (live: switching is bumpless, the new law's state is seeded
from the last measurement); ``<law>.<gain>`` and ``<law>.<option>`` for every law (live);
``reference.*`` (live; see :func:`~rpp_control.trajectory.make_reference`; ``reference.type:
topic`` follows ``/rpp/reference_command`` (joint) or ``/rpp/cartesian_reference_command``
(``reference.space: operational``)); ``robot`` and ``model_mass_scale`` (read-only: the
controller's own model may be wrong on purpose, report experiment 7). Any law follows any
reference: a joint reference is mapped to frame 0 by FK for an operational-space law, a
Cartesian one to the joints by IK for a joint-space law. A law's own state (an adaptive
estimate, a force law's x_F) goes out on ``/rpp/controller/state``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from rpp_msgs_py import cdr, convert, dds, topics
from rpp_msgs_py.executor import StreamExecutor, busy_wait_spec, spin_until_shutdown
from rpp_msgs_py.params import ParameterTable, ParamSpec, float_spec, floats_spec
from trajectory_msgs.msg import MultiDOFJointTrajectory

from rpp_sim.model import ROBOTS, ArmModel, load_model

from .laws import LAWS, ControlLaw, RobotState
from .trajectory import (POINTS_SPACES, REFERENCE_TYPES, SPACES, CartesianReference, JointReference, Reference,
                         ReferenceGenerator, check_reachable, in_space, make_reference)

#: How long a state may wait for its contact wrench before the last known one is used (s, wall).
WRENCH_WAIT_S = 0.05
REFERENCE_KEYS = ("type", "space", "points_space", "q_initial", "q_final", "t_step", "offset", "amplitude", "omega",
                  "times", "waypoints")


def parameter_specs() -> list[ParamSpec]:
    """The controller's parameters (ros__parameters of node ``rpp_controller``). Per-axis
    values have one entry per joint (or frame-0 axis) of the model, or one for all; their
    sizes are checked against the model in :func:`controller_config`."""
    specs = [
        ParamSpec("controller", "str", "joint_pd", "the control law", choices=tuple(LAWS)),
        ParamSpec("robot", "str", "rpp", "the robot the controller's model describes", read_only=True,
                  choices=ROBOTS),
        ParamSpec("robot_parameters_file", "str", "", "robot YAML the controller's model is built from "
                  "(empty: config/robot.yaml or config/link1dof.yaml)", read_only=True),
        floats_spec("model_mass_scale", (), "factor on each link mass in the controller's model (empty: 1)",
                    read_only=True, minimum=1e-3),
        float_spec("state_publish_rate", 100.0, f"messages per second of sim time on {topics.CONTROLLER_REFERENCE}, "
                   f"{topics.CONTROLLER_ERROR} and {topics.CONTROLLER_STATE} (0: one per state; "
                   f"{topics.EFFORT_COMMAND} always answers every state)", minimum=0.0, maximum=1e6),
        busy_wait_spec("the next state"),
        ParamSpec("reference.type", "str", "step", "reference generator", choices=REFERENCE_TYPES),
        ParamSpec("reference.space", "str", "joint", "where the reference is interpolated: joint values or the "
                  "end-effector position in frame 0 (m)", choices=SPACES),
        ParamSpec("reference.points_space", "str", "same", "how q_initial, q_final and waypoints are given: in "
                  "the reference's space, as joint values (mapped by FK) or frame-0 positions (mapped by IK)",
                  choices=POINTS_SPACES),
        floats_spec("reference.q_initial", (), "step: value before t_step (empty: zeros)"),
        floats_spec("reference.q_final", (), "step: value from t_step on (empty: zeros)"),
        float_spec("reference.t_step", 0.0, "step: switching time, s", minimum=0.0, maximum=1e6),
        floats_spec("reference.offset", (), "sinusoid/square: offset (empty: zeros)"),
        floats_spec("reference.amplitude", (), "sinusoid/square: amplitude (empty: zeros)"),
        floats_spec("reference.omega", (1.0,), "sinusoid/square: angular frequency, rad/s", minimum=0.0),
        floats_spec("reference.times", (0.0, 1.0), "cubic/quintic: waypoint times, s (increasing)"),
        floats_spec("reference.waypoints", (), "cubic/quintic: one row of values per time, flattened "
                    "(len = axes x len(times))"),
    ]
    for law in LAWS.values():
        for g in law.gains:
            specs.append(floats_spec(f"{law.name}.{g.name}", g.default, f"{law.name}: {g.description}",
                                     minimum=g.minimum))
        for o in law.options:
            kind = "bool" if isinstance(o.default, bool) else "str"
            specs.append(ParamSpec(f"{law.name}.{o.name}", kind, o.default, f"{law.name}: {o.description}",
                                   choices=o.choices))
    return specs


@dataclass(frozen=True)
class ControllerConfig:
    """Validated controller settings: the law, its gains and options, the reference generator."""

    law: ControlLaw
    gains: Mapping[str, np.ndarray]
    options: Mapping[str, Any]
    reference: ReferenceGenerator | None     # None: follow the reference topic


def controller_config(values: Mapping[str, Any], model: ArmModel) -> ControllerConfig:
    """Build (and so validate) the configuration the parameter values describe."""
    law = LAWS[values["controller"]]
    options = {o.name: values[f"{law.name}.{o.name}"] for o in law.options}
    gains = law.prepare(model, {g.name: values[f"{law.name}.{g.name}"] for g in law.gains}, options)
    ref_cfg = {k: values[f"reference.{k}"] for k in REFERENCE_KEYS}
    reference = make_reference(ref_cfg, model.nq, model.q_min, model.q_max, model=model)
    return ControllerConfig(law, gains, options, reference)


def controller_model(values: Mapping[str, Any]) -> ArmModel:
    """The controller's own model: ``robot`` from ``robot_parameters_file``, masses scaled
    by ``model_mass_scale`` (one factor per link, or none)."""
    scale = values["model_mass_scale"] or None
    return load_model(values["robot"], values["robot_parameters_file"] or None, scale)


class ControllerNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("rpp_controller", **kwargs)
        self.model: ArmModel | None = None
        self.params = ParameterTable(self, parameter_specs(), self._build, self._on_change)
        self.law_state: Any = None
        self._seed_pending = True            # seed the law's state from the next measurement
        self._pending: tuple[int, np.ndarray, np.ndarray] | None = None  # (stamp, q, qdot) awaiting its wrench
        self._wrenches: dict[int, np.ndarray] = {}   # h_e by the stamp of its state
        self._last_stamp = -1
        self._topic_reference: Reference | None = None   # reference.type topic: the latest (until then: hold)
        self.commands_sent = 0
        self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])
        self.command_pub = topics.stream_publisher(self, JointState, topics.EFFORT_COMMAND)
        self.reference_pub = topics.stream_publisher(self, JointState, topics.CONTROLLER_REFERENCE)
        self.error_pub = topics.stream_publisher(self, JointState, topics.CONTROLLER_ERROR)
        self.state_pub = topics.stream_publisher(self, JointState, topics.CONTROLLER_STATE)
        # State and command are per joint; reference and error are in the law's space (joints or frame-0 axes).
        self._joint_codec = cdr.JointStateCodec(self.model.joint_names)
        self._space_codecs = {"joint": self._joint_codec, "operational": cdr.JointStateCodec(topics.FRAME0_AXES,
                                                                                                 topics.FRAME0)}
        self._state_codecs: dict[tuple[str, ...], cdr.JointStateCodec] = {}
        topics.stream_subscription(self, JointState, topics.JOINT_STATES, self._on_state, raw=True)
        topics.stream_subscription(self, JointState, topics.REFERENCE_COMMAND, self._on_reference)
        self.create_subscription(MultiDOFJointTrajectory, topics.CARTESIAN_REFERENCE_COMMAND,
                                 self._on_cartesian_reference, topics.STREAM_QOS)
        self._wrench_sub: Any = None
        self._wrench_watchdog: Any = None
        self._update_wrench_subscription(self.params.config.law)

    def _build(self, values: Mapping[str, Any]) -> ControllerConfig:
        if self.model is None:
            self.model = controller_model(values)
        return controller_config(values, self.model)

    def _on_change(self, config: ControllerConfig, changed: set[str]) -> None:
        if "state_publish_rate" in changed:
            self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])
        if "controller" in changed or changed & {f"{config.law.name}.{n}" for n in config.law.reseed_on}:
            self._seed_pending = True
        if "controller" in changed:
            self._update_wrench_subscription(config.law)
            self.get_logger().info(f"switched to controller '{config.law.name}'")

    def _update_wrench_subscription(self, law: ControlLaw) -> None:
        """Follow /rpp/contact_wrench only while the law reads h_e: each message costs an
        executor turn, 1000 a second. A state waiting for a wrench that does not come
        (the subscription was just created) is answered with the last known h_e after
        WRENCH_WAIT_S, with a warning, so that a lockstep run never stalls."""
        if law.needs_wrench and self._wrench_sub is None:
            self._wrench_sub = topics.stream_subscription(self, WrenchStamped, topics.CONTACT_WRENCH, self._on_wrench)
            self._wrench_watchdog = self.create_timer(WRENCH_WAIT_S, self._answer_stalled_state)
        elif not law.needs_wrench and self._wrench_sub is not None:
            self.destroy_subscription(self._wrench_sub)
            self.destroy_timer(self._wrench_watchdog)
            self._wrench_sub = self._wrench_watchdog = None
            self._wrenches.clear()
        if not law.needs_wrench and self._pending is not None:
            pending, self._pending = self._pending, None
            self._control(*pending)

    def _answer_stalled_state(self) -> None:
        if self._pending is None or time.monotonic() - self._pending_since < WRENCH_WAIT_S:
            return
        pending, self._pending = self._pending, None
        stamp = pending[0]
        self._wrenches[stamp] = self._wrenches[max(self._wrenches)] if self._wrenches else np.zeros(3)
        self.get_logger().warning(f"no {topics.CONTACT_WRENCH} for the state at t = {stamp * 1e-9:.3f} s: "
                                  "using the last known h_e")
        self._control(*pending)

    # --- inputs ----------------------------------------------------------------
    def _on_reference(self, msg: JointState) -> None:
        try:
            a = convert.joint_arrays(msg, self.model.joint_names, ("position",), optional=("velocity", "effort"))
        except convert.MessageError as exc:
            self.get_logger().warning(f"dropped reference: {exc}", throttle_duration_sec=1.0)
            return
        zero = np.zeros(self.model.nq)
        self._topic_reference = JointReference(
            a["position"], zero if a["velocity"] is None else a["velocity"], zero if a["effort"] is None else a["effort"])

    def _on_cartesian_reference(self, msg: MultiDOFJointTrajectory) -> None:
        try:
            x, xdot, xddot = convert.cartesian_arrays(msg, topics.FRAME0)
            check_reachable(self.model, x[None, :], "the Cartesian reference")  # type: ignore[arg-type]
        except (convert.MessageError, ValueError) as exc:
            self.get_logger().warning(f"dropped Cartesian reference: {exc}", throttle_duration_sec=1.0)
            return
        self._topic_reference = CartesianReference(x, xdot, xddot)

    def _on_wrench(self, msg: WrenchStamped) -> None:
        stamp = convert.time_ns(msg.header.stamp)
        self._wrenches[stamp] = convert.wrench_force(msg)
        while len(self._wrenches) > 100:
            self._wrenches.pop(next(iter(self._wrenches)))
        if self._pending is not None and self._pending[0] == stamp:
            pending, self._pending = self._pending, None
            self._control(*pending)

    def _on_state(self, data: bytes) -> None:
        """A joint state, as CDR bytes (decoded here: cheaper than a message object)."""
        try:
            stamp, a = self._joint_codec.arrays(data)
        except convert.MessageError as exc:
            self.get_logger().warning(f"ignored joint state: {exc}", throttle_duration_sec=1.0)
            return
        if stamp < self._last_stamp:   # the simulator was reset: wrenches "from the future" are stale
            self._wrenches = {k: v for k, v in self._wrenches.items() if k <= stamp}
        self._last_stamp = stamp
        if self.params.config.law.needs_wrench and stamp not in self._wrenches:
            self._pending = (stamp, a["position"], a["velocity"])   # computed when its wrench arrives
            self._pending_since = time.monotonic()
            return
        self._control(stamp, a["position"], a["velocity"])

    # --- the control step ------------------------------------------------------
    def _control(self, stamp: int, q: np.ndarray, qdot: np.ndarray) -> None:
        cfg = self.params.config
        t = stamp * 1e-9
        state = RobotState(t, q, qdot, self._wrenches.get(stamp, np.zeros(3)))
        if self._seed_pending:
            self.law_state = cfg.law.initial_state(self.model, state, cfg.gains, cfg.options)
            self._seed_pending = False
        if cfg.reference is None and self._topic_reference is None:
            self._topic_reference = JointReference(q.copy(), np.zeros_like(q), np.zeros_like(q))   # hold
        ref = in_space(self.model, self._topic_reference if cfg.reference is None else cfg.reference.sample(t),
                       cfg.law.space)
        out = cfg.law.compute(self.model, state, ref, cfg.gains, cfg.options, self.law_state)
        self.law_state = out.internal
        self.command_pub.publish(self._joint_codec.encode(stamp, effort=out.tau))
        self.commands_sent += 1
        if self._state_throttle.due(stamp):
            self._publish_law_state(stamp, cfg, ref, out)

    def _publish_law_state(self, stamp: int, cfg: ControllerConfig, ref: Reference, out: Any) -> None:
        """Reference and error in the law's space; the law's own state, if it publishes one."""
        codec = self._space_codecs[cfg.law.space]
        p, v, a = (ref.q, ref.qdot, ref.qddot) if isinstance(ref, JointReference) else (ref.x, ref.xdot, ref.xddot)
        self.reference_pub.publish(codec.encode(stamp, p, v, a))
        self.error_pub.publish(codec.encode(stamp, out.error, out.error_dot))
        estimate = cfg.law.published_state(self.model, cfg.options, self.law_state)
        if estimate is not None:
            names, values = estimate
            if names not in self._state_codecs:
                self._state_codecs[names] = cdr.JointStateCodec(names)
            self.state_pub.publish(self._state_codecs[names].encode(stamp, values))


def main(argv: list[str] | None = None) -> int:
    dds.configure_middleware()
    rclpy.init(args=argv)
    node = ControllerNode()
    spin_until_shutdown(node, StreamExecutor(busy_wait=node.params.values["busy_wait"]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
