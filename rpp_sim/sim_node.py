"""``rpp_sim``: the simulator node, standing in for the arm's hardware.

Simulates the robot named by parameter ``robot`` (read-only): ``rpp``, the RPP arm
(default), or ``link1dof``, the 1-DoF link of the adaptive experiment (section 5.10).
Joint names and message sizes follow that robot's model; the contact wall and
``/rpp/ee_pose`` need the RPP arm's kinematics (with ``link1dof`` the wall is refused
and no pose is published).

Integrates :class:`~rpp_sim.simulator.Simulation` and publishes ``/joint_states``
(effort = torque actually applied), ``/rpp/contact_wrench`` (h_e in frame 0),
``/rpp/ee_pose``, ``/clock`` and the latched ``/robot_description``; takes
``/rpp/effort_command`` (JointState, effort field, stamped with the state it answers).
Pose and clock go out at ``publish_rate.*`` (100 Hz of sim time by default), the rest
every step. The two loop messages travel as CDR bytes (:mod:`rpp_msgs_py.cdr`) and the
node spins on :class:`~rpp_msgs_py.executor.StreamExecutor` in lockstep.

Stepping modes (parameter ``mode``, read-only):
- ``lockstep`` (default): state k is published, the simulator waits for the command
  stamped t_k, steps, publishes state k+1. Deterministic whatever the load. If no
  answer comes within ``command_timeout`` wall seconds the run stops with an error
  naming the topic and the state it waited for. A malformed command is dropped with
  the reason and that step runs the safe behaviour, so the simulation keeps stepping.
- ``realtime``: steps on a wall timer with the last valid command; when that command
  is older than ``command_timeout`` the safe behaviour applies (with a warning), never a stale torque.

Safe behaviour (``timeout_behavior``): ``brake`` applies tau = -brake_damping * qdot
(a joint brake: the arm comes to rest, sagging slowly under gravity); ``zero`` applies no torque.

Services: ``~/pause``, ``~/resume``, ``~/reset`` (std_srvs/Trigger).
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any, Mapping

import numpy as np
import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from geometry_msgs.msg import PoseStamped, WrenchStamped

from rpp_msgs_py import cdr, convert, dds, topics
from rpp_msgs_py.executor import StreamExecutor, busy_wait_spec
from rpp_msgs_py.params import ParameterTable, ParamSpec, float_spec, floats_spec

from .description import JOINT_NAMES
from .model import ROBOTS, ArmModel, RppModel, load_model
from .simulator import Disturbance, SimConfig, Simulation, Wall

MODES = ("lockstep", "realtime")
TIMEOUT_BEHAVIORS = ("brake", "zero")


def parameter_specs() -> list[ParamSpec]:
    """The simulator's parameters (ros__parameters of node ``rpp_sim``)."""
    d = SimConfig()
    per_joint = "one value per joint of the robot; empty (the default): zeros, one per joint"
    return [
        ParamSpec("mode", "str", "lockstep", "lockstep or realtime stepping", read_only=True, choices=MODES),
        float_spec("dt", d.dt, "integration step, s", read_only=True, minimum=1e-5, maximum=0.1),
        ParamSpec("robot", "str", "rpp", "the robot simulated: the RPP arm or the 1-DoF link of section 5.10",
                  read_only=True, choices=ROBOTS),
        ParamSpec("robot_parameters_file", "str", "", "the robot's parameter YAML (empty: config/robot.yaml for "
                  "rpp, config/link1dof.yaml for link1dof)", read_only=True),
        float_spec("duration", 0.0, "sim time after which the run ends, s (0: run until stopped)", minimum=0.0,
                   maximum=1e6),
        ParamSpec("exit_on_done", "bool", False, "shut the node down when the duration is reached",
                  read_only=True),
        busy_wait_spec("the next command (lockstep)"),
        ParamSpec("start_paused", "bool", False, "when ready, wait for ~/resume before t = 0 (lets a recorder "
                  "subscribe to every topic first)", read_only=True),
        ParamSpec("min_subscribers", "int", 1, "lockstep: /joint_states readers to wait for before t = 0",
                  read_only=True, minimum=0, maximum=100),
        floats_spec("q0", (), f"initial joint positions, used at start and reset ({per_joint})"),
        floats_spec("qdot0", (), f"initial joint velocities ({per_joint})"),
        floats_spec("torque_limit", (), f"per-joint saturation |tau| <= limit, 0: none ({per_joint})",
                    minimum=0.0),
        ParamSpec("wall.enabled", "bool", d.wall.enabled, "contact wall on or off: the plane normal to frame-0 "
                  "axis wall.axis at wall.position, the environment on wall.side (robot rpp only: it needs the "
                  "end-effector kinematics)"),
        ParamSpec("wall.axis", "str", d.wall.axis, "the frame-0 axis the wall is normal to (y0 is vertical, up)",
                  choices=Wall.AXES),
        float_spec("wall.position", d.wall.position, "wall position along wall.axis of frame 0, m", minimum=-10,
                   maximum=10),
        ParamSpec("wall.side", "str", d.wall.side, "where the environment is: above (axis coordinate > "
                  "wall.position, pushing the end effector back towards lower values) or below (the mirror)",
                  choices=Wall.SIDES),
        float_spec("wall.stiffness", d.wall.stiffness, "wall stiffness K, N/m (stable over the whole range: beyond "
                   "half the explicit bound, (K dt^2 + 2 D dt) / m_eff = 2, i.e. K = 8.1e4 N/m along x or y at "
                   "dt = 1 ms, the contact is integrated linearly implicitly)", minimum=0.0, maximum=1e7),
        float_spec("wall.damping", d.wall.damping, "wall damping D, N s/m (stable over the whole range, as for "
                   "wall.stiffness)", minimum=0.0, maximum=1e5),
        ParamSpec("disturbance.kind", "str", d.disturbance.kind, "input torque disturbance",
                  choices=Disturbance.KINDS),
        floats_spec("disturbance.amplitude", (), f"per-joint amplitude or std dev ({per_joint})", minimum=0.0),
        float_spec("disturbance.omega", d.disturbance.omega, "sinusoid frequency, rad/s", minimum=0.0, maximum=1e5),
        ParamSpec("disturbance.seed", "int", d.disturbance.seed, "noise seed", read_only=True, minimum=0,
                  maximum=2**31 - 1),
        float_spec("command_timeout", 5.0, "wall seconds without a (fresh) command before the safe behaviour "
                   "(realtime) or an error (lockstep)", minimum=1e-3, maximum=3600.0),
        ParamSpec("timeout_behavior", "str", "brake", "what a missing command leads to", choices=TIMEOUT_BEHAVIORS),
        float_spec("brake_damping", 5.0, "brake: tau = -brake_damping * qdot", minimum=0.0, maximum=1e4),
    ] + [float_spec(f"publish_rate.{topic}", rate, f"{description}: messages per second of sim time (0: every "
                    "step; /joint_states always goes out every step)", minimum=0.0, maximum=1e6)
         for topic, rate, description in PUBLISH_RATES]


