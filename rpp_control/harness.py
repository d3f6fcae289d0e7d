"""The launch-free harness: start the graph, run a scenario, get the signals back.

Part of the public API, so users test their own controllers and scenarios the way
the project tests its own::

    from rpp_control.harness import Harness
    from rpp_control.scenario import Scenario

    with Harness() as h:                       # leases a ROS domain, localhost-only DDS
        result = h.run(Scenario.load("exp1_joint_pd_step"))
    result.q[-1], result.summary()

``Harness.start`` gives a :class:`LiveRun` to act during a run (switch a law through
the parameter services ``ros2 param set`` uses, call the simulator's services).
The nodes run in this process on one executor (``processes=False``) or each as its
own process (``processes=True``, started like ``ros2 run`` does, with
``--ros-args --params-file``). Either way a recorder writes the run's MCAP bag and
the returned signals are read back from that bag. pytest fixtures are in
:mod:`rpp_control.pytest_plugin`.
"""

from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import rclpy
import yaml
from rcl_interfaces.msg import Log, SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from std_srvs.srv import Trigger

from rpp_msgs_py import convert, topics
from rpp_msgs_py.bag import read_bag
from rpp_msgs_py.dds import DomainLease, configure_middleware, localhost_env
from rpp_msgs_py.executor import StreamExecutor
from rpp_msgs_py.params import ParameterError, ParamSpec, did_you_mean

from .scenario import Scenario, check_duration

#: Every topic of a run, recorded by default (parameter events show gain changes and switches).
RUN_TOPICS = (topics.JOINT_STATES, topics.EFFORT_COMMAND, topics.CONTACT_WRENCH, topics.EE_POSE, topics.CLOCK,
              topics.ROBOT_DESCRIPTION, topics.CONTROLLER_REFERENCE, topics.CONTROLLER_ERROR,
              topics.CONTROLLER_STATE, topics.SIM_STATUS, topics.REFERENCE_COMMAND,
              topics.CARTESIAN_REFERENCE_COMMAND, topics.ADMITTANCE_STATE, topics.ADMITTANCE_REFERENCE_COMMAND,
              topics.DIAGNOSTICS, topics.PARAMETER_EVENTS, topics.ROSOUT)

NODE_MODULES = {"rpp_sim": "rpp_sim.sim_node", "rpp_controller": "rpp_control.controller_node",
                "rpp_admittance": "rpp_control.admittance_node", "rpp_recorder": "rpp_msgs_py.recorder_node"}
#: The order nodes start in (the simulator last: it starts the run once its readers are there).
START_ORDER = ("rpp_recorder", "rpp_controller", "rpp_admittance", "rpp_sim")


class RunError(RuntimeError):
    """A run that did not complete: the simulator failed, timed out, or a node died."""


@dataclass
class RunResult:
    """What a run produced: the bag, the simulator's final status, the wall time of the
    stepping (from t = 0 to the end, start-up excluded) and the signals as arrays (one row
    per /joint_states message; t in sim seconds)."""

    scenario: Scenario
    bag: Path
    status: dict[str, Any]
    wall_time: float
    signals: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.status["steps"])

    @property
    def t(self) -> np.ndarray:
        return self.signals["joint_states"]["t"]

    @property
    def q(self) -> np.ndarray:
        return self.signals["joint_states"]["position"]

    @property
    def qdot(self) -> np.ndarray:
        return self.signals["joint_states"]["velocity"]

    @property
    def effort(self) -> np.ndarray:
        return self.signals["joint_states"]["effort"]

    @property
    def command(self) -> np.ndarray:
        return self.signals["effort_command"]["effort"]

    @property
    def error(self) -> np.ndarray:
        return self.signals["controller_error"]["position"]

    @property
    def q_d(self) -> np.ndarray:
        return self.signals["controller_reference"]["position"]

    def summary(self) -> dict[str, Any]:
        """Final and max |error| per axis, max |torque| per joint, steps, real-time factor."""
        err, tau = np.abs(self.error), np.abs(self.command)
        sim_time = self.steps * float(self.scenario.parameters["rpp_sim"].get("dt", 1e-3))
        return {
            "scenario": self.scenario.name, "status": self.status["status"], "steps": self.steps,
            "sim_time_s": sim_time, "wall_time_s": self.wall_time,
            "real_time_factor": sim_time / self.wall_time if self.wall_time > 0 else float("nan"),
            "final_error": err[-1].tolist(), "max_error": err.max(axis=0).tolist(),
            "max_torque": tau.max(axis=0).tolist(), "dropped_commands": self.status.get("dropped_commands", 0),
            "bag": str(self.bag),
        }


