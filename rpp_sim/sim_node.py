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
- ``realtime``: steps at absolute deadlines t0 + k dt of wall time (``time.monotonic``;
  t0 when state 0 goes out, again at a resume) with the last valid command; a malformed
  one is dropped and changes nothing (the last valid one stays in force). A command is taken
  only if it answers a recent state: stamped at most ``command_timeout`` (in sim time)
  before the newest state and not after it (a command from before a reset is later than
  the state); else it is ignored as stale (counted). When the command in force is older
  than ``command_timeout`` (wall time since it came, or sim time since the state it
  answers) the safe behaviour applies (with a warning), never a stale torque.

Real-time loop (the process's ``main``): the executor is spun (callbacks, services,
timers; the command on the :class:`~rpp_msgs_py.executor.StreamExecutor`'s lane) until
``realtime.poll_window`` before the next deadline; then, unless the command answering the
newest state is already in, the lane is polled for it; the step goes out at the deadline
(busy wait for the last stretch); the periodic work (supervision, status, diagnostics) runs
in the slack right after a step, one task a step, not on timers that could fire just before a
deadline; warnings bypass rclpy's logger's ~1 ms search for its caller. A step taken more than
``realtime.late_tolerance`` dt
after its deadline is *late*; one taken a whole dt or more after it has *missed* that
deadline and any others it passed: they are skipped, counted (``missed_deadlines``), and the
step belongs to the latest deadline passed. So the grid never drifts and the simulator never
bursts through back-to-back steps to catch up (which would apply one command to several
states); sim time lags wall time by ``missed_deadlines`` dt instead. A step is *fresh* when it
applies the command answering the state it starts from; every other one is stale
(``stale_command_steps``: an older command, or the safe behaviour for lack of one). The
step period (between consecutive steps; not across a pause) is kept in a histogram of dt/1000
bins up to 10 dt: median and p99 at that resolution, the max exactly. Optionally the process
is placed (``realtime.cpus``: CPU affinity), prioritised (``realtime.priority``: SCHED_FIFO;
``realtime.nice``), which needs CAP_SYS_NICE for a priority or a negative nice: without it a
warning says so and the run goes on. A node spun by another executor (in-process runs, tests)
steps on a ``dt`` timer instead, re-armed at t0, with the same accounting.

A run of ``duration`` = N dt steps publishes N + 1 states, t = 0 ... duration: the last
one, the state the run ends in, is answered by the controller (in lockstep the run is
"done" when that answer comes, or after ``command_timeout``) but that answer is not applied.

Safe behaviour (``timeout_behavior``): ``brake`` applies tau = -brake_damping * qdot
(a joint brake: the arm comes to rest, sagging slowly under gravity); ``zero`` applies no torque.

Effort limits: ``torque_limit`` empty (the default) saturates each joint to the URDF's
``<limit effort>`` (config/robot.yaml ``effort_max``); values override per joint, 0 for a
joint meaning no saturation. Steps in which a joint was clipped are counted.

Failures end the run cleanly, with status "failed" and the reason, the node staying up
(services answer): a diverging step (a non-finite or runaway state, see
:class:`~rpp_sim.simulator.DivergenceError`: never published), a second simulator on the
domain (another publisher of /joint_states or /rpp/sim/status, seen on two graph checks
0.25 s apart: refused before the start, stopped during the run), or any unexpected
exception in a callback (logged once, with its traceback).

Status: ``/rpp/sim/status`` (latched JSON: status, steps, t, dropped_commands, reason,
saturated_steps, stale_command_steps, stale_commands, safe_behavior_steps,
real_time_factor; in real time also fresh_command_steps, fresh_fraction, late_steps,
missed_deadlines, step_period_median, step_period_p99, step_period_max, step_lateness_max,
in seconds, since the node started) on every change of state and at ``status_rate`` (wall Hz)
meanwhile; ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, one status "rpp_sim: simulation",
hardware_id "rpp") every ``diagnostic_period`` wall seconds and on every change of state:
OK while running cleanly, WARN when commands were dropped, ignored as stale or saturated,
or the safe behaviour ran, since the last report (in real time also: fresh steps below
``realtime.warn_fresh_fraction``, more than 1 % of the step periods above
``realtime.warn_period_p99`` dt, or missed deadlines), ERROR once failed.

SIGINT and SIGTERM stop the process's loop at its next turn (within 0.1 s): the node is
destroyed and rclpy shut down from the main thread, exit code 0. rclpy's own signal handlers
are not installed: they shut the context down from another thread at any moment, under a
publish or a wait set being built, which made real-time runs end with an RCLError traceback
(or, rarely, a segmentation fault) on Ctrl-C.

