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
(``reference.space: operational``); with ``reference.topic_rate`` > 0 the controller waits for
the reference stamped with each state in lockstep only, and in real time answers each state at
once with the latest one (``reference.topic_sync``, by default learnt from the simulator's
status)); ``robot`` and ``model_mass_scale`` (read-only: the
controller's own model may be wrong on purpose, report experiment 7). Any law follows any
reference: a joint reference is mapped to frame 0 by FK for an operational-space law, a
Cartesian one to the joints by IK for a joint-space law. A law's own state (an adaptive
estimate, a force law's x_F) goes out on ``/rpp/controller/state``.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":          # before the imports below (seconds on a loaded machine)
    from rpp_msgs_py.stopping import catch_early_signals
    catch_early_signals()

import json
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from rpp_msgs_py import batching, cdr, convert, topics
from rpp_msgs_py.executor import StreamExecutor, busy_wait_spec
from rpp_msgs_py.params import ParameterTable, ParamSpec, float_spec, floats_spec
from rpp_msgs_py.stopping import run_node
from trajectory_msgs.msg import MultiDOFJointTrajectory

from rpp_sim.model import ROBOTS, ArmModel, load_model
from rpp_sim.realtime import apply_placement, parse_cpus, placement_specs

from .laws import LAWS, ControlLaw, RobotState
from .trajectory import (POINTS_SPACES, REFERENCE_TYPES, SPACES, CartesianReference, JointReference, Reference,
                         ReferenceGenerator, check_reachable, in_space, make_reference)

#: How long a state may wait for its contact wrench before the last known one is used (s, wall),
#: and how often the controller checks its inputs for such stalls.
WRENCH_WAIT_S = 0.05
WRENCH_MATCH_WAIT_S = 1.0      # the same before the first wrench after subscribing
WATCHDOG_PERIOD_S = 0.05
#: ``reference.topic_sync``: whether a synchronised reference topic is waited for (see parameter_specs).
SYNC_MODES = ("auto", "lockstep", "realtime")
REFERENCE_KEYS = ("type", "space", "points_space", "q_initial", "q_final", "t_step", "offset", "amplitude", "omega",
                  "times", "waypoints")


def reference_specs() -> list[ParamSpec]:
    """The ``reference.*`` parameters of a reference generator (see
    :func:`~rpp_control.trajectory.make_reference`), shared by every node that has one."""
    return [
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
        *placement_specs("controller", "at start-up"),
        *reference_specs(),
        float_spec("reference.topic_rate", 0.0, "type topic: 0 follows the latest reference as it comes (free "
                   "running); > 0 synchronises with the node that publishes it in lockstep (see "
                   "reference.topic_sync): the state opening each period of this rate (Hz of sim time) waits for "
                   "the reference stamped with it, the others use that one (an outer loop at this rate)",
                   minimum=0.0, maximum=1e6),
        ParamSpec("reference.topic_sync", "str", "auto", "type topic with reference.topic_rate > 0: when to wait "
                  "for the reference stamped with a state. lockstep: always (bit-reproducible runs); realtime: "
                  "never, each state is answered at once with the latest reference, the last one held (with a "
                  "warning after reference.topic_timeout) when the topic goes quiet; auto: as the simulator "
                  f"steps, from its latched {topics.SIM_STATUS} (real time when it reports real-time figures, "
                  "lockstep until a status says otherwise)", read_only=True, choices=SYNC_MODES),
        float_spec("reference.topic_timeout", 2.0, "type topic: wall seconds after which a missing synchronised "
                   "reference is an error, or a quiet free-running topic a warning (a stall of this node itself counts "
                   f"as at most {2 * WATCHDOG_PERIOD_S:g} s of quiet)", minimum=1e-3, maximum=3600.0),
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
    parse_cpus(values["realtime.cpus"])
    law = LAWS[values["controller"]]
    options = {o.name: values[f"{law.name}.{o.name}"] for o in law.options}
    gains = law.prepare(model, {g.name: values[f"{law.name}.{g.name}"] for g in law.gains}, options)
    return ControllerConfig(law, gains, options, reference_generator(values, model))


def reference_generator(values: Mapping[str, Any], model: ArmModel) -> ReferenceGenerator | None:
    """The generator the ``reference.*`` values describe (None: the reference topic), validated for ``model``."""
    return make_reference({k: values[f"reference.{k}"] for k in REFERENCE_KEYS}, model.nq, model.q_min, model.q_max,
                          model=model)


def controller_model(values: Mapping[str, Any]) -> ArmModel:
    """The controller's own model: ``robot`` from ``robot_parameters_file``, masses scaled
    by ``model_mass_scale`` (one factor per link, or none)."""
    scale = values["model_mass_scale"] or None
    return load_model(values["robot"], values["robot_parameters_file"] or None, scale)


def waits_for_reference(values: Mapping[str, Any], generator: ReferenceGenerator | None, sim_realtime: bool) -> bool:
    """Whether the controller waits for the reference topic state by state: reference.type
    topic (no ``generator``) with reference.topic_rate > 0, in lockstep only
    (reference.topic_sync; ``sim_realtime``: the simulator steps in real time). In real time a
    state cannot wait for an outer loop without missing its deadline: the latest reference answers it."""
    if generator is not None or values["reference.topic_rate"] == 0:
        return False
    sync = values["reference.topic_sync"]
    return sync == "lockstep" or (sync == "auto" and not sim_realtime)


def _at_rest(ref: Reference) -> Reference:
    """What holding a reference means: its position, with no velocity or acceleration (a held
    outer-loop frame would otherwise keep asking for the velocity it had when its node died)."""
    if isinstance(ref, JointReference):
        return JointReference(ref.q, np.zeros_like(ref.qdot), np.zeros_like(ref.qddot))
    return CartesianReference(ref.x, np.zeros_like(ref.xdot), np.zeros_like(ref.xddot))


@dataclass
class _Pending:
    """A state waiting for the inputs that answer it: its contact wrench (laws that read
    h_e) and, with a synchronised reference topic, the reference stamped with it."""

    stamp: int
    q: np.ndarray
    qdot: np.ndarray
    needs_reference: bool
    since: float
    reported: bool = False


class ControllerNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("rpp_controller", **kwargs)
        self.model: ArmModel | None = None
        self.params = ParameterTable(self, parameter_specs(), self._build, self._on_change)
        self.law_state: Any = None
        self._seed_pending = True            # seed the law's state from the next measurement
        self._pending: _Pending | None = None
        self._wrenches: dict[int, np.ndarray] = {}   # h_e by the stamp of its state, for states to come
        self._last_h_e: np.ndarray | None = None     # the h_e of the last state answered
        self._answered_stamp = -1
        self._last_stamp = -1
        # reference.type topic: the reference in force (until the first one: hold), the
        # references of a synchronised topic by stamp, and for how long it has been quiet.
        self._topic_reference: Reference | None = None
        self._topic_references: dict[int, Reference] = {}
        self._topic_reference_quiet: float | None = None   # None: none has come yet
        self._topic_reference_stale = False
        self._watchdog_wall = time.monotonic()
        self._sim_realtime = False                        # reference.topic_sync auto: what the simulator said
        self.commands_sent = 0
        self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])
        self._reference_throttle = topics.SimTimeThrottle(self.params.values["reference.topic_rate"])
        # The streams go in batches to the recorder too (rpp_msgs_py.batching): it reads none of them itself.
        self.command_pub = batching.BatchedPublisher(self, JointState, topics.EFFORT_COMMAND)
        self.reference_pub = batching.BatchedPublisher(self, JointState, topics.CONTROLLER_REFERENCE)
        self.error_pub = batching.BatchedPublisher(self, JointState, topics.CONTROLLER_ERROR)
        self.state_pub = batching.BatchedPublisher(self, JointState, topics.CONTROLLER_STATE)
        # State and command are per joint; reference and error are in the law's space (joints or frame-0 axes).
        self._joint_codec = cdr.JointStateCodec(self.model.joint_names)
        self._space_codecs = {"joint": self._joint_codec, "operational": cdr.JointStateCodec(topics.FRAME0_AXES,
                                                                                                 topics.FRAME0)}
        self._state_codecs: dict[tuple[str, ...], cdr.JointStateCodec] = {}
        topics.stream_subscription(self, JointState, topics.JOINT_STATES, self._on_state, raw=True)
        topics.stream_subscription(self, JointState, topics.REFERENCE_COMMAND, self._on_reference)
        self._cartesian_layouts: dict[int, cdr.CdrLayout] = {}     # by message size
        topics.stream_subscription(self, MultiDOFJointTrajectory, topics.CARTESIAN_REFERENCE_COMMAND,
                                   self._on_cartesian_reference, raw=True)
        self._wrench_sub: Any = None
        self._update_wrench_subscription(self.params.config.law)
        if self.params.values["reference.topic_sync"] == "auto":
            self.create_subscription(String, topics.SIM_STATUS, self._on_sim_status, topics.LATCHED_QOS)
        self.create_timer(WATCHDOG_PERIOD_S, self._watchdog)

    def _build(self, values: Mapping[str, Any]) -> ControllerConfig:
        if self.model is None:
            self.model = controller_model(values)
        return controller_config(values, self.model)

    def _on_change(self, config: ControllerConfig, changed: set[str]) -> None:
        if "state_publish_rate" in changed:
            self._state_throttle = topics.SimTimeThrottle(self.params.values["state_publish_rate"])
        if "reference.topic_rate" in changed:
            self._reference_throttle = topics.SimTimeThrottle(self.params.values["reference.topic_rate"])
        if "controller" in changed or changed & {f"{config.law.name}.{n}" for n in config.law.reseed_on}:
            self._seed_pending = True
        if "controller" in changed:
            self._update_wrench_subscription(config.law)
            self.get_logger().info(f"switched to controller '{config.law.name}'")

    def _update_wrench_subscription(self, law: ControlLaw) -> None:
        """Follow /rpp/contact_wrench only while the law reads h_e: each message costs an
        executor turn, 1000 a second. The writer keeps its history for late readers
        (WRENCH_QOS), so the state being answered at a switch gets its own wrench."""
        if law.needs_wrench and self._wrench_sub is None:
            self._wrench_sub = topics.stream_subscription(self, WrenchStamped, topics.CONTACT_WRENCH, self._on_wrench,
                                                          qos=topics.WRENCH_QOS)
        elif not law.needs_wrench and self._wrench_sub is not None:
            self.destroy_subscription(self._wrench_sub)
            self._wrench_sub = None
            self._wrenches.clear()
            self._last_h_e = None
        self._answer_if_ready()

    def destroy_node(self) -> None:
        """The messages still waiting for their batch go to the recorder first."""
        batching.close_node(self)
        super().destroy_node()

    def _watchdog(self) -> None:
        """A state waiting for a wrench that does not come is answered with the last known h_e
        after WRENCH_WAIT_S (WRENCH_MATCH_WAIT_S while the subscription has delivered none),
        with a warning, so that a lockstep run never stalls on it. A state waiting for its synchronised reference is
        not: the outer loop is part of the run, and its absence an error, logged once (the
        simulator then stops the run for want of a command). A free-running reference topic
        (also a synchronised one in real time) that has gone quiet is held, with a warning."""
        now, pending = time.monotonic(), self._pending
        timeout = self.params.values["reference.topic_timeout"]
        # A turn that comes late means this node was starved (its references may be waiting in the
        # queue): count at most two periods of it as the topic's quiet time.
        turn, self._watchdog_wall = min(now - self._watchdog_wall, 2 * WATCHDOG_PERIOD_S), now
        # Until the new subscription has delivered a first wrench (matching takes a moment, and
        # then brings the writer's history), waiting is better than answering with no h_e at all.
        wait = WRENCH_WAIT_S if self._last_h_e is not None else WRENCH_MATCH_WAIT_S
        if pending is not None and self.params.config.law.needs_wrench and pending.stamp not in self._wrenches \
                and now - pending.since >= wait:
            self._wrenches[pending.stamp] = np.zeros(3) if self._last_h_e is None else self._last_h_e
            self.get_logger().warning(f"no {topics.CONTACT_WRENCH} for the state at t = {pending.stamp * 1e-9:.3f} s: "
                                      "using the last known h_e")
            self._answer_if_ready()
        pending = self._pending
        if pending is not None and pending.needs_reference and not pending.reported and now - pending.since > timeout:
            pending.reported = True
            self.get_logger().error(
                f"no reference on {self._reference_topic()} for the state at t = {pending.stamp * 1e-9:.3f} s "
                f"within {timeout:g} s (reference.topic_rate = {self.params.values['reference.topic_rate']:g} Hz): "
                "is the node that publishes it (e.g. the admittance outer loop rpp_admittance) running?")
        free_running = self.params.config.reference is None and not self._synchronised()
        if self._topic_reference_quiet is not None:
            self._topic_reference_quiet += turn
        if free_running and not self._topic_reference_stale and (self._topic_reference_quiet or 0.0) > timeout:
            self._topic_reference_stale = True
            if self._topic_reference is not None:
                self._topic_reference = _at_rest(self._topic_reference)
            self.get_logger().warning(f"no new reference on {self._reference_topic()} for {timeout:g} s: "
                                      "holding the last one (at rest: its velocity and acceleration zeroed)")

    def _synchronised(self) -> bool:
        """:func:`waits_for_reference` with this node's values and what the simulator said."""
        return waits_for_reference(self.params.values, self.params.config.reference, self._sim_realtime)

    def _on_sim_status(self, msg: String) -> None:
        """reference.topic_sync auto: the simulator steps in real time when its status carries the
        real-time figures (rpp_sim's documented status). On becoming real time, a state waiting
        for its reference is answered with the latest one."""
        try:
            realtime = "fresh_command_steps" in json.loads(msg.data)
        except (ValueError, TypeError):
            return
        if realtime == self._sim_realtime:
            return
        self._sim_realtime = realtime
        self.get_logger().info(f"the simulator steps in {'real time' if realtime else 'lockstep'}: "
                               f"{'not ' if realtime else ''}waiting for each state's reference on "
                               f"{self._reference_topic()}")
        if realtime and self._topic_references:
            self._topic_reference = self._topic_references[max(self._topic_references)]
            self._topic_references.clear()
        if realtime and self._pending is not None:
            self._pending.needs_reference = False
            self._answer_if_ready()

    def _reference_topic(self) -> str:
        space = self.params.values["reference.space"]
        return topics.CARTESIAN_REFERENCE_COMMAND if space == "operational" else topics.REFERENCE_COMMAND

    # --- inputs ----------------------------------------------------------------
    def _on_reference(self, msg: JointState) -> None:
        try:
            a = convert.joint_arrays(msg, self.model.joint_names, ("position",), optional=("velocity", "effort"))
        except convert.MessageError as exc:
            self.get_logger().warning(f"dropped reference: {exc}", throttle_duration_sec=1.0)
            return
        zero = np.zeros(self.model.nq)
        self._take_reference(convert.time_ns(msg.header.stamp), JointReference(
            a["position"], zero if a["velocity"] is None else a["velocity"], zero if a["effort"] is None else a["effort"]))

    def _on_cartesian_reference(self, data: bytes) -> None:
        """A Cartesian reference as CDR bytes (an outer loop's frame every step): read at the
        offsets of the last one laid out alike (:func:`~rpp_msgs_py.cdr.cartesian_reference_layout`),
        else through rclpy, whose deserialisation (~0.35 ms measured here) is a third of a 1 ms step."""
        try:
            stamp, (x, xdot, xddot) = self._cartesian_arrays(data)
            check_reachable(self.model, x[None, :], "the Cartesian reference")  # type: ignore[arg-type]
        except (convert.MessageError, ValueError) as exc:
            self.get_logger().warning(f"dropped Cartesian reference: {exc}", throttle_duration_sec=1.0)
            return
        self._take_reference(stamp, CartesianReference(x, xdot, xddot))

    def _cartesian_arrays(self, data: bytes) -> tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(stamp in ns, (x, xdot, xddot)) of a Cartesian reference's CDR bytes, as
        :func:`~rpp_msgs_py.convert.cartesian_arrays` gives them; MessageError with the reason."""
        buf = np.frombuffer(data, dtype=np.uint8)
        layout = self._cartesian_layouts.get(buf.size)
        if layout is None or not np.array_equal(buf[layout.keep], layout.expected):
            try:
                layout = self._cartesian_layouts[buf.size] = cdr.cartesian_reference_layout(data)
            except convert.MessageError:         # e.g. big-endian CDR: rclpy reads it
                from rclpy.serialization import deserialize_message
                msg = deserialize_message(data, MultiDOFJointTrajectory)
                return convert.time_ns(msg.header.stamp), convert.cartesian_arrays(msg, topics.FRAME0)
        if layout.frame_id not in ("", topics.FRAME0):
            raise convert.MessageError(f"frame '{layout.frame_id}' is not {topics.FRAME0}")
        out = tuple(np.zeros(3) if where is None else np.frombuffer(data, "<f8", 3, where[0]).copy()
                    for where in (layout.fields["x"], layout.fields["xdot"], layout.fields["xddot"]))
        if not all(np.isfinite(a).all() for a in out):
            raise convert.MessageError(f"not finite: {[a.tolist() for a in out]}")
        sec, nanosec = int.from_bytes(data[4:8], "little", signed=True), int.from_bytes(data[8:12], "little")
        return sec * 1_000_000_000 + nanosec, out  # type: ignore[return-value]

    def _take_reference(self, stamp: int, ref: Reference) -> None:
        """A reference from a topic: in force at once (free-running, real time), or kept by its
        stamp for the state it answers (:meth:`_synchronised`: lockstep with an outer loop)."""
        self._topic_reference_quiet, self._topic_reference_stale = 0.0, False
        if not self._synchronised():
            self._topic_reference = ref
            return
        self._topic_references[stamp] = ref
        while len(self._topic_references) > 100:
            self._topic_references.pop(next(iter(self._topic_references)))
        self._answer_if_ready()

    def _on_wrench(self, msg: WrenchStamped) -> None:
        stamp = convert.time_ns(msg.header.stamp)
        if stamp > self._answered_stamp:       # an older one (e.g. the writer's history) answers nothing
            self._wrenches[stamp] = convert.wrench_force(msg)
            self._answer_if_ready()

    def _on_state(self, data: bytes) -> None:
        """A joint state, as CDR bytes (decoded here: cheaper than a message object)."""
        try:
            stamp, a = self._joint_codec.arrays(data)
        except convert.MessageError as exc:
            self.get_logger().warning(f"ignored joint state: {exc}", throttle_duration_sec=1.0)
            return
        if stamp < self._last_stamp:   # the simulator was reset: inputs "from the future" are stale
            self._wrenches = {k: v for k, v in self._wrenches.items() if k <= stamp}
            self._answered_stamp = -1
            self._topic_references = {k: v for k, v in self._topic_references.items() if k <= stamp}
        self._last_stamp = stamp
        self._pending = _Pending(stamp, a["position"], a["velocity"],
                                 self._synchronised() and self._reference_throttle.due(stamp), time.monotonic())
        self._answer_if_ready()

    def _answer_if_ready(self) -> None:
        """Answer the pending state once its wrench and its reference (where needed) are in."""
        pending = self._pending
        if pending is None:
            return
        if self.params.config.law.needs_wrench and pending.stamp not in self._wrenches:
            return
        if pending.needs_reference:
            if pending.stamp not in self._topic_references:
                return
            self._topic_reference = self._topic_references[pending.stamp]
        self._pending = None
        self._control(pending.stamp, pending.q, pending.qdot)

    # --- the control step ------------------------------------------------------
    def _control(self, stamp: int, q: np.ndarray, qdot: np.ndarray) -> None:
        cfg = self.params.config
        t = stamp * 1e-9
        h_e = self._wrenches.pop(stamp, None)
        if h_e is not None:
            self._last_h_e = h_e
        if len(self._wrenches) > 10:           # wrenches of states that never came (or came unanswered)
            self._wrenches = {k: v for k, v in self._wrenches.items() if k > stamp}
        self._answered_stamp = stamp
        state = RobotState(t, q, qdot, np.zeros(3) if h_e is None else h_e)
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
        own_state = cfg.law.published_state(self.model, cfg.options, self.law_state)
        if own_state is not None:
            names, values = own_state
            if names not in self._state_codecs:
                self._state_codecs[names] = cdr.JointStateCodec(names)
            self.state_pub.publish(self._state_codecs[names].encode(stamp, values))


def placed_executor(node: Node) -> StreamExecutor:
    """A node process's executor (``busy_wait``), once its threads, the middleware's too, are
    placed and prioritised as its ``realtime.*`` parameters ask (:func:`rpp_sim.realtime.apply_placement`:
    what is refused, e.g. SCHED_FIFO without CAP_SYS_NICE, is a warning and the node runs on)."""
    for warning in apply_placement(node.params.values):   # type: ignore[attr-defined]
        node.get_logger().warning(warning + "; the node runs on without it")
    return StreamExecutor(busy_wait=node.params.values["busy_wait"])   # type: ignore[attr-defined]


def main(argv: list[str] | None = None) -> int:
    return run_node(argv, ControllerNode, placed_executor)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