#: Topics published at a rate of their own: name, default rate (Hz of sim time, 0: every
#: step) and what they carry. Every message costs each of its readers (the recorder reads
#: all), so what the loop does not need goes out at 100 Hz, as simulators publish /clock and
#: controllers their state; the sensor data stays at every step: laws that read h_e answer
#: each state with the wrench of the same step.
PUBLISH_RATES = (
    ("contact_wrench", 0.0, f"{topics.CONTACT_WRENCH} (h_e)"),
    ("ee_pose", 100.0, f"{topics.EE_POSE} (forward kinematics of /joint_states; robot rpp only)"),
    ("clock", 100.0, f"{topics.CLOCK} (sim time for use_sim_time nodes)"),
)


#: The per-joint parameters: empty means zeros, one per joint of the robot.
PER_JOINT = ("q0", "qdot0", "torque_limit", "disturbance.amplitude")


def sim_config(values: Mapping[str, Any], nq: int = len(JOINT_NAMES)) -> SimConfig:
    """The SimConfig the parameter values describe for a robot of ``nq`` joints (default:
    the RPP arm's 3), an empty per-joint value standing for zeros(nq). Not validated here:
    SimConfig.validate(model) checks every length against the model, in one place."""
    def per_joint(name: str) -> tuple[float, ...]:
        return tuple(values[name]) if len(values[name]) else (0.0,) * nq

    return SimConfig(
        dt=values["dt"], q0=per_joint("q0"), qdot0=per_joint("qdot0"), torque_limit=per_joint("torque_limit"),
        wall=Wall(values["wall.enabled"], axis=values["wall.axis"], position=values["wall.position"],
                  side=values["wall.side"], stiffness=values["wall.stiffness"], damping=values["wall.damping"]),
        disturbance=Disturbance(values["disturbance.kind"], per_joint("disturbance.amplitude"),
                                values["disturbance.omega"], values["disturbance.seed"]),
    )