#: The JointState topics of a run and their keys in :attr:`RunResult.signals`.
JOINT_SIGNALS = {topics.JOINT_STATES: "joint_states", topics.EFFORT_COMMAND: "effort_command",
                 topics.CONTROLLER_REFERENCE: "controller_reference", topics.CONTROLLER_ERROR: "controller_error",
                 topics.CONTROLLER_STATE: "controller_state", topics.ADMITTANCE_STATE: "admittance_state"}


def _stamps(messages: list) -> np.ndarray:
    return np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in messages])


def load_signals(bag: Path) -> dict[str, dict[str, np.ndarray]]:
    """The numeric topics of a run's bag as arrays: for the JointState topics t (sim
    time of the header stamp), position, velocity, effort (N x 3); for the contact
    wrench t and force (N x 3). A bag that cannot be read (cut short, or written over by
    another run) raises RunError naming it."""
    try:
        messages = read_bag(bag)
    except Exception as exc:   # mcap, struct and decoding errors alike: the bag is the problem
        raise RunError(f"cannot read the bag {bag}: {type(exc).__name__}: {exc}") from exc
    out: dict[str, dict[str, np.ndarray]] = {}
    for topic, key in JOINT_SIGNALS.items():
        rows = [m for _, m in messages.get(topic, [])]
        out[key] = {"t": _stamps(rows), **{f: np.array([list(getattr(r, f)) for r in rows], dtype=float)
                                             for f in ("position", "velocity", "effort")}}
    # Cartesian references as published, in whatever frame (a malformed one has no point to show)
    frames, points = [], []
    for _, m in messages.get(topics.CARTESIAN_REFERENCE_COMMAND, []):
        try:
            points.append(convert.cartesian_arrays(m, m.header.frame_id))
            frames.append(m)
        except convert.MessageError:
            continue
    out["cartesian_reference"] = {"t": _stamps(frames), "frame_id": np.array([m.header.frame_id for m in frames]),
                                  **{key: np.array([p[i] for p in points]).reshape(-1, 3)
                                     for i, key in enumerate(("x", "xdot", "xddot"))}}
    wrenches = [m for _, m in messages.get(topics.CONTACT_WRENCH, [])]
    out["contact_wrench"] = {
        "t": _stamps(wrenches),
        "force": np.array([[r.wrench.force.x, r.wrench.force.y, r.wrench.force.z] for r in wrenches]).reshape(-1, 3),
    }
    return out


def node_specs(node: str) -> dict[str, ParamSpec]:
    """The parameter specs of a node a scenario configures (its module's ``parameter_specs()``)."""
    return {spec.name: spec for spec in importlib.import_module(NODE_MODULES[node]).parameter_specs()}