Services: ``~/pause``, ``~/resume``, ``~/reset`` (std_srvs/Trigger).
"""

from __future__ import annotations

import sys

if __name__ == "__main__":          # before the imports below (seconds on a loaded machine)
    from rpp_msgs_py.stopping import catch_early_signals
    catch_early_signals()

import json
import os
import time
import traceback
from typing import Any, Callable, Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from geometry_msgs.msg import PoseStamped, WrenchStamped

from rpp_msgs_py import batching, cdr, convert, topics
from rpp_msgs_py.executor import StreamExecutor, busy_wait_spec
from rpp_msgs_py.stopping import StopRequest, run_node
from rpp_msgs_py.params import ParameterTable, ParamSpec, float_spec, floats_spec

from .model import ROBOTS, ArmModel, RppModel, load_model
from .realtime import (StepTiming, apply_placement, parse_cpus, placement_specs, set_timer_slack,
                       under_realtime_policy)
from .simulator import DivergenceError, Disturbance, SimConfig, Simulation, Wall, effort_limits

MODES = ("lockstep", "realtime")
TIMEOUT_BEHAVIORS = ("brake", "zero")
#: The name and hardware id of the simulator's DiagnosticStatus on /diagnostics.
DIAGNOSTIC_NAME, HARDWARE_ID = "rpp_sim: simulation", "rpp"
#: Wall seconds between two looks at the graph for another simulator; it must be seen on
#: two looks in a row (a node that is going away leaves the graph a little later).
GRAPH_CHECK_PERIOD = 0.25
#: The node name DDS gives an endpoint whose node is not discovered yet; such a publisher
#: is waited for up to NODE_NAME_WAIT wall seconds so that the failure can name it.
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"
NODE_NAME_WAIT = 2.0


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
        float_spec("duration", 0.0, "sim time after which the run ends, s (0: run until stopped); a run of N "
                   "steps publishes N + 1 states, the last at t = duration", minimum=0.0, maximum=1e6),
        ParamSpec("exit_on_done", "bool", False, "shut the node down when the duration is reached",
                  read_only=True),
        busy_wait_spec("the next command (lockstep)"),
        ParamSpec("start_paused", "bool", False, "when ready, wait for ~/resume before t = 0 (lets a recorder "
                  "subscribe to every topic first)", read_only=True),
        ParamSpec("min_subscribers", "int", 1, "lockstep: /joint_states readers to wait for before t = 0 (a recorder reading "
                  "its batches counts)",
                  read_only=True, minimum=0, maximum=100),
        floats_spec("q0", (), f"initial joint positions, used at start and reset ({per_joint})"),
        floats_spec("qdot0", (), f"initial joint velocities ({per_joint})"),
        floats_spec("torque_limit", (), "per-joint saturation |tau| <= limit (N m or N), one value per joint of "
                    "the robot; empty (the default): the URDF's effort limits (<limit effort>, from effort_max "
                    "of the robot's parameter YAML); 0 for a joint: no saturation of that joint", minimum=0.0),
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
                   "(realtime) or an error (lockstep); in realtime also how much older (sim time) than the newest "
                   "state a command may answer before it is ignored as stale", minimum=1e-3, maximum=3600.0),
        ParamSpec("timeout_behavior", "str", "brake", "what a missing command leads to", choices=TIMEOUT_BEHAVIORS),
        float_spec("brake_damping", 5.0, "brake: tau = -brake_damping * qdot", minimum=0.0, maximum=1e4),
        float_spec("status_rate", 2.0, f"{topics.SIM_STATUS} progress messages per wall second while running "
                   "(besides one on every change of state)", read_only=True, minimum=0.1, maximum=100.0),
        float_spec("diagnostic_period", 1.0, f"wall seconds between two {topics.DIAGNOSTICS} reports (besides one on "
                   "every change of state), as diagnostic_updater.period", read_only=True, minimum=0.01,
                   maximum=60.0),
        float_spec("realtime.poll_window", 3e-4, "real time: how long before each deadline the loop stops "
                   "sleeping and polls for the command answering the newest state, then steps at the deadline "
                   "(busy wait), s; below dt. Longer: steps closer to their deadline, more CPU", read_only=True,
                   minimum=0.0, maximum=0.01),
        float_spec("realtime.late_tolerance", 0.2, "real time: a step later than this fraction of dt after its "
                   "deadline is counted late (a whole dt: the deadline is missed and skipped)", read_only=True,
                   minimum=0.01, maximum=1.0),
        float_spec("realtime.warn_fresh_fraction", 0.999, f"real time: {topics.DIAGNOSTICS} warns when fewer "
                   "steps than this fraction applied the command answering their own state since the last report",
                   read_only=True, minimum=0.0, maximum=1.0),
        float_spec("realtime.warn_period_p99", 1.5, f"real time: {topics.DIAGNOSTICS} warns when the p99 of the "
                   "step period since the last report exceeds this many dt", read_only=True, minimum=1.0,
                   maximum=100.0),
    ] + placement_specs("simulator", "when it steps in real time") + [float_spec(f"publish_rate.{topic}", rate, f"{description}: messages per second of sim time (0: every "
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


#: The per-joint parameters: one value per joint, or empty for the default: zeros, one per
#: joint, except torque_limit, whose default is the URDF's effort limits.
PER_JOINT = ("q0", "qdot0", "torque_limit", "disturbance.amplitude")


def check_step_related(values: Mapping[str, Any]) -> None:
    """The checks of the simulator's values that involve dt besides :func:`sim_config`'s:
    publish rates no faster than the step rate, the real-time poll window below dt, the CPU
    list readable. ValueError naming the parameter."""
    for topic, _, _ in PUBLISH_RATES:
        rate = values[f"publish_rate.{topic}"]
        if rate * values["dt"] > 1.0 + 1e-9:
            raise ValueError(f"publish_rate.{topic} = {rate} Hz is faster than the step rate 1/dt = "
                             f"{1.0 / values['dt']:g} Hz (0 means every step)")
    if values["realtime.poll_window"] >= values["dt"]:
        raise ValueError(f"realtime.poll_window = {values['realtime.poll_window']:g} s must be below dt = "
                         f"{values['dt']:g} s")
    parse_cpus(values["realtime.cpus"])


def sim_config(values: Mapping[str, Any], model: ArmModel) -> SimConfig:
    """The SimConfig the parameter values describe for ``model``: an empty per-joint value
    stands for zeros(nq), an empty ``torque_limit`` for the URDF's effort limits
    (:func:`~rpp_sim.simulator.effort_limits`). Not validated here: SimConfig.validate(model)
    checks every length against the model, in one place."""
    nq = model.nq

    def per_joint(name: str, default: tuple[float, ...] | None = None) -> tuple[float, ...]:
        return tuple(values[name]) if len(values[name]) else (default or (0.0,) * nq)

    return SimConfig(
        dt=values["dt"], q0=per_joint("q0"), qdot0=per_joint("qdot0"),
        torque_limit=per_joint("torque_limit", tuple(float(x) for x in effort_limits(model))),
        wall=Wall(values["wall.enabled"], axis=values["wall.axis"], position=values["wall.position"],
                  side=values["wall.side"], stiffness=values["wall.stiffness"], damping=values["wall.damping"]),
        disturbance=Disturbance(values["disturbance.kind"], per_joint("disturbance.amplitude"),
                                values["disturbance.omega"], values["disturbance.seed"]),
    )


def _log_warning(logger: Any, message: str) -> None:
    """``logger.warning(message)`` without rclpy's search for the caller, which costs about 1 ms
    per call here, throttled or not (inspect.getmodule scans every loaded module), 20 ms the
    first time: more than a 1 kHz step's slack. rcutils directly (console and /rosout alike)."""
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation
        from rclpy.impl.logging_severity import LoggingSeverity

        rclpy_implementation.rclpy_logging_rcutils_log(LoggingSeverity.WARN, logger.name, message, "SimNode",
                                                      __file__, 0)
    except (ImportError, AttributeError, TypeError):     # another rclpy: the public way
        logger.warning(message)


