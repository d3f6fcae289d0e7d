"""How fast the lockstep loop runs over DDS, next to what the middleware allows here.

One run on one machine prints:

(a) round trips per second of a bare rclpy ping-pong between two processes with
    the lockstep loop's message types and QoS (sensor_msgs/JointState out with
    position, velocity and effort, JointState back with effort, stamped like the
    loop, :data:`rpp_msgs_py.topics.STREAM_QOS`; each side on a
    SingleThreadedExecutor to which its node is added once): the middleware's limit;
(b) steps per second of the lockstep loop, simulator + controller + recorder as
    separate processes started by :class:`rpp_control.harness.Harness`
    (``processes=True``), the nodes with their default parameters (so rpp_sim and
    rpp_controller spin on a StreamExecutor polling 1 ms before sleeping,
    ``busy_wait``). The reported rate is taken from the bag: steps over the span
    of the DDS source timestamps (``publish_time``) of the steps + 1 /joint_states
    (t = 0 ... duration: the simulator publishes the state the run ends in too), i.e.
    measured on the simulator's side, whatever the harness counts in its ``wall_time``
    (start-up once included; now from the simulator's resume to its last status, as
    seen by the harness's probe). The span of the recorder's receive times
    (``log_time``) and steps / ``wall_time`` are printed as cross-checks;
(c) steps per second of the same loop without DDS: ``Simulation.step`` and the law's
    ``compute`` (with the reference sample) called in a plain Python loop;

and b/a against the goal b/a >= 0.6. Next to (b):

- (b) without the recorder (rpp_sim + rpp_controller only), and the recorder's share of
  the loop, 1 - (b) / that, against the goal <= 10 %, both from the simulator's own
  ``real_time_factor`` (its final status: steps over its stepping wall time), the one
  measure both runs have; the share is the median over pairs of runs made one after the
  other (the 3 rounds and ``--share-pairs`` more), as the machine's speed drifts between
  rounds and a best of 3 compares runs of different spells; each process's CPU per step
  between the simulator's "running" and "done" statuses (``/proc``: the simulator, the
  controller, the recorder, and this process, the harness); and (b) with the recorder's
  ``idle_priority`` true (its middleware threads under SCHED_IDLE, :mod:`rpp_msgs_py.idle`);
- (b) under load: the same run with :data:`COMPETITORS` CPU-bound processes
  (``python -c 'while True: pass'``, started before the run and killed after it) competing
  for the CPUs, with the nodes' default ``busy_wait`` and with ``busy_wait = 0``, and the
  ratio loaded / unloaded against the goal >= 0.5 (issue 12: on 2 CPUs two pollers and a
  competitor fight for the cores).

(a), (b) and the variants next to (b) are the best of 3 runs each, the runs alternating so
that all meet the same spells of a noisy machine. Every process loads the project's Fast
DDS profile (:data:`rpp_msgs_py.dds.FASTDDS_PROFILES`).

Below the goal, or with ``--profile``, it adds a profile hint: the cost
per step of each piece of the simulator's and controller's work, timed in this
process on the real nodes and the core they call, and ping-pong variants that
isolate the executor style and the recorder, and (b) without ``busy_wait``.

Run: ``python bench/bench_graph.py [--steps N]`` (one to two minutes at the default N;
``--no-load`` leaves out the runs under load).
Every process runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in a leased
ROS domain of its own (:mod:`rpp_msgs_py.dds`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"   # before rclpy is imported anywhere
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from rpp_msgs_py.dds import DomainLease, configure_middleware, localhost_env  # noqa: E402

configure_middleware()   # the project's Fast DDS profile here too, as in every process of (a) and (b)

SCENARIO = "exp1_joint_pd_step"
GOAL_RATIO = 0.6
#: The recorder's share of the lockstep loop, 1 - (b) / (b without recorder), at most this.
GOAL_RECORDER_SHARE = 0.10
#: (b) under load / (b) unloaded, at least this.
GOAL_LOADED_RATIO = 0.5
#: CPU-bound processes competing with the loaded variants of (b).
COMPETITORS = 1
#: The loaded variants of (b): label and parameter overrides per node.
LOADED_VARIANTS: tuple[tuple[str, dict[str, dict[str, Any]]], ...] = (
    ("default busy_wait", {}),
    ("busy_wait = 0", {"rpp_sim": {"busy_wait": 0.0}, "rpp_controller": {"busy_wait": 0.0}}))
PING_TOPIC = "/bench/ping"
PONG_TOPIC = "/bench/pong"
JOINT_NAMES = ("theta1", "d2", "d3")
WARMUP_ROUND_TRIPS = 200
STALL_TIMEOUT_S = 15.0
#: Rates are the best of a few runs: other work on the machine only ever lowers them.
#: (a) and (b) runs alternate, so that both see the same spells of a noisy machine.
REPEATS = 3
VARIANT_RUNS = 2
#: How both sides spin: ``executor``: rclpy's SingleThreadedExecutor with the node added
#: once (the pinger) and rclpy.spin (the echo): plain rclpy, the baseline (a);
#: ``stream``: :class:`rpp_msgs_py.executor.StreamExecutor` on both sides with the nodes'
#: default ``busy_wait``, as rpp_sim and
#: rpp_controller spin. (rclpy.experimental.EventsExecutor, rclpy 7.1.6 here, delivers
#: nothing when spun with spin() and ignores SIGINT, so it is not offered.)
STYLES = ("executor", "stream")
#: What a round trip carries: ``bare``: one JointState each way; ``lockstep``: the lockstep
#: loop's messages: Clock, WrenchStamped, PoseStamped then the JointState out, the answer
#: then two more JointStates back, the wrench also subscribed by the echo side.
SHAPES = ("bare", "lockstep")


# --- (a) the ping-pong: child-process roles ------------------------------------------
def _stamp(k: int) -> Any:
    """The stamp of lockstep step k at dt = 1 ms, as the simulator writes it."""
    from builtin_interfaces.msg import Time

    ns = k * 1_000_000
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _spin_forever(node: Any, style: str) -> int:
    """Spin (on a StreamExecutor for the ``stream`` style) until SIGINT, as the project's nodes do."""
    from rpp_msgs_py.executor import DEFAULT_BUSY_WAIT_S, StreamExecutor, spin_until_shutdown

    spin_until_shutdown(node, StreamExecutor(busy_wait=DEFAULT_BUSY_WAIT_S) if style == "stream" else None)
    return 0