class SimNode(Node):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("rpp_sim", **kwargs)
        self.model: ArmModel | None = None     # built from robot + robot_parameters_file by the first _build
        self.sim: Simulation | None = None
        self.params = ParameterTable(self, parameter_specs(), self._build, self._apply)
        self.sim = Simulation(self.model, self.params.config)
        v = self.params.values
        self.throttles = {topic: topics.SimTimeThrottle(v[f"publish_rate.{topic}"]) for topic, _, _ in PUBLISH_RATES}
        self.mode, self.duration_steps = v["mode"], self._duration_steps()
        # The end-effector pose needs the RPP arm's kinematics (None: a robot without them).
        self._kinematics: RppModel | None = self.model if isinstance(self.model, RppModel) else None

        self.state_pub = topics.stream_publisher(self, JointState, topics.JOINT_STATES)
        self.wrench_pub = topics.stream_publisher(self, WrenchStamped, topics.CONTACT_WRENCH, topics.WRENCH_QOS)
        # Created for every robot, though only the RPP arm publishes a pose: the harness waits
        # until the recorder reads each stream topic, and the recorder subscribes only to
        # topics that have a publisher. /rpp/contact_wrench stays zeros without a wall.
        self.pose_pub = topics.stream_publisher(self, PoseStamped, topics.EE_POSE)
        self.clock_pub = topics.stream_publisher(self, Clock, topics.CLOCK)
        self.status_pub = self.create_publisher(String, topics.SIM_STATUS, topics.LATCHED_QOS)
        self.create_publisher(String, topics.ROBOT_DESCRIPTION, topics.LATCHED_QOS).publish(
            String(data=self.model.urdf))
        self._codec = cdr.JointStateCodec(self.model.joint_names)
        self._wrench_codec = cdr.WrenchStampedCodec(topics.FRAME0)
        self.command_sub = topics.stream_subscription(self, JointState, topics.EFFORT_COMMAND, self._on_command,
                                                      raw=True)
        self.create_service(Trigger, "~/pause", self._srv_pause)
        self.create_service(Trigger, "~/resume", self._srv_resume)
        self.create_service(Trigger, "~/reset", self._srv_reset)

        self.status = "waiting"          # waiting -> running <-> paused -> done | failed
        self.reason = ""
        self.dropped_commands = 0
        self.last_drop_reason = ""
        self._awaiting_ns: int | None = None      # lockstep: stamp of the state awaiting its command
        self._published_wall = 0.0
        self._started = False
        self._held_command: np.ndarray | None = None   # lockstep: the answer that arrived while paused
        self._last_command: np.ndarray | None = None   # realtime: last valid command and its arrival
        self._last_command_wall = 0.0
        self._timed_out = False
        self._created_wall = time.monotonic()
        self.create_timer(0.01, self._supervise)
        if self.mode == "realtime":
            self.create_timer(v["dt"], self._realtime_tick)
        self._publish_status()

    # --- parameters ----------------------------------------------------------
    def _build(self, values: Mapping[str, Any]) -> SimConfig:
        if self.model is None:     # robot and robot_parameters_file are read-only: built once
            self.model = load_model(values["robot"], values["robot_parameters_file"] or None)
        for topic, _, _ in PUBLISH_RATES:
            rate = values[f"publish_rate.{topic}"]
            if rate * values["dt"] > 1.0 + 1e-9:
                raise ValueError(f"publish_rate.{topic} = {rate} Hz is faster than the step rate 1/dt = "
                                 f"{1.0 / values['dt']:g} Hz (0 means every step)")
        return sim_config(values, self.model.nq).validate(self.model)

    def _apply(self, config: SimConfig, changed: set[str]) -> None:
        if self.sim is None:
            return
        self.sim.configure(config)      # q0/qdot0 take effect at the next reset
        self.duration_steps = self._duration_steps()
        for topic in self.throttles:
            if f"publish_rate.{topic}" in changed:
                self.throttles[topic] = topics.SimTimeThrottle(self.params.values[f"publish_rate.{topic}"])

    def _duration_steps(self) -> int:
        v = self.params.values
        return int(round(v["duration"] / v["dt"])) if v["duration"] > 0 else 0

    # --- publishing ----------------------------------------------------------
    def _publish_state(self, tau_applied: np.ndarray) -> None:
        """Publish the current state (in lockstep: and await the command answering it)."""
        sim, t = self.sim, self.sim.t
        stamp_ns = convert.sim_time_ns(t)
        if self.mode == "lockstep":
            self._awaiting_ns = stamp_ns
        # Joint states first: they are what the controller answers, on the critical path of
        # lockstep. A controller that needs h_e holds the state until its wrench arrives.
        self.state_pub.publish(self._codec.encode(stamp_ns, sim.q, sim.qdot, tau_applied))
        self._published_wall = time.monotonic()
        if self.throttles["contact_wrench"].due(stamp_ns):
            self.wrench_pub.publish(self._wrench_codec.encode(stamp_ns, sim.contact_wrench()))
        if self._kinematics is not None and self.throttles["ee_pose"].due(stamp_ns):
            self.pose_pub.publish(convert.pose(t, self._kinematics.fk(sim.q, "0"), topics.FRAME0))
        if self.throttles["clock"].due(stamp_ns):
            self.clock_pub.publish(Clock(clock=convert.time_msg(t)))

    def _publish_status(self) -> None:
        self.status_pub.publish(String(data=json.dumps({
            "status": self.status, "steps": self.sim.step_count, "t": self.sim.t,
            "dropped_commands": self.dropped_commands, "reason": self.reason})))

    def _safe_torque(self) -> np.ndarray:
        if self.params.values["timeout_behavior"] == "brake":
            return -self.params.values["brake_damping"] * self.sim.qdot
        return np.zeros(self.model.nq)

    def _finish(self, status: str, reason: str = "") -> None:
        self.status, self.reason = status, reason
        self._awaiting_ns = None
        (self.get_logger().error if status == "failed" else self.get_logger().info)(
            f"run {status} after {self.sim.step_count} steps (t = {self.sim.t:.3f} s)"
            + (f": {reason}" if reason else ""))
        self._publish_status()

    def wait_for_readers(self, timeout_s: float = 5.0) -> None:
        """Before exiting: wait until reliable readers acknowledged what was published
        (the final status, the last states), so that nothing is lost with the process."""
        for pub in (self.state_pub, self.wrench_pub, self.pose_pub, self.clock_pub, self.status_pub):
            pub.wait_for_all_acked(Duration(seconds=timeout_s))

    @property
    def finished(self) -> bool:
        return self.status in ("done", "failed")

    # --- stepping ------------------------------------------------------------
    def _advance(self, tau_command: np.ndarray) -> None:
        """One step under tau_command, then publish the new state (or finish)."""
        tau = self.sim.step(tau_command)
        if self.duration_steps and self.sim.step_count >= self.duration_steps:
            self._finish("done")
            return
        self._publish_state(tau)

    def _start(self) -> None:
        self._started = True
        self.status = "running"
        self._last_command_wall = time.monotonic()
        self._publish_status()
        self._publish_state(np.zeros(self.model.nq))

    def _drop(self, what: str, reason: str) -> None:
        self.dropped_commands += 1
        self.last_drop_reason = reason
        self.get_logger().warning(f"dropped effort command {what}: {reason}", throttle_duration_sec=1.0)

    def _on_command(self, data: bytes) -> None:
        """An effort command, as CDR bytes (decoded here: cheaper than a message object)."""
        try:
            stamp_ns, arrays = self._codec.arrays(data, fields=("effort",))
            tau = arrays["effort"]
        except convert.MessageError as exc:
            try:
                stamp_ns = cdr.decode_joint_state(data).stamp_ns
            except convert.MessageError:
                self._drop("(undecodable)", str(exc))   # no stamp to answer: the state keeps waiting
                return
            tau = None
            self._drop(f"stamped {stamp_ns} ns", str(exc))
        if self.mode == "realtime":
            if tau is not None:
                self._last_command, self._last_command_wall = tau, time.monotonic()
            return
        if stamp_ns != self._awaiting_ns:
            return   # stale: it answers an earlier state (e.g. before a reset)
        tau = self._safe_torque() if tau is None else tau
        if self.status == "paused":
            self._held_command = tau   # applied on resume
        elif self.status == "running":
            self._advance(tau)

    def _realtime_tick(self) -> None:
        if self.status != "running":
            return
        age = time.monotonic() - self._last_command_wall
        if self._last_command is None or age > self.params.values["command_timeout"]:
            if not self._timed_out:
                self.get_logger().warning(
                    f"no fresh command on {topics.EFFORT_COMMAND} for {age:.3f} s: applying the "
                    f"'{self.params.values['timeout_behavior']}' safe behaviour")
            self._timed_out = True
            self._advance(self._safe_torque())
        else:
            self._timed_out = False
            self._advance(self._last_command)

    def _supervise(self) -> None:
        if self.finished:
            return
        if self.status == "waiting":
            ready = self.state_pub.get_subscription_count() >= self.params.values["min_subscribers"]
            if self.mode == "lockstep":
                ready = ready and self.command_sub.get_publisher_count() >= 1
            if ready and self.params.values["start_paused"]:
                self.status = "paused"
                self._publish_status()
            elif ready:
                self._start()
            elif self.mode == "lockstep" and time.monotonic() - self._created_wall > self.params.values["command_timeout"]:
                self._finish("failed", f"no controller publishing on {topics.EFFORT_COMMAND} (or fewer than "
                             f"{self.params.values['min_subscribers']} readers of {topics.JOINT_STATES}) within "
                             f"{self.params.values['command_timeout']:.1f} s")
            return
        if self.mode == "lockstep" and self.status == "running" and self._awaiting_ns is not None:
            waited = time.monotonic() - self._published_wall
            if waited > self.params.values["command_timeout"]:
                self._finish("failed", f"no command on {topics.EFFORT_COMMAND} answering the state at "
                             f"t = {self._awaiting_ns * 1e-9:.3f} s within {waited:.1f} s (is a controller running?)")

    # --- services ------------------------------------------------------------
    def _srv_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.status != "running":
            response.success, response.message = False, f"cannot pause: simulator is {self.status}"
            return response
        self.status = "paused"
        self._publish_status()
        response.success, response.message = True, f"paused at t = {self.sim.t:.3f} s"
        return response

    def _srv_resume(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.status != "paused":
            response.success, response.message = False, f"cannot resume: simulator is {self.status}"
            return response
        if not self._started:
            self._start()
            response.success, response.message = True, "started at t = 0"
            return response
        self.status = "running"
        self._last_command_wall = time.monotonic()
        self._publish_status()
        held, self._held_command = self._held_command, None
        if held is not None:
            self._advance(held)
        response.success, response.message = True, f"resumed at t = {self.sim.t:.3f} s"
        return response

    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.finished:
            response.success, response.message = False, f"cannot reset: run is {self.status}"
            return response
        self.sim.reset()
        self._last_command = self._held_command = None
        if self.status in ("running", "paused"):
            self.status = "running"
            self._start()
        response.success, response.message = True, "reset to q0 at t = 0"
        return response


def main(argv: list[str] | None = None) -> int:
    dds.configure_middleware()
    rclpy.init(args=argv)
    node = SimNode()
    # Lockstep: the command is the critical path, taken on the executor's fast lane.
    # Real time: the step timer is, so every turn is a standard one.
    executor = (StreamExecutor(busy_wait=node.params.values["busy_wait"]) if node.mode == "lockstep"
                else SingleThreadedExecutor())
    executor.add_node(node)
    code = 0
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if node.finished and node.params.values["exit_on_done"]:
                code = 0 if node.status == "done" else 1
                node.wait_for_readers()
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown(timeout_sec=0)
        node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv))
