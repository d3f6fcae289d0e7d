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
the returned signals are read back from that bag (:mod:`rpp_control.results`: the
:class:`~rpp_control.results.RunResult` a run returns). pytest fixtures are in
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
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import rclpy
import yaml
from rcl_interfaces.msg import Log, SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.parameter import Parameter, parameter_value_to_python
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from std_srvs.srv import Trigger

from rpp_msgs_py import batching, topics
from rpp_msgs_py.bag import LOST_METADATA, BagError
from rpp_msgs_py.bag_reader import read_metadata
from rpp_msgs_py.dds import PARENT_VARIABLE, DomainLease, configure_middleware, localhost_env
from rpp_msgs_py.executor import StreamExecutor
from rpp_msgs_py.params import ParameterError, ParamSpec, did_you_mean

from .results import RunError, RunResult, load_signals_under, run_signals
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
#: The rpp_recorder parameters every run sets itself.
HARNESS_RECORDER_PARAMETERS = ("output", "topics", "run_metadata")
#: A node whose death starves another one: the topic it publishes and the node that waits for it.
WAITED_FOR = {"rpp_admittance": (topics.CARTESIAN_REFERENCE_COMMAND, "rpp_controller")}


#: At most this many distinct error lines of the nodes are kept for a failure's message.
MAX_ERROR_LINES = 50
#: The longest executor turn of the harness while it waits on a run [s]: messages end a turn at
#: once, so this only bounds how late a dead node or a time-based condition is seen. Each turn
#: costs the CPU the loop runs on (about 0.1-0.4 ms here); at 10 ms the harness took 4 % of a core.
SPIN_PERIOD_S = 0.05


class _OutputTail:
    """Drains a node process's output (stdout and stderr) in a thread, keeping the last
    lines: a process logging throughout a long run never blocks on a full pipe, and the
    harness holds a bounded tail, what a failure's message shows."""

    def __init__(self, stream: Any, lines: int = 200) -> None:
        self._lines: deque[str] = deque(maxlen=lines)
        self._thread = threading.Thread(target=self._drain, args=(stream,), daemon=True)
        self._thread.start()

    def _drain(self, stream: Any) -> None:
        try:
            for line in stream:
                self._lines.append(line)
        except (OSError, ValueError):   # closed under us
            pass

    def text(self, wait: float = 2.0) -> str:
        """The tail; after the process exited, once its output is all read (at most ``wait`` s)."""
        self._thread.join(wait)
        return "".join(self._lines)


def node_specs(node: str) -> dict[str, ParamSpec]:
    """The parameter specs of a node a scenario configures (its module's ``parameter_specs()``)."""
    return {spec.name: spec for spec in importlib.import_module(NODE_MODULES[node]).parameter_specs()}


def check_run(scenario: Scenario, duration: float | None = None,
              bag: str | Path | None = None) -> tuple[Scenario, float]:
    """Check a run before anything is written or started: its parameters
    (:func:`check_parameters`), then each node's complete values through the node's own
    builders (:func:`rpp_control.offline.build_core`: what would make a node exit at
    start-up, such as a gain list of the wrong size), and the bag path. Returns the
    scenario with coerced values and the duration; raises ValueError, one line naming what
    is wrong."""
    from .offline import build_core      # offline builds on this module

    checked, run_duration = check_parameters(scenario, duration)
    build_core(checked, run_duration)
    if bag is not None:
        check_bag_path(Path(bag))
    return checked, run_duration


def check_parameters(scenario: Scenario, duration: float | None = None) -> tuple[Scenario, float]:
    """Every parameter of the scenario (file and overrides) against its node's specs, an
    unknown name with the closest known one, every value through its spec (integers become
    floats where floats are meant, so that lists like ``[0, 0.5, 1]`` reach rcl and rclpy
    as floats), and the duration (the scenario's, or ``duration``: > 0 s). Returns the
    scenario with coerced values and the duration; raises ValueError, one line naming what
    is wrong."""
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


def _params_file(scenario: Scenario, duration: float, path: Path, processes: bool, bag: Path,
                 recorder: dict[str, Any] | None = None) -> Path:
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
             **{n: {"ros__parameters": p} for n, p in scenario.parameters.items()}}), **(recorder or {})}},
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


def _exit_reason(returncode: int) -> str:
    """How a node process ended, in words (a negative return code is the signal that killed it)."""
    if returncode < 0:
        return f"was killed by {signal.Signals(-returncode).name}"
    if returncode == 0:
        return "stopped (exit code 0: SIGINT, SIGTERM or a shutdown from outside)"
    return f"exited with code {returncode}"