def role_echo(style: str, shape: str) -> int:
    """Answer every ping with a JointState carrying effort only, stamped like the ping
    (what rpp_controller sends back), until SIGINT. ``lockstep`` shape: also subscribe to
    the wrench and publish two more JointStates after the answer, as rpp_controller does."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from sensor_msgs.msg import JointState

    from rpp_msgs_py.topics import STREAM_QOS

    rclpy.init()
    node = rclpy.create_node("bench_echo")
    reply = JointState(name=list(JOINT_NAMES), effort=[0.0, 0.0, 0.0])
    extra = JointState(name=list(JOINT_NAMES), position=[0.0] * 3, velocity=[0.0] * 3, effort=[0.0] * 3)
    pub = node.create_publisher(JointState, PONG_TOPIC, STREAM_QOS)
    extra_pubs = [node.create_publisher(JointState, f"/bench/extra_{i}", STREAM_QOS)
                  for i in range(2 if shape == "lockstep" else 0)]
    wrenches: dict[int, Any] = {}

    def on_ping(msg: JointState) -> None:
        reply.header.stamp = msg.header.stamp
        reply.effort = [1.0, -2.0, 3.0]
        pub.publish(reply)
        extra.header.stamp = msg.header.stamp
        for extra_pub in extra_pubs:
            extra_pub.publish(extra)

    node.create_subscription(JointState, PING_TOPIC, on_ping, STREAM_QOS)
    if shape == "lockstep":
        node.create_subscription(WrenchStamped, "/bench/wrench",
                                 lambda m: wrenches.__setitem__(m.header.stamp.nanosec, m), STREAM_QOS)
    return _spin_forever(node, style)


def role_ping(style: str, shape: str, round_trips: int, min_readers: int) -> int:
    """Send JointState pings (3 names, position, velocity, effort), the next one from the
    callback of the previous answer, and print the round-trip rate as JSON. ``lockstep``
    shape: publish a Clock, a WrenchStamped and a PoseStamped before each ping, as rpp_sim does."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from rpp_msgs_py.executor import DEFAULT_BUSY_WAIT_S, StreamExecutor
    from rpp_msgs_py.topics import STREAM_QOS

    rclpy.init()
    node = rclpy.create_node("bench_ping")
    ping = JointState(name=list(JOINT_NAMES))
    pub = node.create_publisher(JointState, PING_TOPIC, STREAM_QOS)
    before: list[tuple[Any, Any]] = []
    if shape == "lockstep":
        before = [(node.create_publisher(Clock, "/bench/clock", STREAM_QOS), Clock()),
                  (node.create_publisher(WrenchStamped, "/bench/wrench", STREAM_QOS), WrenchStamped()),
                  (node.create_publisher(PoseStamped, "/bench/pose", STREAM_QOS), PoseStamped())]
    total = WARMUP_ROUND_TRIPS + round_trips
    progress = {"k": 0, "t0": 0.0, "t1": 0.0}

    def send(k: int) -> None:
        stamp = _stamp(k)
        for extra_pub, msg in before:
            if isinstance(msg, Clock):
                msg.clock = stamp
            else:
                msg.header.stamp = stamp
            extra_pub.publish(msg)
        ping.header.stamp = stamp
        ping.position = [0.1 * k, 0.2, 0.3]
        ping.velocity = [0.0, 0.1, 0.2]
        ping.effort = [1.0, 2.0, 3.0]
        pub.publish(ping)

    def on_pong(msg: JointState) -> None:
        k = progress["k"]
        if msg.header.stamp != _stamp(k):
            return
        k = progress["k"] = k + 1
        if k == WARMUP_ROUND_TRIPS:
            progress["t0"] = time.perf_counter()
        if k == total:
            progress["t1"] = time.perf_counter()
            return
        send(k)

    sub = node.create_subscription(JointState, PONG_TOPIC, on_pong, STREAM_QOS)
    executor = (StreamExecutor(context=node.context, busy_wait=DEFAULT_BUSY_WAIT_S) if style == "stream"
                else SingleThreadedExecutor(context=node.context))
    executor.add_node(node)

    def spin() -> None:
        executor.spin_once(timeout_sec=0.1)
    result: dict[str, Any] = {"style": style, "shape": shape}
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() < min_readers or sub.get_publisher_count() < 1:
        spin()
        if time.monotonic() > deadline:
            result["error"] = (f"discovery: {pub.get_subscription_count()} readers of {PING_TOPIC} "
                               f"(need {min_readers}), {sub.get_publisher_count()} writers of {PONG_TOPIC}")
            break
    if "error" not in result:
        time.sleep(0.3)   # let every reader's side of the match settle too
        send(0)
        last, last_k = time.monotonic(), 0
        while progress["k"] < total:
            spin()
            if progress["k"] != last_k:
                last, last_k = time.monotonic(), progress["k"]
            elif time.monotonic() - last > STALL_TIMEOUT_S:
                result["error"] = f"stalled after {last_k} round trips"
                break
    if "error" not in result:
        elapsed = progress["t1"] - progress["t0"]
        result.update(round_trips=round_trips, seconds=elapsed, rate=round_trips / elapsed)
    print(json.dumps(result), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if "error" not in result else 1


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT, then SIGKILL after 10 s: only for processes this script started."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def ping_pong(round_trips: int, style: str = "executor", shape: str = "bare", with_recorder: bool = False) -> float:
    """Round trips per second between two fresh processes in a leased domain (see
    :data:`STYLES`, :data:`SHAPES`); with ``with_recorder`` a third process, rpp_recorder,
    records every /bench topic."""
    me = str(Path(__file__).resolve())
    with DomainLease() as domain_id, tempfile.TemporaryDirectory(prefix="rpp_bench_") as tmp:
        env = localhost_env(domain_id)
        procs = [subprocess.Popen([sys.executable, me, "--role", "echo", "--style", style, "--shape", shape], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        if with_recorder:
            recorded = [PING_TOPIC, PONG_TOPIC, "/bench/clock", "/bench/wrench", "/bench/pose", "/bench/extra_0",
                        "/bench/extra_1"]
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "rpp_msgs_py.recorder_node", "--ros-args",
                 "-p", f"output:={tmp}/pingpong.mcap", "-p", f"topics:=[{','.join(recorded)}]",
                 "-p", "discovery_period:=0.1"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        try:
            out = subprocess.run(
                [sys.executable, me, "--role", "ping", "--style", style, "--shape", shape, "--steps", str(round_trips),
                 "--min-readers", str(2 if with_recorder else 1)],
                env=env, capture_output=True, text=True, timeout=120)
        finally:
            for proc in procs:
                _stop(proc)
        lines = out.stdout.strip().splitlines()
        if not lines:
            raise RuntimeError(f"ping-pong ({style}, {shape}) printed nothing; stderr:\n{out.stderr[-2000:]}")
        result = json.loads(lines[-1])
        if "error" in result:
            raise RuntimeError(f"ping-pong ({style}, {shape}): {result['error']}")
        return float(result["rate"])


# --- (b) the lockstep loop over DDS ------------------------------------------------
class CpuHogs:
    """``n`` CPU-bound child processes (``python -c 'while True: pass'``) for the span of a
    ``with`` block: started on entry, killed on exit (only the processes started here)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "CpuHogs":
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
                      for _ in range(self.n)]
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self.procs:
            proc.kill()
        for proc in self.procs:
            proc.wait()
        self.procs = []


def _process_cpu_s() -> dict[str, float]:
    """CPU time [s] (user + system, every thread) of this process ("harness") and of its node
    processes, by node name (Linux /proc; {} elsewhere)."""
    from rpp_control.harness import NODE_MODULES

    node_of_module = {module: node for node, module in NODE_MODULES.items()}
    tick = os.sysconf("SC_CLK_TCK")
    found = {"harness": time.process_time()}
    try:
        children = {int(pid) for task in Path("/proc/self/task").iterdir()
                    for pid in (task / "children").read_text().split()}
    except OSError:
        return {}
    for pid in children:
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        name = node_of_module.get(argv[2].decode() if len(argv) > 2 else "")
        if name:
            fields = stat[stat.rindex(")") + 2:].split()
            found[name] = (int(fields[11]) + int(fields[12])) / tick
    return found


def lockstep_rate(steps: int, overrides: dict[str, dict[str, Any]] | None = None,
                  competitors: int = 0, strict: bool = True,
                  recorder_parameters: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the scenario for ``steps`` steps with each node its own process (``overrides``:
    parameters per node on top of the scenario's; ``recorder_parameters``: rpp_recorder's besides
    the harness's; ``competitors``: CPU-bound processes
    running meanwhile, :class:`CpuHogs`); the stepping rate from the bag (publish_time and
    log_time spans of /joint_states, over the steps between the first and last recorded),
    steps over the harness's ``wall_time`` and the simulator's own rate (``sim_rate``: its
    final ``real_time_factor`` / dt). A recorder that lost /joint_states messages (a
    starved one) is an error if ``strict``, else ``lost`` says how many."""
    from mcap.reader import make_reader

    from rpp_control.harness import Harness
    from rpp_control.scenario import Scenario

    scenario = Scenario.load(SCENARIO)
    for node, values in (overrides or {}).items():
        scenario.parameters.setdefault(node, {}).update(values)
    dt = float(scenario.parameters["rpp_sim"].get("dt", 1e-3))
    cpu: dict[str, dict[str, float]] = {}

    def sample_cpu(status: dict[str, Any]) -> None:
        if status.get("status") in ("running", "done") and status["status"] not in cpu:
            cpu[status["status"]] = {**_process_cpu_s(), "steps": float(status.get("steps", 0))}

    with CpuHogs(competitors), Harness() as harness:
        result = harness.run(scenario, duration=steps * dt, processes=True, timeout=300.0,
                             recorder_parameters=recorder_parameters, on_status=sample_cpu)
        publish_ns, log_ns, stamp_ns = [], [], []
        with open(result.bag, "rb") as stream:
            for _, _, message in make_reader(stream).iter_messages(topics=["/joint_states"]):
                publish_ns.append(message.publish_time)
                log_ns.append(message.log_time)
                sec, nanosec = struct.unpack_from("<iI", message.data, 4)   # header.stamp, after the CDR header
                stamp_ns.append(sec * 1_000_000_000 + nanosec)
    lost = steps + 1 - len(publish_ns)
    if result.steps != steps or (strict and lost) or len(publish_ns) < 2:
        raise RuntimeError(f"expected {steps} steps and {steps + 1} /joint_states messages, got {result.steps} steps "
                           f"and {len(publish_ns)} messages (status {result.status})")
    spanned = round((max(stamp_ns) - min(stamp_ns)) * 1e-9 / dt)   # steps between the first and last recorded
    publish_span = (max(publish_ns) - min(publish_ns)) * 1e-9
    log_span = (max(log_ns) - min(log_ns)) * 1e-9
    return {"steps": steps, "lost": lost, "publish_rate": spanned / publish_span, "log_rate": spanned / log_span,
            "wall_time": result.wall_time, "wall_rate": steps / result.wall_time,
            "sim_rate": float(result.status.get("real_time_factor", float("nan"))) / dt,
            "dropped_commands": float(result.status.get("dropped_commands", 0)), "q_last": result.q[-1],
            "cpu_us_per_step": _cpu_per_step(cpu)}


def _cpu_per_step(cpu: dict[str, dict[str, float]]) -> dict[str, float]:
    """CPU [us] per step of each process between the simulator's first "running" and its
    "done" status, from :func:`_process_cpu_s` samples ({} when one is missing)."""
    start, end = cpu.get("running"), cpu.get("done")
    if not start or not end or end["steps"] <= start["steps"]:
        return {}
    steps = end["steps"] - start["steps"]
    return {name: (end[name] - start[name]) / steps * 1e6 for name in start if name != "steps" and name in end}


def lockstep_rate_without_recorder(steps: int) -> dict[str, float]:
    """Steps per second of the lockstep loop with only rpp_sim and rpp_controller as
    processes (no recorder): ``probe_rate`` timed by a probe in this process from the
    simulator's "running" to its "done" status (the probe is matched before the controller
    starts, so both arrive live), ``sim_rate`` the simulator's own (its final
    ``real_time_factor`` / dt)."""
    import rclpy
    import yaml
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from rpp_control.scenario import Scenario
    from rpp_msgs_py import topics

    scenario = Scenario.load(SCENARIO)
    dt = float(scenario.parameters["rpp_sim"].get("dt", 1e-3))
    seen: list[tuple[float, dict[str, Any]]] = []
    with DomainLease() as domain_id, tempfile.TemporaryDirectory(prefix="rpp_bench_") as tmp:
        params = Path(tmp) / "params.yaml"
        # command_timeout: the controller, started once the simulator waits, may take more than the
        # default 5 s to come up on a loaded machine.
        sim_parameters = {**scenario.node_parameters("rpp_sim"), "duration": steps * dt, "min_subscribers": 1,
                          "exit_on_done": True, "command_timeout": 60.0}
        params.write_text(yaml.safe_dump({
            "rpp_sim": {"ros__parameters": sim_parameters},
            "rpp_controller": {"ros__parameters": scenario.node_parameters("rpp_controller")}}))
        env = localhost_env(domain_id)
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        node = rclpy.create_node("bench_status_probe", context=context)
        node.create_subscription(String, topics.SIM_STATUS,
                                 lambda m: seen.append((time.perf_counter(), json.loads(m.data))), topics.LATCHED_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        procs: list[subprocess.Popen] = []

        def spin_until(status: tuple[str, ...], timeout: float) -> None:
            deadline = time.monotonic() + timeout
            while not any(s["status"] in status for _, s in seen):
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no simulator status in {status} within {timeout:.0f} s; seen {seen}")

        try:
            for module in ("rpp_sim.sim_node", "rpp_control.controller_node"):
                cmd = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params)]
                procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                if module == "rpp_sim.sim_node":
                    spin_until(("waiting",), 30.0)
            spin_until(("done", "failed"), 300.0)
        finally:
            for proc in procs:
                _stop(proc)
            executor.shutdown(timeout_sec=0)
            node.destroy_node()
            context.try_shutdown()
    ended, final = next((t, s) for t, s in seen if s["status"] in ("done", "failed"))
    started = min((t for t, s in seen if s["status"] == "running"), default=None)
    if started is None or final["status"] != "done" or int(final["steps"]) != steps:
        raise RuntimeError(f"the run without recorder ended with {final}")
    return {"probe_rate": steps / (ended - started),
            "sim_rate": float(final.get("real_time_factor", float("nan"))) / dt}


# --- (c) the same loop without DDS -------------------------------------------------
def _core(scenario_name: str = SCENARIO) -> dict[str, Any]:
    """The simulator and controller core of a scenario, built as the nodes build them
    (parameter defaults + scenario values, validated by the nodes' own builders)."""
    from rpp_control.controller_node import controller_config, controller_model
    from rpp_control.controller_node import parameter_specs as controller_specs
    from rpp_control.scenario import Scenario
    from rpp_sim.model import load_model
    from rpp_sim.sim_node import parameter_specs as sim_specs
    from rpp_sim.sim_node import sim_config
    from rpp_sim.simulator import Simulation

    scenario = Scenario.load(scenario_name)

    def values(specs: list[Any], node: str) -> dict[str, Any]:
        given = scenario.node_parameters(node)
        return {s.name: s.coerce(given.get(s.name, s.default)) for s in specs}

    sim_values, ctrl_values = values(sim_specs(), "rpp_sim"), values(controller_specs(), "rpp_controller")
    sim_model = load_model(sim_values.get("robot", "rpp"), sim_values["robot_parameters_file"] or None)
    ctrl_model = controller_model(ctrl_values)
    sim = Simulation(sim_model, sim_config(sim_values, sim_model).validate(sim_model))
    return {"scenario": scenario, "sim": sim, "sim_model": sim_model, "ctrl_model": ctrl_model,
            "config": controller_config(ctrl_values, ctrl_model), "sim_values": sim_values,
            "ctrl_values": ctrl_values}


def plain_loop_rate(steps: int, repeats: int = 3) -> tuple[float, np.ndarray]:
    """Steps per second of Simulation.step + reference.sample + law.compute in a plain
    loop (best of ``repeats``), with the state the controller would receive; and q after
    ``steps`` steps (the last state the lockstep run publishes, for a cross-check)."""
    from rpp_control.laws import RobotState

    best, q_last = 0.0, np.full(3, np.nan)
    for _ in range(repeats):
        core = _core()
        sim, model, cfg = core["sim"], core["ctrl_model"], core["config"]
        law_state = cfg.law.initial_state(model, RobotState(sim.t, sim.q, sim.qdot, sim.contact_wrench()),
                                          cfg.gains, cfg.options)
        start = time.perf_counter()
        for k in range(steps):
            state = RobotState(sim.t, sim.q, sim.qdot, sim.contact_wrench())
            out = cfg.law.compute(model, state, cfg.reference.sample(state.t), cfg.gains, cfg.options, law_state)
            law_state = out.internal
            sim.step(out.tau)
        best = max(best, steps / (time.perf_counter() - start))
        q_last = sim.q.copy()
    return best, q_last


# --- the profile hint ---------------------------------------------------------------
def _cost_us(f: Callable[[], object], target_s: float = 0.05) -> float:
    """Cost of one call of f in microseconds: the best of 5 repeats of about target_s / 5
    each (other work on the machine only ever adds time)."""
    number = max(1, int(target_s / 5 / max(timeit.timeit(f, number=1), 1e-7)))
    return min(timeit.repeat(f, number=number, repeat=5)) / number * 1e6


def profile_costs() -> list[tuple[str, str, float]]:
    """(process, piece of work, microseconds per step) of the simulator's and the
    controller's work, timed in this process: the core calls, message building,
    (de)serialization, publishing (to a topic without readers: the rmw write, no
    delivery), the real nodes' callbacks and executor turns."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from rpp_control.laws import RobotState
    from rpp_msgs_py import cdr, convert, topics

    core = _core()
    sim, sim_model, model, cfg = core["sim"], core["sim_model"], core["ctrl_model"], core["config"]
    names = sim_model.joint_names
    for _ in range(50):   # a state off the initial rest
        sim.step(np.array([5.0, 20.0, 5.0]))
    q, qdot, t = sim.q.copy(), sim.qdot.copy(), sim.t
    tau = np.array([1.0, 2.0, 3.0])
    codec = cdr.JointStateCodec(names)
    state_bytes, command_bytes = codec.encode(1, q, qdot, tau), codec.encode(1, effort=tau)
    ref = cfg.reference.sample(t)
    robot_state = RobotState(t, q, qdot, np.zeros(3))
    out = cfg.law.compute(model, robot_state, ref, cfg.gains, cfg.options, None)

    wrench_codec = cdr.WrenchStampedCodec(topics.FRAME0)

    def encode_sim_messages() -> tuple[bytes, bytes]:
        return codec.encode(1, q, qdot, tau), wrench_codec.encode(1, sim.contact_wrench())

    def build_side_messages() -> tuple[Any, ...]:
        return convert.pose(t, sim_model.fk(q, "0"), topics.FRAME0), Clock(clock=convert.time_msg(t))

    def encode_controller_messages() -> tuple[bytes, ...]:
        return (codec.encode(1, effort=out.tau), codec.encode(1, ref.q, ref.qdot, ref.qddot),
                codec.encode(1, out.error, out.error_dot))

    side_messages, ctrl_messages = build_side_messages(), encode_controller_messages()
    rows: list[tuple[str, str, float]] = [
        ("sim", "Simulation.step (forward dynamics, integration)", _cost_us(lambda: sim.step(tau))),
        ("sim", "decode the command (cdr.JointStateCodec.arrays)",
         _cost_us(lambda: codec.arrays(command_bytes, fields=("effort",)))),
        ("sim", "encode /joint_states and the wrench (cdr codecs, incl. h_e)", _cost_us(encode_sim_messages)),
        ("sim", "build PoseStamped, Clock (convert.*, incl. fk; 100 Hz by default)", _cost_us(build_side_messages)),
        ("sim", "serialize those 2 messages (rclpy CDR)",
         _cost_us(lambda: [serialize_message(m) for m in side_messages])),
        ("controller", "decode the state (cdr.JointStateCodec.arrays)", _cost_us(lambda: codec.arrays(state_bytes))),
        ("controller", f"reference.sample + {cfg.law.name}.compute",
         _cost_us(lambda: cfg.law.compute(model, robot_state, cfg.reference.sample(t), cfg.gains, cfg.options, None))),
        ("controller", "encode command, reference, error (cdr.JointStateCodec)", _cost_us(encode_controller_messages)),
    ]

    with DomainLease() as domain_id:
        context = rclpy.context.Context()
        rclpy.init(context=context, domain_id=domain_id)
        try:
            node = rclpy.create_node("bench_publish", context=context)
            sim_messages = (*encode_sim_messages(), *side_messages)
            sim_pubs = [node.create_publisher(JointState, "/bench/unread_state", topics.STREAM_QOS),
                        node.create_publisher(WrenchStamped, "/bench/unread_wrench", topics.STREAM_QOS)] + [
                node.create_publisher(type(m), f"/bench/unread_{i}", topics.STREAM_QOS) for i, m in enumerate(side_messages)]
            ctrl_pubs = [node.create_publisher(JointState, f"/bench/unread_ctrl_{i}", topics.STREAM_QOS) for i in range(3)]
            rows.append(("sim", "publish those 2 bytes + 2 messages (no reader: rmw write)",
                         _cost_us(lambda: [p.publish(m) for p, m in zip(sim_pubs, sim_messages)])))
            rows.append(("controller", "publish those 3 bytes (no reader: rmw write)",
                         _cost_us(lambda: [p.publish(m) for p, m in zip(ctrl_pubs, ctrl_messages)])))
            node.destroy_node()
            rows.extend(_node_costs(context, core, state_bytes, tau))
        finally:
            context.try_shutdown()
    return rows


def _node_costs(context: Any, core: dict[str, Any], state_bytes: bytes, tau: np.ndarray) -> list[tuple[str, str, float]]:
    """Executor turns and the real nodes' per-step work, timed on nodes built in
    ``context`` from the scenario's parameters. Uses the nodes' private callbacks, so a
    rename degrades to a note rather than a failure."""
    from rclpy.parameter import Parameter

    from rpp_control.controller_node import ControllerNode
    from rpp_sim.sim_node import SimNode

    scenario = core["scenario"]
    rows: list[tuple[str, str, float]] = []
    # min_subscribers high: the simulator stays "waiting", so nothing steps on its own.
    sim_overrides = {**scenario.node_parameters("rpp_sim"), "min_subscribers": 100, "duration": 0.0}
    sim_node = SimNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in sim_overrides.items()])
    ctrl_node = ControllerNode(context=context, parameter_overrides=[
        Parameter(k, value=v) for k, v in scenario.node_parameters("rpp_controller").items()])
    try:
        rows.extend(_turn_costs(context, sim_node, ctrl_node))
        try:
            rows.append(("sim", "SimNode._publish_state (the 4 messages, built + published)",
                         _cost_us(lambda: sim_node._publish_state(tau))))
        except AttributeError as exc:
            rows.append(("sim", f"SimNode._publish_state unavailable ({exc})", float("nan")))
        try:
            rows.append(("controller", "ControllerNode._on_state (whole control callback)",
                         _cost_us(lambda: ctrl_node._on_state(state_bytes))))
        except AttributeError as exc:
            rows.append(("controller", f"ControllerNode._on_state unavailable ({exc})", float("nan")))
    finally:
        sim_node.destroy_node()
        ctrl_node.destroy_node()
    return rows


def _turn_costs(context: Any, sim_node: Any, ctrl_node: Any) -> list[tuple[str, str, float]]:
    """The cost of one executor turn that takes one message, for each real node and a
    bare one: publish a JointState from another node of ``context`` (same participant,
    delivered in-process) and spin once; the publish is timed alone and subtracted. The
    callbacks taken are cheap ones (a stale command for the waiting simulator, a
    reference for the controller, a no-op)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    from rpp_msgs_py import convert, topics
    from rpp_msgs_py.executor import StreamExecutor

    rows: list[tuple[str, str, float]] = []
    bare = rclpy.create_node("bench_bare", context=context)
    bare.create_subscription(JointState, "/bench/bare_in", lambda m: None, topics.STREAM_QOS)
    # 1 subscription + 5 publishers, with rclpy's default QoS event handlers (two waitables
    # per publisher, rebuilt into every wait set) and without them.
    with_events = rclpy.create_node("bench_events_default", context=context)
    without_events = rclpy.create_node("bench_events_off", context=context)
    with_events.create_subscription(JointState, "/bench/events_default_in", lambda m: None, topics.STREAM_QOS)
    without_events.create_subscription(JointState, "/bench/events_off_in", lambda m: None, topics.STREAM_QOS,
                                       event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
    for i in range(5):
        with_events.create_publisher(JointState, f"/bench/events_default_out_{i}", topics.STREAM_QOS)
        without_events.create_publisher(JointState, f"/bench/events_off_out_{i}", topics.STREAM_QOS,
                                        event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
    source = rclpy.create_node("bench_turn_source", context=context)
    msg = convert.joint_state(JOINT_NAMES, 0.5, position=np.zeros(3), effort=np.zeros(3))
    standard, stream = SingleThreadedExecutor, StreamExecutor
    cases = (("sim", "SimNode on SingleThreadedExecutor", sim_node, topics.EFFORT_COMMAND, standard),
             ("sim", "SimNode on StreamExecutor as rpp_sim main", sim_node, topics.EFFORT_COMMAND, stream),
             ("controller", "ControllerNode on SingleThreadedExecutor", ctrl_node, topics.REFERENCE_COMMAND, standard),
             ("controller", "ControllerNode on StreamExecutor as rpp_controller main", ctrl_node,
              topics.REFERENCE_COMMAND, stream),
             ("either", "bare node with 1 subscription", bare, "/bench/bare_in", standard),
             ("either", "1 sub + 5 pubs, default QoS event handlers", with_events, "/bench/events_default_in", standard),
             ("either", "1 sub + 5 pubs, use_default_callbacks=False", without_events, "/bench/events_off_in",
              standard))
    try:
        for who, label, node, topic, executor_type in cases:
            pub = source.create_publisher(JointState, topic, topics.STREAM_QOS)
            deadline = time.monotonic() + 5.0
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            executor = executor_type(context=context)
            executor.add_node(node)

            def turn() -> None:
                pub.publish(msg)
                executor.spin_once(timeout_sec=1.0)
            publish_only = _cost_us(lambda: pub.publish(msg))
            for _ in range(1100):   # drain what publish_only queued (depth 1000)
                executor.spin_once(timeout_sec=0.0)
            rows.append((who, f"executor turn taking 1 message ({label})", _cost_us(turn, 0.1) - publish_only))
            executor.remove_node(node)
            executor.shutdown(timeout_sec=0)
            source.destroy_publisher(pub)
    finally:
        for node in (source, bare, with_events, without_events):
            node.destroy_node()
    return rows


# --- main ---------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000,
                        help="lockstep steps of (b), plain-loop steps of (c) and ping-pong round trips of (a)")
    parser.add_argument("--no-profile", action="store_true", help="skip the profile hint even below the goal")
    parser.add_argument("--profile", action="store_true", help="print the profile hint even above the goal")
    parser.add_argument("--no-load", action="store_true", help="leave out the runs of (b) under load")
    parser.add_argument("--share-pairs", type=int, default=3, metavar="N",
                        help="pairs of (b) with and without the recorder run after the others, for the recorder's "
                             f"share (the median over these and the first {REPEATS} pairs)")
    parser.add_argument("--role", choices=("echo", "ping"), help=argparse.SUPPRESS)
    parser.add_argument("--style", choices=STYLES, default="executor", help=argparse.SUPPRESS)
    parser.add_argument("--shape", choices=SHAPES, default="bare", help=argparse.SUPPRESS)
    parser.add_argument("--min-readers", type=int, default=1, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "echo":
        return role_echo(args.style, args.shape)
    if args.role == "ping":
        return role_ping(args.style, args.shape, args.steps, args.min_readers)
    if args.steps < 100:
        parser.error("--steps must be >= 100")
    if args.share_pairs < 0:
        parser.error("--share-pairs must be >= 0")

    import pinocchio
    import rclpy  # noqa: F401  - fail early if ROS is missing

    started = time.monotonic()
    load = os.getloadavg()[0]
    print(f"bench_graph: {platform.node()}, {os.cpu_count()} CPUs (load average {load:.2f} at start), "
          f"Python {platform.python_version()}, RMW {os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')}, "
          f"pinocchio {pinocchio.__version__}; scenario {SCENARIO}, {args.steps} steps / round trips")
    runs, lockstep_runs, bare_runs, idle_runs = [], [], [], []
    loaded_runs: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in LOADED_VARIANTS}
    for _ in range(REPEATS):   # alternating: all see the same spells of machine noise
        runs.append(ping_pong(args.steps))
        lockstep_runs.append(lockstep_rate(args.steps))
        bare_runs.append(lockstep_rate_without_recorder(args.steps))
        idle_runs.append(lockstep_rate(args.steps, recorder_parameters={"idle_priority": True}))
        if not args.no_load:
            for label, overrides in LOADED_VARIANTS:
                loaded_runs[label].append(lockstep_rate(args.steps, overrides, competitors=COMPETITORS, strict=False))
    share_runs, share_bare = list(lockstep_runs), list(bare_runs)
    for _ in range(args.share_pairs):   # more pairs for the recorder's share, (b) with and without it
        share_runs.append(lockstep_rate(args.steps))
        share_bare.append(lockstep_rate_without_recorder(args.steps))
    a = max(runs)
    print(f"(a) bare rclpy ping-pong, 2 processes, JointState <-> JointState, STREAM_QOS: "
          f"{a:9.0f} round trips/s  ({1e6 / a:7.1f} us each; best of {REPEATS}: "
          f"{', '.join(f'{r:.0f}' for r in runs)})")
    b = max(lockstep_runs, key=lambda r: r["publish_rate"])
    b_runs = ", ".join(f"{r['publish_rate']:.0f}" for r in lockstep_runs)
    print(f"(b) lockstep loop, rpp_sim + rpp_controller + rpp_recorder processes:       "
          f"{b['publish_rate']:9.0f} steps/s        ({1e6 / b['publish_rate']:7.1f} us each; best of "
          f"{REPEATS}, alternating with (a): {b_runs})")
    print(f"    reported: steps / span of the steps + 1 /joint_states publish_time (sim side) in the bag; for that run "
          f"the log_time span gives {b['log_rate']:.0f} steps/s, steps / harness wall_time ({b['wall_time']:.2f} s) "
          f"{b['wall_rate']:.0f} steps/s; dropped commands {b['dropped_commands']:.0f}")
    c, q_plain = plain_loop_rate(args.steps)
    print(f"(c) plain Python loop, Simulation.step + reference.sample + law.compute:    "
          f"{c:9.0f} steps/s        ({1e6 / c:7.1f} us each)")
    print(f"    same computation as (b): max |q_c - q_b| after {args.steps} steps is "
          f"{float(np.max(np.abs(q_plain - b['q_last']))):.1e}")
    ratio = b["publish_rate"] / a
    verdict = "meets" if ratio >= GOAL_RATIO else "BELOW"
    print(f"b/a = {ratio:.3f}   (goal b/a >= {GOAL_RATIO}: {verdict} the goal);  c/b = {c / b['publish_rate']:.1f}")
    without = max(r["sim_rate"] for r in bare_runs)
    print_recorder_share(share_runs, share_bare, idle_runs)
    if not args.no_load:
        print_loaded(lockstep_runs, loaded_runs)

    if args.profile or (ratio < GOAL_RATIO and not args.no_profile):
        print_profile_hint(args.steps, a, b["publish_rate"], without)
    print(f"total bench time {time.monotonic() - started:.1f} s (load average now {os.getloadavg()[0]:.2f}: "
          f"other work on the machine lowers every rate)")
    return 0


def _best(runs: list[dict[str, Any]], key: str = "sim_rate") -> float:
    return max(r[key] for r in runs)


def _median(runs: list[dict[str, Any]], key: str = "sim_rate") -> float:
    return float(np.median([r[key] for r in runs]))


def _listing(runs: list[dict[str, Any]], key: str = "sim_rate") -> str:
    return ", ".join(f"{r[key]:.0f}" for r in runs)


def print_recorder_share(with_recorder: list[dict[str, Any]], without: list[dict[str, float]],
                         idle_priority: list[dict[str, Any]]) -> None:
    """(b) with and without the recorder, by the simulator's own rate, and the recorder's share;
    next to it the recorder with ``idle_priority`` true (its middleware threads under SCHED_IDLE).
    The verdict takes the median of the shares of runs made one after the other (a pair), since
    this machine's speed drifts between rounds; best of each and the medians are printed too."""
    rec, bare, idle = _best(with_recorder), _best(without), _best(idle_priority)
    pairs = sorted(1.0 - r["sim_rate"] / b["sim_rate"] for r, b in zip(with_recorder, without))
    share = float(np.median(pairs))
    verdict = "meets" if share <= GOAL_RECORDER_SHARE else "ABOVE"
    print(f"(b) by the simulator's own real_time_factor: with recorder {rec:.0f} steps/s ({_listing(with_recorder)}), "
          f"rpp_sim + rpp_controller only {bare:.0f} steps/s ({_listing(without)}); best of {len(without)} each")
    print(f"    recorder share 1 - with/without = {share * 100:.1f} %, the median of {len(pairs)} pairs run one after "
          f"the other ({', '.join(f'{p * 100:.1f}' for p in pairs)} %; goal <= {GOAL_RECORDER_SHARE * 100:.0f} %: "
          f"{verdict} the goal); best of each {(1.0 - rec / bare) * 100:.1f} %, by the medians "
          f"{(1.0 - _median(with_recorder) / _median(without)) * 100:.1f} %")
    per_step = [r["cpu_us_per_step"] for r in with_recorder if r.get("cpu_us_per_step")]
    if per_step:
        names = [n for n in ("rpp_sim", "rpp_controller", "rpp_recorder", "harness") if all(n in c for c in per_step)]
        print("    CPU per step while stepping (median of the runs with the recorder; the loop's two "
              "processes poll, so theirs is about their wall time): "
              + ", ".join(f"{n} {np.median([c[n] for c in per_step]):.1f} us" for n in names))
    print(f"    with the recorder's idle_priority true: {idle:.0f} steps/s ({_listing(idle_priority)}), "
          f"share {(1.0 - idle / bare) * 100:.1f} %, by the medians "
          f"{(1.0 - _median(idle_priority) / _median(without)) * 100:.1f} %")


def print_loaded(unloaded: list[dict[str, Any]], loaded: dict[str, list[dict[str, Any]]]) -> None:
    """(b) under load next to (b), and loaded / unloaded against GOAL_LOADED_RATIO (the
    default busy_wait is the one the goal is about)."""
    base = _best(unloaded, "publish_rate")
    print(f"(b) with {COMPETITORS} competing CPU-bound process(es) on {os.cpu_count()} CPUs (publish_time spans, "
          f"best of {REPEATS}; unloaded {base:.0f} steps/s):")
    for label, runs in loaded.items():
        rate = _best(runs, "publish_rate")
        ratio = rate / base
        verdict = "meets" if ratio >= GOAL_LOADED_RATIO else "BELOW"
        lost = [r["lost"] for r in runs if r["lost"]]
        print(f"    loaded, {label:18s} {rate:7.0f} steps/s ({_listing(runs, 'publish_rate')}): loaded/unloaded = "
              f"{ratio:.2f}  (goal >= {GOAL_LOADED_RATIO}: {verdict} the goal)"
              + (f"; the starved recorder LOST /joint_states messages in {len(lost)} run(s): "
                 f"{', '.join(map(str, lost))} of {runs[0]['steps'] + 1}" if lost else ""))


def print_profile_hint(steps: int, a: float, b: float, without_recorder: float | None = None) -> None:
    """Per-step costs in the simulator and controller processes, and variants of (a) and
    (b) that isolate the recorder, the message count and the executor style
    (``without_recorder``: (b) without the recorder as measured already, else measured here)."""
    print("\nprofile hint: where a lockstep step's time goes (us per step, timed in-process, best of 5)")
    rows = profile_costs()
    width = max(len(what) for _, what, _ in rows)
    for process in ("sim", "controller", "either"):
        for who, what, us in rows:
            if who == process:
                print(f"  {who:10s} {what:{width}s} {us:8.1f}")
    cost = {what: us for _, what, us in rows}

    def find(prefix: str) -> float:
        return next((us for what, us in cost.items() if what.startswith(prefix)), float("nan"))

    sim_turn = find("executor turn taking 1 message (SimNode on StreamExecutor")
    ctrl_turn = find("executor turn taking 1 message (ControllerNode on StreamExecutor")
    on_path = (find("Simulation.step") + find("SimNode._publish_state") + find("decode the command")
               + find("ControllerNode._on_state") + sim_turn + ctrl_turn)
    print(f"  per step at (b): {1e6 / b:.0f} us; one bare round trip (a): {1e6 / a:.0f} us")
    print(f"  critical path estimate {on_path:.0f} us = sim: turn for the command + step + publish its messages; "
          f"controller: turn for the state + control callback (in-process costs, no readers)")
    print(f"  the rest, {1e6 / b - on_path:.0f} us: DDS delivery (2 hops a step, each publish of a hot message "
          f"pushed to its peer and to the recorder) and CPU contention of 3 processes on {os.cpu_count()} CPUs")
    n = max(1000, steps // 2)
    print(f"  variants (best of {VARIANT_RUNS}; (b) variant {steps} steps, (a) variants {n} round trips):")
    try:
        no_busy_wait = {"rpp_sim": {"busy_wait": 0.0}, "rpp_controller": {"busy_wait": 0.0}}
        rate = max(lockstep_rate(steps, no_busy_wait)["publish_rate"] for _ in range(VARIANT_RUNS))
        print(f"  variant of (b): {'busy_wait = 0 (the nodes sleep at once)':61s} {rate:7.0f} steps/s       "
              f"({1e6 / rate:6.1f} us, {rate / a:.2f} x a)")
    except RuntimeError as exc:
        print(f"  variant of (b) with busy_wait = 0: failed ({exc})")
    try:
        rate = without_recorder or max(lockstep_rate_without_recorder(steps)["sim_rate"] for _ in range(VARIANT_RUNS))
        print(f"  variant of (b): {'rpp_sim + rpp_controller only, no recorder':61s} {rate:7.0f} steps/s       "
              f"({1e6 / rate:6.1f} us, {rate / a:.2f} x a)")
    except RuntimeError as exc:
        print(f"  variant of (b) without recorder: failed ({exc})")
    for style, shape, recorder, label in (
            ("stream", "bare", False, "both sides on StreamExecutor (as rpp_sim, rpp_controller)"),
            ("executor", "bare", True, "rpp_recorder recording both topics"),
            ("executor", "lockstep", False, "the loop's 7 messages a step (4 out, 3 back)"),
            ("executor", "lockstep", True, "the loop's 7 messages + rpp_recorder recording them")):
        try:
            rate = max(ping_pong(n, style, shape, recorder) for _ in range(VARIANT_RUNS))
            print(f"  variant of (a): {label:61s} {rate:7.0f} round trips/s ({1e6 / rate:6.1f} us, {rate / a:.2f} x a)")
        except RuntimeError as exc:
            print(f"  variant of (a): {label}: failed ({exc})")


if __name__ == "__main__":
    raise SystemExit(main())