def _fully_qualified(name: str, namespace: str) -> str:
    return namespace.rstrip("/") + "/" + name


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

        # The streams go in batches to the recorder too (rpp_msgs_py.batching): it reads none of them itself.
        self.state_pub = batching.BatchedPublisher(self, JointState, topics.JOINT_STATES)
        self.wrench_pub = batching.BatchedPublisher(self, WrenchStamped, topics.CONTACT_WRENCH, topics.WRENCH_QOS)
        # Created for every robot, though only the RPP arm publishes a pose: the harness waits
        # until the recorder reads each stream topic, and the recorder subscribes only to
        # topics that have a publisher. /rpp/contact_wrench stays zeros without a wall.
        self.pose_pub = batching.BatchedPublisher(self, PoseStamped, topics.EE_POSE)
        self.clock_pub = batching.BatchedPublisher(self, Clock, topics.CLOCK)
        self.status_pub = self.create_publisher(String, topics.SIM_STATUS, topics.LATCHED_QOS)
        # As diagnostic_updater publishes: rclpy's default QoS (reliable, volatile, depth 10).
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, 10)
        self.create_publisher(String, topics.ROBOT_DESCRIPTION, topics.LATCHED_QOS).publish(
            String(data=self.model.urdf))
        self._codec = cdr.JointStateCodec(self.model.joint_names)
        self._wrench_codec = cdr.WrenchStampedCodec(topics.FRAME0)
        self.command_sub = topics.stream_subscription(self, JointState, topics.EFFORT_COMMAND,
                                                      self._guarded("the effort command callback", self._on_command),
                                                      raw=True)
        for name, handler in (("pause", self._srv_pause), ("resume", self._srv_resume), ("reset", self._srv_reset)):
            self.create_service(Trigger, f"~/{name}", self._guarded_service(name, handler))

        self.status = "waiting"          # waiting -> running <-> paused -> done | failed
        self.reason = ""
        self.dropped_commands = 0        # malformed commands, dropped with their reason
        self.last_drop_reason = ""
        self.stale_commands = 0          # commands answering no recent state, ignored
        self.stale_command_steps = 0     # realtime: steps without the command answering the state stepped from
        self.fresh_command_steps = 0     # realtime: steps with the command answering the state stepped from
        self.safe_behavior_steps = 0     # steps run under the safe behaviour
        self._awaiting_ns: int | None = None      # lockstep: stamp of the state awaiting its command
        self._latest_state_ns: int | None = None  # stamp of the newest state published
        self._final = False              # the state at t = duration is out: its answer ends the run (lockstep)
        self._published_wall = 0.0
        self._started = False
        self._held_command: np.ndarray | None = None   # lockstep: the answer that arrived while paused
        self._last_command: np.ndarray | None = None   # realtime: last valid command, the state it answers, arrival
        self._last_command_ns = 0
        self._last_command_wall = 0.0
        self._timed_out = False
        self._created_wall = time.monotonic()
        self._stepped = 0                # steps taken while running, across resets (real-time factor)
        self._running_wall = 0.0         # wall seconds spent running, up to _running_since
        self._running_since: float | None = None
        self._others = ""                # another simulator seen at the last graph check ('' : none)
        self._unnamed_since: float | None = None  # since when another simulator's node name is unknown
        self._graph_check_due = 0.0
        self._start_after: float | None = None    # ready: start once the graph was looked at again
        self._unexpected_logged = False
        self._warned: dict[str, float] = {}      # _warn: when each kind of warning may be logged again
        # Real time: the deadlines and how they were kept; the counts since the last diagnostics
        # (steps, fresh steps, periods above realtime.warn_period_p99 dt) and the missed deadlines then.
        self.timing = StepTiming(v["dt"], v["realtime.late_tolerance"])
        self._window = [0, 0, 0]
        self._missed_reported = 0
        self._reported: tuple[int, ...] = self._warning_counts()   # the counts at the last diagnostics
        # Periodic work: rclpy timers, except under the real-time loop, which runs it in the slack
        # right after a step (run_housekeeping), where it cannot push a step past its deadline.
        self._housekeeping = [(0.01, self._guarded("the supervision timer", self._supervise)),
                              (1.0 / v["status_rate"], self._guarded("the status timer", self._on_status_timer)),
                              (v["diagnostic_period"], self._guarded("the diagnostics timer", self._publish_diagnostics))]
        self._housekeeping_due = [0.0] * len(self._housekeeping)
        self._housekeeping_timers = [self.create_timer(period, callback) for period, callback in self._housekeeping]
        # Real time spun by another executor: a dt timer, re-armed at t0 (main() uses its deadline loop instead).
        self._step_timer = (self.create_timer(v["dt"], self._guarded("the real-time step timer", self._on_step_timer))
                            if self.mode == "realtime" else None)
        self.poll_yields = False       # see use_deadline_loop
        self._report()

    # --- parameters ----------------------------------------------------------
    def _build(self, values: Mapping[str, Any]) -> SimConfig:
        if self.model is None:     # robot and robot_parameters_file are read-only: built once
            self.model = load_model(values["robot"], values["robot_parameters_file"] or None)
        check_step_related(values)
        return sim_config(values, self.model).validate(self.model)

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

    # --- no exception escapes a callback ---------------------------------------
    def _guarded(self, where: str, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback``, with any exception turned into a failed run (see :meth:`_unexpected`)."""
        def guarded(*args: Any) -> None:
            try:
                callback(*args)
            except Exception as exc:  # noqa: BLE001 - the node must outlive it: the run fails instead
                self._unexpected(where, exc)
        return guarded

    def _guarded_service(self, name: str, handler: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        def guarded(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            try:
                return handler(request, response)
            except Exception as exc:  # noqa: BLE001
                self._unexpected(f"the ~/{name} service", exc)
                response.success, response.message = False, f"{name} failed: {type(exc).__name__}: {exc}"
                return response
        return guarded

    def _unexpected(self, where: str, exc: Exception) -> None:
        """An exception in ``where``: the run fails with it as the reason; the first one is
        logged with its traceback. Quiet while the context shuts down (SIGINT mid-callback)."""
        if not self.context.ok():
            return
        try:
            if not self._unexpected_logged:
                self._unexpected_logged = True
                self.get_logger().error(f"unexpected error in {where}:\n{traceback.format_exc()}")
            if not self.finished:
                self._finish("failed", f"unexpected error in {where}: {type(exc).__name__}: {exc}")
        except Exception:  # noqa: BLE001 - e.g. the context went away meanwhile: nothing left to tell
            pass

    # --- publishing ----------------------------------------------------------
    def _publish_state(self, tau_applied: np.ndarray) -> None:
        """Publish the current state (in lockstep: and await the command answering it)."""
        sim, t = self.sim, self.sim.t
        stamp_ns = convert.sim_time_ns(t)
        if self.mode == "lockstep":
            self._awaiting_ns = stamp_ns
        self._latest_state_ns = stamp_ns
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

    def status_report(self) -> dict[str, Any]:
        """What /rpp/sim/status says (and /diagnostics, as key-values)."""
        running = self._running_wall + (time.monotonic() - self._running_since if self._running_since else 0.0)
        rtf = self._stepped * self.sim.config.dt / running if running > 0 else 0.0
        return {"status": self.status, "steps": self.sim.step_count, "t": self.sim.t,
                "dropped_commands": self.dropped_commands, "reason": self.reason,
                "saturated_steps": self.sim.saturated_steps, "stale_command_steps": self.stale_command_steps,
                "stale_commands": self.stale_commands, "safe_behavior_steps": self.safe_behavior_steps,
                "real_time_factor": round(rtf, 4), **(self._realtime_report() if self.mode == "realtime" else {})}

    def _realtime_report(self) -> dict[str, Any]:
        """Real time: fresh steps and how the deadlines were kept (since the node started)."""
        stepped = self.fresh_command_steps + self.stale_command_steps
        return {"fresh_command_steps": self.fresh_command_steps,
                "fresh_fraction": round(self.fresh_command_steps / stepped, 6) if stepped else 1.0,
                **self.timing.figures()}

    def _publish_status(self) -> None:
        self.status_pub.publish(String(data=json.dumps(self.status_report())))

    def _on_status_timer(self) -> None:
        if self.status == "running":
            self._publish_status()

    def _warning_counts(self) -> tuple[int, ...]:
        return (self.dropped_commands, self.stale_commands, self.sim.saturated_steps, self.safe_behavior_steps)

    def _publish_diagnostics(self) -> None:
        """One DiagnosticStatus: ERROR once failed; WARN when commands were dropped or ignored
        as stale, torques saturated or the safe behaviour ran since the last report (or it is
        in force now); OK otherwise. The counts (since the start) as key-values."""
        report = self.status_report()
        counts = self._warning_counts()
        recent = [f"{now - before} {what}" for now, before, what in zip(
            counts, self._reported, ("commands dropped", "stale commands ignored", "saturated steps",
                                     "steps under the safe behaviour")) if now > before]
        self._reported = counts
        if self.mode == "realtime":
            recent += self._realtime_warnings()
        if self.status == "failed":
            level, message = DiagnosticStatus.ERROR, f"failed: {self.reason}"
        elif recent or self._timed_out:
            level = DiagnosticStatus.WARN
            message = f"{self.status}: " + ", ".join(
                recent + ([f"no fresh command, '{self.params.values['timeout_behavior']}' in force"]
                          if self._timed_out else [])) + (" since the last report" if recent else "")
        else:
            level, message = DiagnosticStatus.OK, self.status
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [DiagnosticStatus(level=level, name=DIAGNOSTIC_NAME, hardware_id=HARDWARE_ID, message=message,
                                         values=[KeyValue(key=k, value=str(v)) for k, v in report.items()])]
        self.diagnostics_pub.publish(array)

    def _realtime_warnings(self) -> list[str]:
        """Real time, since the last report: fresh steps below realtime.warn_fresh_fraction, more
        than 1 % of the periods above realtime.warn_period_p99 dt (its p99 above it), missed deadlines."""
        v = self.params.values
        steps, fresh, slow = self._window
        missed = self.timing.missed_deadlines - self._missed_reported
        self._window, self._missed_reported = [0, 0, 0], self.timing.missed_deadlines
        out = []
        if steps and fresh < v["realtime.warn_fresh_fraction"] * steps:
            out.append(f"{100.0 * fresh / steps:.2f} % fresh command steps (of {steps}; below "
                       f"{100.0 * v['realtime.warn_fresh_fraction']:g} %)")
        if steps and slow > 0.01 * steps:
            out.append(f"step period p99 above {v['realtime.warn_period_p99']:g} dt ({slow} of {steps} periods)")
        if missed:
            out.append(f"{missed} missed deadlines")
        return out

    def _report(self) -> None:
        """A change of state: status and diagnostics at once."""
        self._publish_status()
        self._publish_diagnostics()

    def _safe_torque(self) -> np.ndarray:
        self.safe_behavior_steps += 1
        if self.params.values["timeout_behavior"] == "brake":
            return -self.params.values["brake_damping"] * self.sim.qdot
        return np.zeros(self.model.nq)

    def _set_running(self, running: bool) -> None:
        """Keep the wall time spent running (the real-time factor's denominator)."""
        now = time.monotonic()
        if self._running_since is not None:
            self._running_wall += now - self._running_since
        self._running_since = now if running else None

    def _finish(self, status: str, reason: str = "") -> None:
        self.status, self.reason = status, reason
        self._awaiting_ns = None
        self._final = False
        self._set_running(False)
        batching.flush_node(self)     # the recorder has every state before the status says the run ended
        (self.get_logger().error if status == "failed" else self.get_logger().info)(
            f"run {status} after {self.sim.step_count} steps (t = {self.sim.t:.3f} s)"
            + (f": {reason}" if reason else ""))
        self._report()

    def wait_for_readers(self, timeout_s: float = 5.0, stop: Callable[[], bool] = lambda: False) -> None:
        """Before exiting: wait until reliable readers acknowledged what was published
        (the final status, the last states), so that nothing is lost with the process;
        ``stop()`` true (a signal) ends the wait."""
        for pub in (self.state_pub, self.wrench_pub, self.pose_pub, self.clock_pub, self.status_pub,
                    self.diagnostics_pub):
            deadline = time.monotonic() + timeout_s
            while not pub.wait_for_all_acked(Duration(seconds=0.05)):
                if stop() or time.monotonic() > deadline:
                    return

    def destroy_node(self) -> None:
        """The messages still waiting for their batch go to the recorder first."""
        batching.close_node(self)
        super().destroy_node()

    @property
    def finished(self) -> bool:
        return self.status in ("done", "failed")

    # --- stepping ------------------------------------------------------------
    def _advance(self, tau_command: np.ndarray) -> None:
        """One step under tau_command, then publish the new state; at the duration that
        state is the last (lockstep: its answer, not applied, ends the run)."""
        try:
            tau = self.sim.step(tau_command)
        except DivergenceError as exc:     # the state was not advanced: nothing bad is published
            self._finish("failed", str(exc))
            return
        self._stepped += 1
        self._publish_state(tau)
        if self.duration_steps and self.sim.step_count >= self.duration_steps:
            if self.mode == "lockstep":
                self._final = True
            else:
                self._finish("done")

    def _start(self) -> None:
        self._started = True
        self.status = "running"
        self._set_running(True)
        self._last_command_wall = time.monotonic()
        self._report()
        self._anchor_deadlines()
        self._publish_state(np.zeros(self.model.nq))

    def _anchor_deadlines(self) -> None:
        """Real time: a new grid of deadlines from now (state 0 or a resume); the step timer
        of an in-process node is re-armed on it."""
        if self.mode != "realtime":
            return
        self.timing.anchor(time.monotonic())
        if self._step_timer is not None:
            self._step_timer.reset()

    def _warn(self, kind: str, message: str, throttle_s: float = 1.0) -> None:
        """A warning of ``kind`` at most every ``throttle_s`` wall seconds, at a cost the step
        loop affords (:func:`_log_warning`, throttled here: rclpy's throttle pays the search first)."""
        now = time.monotonic()
        if now < self._warned.get(kind, 0.0):
            return
        self._warned[kind] = now + throttle_s
        _log_warning(self.get_logger(), message)

    def _drop(self, what: str, reason: str) -> None:
        self.dropped_commands += 1
        self.last_drop_reason = reason
        self._warn("drop", f"dropped effort command {what}: {reason}")

    def _stale(self, stamp_ns: int, why: str) -> None:
        self.stale_commands += 1
        self._warn("stale", f"ignored effort command stamped {stamp_ns * 1e-9:.6f} s: {why}")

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
            self._on_realtime_command(stamp_ns, tau)
            return
        if stamp_ns != self._awaiting_ns:
            if self.status in ("running", "paused") and self._started:
                self._stale(stamp_ns, f"it answers no state awaiting a command (awaiting "
                                      f"{(self._awaiting_ns or 0) * 1e-9:.6f} s; e.g. from before a reset)")
            return
        if self._final:
            self._finish("done")     # the answer to the state at t = duration: the run is complete
            return
        tau = self._safe_torque() if tau is None else tau
        if self.status == "paused":
            self._held_command = tau   # applied on resume
        elif self.status == "running":
            self._advance(tau)

    def _on_realtime_command(self, stamp_ns: int, tau: np.ndarray | None) -> None:
        """Real time: a valid command answering a recent state becomes the command in force."""
        if tau is None or self.status not in ("running", "paused"):
            return      # dropped (counted): the command in force stays, nothing changes
        latest = self._latest_state_ns
        timeout_ns = int(self.params.values["command_timeout"] * 1e9)
        if latest is None or stamp_ns > latest:
            self._stale(stamp_ns, f"no state published at that time (newest {(latest or 0) * 1e-9:.6f} s; "
                                  "e.g. from before a reset)")
        elif latest - stamp_ns > timeout_ns:
            self._stale(stamp_ns, f"it answers a state {(latest - stamp_ns) * 1e-9:.3f} s older than the newest, "
                                  f"beyond command_timeout")
        else:
            self._last_command, self._last_command_ns, self._last_command_wall = tau, stamp_ns, time.monotonic()

    # --- real time -----------------------------------------------------------
    def use_deadline_loop(self, poll_yields: bool = False) -> None:
        """The process's loop (:func:`main`) steps this node at its deadlines and runs its periodic
        work (:meth:`run_housekeeping`): no step timer, no periodic timers. ``poll_yields``: the
        poll before each deadline yields the CPU after each turn (under SCHED_FIFO, where a woken
        thread of the same priority, the middleware's bringing the command, waits for that)."""
        self.poll_yields = poll_yields
        for timer in self._housekeeping_timers + ([self._step_timer] if self._step_timer is not None else []):
            self.destroy_timer(timer)
        self._housekeeping_timers, self._step_timer = [], None
        self._housekeeping_due = [time.monotonic()] * len(self._housekeeping)

    def run_housekeeping(self, now: float) -> None:
        """Under the real-time loop: the first periodic task due (supervision, status, diagnostics),
        one a call, so that the slack after one step holds it."""
        for i, (period, callback) in enumerate(self._housekeeping):
            if now >= self._housekeeping_due[i]:
                self._housekeeping_due[i] = now + period
                callback()
                return

    def housekeeping_due(self) -> float:
        """When the next periodic task is due (``time.monotonic`` s)."""
        return min(self._housekeeping_due)

    def next_deadline(self) -> float | None:
        """Real time: when the next step is due (``time.monotonic`` s); None when nothing steps."""
        if self.mode != "realtime" or self.status != "running":
            return None
        return self.timing.next_deadline

    def command_in_hand(self) -> bool:
        """Real time: the command answering the newest state is in (nothing more to wait for)."""
        return self._last_command is not None and self._last_command_ns == self._latest_state_ns

    def _on_step_timer(self) -> None:
        """In-process real time: the timer, re-armed at t0, fires at or after each deadline."""
        now = time.monotonic()
        if self.status == "running" and now >= self.timing.next_deadline - 0.5 * self.timing.dt:
            self.step_at_deadline(now)

    def step_at_deadline(self, now: float) -> None:
        """Real time: the step due at the deadline ``now`` reached (late, missed deadlines and the
        period counted), with the command in force: fresh if it answers the state stepped from."""
        if self.status != "running":
            return
        missed, deadline = self.timing.missed_deadlines, self.timing.next_deadline
        _, period = self.timing.record(now)
        if self.timing.missed_deadlines > missed:
            self._warn("missed", f"the step from t = {self.sim.t:.3f} s came {1e3 * (now - deadline):.1f} ms after "
                       f"its deadline: {self.timing.missed_deadlines - missed} missed ({self.timing.missed_deadlines} "
                       "in all; at most one such warning a second)")
        window = self._window
        window[0] += 1
        if period is not None and period > self.params.values["realtime.warn_period_p99"] * self.timing.dt:
            window[2] += 1
        timeout = self.params.values["command_timeout"]
        state_ns = convert.sim_time_ns(self.sim.t)
        age = now - self._last_command_wall
        if (self._last_command is None or age > timeout
                or (state_ns - self._last_command_ns) * 1e-9 > timeout):
            if not self._timed_out:
                self._warn("timeout", f"no fresh command on {topics.EFFORT_COMMAND} for {age:.3f} s: applying the "
                           f"'{self.params.values['timeout_behavior']}' safe behaviour", throttle_s=0.0)
            self._timed_out = True
            self.stale_command_steps += 1
            self._advance(self._safe_torque())
            return
        self._timed_out = False
        if self._last_command_ns == state_ns:
            self.fresh_command_steps += 1
            window[1] += 1
        else:
            self.stale_command_steps += 1
        self._advance(self._last_command)

    # --- supervision ---------------------------------------------------------
    def _other_simulators(self) -> str:
        """Who else publishes /joint_states or /rpp/sim/status on this domain ('': nobody):
        their fully qualified node names."""
        me = (self.get_name(), self.get_namespace())
        others: list[str] = []
        for topic in (topics.JOINT_STATES, topics.SIM_STATUS):
            infos = self.get_publishers_info_by_topic(topic)
            mine = sum((i.node_name, i.node_namespace) == me for i in infos)
            others += [_fully_qualified(i.node_name, i.node_namespace) for i in infos
                       if (i.node_name, i.node_namespace) != me]
            if mine > 1:
                others.append(f"{_fully_qualified(*me)} (another node of this very name)")
        return ", ".join(dict.fromkeys(others))

    def _check_graph(self) -> bool:
        """Look for another simulator (every GRAPH_CHECK_PERIOD); True once it is seen on
        two looks in a row, with its node name known or unknown for NODE_NAME_WAIT, and the
        run failed."""
        now = time.monotonic()
        if now < self._graph_check_due:
            return False
        self._graph_check_due = now + GRAPH_CHECK_PERIOD
        others, seen_before = self._other_simulators(), self._others
        self._others = others
        if UNKNOWN_NODE_NAME not in others:
            self._unnamed_since = None
        elif self._unnamed_since is None:
            self._unnamed_since = now
        if not (others and seen_before) or (self._unnamed_since is not None
                                            and now - self._unnamed_since < NODE_NAME_WAIT):
            return False
        what = f"another simulator on this ROS domain publishes {topics.JOINT_STATES} or {topics.SIM_STATUS}: {others}"
        if self._started:
            self._finish("failed", f"{what}; stopping, since a controller would answer both (one simulator per domain)")
        else:
            self._finish("failed", f"refusing to start: {what} (one simulator per domain)")
        return True

    def _supervise(self) -> None:
        if self.finished or self._check_graph():
            return
        v = self.params.values
        if self.status == "waiting":
            ready = self.state_pub.get_subscription_count() >= v["min_subscribers"]
            if self.mode == "lockstep":
                ready = ready and self.command_sub.get_publisher_count() >= 1
            now = time.monotonic()
            if ready and self._start_after is None:
                # Discovery brings the readers and another simulator alike: look at the graph
                # once more, GRAPH_CHECK_PERIOD from now, before the first state goes out.
                self._start_after = self._graph_check_due = now + GRAPH_CHECK_PERIOD
            if ready and (now < (self._start_after or 0.0) or self._others):
                pass     # not yet looked again, or another simulator seen: the next look confirms it or clears it
            elif ready and v["start_paused"]:
                self.status = "paused"
                self._report()
            elif ready:
                self._start()
            elif self.mode == "lockstep" and time.monotonic() - self._created_wall > v["command_timeout"]:
                self._finish("failed", f"no controller publishing on {topics.EFFORT_COMMAND} (or fewer than "
                             f"{v['min_subscribers']} readers of {topics.JOINT_STATES}) within "
                             f"{v['command_timeout']:.1f} s")
            return
        if self.mode == "lockstep" and self.status == "running" and self._awaiting_ns is not None:
            waited = time.monotonic() - self._published_wall
            if waited > v["command_timeout"] and self._final:
                self.get_logger().warning(f"no answer to the final state (t = {self.sim.t:.3f} s) on "
                                          f"{topics.EFFORT_COMMAND} within {waited:.1f} s")
                self._finish("done")
            elif waited > v["command_timeout"]:
                self._finish("failed", f"no command on {topics.EFFORT_COMMAND} answering the state at "
                             f"t = {self._awaiting_ns * 1e-9:.3f} s within {waited:.1f} s (is a controller running?)")

    # --- services ------------------------------------------------------------
    def _srv_pause(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.status != "running":
            response.success, response.message = False, f"cannot pause: simulator is {self.status}"
            return response
        self.status = "paused"
        self._set_running(False)
        self._report()
        response.success, response.message = True, f"paused at t = {self.sim.t:.3f} s"
        return response

    def _srv_resume(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.status != "paused":
            response.success, response.message = False, f"cannot resume: simulator is {self.status}"
            return response
        if not self._started:
            if self._others:
                response.success, response.message = False, (
                    f"cannot start: another simulator publishes {topics.JOINT_STATES} or {topics.SIM_STATUS}: "
                    f"{self._others}")
                return response
            self._start()
            response.success, response.message = True, "started at t = 0"
            return response
        self.status = "running"
        self._set_running(True)
        self._last_command_wall = time.monotonic()
        self._report()
        self._anchor_deadlines()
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
        self._final = False
        if self.status in ("running", "paused"):
            self.status = "running"
            self._start()
        response.success, response.message = True, "reset to q0 at t = 0"
        return response


def _realtime_turn(node: SimNode, executor: StreamExecutor, stop: StopRequest) -> None:
    """One turn of the real-time loop: spin until ``realtime.poll_window`` before the next
    deadline; in that last stretch poll the lane for the command answering the newest state
    (unless it is in), then step at the deadline and run the periodic work due, if any."""
    clock = time.monotonic
    deadline = node.next_deadline()
    if deadline is None:       # not stepping (waiting, paused, done): callbacks, and the periodic work on time
        node.run_housekeeping(clock())
        executor.spin_once(timeout_sec=min(max(node.housekeeping_due() - clock(), 0.0), 0.1))
        return
    remaining = deadline - clock()
    window = node.params.values["realtime.poll_window"]
    if remaining > window:
        executor.spin_once(timeout_sec=min(remaining - window, 0.1))
        return
    while not stop.requested:
        if clock() >= deadline:
            break
        if not node.command_in_hand():
            executor.spin_once(timeout_sec=0)
        if node.poll_yields:
            os.sched_yield()
    if not stop.requested and node.next_deadline() == deadline:   # still running (no pause, reset meanwhile)
        node.step_at_deadline(clock())
        node.run_housekeeping(clock())      # the slack right after the step


def _spin(node: SimNode, executor: StreamExecutor, stop: StopRequest) -> int:
    """The process's loop until a stop request, an external shutdown or (exit_on_done) the end of
    the run: lockstep turns, or real-time turns stepping at the deadlines. The exit code."""
    realtime = node.mode == "realtime"
    while not stop.requested and node.context.ok():
        if realtime:
            _realtime_turn(node, executor, stop)
        else:
            executor.spin_once(timeout_sec=0.1)
        if node.finished and node.params.values["exit_on_done"]:
            node.wait_for_readers(stop=lambda: stop.requested)
            return 0 if node.status == "done" else 1
    return 0


def _prepare_realtime(node: SimNode) -> None:
    """Before the real-time loop: placement and priority as asked (warnings when refused) and
    1 ns timer slack (the start-up's objects are already out of the garbage collector's sweeps:
    :func:`rpp_msgs_py.stopping.run_node`)."""
    v = node.params.values
    for warning in apply_placement(v):
        node.get_logger().warning(warning + "; the run goes on without it")
    set_timer_slack()
    node.use_deadline_loop(poll_yields=under_realtime_policy())


def _make_executor(node: SimNode) -> StreamExecutor:
    """Lockstep: the command is the critical path, taken on the executor's fast lane (polling
    busy_wait). Real time: the deadline loop polls the lane itself, in the last stretch."""
    return StreamExecutor(busy_wait=node.params.values["busy_wait"] if node.mode == "lockstep" else 0.0)


def _loop(node: SimNode, executor: StreamExecutor, stop: StopRequest) -> int:
    if node.mode == "realtime":
        _prepare_realtime(node)
    return _spin(node, executor, stop)


def main(argv: list[str] | None = None) -> int:
    return run_node(argv, SimNode, _make_executor, _loop)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