def check_run(scenario: Scenario, duration: float | None = None,
              bag: str | Path | None = None) -> tuple[Scenario, float]:
    """Check a run before anything is written or started: every parameter of the scenario
    (file and overrides) against its node's specs, an unknown name with the closest
    known one, every value through its spec (integers become floats where floats are
    meant, so that lists like ``[0, 0.5, 1]`` reach rcl and rclpy as floats), the duration
    (the scenario's, or ``duration``: > 0 s) and the bag path. Returns the scenario with
    coerced values and the duration; raises ValueError, one line naming what is wrong."""
    out = Scenario(scenario.name, scenario.duration, scenario.description, {}, scenario.source,
                   dict(scenario.overridden))
    for node in scenario.nodes:
        specs = node_specs(node)
        values = {}
        for name, value in scenario.node_parameters(node).items():
            spec = specs.get(name)
            if spec is None:
                raise ValueError(f"{scenario.origin(node, name)}: unknown parameter '{node}.{name}'"
                                 + did_you_mean(name, specs, prefix=f"{node}."))
            try:
                values[name] = spec.coerce(value)
            except ParameterError as exc:
                why = str(exc).replace(f"parameter '{name}'", f"parameter '{node}.{name}'", 1)
                raise ValueError(f"{scenario.origin(node, name)}: {why}") from None
        out.parameters[node] = values
    robots = {node: out.node_parameters(node).get("robot", "rpp") for node in ("rpp_sim", "rpp_controller")}
    if robots["rpp_sim"] != robots["rpp_controller"]:
        raise ValueError(f"scenario '{scenario.name}': rpp_sim.robot '{robots['rpp_sim']}' and rpp_controller.robot "
                         f"'{robots['rpp_controller']}' differ: the controller must model the robot simulated")
    if "rpp_admittance" in out.nodes:
        _check_outer_loop(out)
    run_duration = scenario.duration if duration is None else check_duration(duration, "the run")
    sim_limit = node_specs("rpp_sim")["duration"].maximum
    if sim_limit is not None and run_duration > sim_limit:
        raise ValueError(f"the run: duration must be <= {sim_limit:g} s (rpp_sim's limit), got {run_duration:g}")
    if bag is not None:
        check_bag_path(Path(bag))
    return out, run_duration


def check_bag_path(bag: Path) -> None:
    """ValueError unless a bag can be written at ``bag`` (a file, in a directory that
    exists or can be created, writable)."""
    if bag.is_dir():
        raise ValueError(f"bag {bag} is a directory: give a file name, e.g. {bag / 'run.mcap'}")
    ancestor = bag.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"cannot write the bag {bag}: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write the bag {bag}: {ancestor} is not writable")