class LiveRun:
    """A run in progress. A probe node in the harness's context follows /clock and the
    simulator's status and owns the clients used to act on the graph."""

    def __init__(self, harness: "Harness", scenario: Scenario, duration: float, bag: Path, processes: bool,
                 timeout: float, recorder_parameters: dict[str, Any] | None = None) -> None:
        self.harness, self.scenario, self.duration, self.bag = harness, scenario, duration, bag
        self.processes, self.timeout = processes, timeout
        self.realtime = scenario.node_parameters("rpp_sim").get("mode", "lockstep") == "realtime"
        self.context = harness.context
        self.executor = StreamExecutor(context=self.context)
        self.sim_time = 0.0
        self.status: dict[str, Any] = {"status": "starting", "steps": 0}
        self.nodes: dict[str, Any] = {}
        self.procs: dict[str, subprocess.Popen] = {}
        self._clients: dict[tuple[str, str], Any] = {}
        # A hidden node (leading underscore, as ros2cli's daemon): the recorder does not store its parameters.
        self.probe = rclpy.create_node(f"_rpp_harness_probe_{os.getpid()}", context=self.context,
                                       start_parameter_services=False)
        self.probe.create_subscription(String, topics.SIM_STATUS, self._on_status, topics.LATCHED_QOS)
        self.errors: list[str] = []      # what the nodes logged as errors: the why of a failed run
        self.warnings: list[str] = []    # what went wrong without ending the run (RunResult.warnings)
        self._output: dict[str, _OutputTail] = {}     # the last lines each node process printed
        self.on_status: Callable[[dict[str, Any]], None] | None = None   # called with every status
        self.probe.create_subscription(Log, topics.ROSOUT, self._on_log, 100)
        self.executor.add_node(self.probe)
        # The params file lives only until the nodes have read it (they parse it at start-up),
        # so that not even a SIGKILL of this process leaves it behind once the run is stepping.
        handle, name = tempfile.mkstemp(prefix=f"rpp_{bag.stem}_", suffix=".params.yaml")
        os.close(handle)
        self.params_file = _params_file(scenario, duration, Path(name), processes, bag, recorder_parameters)
        self._started = time.monotonic()
        try:
            self._start_nodes()
            self._start_when_recording()
        except BaseException:
            self.close()
            raise
        finally:
            self.params_file.unlink(missing_ok=True)

    # --- start / stop ------------------------------------------------------------
    def _start_nodes(self) -> None:
        names = [n for n in START_ORDER if n == "rpp_recorder" or n in self.scenario.nodes]
        if self.processes:
            env = localhost_env(self.harness.domain_id)
            for name in names:
                self.procs[name] = subprocess.Popen(
                    [sys.executable, "-m", NODE_MODULES[name], "--ros-args", "--params-file", str(self.params_file)],
                    env={**env, PARENT_VARIABLE: str(os.getpid())}, stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT, text=True)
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

        def reads(node: str, topic: str) -> bool:
            # The recorder reads a batched stream from its batch topic (rpp_msgs_py.batching).
            read = (topic, batching.batch_topic(topic)) if node == "rpp_recorder" else (topic,)
            return any(info.node_name == node for name in read
                       for info in self.probe.get_subscriptions_info_by_topic(name))

        def recorder_ready() -> bool:
            return self.status["status"] == "paused" and all(reads(node, topic) for node, topic in readers)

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
            line = f"{msg.name}: {msg.msg}"
            # distinct lines only, and a few: a node logging an error every step of a long run costs nothing
            if len(self.errors) < MAX_ERROR_LINES and line not in self.errors:
                self.errors.append(line)

    def _failure(self, what: str) -> RunError:
        said = "".join(f"\n  {line}" for line in dict.fromkeys(self.errors))
        return RunError(what + (f"\nthe nodes said:{said}" if said else ""))

    @property
    def finished(self) -> bool:
        return self.status["status"] in ("done", "failed")

    def _check_alive(self) -> None:
        for name, proc in self.procs.items():
            tail = self._output.get(name)
            if tail is None and proc.stdout is not None:
                tail = self._output[name] = _OutputTail(proc.stdout)
            if proc.poll() is None:
                continue
            if name == "rpp_sim" and not self.finished and proc.returncode == 0:
                self._await_final_status()        # its last status may still be on its way
            if name == "rpp_sim" and self.finished:
                continue                          # the simulator ends the run
            reached = max(self.sim_time, float(self.status.get("t", 0.0)))    # (the last periodic status)
            topic, reader = WAITED_FOR.get(name, ("", ""))
            starves = f" (publisher of {topic}, which {reader} waits for)" if topic else ""
            if name == "rpp_admittance" and self.realtime:
                # Real time: the inner loop holds the last compliant frame (and warns); the run goes on.
                if not any(w.startswith(f"node {name} ") for w in self.warnings):
                    self.warnings.append(f"node {name}{starves} {_exit_reason(proc.returncode)} at sim time "
                                         f"{reached:.3f} s; in real time the run went on, {reader} holding "
                                         f"the last reference on {topic}")
                continue
            said = (tail.text() if tail is not None else "").strip()
            raise self._failure(f"node {name}{starves} {_exit_reason(proc.returncode)} before the run ended (sim "
                                f"time {reached:.3f} s){self._bag_hint(name)}"
                                + (f"; its last output:\n{said[-3000:]}" if said else ""))
        if time.monotonic() - self._started > self.timeout:
            raise RunError(f"run of '{self.scenario.name}' did not finish within {self.timeout:g} s wall time "
                           f"(sim time {self.sim_time:.3f} s, status {self.status})")

    def _await_final_status(self, grace_s: float = 2.0) -> None:
        deadline = time.monotonic() + grace_s
        while not self.finished and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)

    def _bag_hint(self, dead: str) -> str:
        """What became of the bag when a node died: the recorder closes it unless it was killed."""
        recorder = self.procs.get("rpp_recorder")
        if dead == "rpp_recorder" and recorder is not None and recorder.returncode == -signal.SIGKILL:
            fixed = self.bag.with_name(f"{self.bag.stem}.recovered.mcap")
            return f"; the bag {self.bag} was not closed: 'rpp bag recover {self.bag} {fixed}' completes it"
        return f"; the bag {self.bag} holds the run so far"

    def spin_until(self, predicate: Callable[[], bool]) -> None:
        """Spin the executor until ``predicate()`` holds, the run fails, or the timeout."""
        while not predicate():
            self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)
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
        self.close()       # in-process: the recorder takes the batches still waiting first
        try:
            lost = read_metadata(self.bag).get(LOST_METADATA, {})
        except BagError:
            lost = {}      # a bag that does not read says so when its signals are read (RunError)
        for topic, count in lost.items():
            self.warnings.append(f"rpp_recorder lost {count} messages of {topic} (published, never recorded): "
                                 "the bag is incomplete")
        return RunResult(self.scenario, self.bag, dict(self.status), wall, run_signals(self.bag),
                         list(self.warnings))

    def _wait_recorder_drained(self) -> None:
        self.executor.spin_once(timeout_sec=0.0)
        time.sleep(0.5)   # delivery to the recorder process: reliable, so well within this
        proc = self.procs["rpp_recorder"]
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            tail = self._output.get("rpp_recorder")
            said = tail.text().strip()[-4000:] if tail is not None else ""
            raise RunError("the recorder did not close its bag within 20 s of SIGINT"
                           + (f"; its last output (thread tracebacks after 12 s):\n{said}" if said else ""))

    def close(self) -> None:
        # The recorder stops last: the other nodes send the messages still waiting for their
        # batch (rpp_msgs_py.batching) as they stop, e.g. the states before a node died.
        others = [proc for name, proc in self.procs.items() if name != "rpp_recorder"]
        recorder = [proc for name, proc in self.procs.items() if name == "rpp_recorder"]
        for group in (others, recorder):
            for proc in group:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            for proc in group:
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        # In process likewise (the recorder is last in reversed START_ORDER): each node sends what
        # waits for its batch as it is destroyed, and the recorder takes it before it closes.
        for name in reversed(START_ORDER):
            node = self.nodes.pop(name, None)
            if node is not None:
                if name == "rpp_recorder":
                    if self.harness.context.ok():
                        from rpp_msgs_py.recorder_node import drain

                        drain(self.executor, node)    # e.g. the controller's last error, after the last command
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
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._workdir = Path(workdir) if workdir is not None else None
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        self._runs = 0

    @property
    def workdir(self) -> Path:
        """Where runs without a bag path write their bags: the directory given, else a
        temporary one made on first use (so a run given its bag path leaves nothing behind)."""
        if self._workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="rpp_run_")
            self._workdir = Path(self._tmp.name)
        self._workdir.mkdir(parents=True, exist_ok=True)
        return self._workdir

    def start(self, scenario: Scenario, *, duration: float | None = None, bag: str | Path | None = None,
              processes: bool = False, timeout: float | None = None,
              recorder_parameters: dict[str, Any] | None = None) -> LiveRun:
        """Start the graph for ``scenario`` for ``duration`` s of sim time (default: the
        scenario's); the returned LiveRun ends with :meth:`LiveRun.finish`. The scenario,
        duration and bag path are checked first (:func:`check_run`): a ValueError then, and
        nothing written or started. ``timeout`` (wall s) bounds the whole run; by default it
        follows from the run: :func:`default_timeout`. ``recorder_parameters``: rpp_recorder
        parameters besides the ones the harness sets (e.g. ``chunk_size``, ``idle_priority``)."""
        owned = sorted(set(recorder_parameters or {}) & set(HARNESS_RECORDER_PARAMETERS))
        if owned:
            raise ValueError(f"recorder_parameters: {owned} are set by the harness")
        bag = Path(bag) if bag is not None else self.workdir / f"{scenario.name}_{self._runs + 1}.mcap"
        scenario, run_duration = check_run(scenario, duration, bag)
        self._runs += 1
        bag.parent.mkdir(parents=True, exist_ok=True)
        if timeout is None:
            timeout = default_timeout(scenario, run_duration)
        return LiveRun(self, scenario, run_duration, bag, processes, timeout, recorder_parameters)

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
            load_signals_under(Path(self._tmp.name))    # results still held keep their signals
            self._tmp.cleanup()

    def __enter__(self) -> "Harness":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