def _params_file(scenario: Scenario, duration: float, path: Path, processes: bool, bag: Path) -> Path:
    """The run's params file, for a scenario checked by :func:`check_run` (values coerced:
    floats are written as floats, so that rcl's parser takes every list)."""
    # The run's length is ``duration`` alone (Scenario refuses rpp_sim.duration); the harness owns start and exit.
    sim = {"min_subscribers": 2, **scenario.node_parameters("rpp_sim"), "duration": duration, "start_paused": True,
           "exit_on_done": processes}
    doc = {
        "rpp_sim": {"ros__parameters": sim},
        **{node: {"ros__parameters": scenario.node_parameters(node)} for node in scenario.nodes if node != "rpp_sim"},
        "rpp_recorder": {"ros__parameters": {"output": str(bag), "topics": list(RUN_TOPICS), "run_metadata": json.dumps(
            {"name": scenario.name, "description": scenario.description, "duration": duration,
             **{n: {"ros__parameters": p} for n, p in scenario.parameters.items()}})}},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _check_outer_loop(scenario: Scenario) -> None:
    """An admittance run needs the controller to follow the outer loop's compliant frame
    (reference.type topic in frame 0) and, in lockstep, to wait for it at the outer loop's
    rate, so that the run is reproducible: refuse a scenario that does not say so."""
    ctrl, outer = scenario.node_parameters("rpp_controller"), scenario.node_parameters("rpp_admittance")
    sim = scenario.node_parameters("rpp_sim")
    if ctrl.get("reference.type") != "topic" or ctrl.get("reference.space") != "operational":
        raise ValueError(f"scenario '{scenario.name}' runs rpp_admittance: rpp_controller must follow its compliant "
                         "frame (reference.type: topic, reference.space: operational)")
    step_rate = 1.0 / float(sim.get("dt", 1e-3))
    outer_rate = float(outer.get("rate", 0.0)) or step_rate
    inner_rate = float(ctrl.get("reference.topic_rate", 0.0))
    if sim.get("mode", "lockstep") == "lockstep" and abs(min(inner_rate, step_rate) - min(outer_rate, step_rate)) > 1e-9:
        raise ValueError(f"scenario '{scenario.name}': in lockstep rpp_controller.reference.topic_rate "
                         f"({inner_rate:g} Hz) must be the outer loop's rate ({outer_rate:g} Hz: rpp_admittance.rate, "
                         "0 meaning every step), or the controller does not wait for the compliant frame")


def default_timeout(scenario: Scenario, duration: float) -> float:
    """The wall-time bound of a run that nothing else ends: start-up and shut-down (60 s),
    plus the run itself: its duration in real time (twice, for a slow machine), and in
    lockstep 20 wall s per sim s (a loop at 1/20 of real time is far below any machine's;
    a stalled lockstep run ends sooner anyway, by the simulator's command_timeout)."""
    realtime = scenario.node_parameters("rpp_sim").get("mode", "lockstep") == "realtime"
    return 60.0 + (2.0 if realtime else 20.0) * duration


class LiveRun:
    """A run in progress. A probe node in the harness's context follows /clock and the
    simulator's status and owns the clients used to act on the graph."""

    def __init__(self, harness: "Harness", scenario: Scenario, duration: float, bag: Path, processes: bool,
                 timeout: float) -> None:
        self.harness, self.scenario, self.duration, self.bag = harness, scenario, duration, bag
        self.processes, self.timeout = processes, timeout
        self.context = harness.context
        self.executor = StreamExecutor(context=self.context)
        self.sim_time = 0.0
        self.status: dict[str, Any] = {"status": "starting", "steps": 0}
        self.nodes: dict[str, Any] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self._clients: dict[tuple[str, str], Any] = {}
        self.probe = rclpy.create_node(f"rpp_harness_probe_{os.getpid()}", context=self.context)
        self.probe.create_subscription(String, topics.SIM_STATUS, self._on_status, topics.LATCHED_QOS)
        self.errors: list[str] = []      # what the nodes logged as errors: the why of a failed run
        self.on_status: Callable[[dict[str, Any]], None] | None = None   # called with every status
        self.probe.create_subscription(Log, topics.ROSOUT, self._on_log, 100)
        self.executor.add_node(self.probe)
        self.params_file = _params_file(scenario, duration, harness.workdir / f"{bag.stem}.params.yaml", processes, bag)
        self._started = time.monotonic()
        try:
            self._start_nodes()
            self._start_when_recording()
        except BaseException:
            self.close()
            raise

    # --- start / stop ------------------------------------------------------------
    def _start_nodes(self) -> None:
        names = [n for n in START_ORDER if n == "rpp_recorder" or n in self.scenario.nodes]
        if self.processes:
            env = localhost_env(self.harness.domain_id)
            for name in names:
                self.procs[name] = subprocess.Popen(
                    [sys.executable, "-m", NODE_MODULES[name], "--ros-args", "--params-file", str(self.params_file)],
                    env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            return
        from rpp_msgs_py.recorder_node import RecorderNode
        from rpp_sim.sim_node import SimNode

        from .admittance_node import AdmittanceNode
        from .controller_node import ControllerNode

        classes = {"rpp_recorder": RecorderNode, "rpp_controller": ControllerNode, "rpp_admittance": AdmittanceNode,
                   "rpp_sim": SimNode}
        doc = yaml.safe_load(self.params_file.read_text())
        for name in names:
            cls = classes[name]
            overrides = [Parameter(k, value=v) for k, v in doc[name]["ros__parameters"].items()]
            node = cls(context=self.context, parameter_overrides=overrides)
            self.nodes[name] = node
            self.executor.add_node(node)

    def _start_when_recording(self) -> None:
        """The simulator starts paused; resume it once the recorder reads every stream of the run."""
        streams = [topics.JOINT_STATES, topics.EFFORT_COMMAND, topics.CONTACT_WRENCH, topics.EE_POSE, topics.CLOCK,
                   topics.CONTROLLER_REFERENCE, topics.CONTROLLER_ERROR]
        # (reader, topic): the recorder reads every stream; an outer loop's frame reaches the controller
        readers = [("rpp_recorder", topic) for topic in streams]
        if "rpp_admittance" in self.scenario.nodes:
            readers += [("rpp_recorder", topics.CARTESIAN_REFERENCE_COMMAND), ("rpp_recorder", topics.ADMITTANCE_STATE),
                        ("rpp_controller", topics.CARTESIAN_REFERENCE_COMMAND),
                        ("rpp_admittance", topics.CONTACT_WRENCH)]

        def recorder_ready() -> bool:
            return self.status["status"] == "paused" and all(
                any(info.node_name == node for info in self.probe.get_subscriptions_info_by_topic(topic))
                for node, topic in readers)

        self.spin_until(recorder_ready)
        settle = time.monotonic() + 0.2   # graph information precedes endpoint matching by a little
        self.spin_until(lambda: time.monotonic() > settle)
        response = self.trigger("/rpp_sim/resume")
        if not response.success:
            raise RunError(f"could not start the simulator: {response.message}")
        self._stepping_since = time.monotonic()

    def _on_clock(self, msg: Clock) -> None:
        self.sim_time = msg.clock.sec + 1e-9 * msg.clock.nanosec

    def _on_status(self, msg: String) -> None:
        self.status = json.loads(msg.data)
        if self.on_status is not None:
            self.on_status(self.status)

    def _on_log(self, msg: Log) -> None:
        if msg.level >= Log.ERROR and msg.name in self.scenario.nodes:
            self.errors.append(f"{msg.name}: {msg.msg}")

    def _failure(self, what: str) -> RunError:
        said = "".join(f"\n  {line}" for line in dict.fromkeys(self.errors))
        return RunError(what + (f"\nthe nodes said:{said}" if said else ""))

    @property
    def finished(self) -> bool:
        return self.status["status"] in ("done", "failed")

    def _check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is None:
                continue
            sim_ended_the_run = name == "rpp_sim" and (proc.returncode == 0 or self.finished)
            if not sim_ended_the_run:
                raise self._failure(f"node {name} exited with code {proc.returncode}:\n{proc.stdout.read()[-3000:]}")
        if time.monotonic() - self._started > self.timeout:
            raise RunError(f"run of '{self.scenario.name}' did not finish within {self.timeout:g} s wall time "
                           f"(sim time {self.sim_time:.3f} s, status {self.status})")

    def spin_until(self, predicate: Callable[[], bool]) -> None:
        """Spin the executor until ``predicate()`` holds, the run fails, or the timeout."""
        while not predicate():
            self.executor.spin_once(timeout_sec=0.01)
            self._check_alive()
            if self.status["status"] == "failed":
                self.executor.spin_once(timeout_sec=0.05)      # the last log lines
                raise self._failure(f"simulator failed: {self.status.get('reason', '')}")

    def spin_until_sim_time(self, t: float) -> None:
        """Spin until sim time reaches ``t`` (or the run ends). /clock is followed only
        meanwhile: a reader of every step would load the loop it measures."""
        clock = self.probe.create_subscription(Clock, topics.CLOCK, self._on_clock, topics.STREAM_QOS)
        try:
            self.spin_until(lambda: self.sim_time >= t or self.finished)
        finally:
            self.probe.destroy_subscription(clock)

    # --- acting on the graph (the services ros2 param set / ros2 service call use) ---
    def _call(self, srv_type: Any, name: str, request: Any, timeout: float = 10.0) -> Any:
        client = self._clients.get((srv_type.__name__, name))
        if client is None:
            client = self._clients[(srv_type.__name__, name)] = self.probe.create_client(srv_type, name)
        deadline = time.monotonic() + timeout
        while not client.service_is_ready():
            self.executor.spin_once(timeout_sec=0.01)
            if time.monotonic() > deadline:
                raise RunError(f"service {name} is not available")
        future = client.call_async(request)
        self.spin_until(future.done)
        return future.result()

    def set_parameters(self, node: str, **values: Any) -> list[SetParametersResult]:
        """Set parameters of a node through its ``~/set_parameters`` service; one result per value."""
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return list(self._call(SetParameters, f"/{node}/set_parameters", request).results)

    def get_parameters(self, node: str, *names: str) -> list[Any]:
        response = self._call(GetParameters, f"/{node}/get_parameters", GetParameters.Request(names=list(names)))
        return [parameter_value_to_python(v) for v in response.values]

    def trigger(self, service: str) -> Trigger.Response:
        """Call a std_srvs/Trigger service, e.g. ``/rpp_sim/pause``."""
        return self._call(Trigger, service, Trigger.Request())

    # --- the end -------------------------------------------------------------------
    def finish(self) -> RunResult:
        """Run to the end of the scenario, stop every node, return the signals from the bag."""
        self.spin_until(lambda: self.finished)
        wall = time.monotonic() - self._stepping_since
        steps = int(self.status["steps"])
        if self.processes:
            self._wait_recorder_drained()
        else:
            recorder = self.nodes["rpp_recorder"]
            deadline = time.monotonic() + 10.0
            while recorder.message_counts().get(topics.JOINT_STATES, 0) < steps and time.monotonic() < deadline:
                self.executor.spin_once(timeout_sec=0.01)
            recorder.take_all()   # e.g. the controller's last error, published after the last command
        self.close()
        return RunResult(self.scenario, self.bag, dict(self.status), wall, load_signals(self.bag))

    def _wait_recorder_drained(self) -> None:
        self.executor.spin_once(timeout_sec=0.0)
        time.sleep(0.5)   # delivery to the recorder process: reliable, so well within this
        proc = self.procs["rpp_recorder"]
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise RunError("the recorder did not close its bag within 20 s of SIGINT")

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for name in reversed(START_ORDER):
            node = self.nodes.pop(name, None)
            if node is not None:
                if name == "rpp_recorder":
                    node.close()
                self.executor.remove_node(node)
                node.destroy_node()
        self.executor.remove_node(self.probe)
        self.probe.destroy_node()
        self.executor.shutdown(timeout_sec=0)

    def __enter__(self) -> "LiveRun":
        return self

    def __exit__(self, *exc: object) -> None:
        if self.nodes or any(p.poll() is None for p in self.procs.values()):
            self.close()


class Harness:
    """Owns a ROS domain (localhost-only discovery) and an rclpy context for runs: the
    ``domain_id`` given (e.g. the user's ``ROS_DOMAIN_ID``, so that a run can be watched
    from another terminal), else one leased for this harness alone (tests)."""

    def __init__(self, workdir: str | Path | None = None, domain_id: int | None = None) -> None:
        configure_middleware()
        self._lease = DomainLease()
        self.domain_id = self._lease.acquire(domain_id)
        self.domain_leased, self.domain_exclusive = domain_id is None, self._lease.exclusive
        self._tmp = tempfile.TemporaryDirectory(prefix="rpp_run_") if workdir is None else None
        self.workdir = Path(workdir) if workdir is not None else Path(self._tmp.name)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self._runs = 0

    def start(self, scenario: Scenario, *, duration: float | None = None, bag: str | Path | None = None,
              processes: bool = False, timeout: float | None = None) -> LiveRun:
        """Start the graph for ``scenario`` for ``duration`` s of sim time (default: the
        scenario's); the returned LiveRun ends with :meth:`LiveRun.finish`. The scenario,
        duration and bag path are checked first (:func:`check_run`): a ValueError then, and
        nothing written or started. ``timeout`` (wall s) bounds the whole run; by default it
        follows from the run: :func:`default_timeout`."""
        bag = Path(bag) if bag is not None else self.workdir / f"{scenario.name}_{self._runs + 1}.mcap"
        scenario, run_duration = check_run(scenario, duration, bag)
        self._runs += 1
        bag.parent.mkdir(parents=True, exist_ok=True)
        if timeout is None:
            timeout = default_timeout(scenario, run_duration)
        return LiveRun(self, scenario, run_duration, bag, processes, timeout)

    def run(self, scenario: Scenario, *, on_status: Callable[[dict[str, Any]], None] | None = None,
            **kwargs: Any) -> RunResult:
        """Run ``scenario`` to its end (see :meth:`start` for the options); ``on_status`` is
        called with each status the simulator publishes (progress, periodically)."""
        with self.start(scenario, **kwargs) as live:
            live.on_status = on_status
            return live.finish()

    def close(self) -> None:
        self.context.try_shutdown()
        self._lease.release()
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> "Harness":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
