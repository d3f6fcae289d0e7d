"""``rpp replay``: playback onto a live graph, and the controller regression (``--check``).

Playback: a 0.3 s exp1 run is played by ``rpp_replay`` (``python -m rpp_msgs_py.player_node``,
its ``main``) as a process, and what it publishes is recorded by the project's recorder
(:class:`~rpp_msgs_py.recorder_node.RecorderNode`, in this process, its own context) and
compared message for message with the original bag: same count and order per topic, the CDR
bytes as recorded (Fast DDS pads a payload published as raw bytes with up to 3 zero bytes to a
multiple of 4: equal up to that padding, and exactly equal when the recorded length is already
aligned), equal decoded values, the recorded QoS offered again, the order across topics (see
:func:`assert_merged_order`), and the timing of the inter-message log-time gaps within the
tolerances below at ``--rate 1`` and scaled at ``--rate 2``. Then ``--topics``,
``--start-paused`` with the ``~/resume``, ``~/play_next`` and ``~/is_paused`` services and the
live ``rate`` parameter, ``--start-offset`` with ``--exclude-topics`` and ``~/pause`` midway,
``--clock`` with ``--remap``, ``--loop`` with ``~/stop``, and the ``rpp replay`` command itself
with ROS arguments after its options (``--ros-args -p rate:=5.0``).

Regression: recorded runs are recomputed by a fresh controller configured from the bag
(:func:`rpp_control.regression.check_bag`) bit for bit: exp1, exp1 with a live gain change and
a law switch, the adaptive link (exp12a), compliance and impedance against the wall (exp13,
exp15a: the impedance law reads h_e) and the admittance outer loop (exp16a: synchronised
Cartesian references); a changed gain shows per joint where it acts, another law
(``--set rpp_controller.controller=inverse_dynamics``) is "different" on every joint.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pytest
import rclpy
import yaml
from mcap.reader import make_reader
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from rpp_control.harness import Harness
from rpp_control.regression import RegressionReport, assert_controller_unchanged, check_bag, check_main
from rpp_control.scenario import Scenario
from rpp_msgs_py.interfaces import message_class
from rpp_msgs_py.bag_reader import read_bag
from rpp_msgs_py.dds import DomainLease, localhost_env
from rpp_msgs_py.player_node import main as replay_main
from rpp_msgs_py.recorder_node import RecorderNode, drain

REPO = Path(__file__).resolve().parents[1]
PLAYER = "/rpp_player"
#: How the player is started: ``rpp_replay`` (the player module's main), or the ``rpp`` command's
#: ``replay`` (its console script next to this interpreter, else its module).
PLAYER_MODULE = (sys.executable, "-m", "rpp_msgs_py.player_node")
_RPP_SCRIPT = Path(sys.executable).with_name("rpp")
RPP_REPLAY = ((str(_RPP_SCRIPT),) if _RPP_SCRIPT.is_file() else (sys.executable, "-m", "rpp_control.cli")) + ("replay",)
RUN_S = 0.3
#: Timing tolerance of a replay, on /joint_states (see :func:`assert_timing`): the
#: inter-message log-time gaps against the original's divided by the rate (median and 95th
#: percentile of |error|), the rate itself (Theil-Sen slope of replayed against original log
#: times, relative error; on a replay shorter than 0.3 s the drift it makes, at most 3 ms), and a
#: gross bound on each message against the scaled schedule (95th percentile). Measured on this
#: 2-CPU machine over 8 replays: gap median 0.05-0.36 ms, p95 0.2-2.2 ms, rate within 0.7 % (in
#: later suites twice 1.1-1.2 %); schedule p95 0.6-5 ms, once 12 ms: a lockstep run's bag
#: has bursts of messages denser (> 2 kHz) than the player publishes them, so it falls behind by
#: a few ms and catches up, more when another process takes the CPU.
GAP_MEDIAN_S = 0.5e-3
GAP_P95_S = 3.0e-3
SCHEDULE_P95_S = 25e-3
RATE_ERROR = 0.01
RATE_DRIFT_S = 3e-3
TIMEOUT_S = 30.0


@dataclass(frozen=True)
class Msg:
    log_time: int
    publish_time: int
    data: bytes


def load(path: Path) -> tuple[dict[str, list[Msg]], dict[str, list[dict]], dict[str, str]]:
    """Messages per topic in log-time order, offered QoS and type per channel."""
    messages: dict[str, list[Msg]] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        qos = {c.topic: yaml.safe_load(c.metadata["offered_qos_profiles"]) for c in summary.channels.values()}
        types = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for _, channel, message in reader.iter_messages(log_time_order=True):
            messages.setdefault(channel.topic, []).append(Msg(message.log_time, message.publish_time, message.data))
    return messages, qos, types


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 0.3 s run of exp1: every topic of the graph, latched ones included."""
    with Harness(workdir=tmp_path_factory.mktemp("original")) as harness:
        return harness.run(Scenario.load("exp1_joint_pd_step"), duration=RUN_S).bag


class Session:
    """A leased domain; the player as a process; in this process (a context of its own) the
    recorder and a client node for the player's services and parameters."""

    def __init__(self, domain: int, bag: Path, tmp_path: Path, player_args: Sequence[str],
                 record_topics: Sequence[str] = (), command: Sequence[str] = PLAYER_MODULE) -> None:
        env = localhost_env(domain)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
        self.log = tmp_path / "player.log"
        with open(self.log, "wb") as log:
            self.player = subprocess.Popen([*command, str(bag), *player_args],
                                           env=env, stdout=log, stderr=subprocess.STDOUT)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.output = tmp_path / "replayed.mcap"
        overrides = [Parameter("output", value=str(self.output)), Parameter("discovery_period", value=0.05),
                     Parameter("record_parameters", value=False)]
        if record_topics:
            overrides.append(Parameter("topics", value=list(record_topics)))
        self.recorder = RecorderNode(context=self.context, enable_rosout=False, parameter_overrides=overrides)
        self.node = rclpy.create_node("rpp_test_replay_client", context=self.context, enable_rosout=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.recorder)
        self.executor.add_node(self.node)
        self._clients: dict[str, Any] = {}

    def spin_until(self, predicate: Callable[[], bool], timeout: float = TIMEOUT_S, what: str = "") -> None:
        """Poll as ``rpp_recorder`` does (take what is queued, one executor turn, sleep), so
        that this process leaves the CPU to the player being timed."""
        deadline = time.monotonic() + timeout
        while not predicate():
            self.recorder.take_all()
            self.executor.spin_once(timeout_sec=0.0)
            time.sleep(0.005)
            assert time.monotonic() < deadline, f"timed out waiting for {what}\n{self.log.read_text()[-3000:]}"

    def spin_for(self, seconds: float) -> None:
        """Record what comes for ``seconds`` of wall time."""
        deadline = time.monotonic() + seconds
        self.spin_until(lambda: time.monotonic() >= deadline)

    def counts(self, topics: Sequence[str]) -> dict[str, int]:
        """Messages recorded so far on ``topics``."""
        counts = self.recorder.message_counts()
        return {t: counts.get(t, 0) for t in topics}

    def wait_subscribed(self, topics: Sequence[str]) -> None:
        """Until the recorder reads every topic from the player (its side of the match)."""
        subs = self.recorder._subscriptions_by_topic

        def ready() -> bool:
            assert self.player.poll() is None, f"player exited early:\n{self.log.read_text()}"
            return all(t in subs and subs[t].get_publisher_count() > 0 for t in topics)

        self.spin_until(ready, what=f"the recorder to subscribe to {list(topics)}")

    def call(self, srv_type: Any, name: str, request: Any) -> Any:
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(srv_type, name)
        self.spin_until(client.service_is_ready, what=f"service {name}")
        future = client.call_async(request)
        self.spin_until(future.done, what=f"the answer of {name}")
        return future.result()

    def trigger(self, service: str) -> Trigger.Response:
        return self.call(Trigger, f"{PLAYER}/{service}", Trigger.Request())

    def finish(self) -> dict[str, list[Msg]]:
        """Wait for the player to end, record what is still queued, close the bag."""
        self.spin_until(lambda: self.player.poll() is not None, what="the player to end")
        assert self.player.returncode == 0, self.log.read_text()
        drain(self.executor, self.recorder)
        self.recorder.close()
        return load(self.output)[0]

    def close(self) -> None:
        if self.player.poll() is None:
            self.player.kill()
            self.player.wait()
        self.recorder.close()
        self.executor.shutdown()
        self.recorder.destroy_node()
        self.node.destroy_node()
        self.context.try_shutdown()


@contextmanager
def session(bag: Path, tmp_path: Path, *player_args: str, record_topics: Sequence[str] = (),
            command: Sequence[str] = PLAYER_MODULE) -> Iterator[Session]:
    with DomainLease() as domain:
        s = Session(domain, bag, tmp_path, player_args, record_topics, command)
        try:
            yield s
        finally:
            s.close()


def padded(data: bytes) -> bytes:
    """What a subscriber receives for raw-published bytes: zero-padded to a multiple of 4."""
    return data + b"\0" * (-len(data) % 4)


def assert_same_messages(original: list[Msg], replayed: list[Msg], type_name: str, topic: str) -> None:
    """Count, order, CDR bytes (up to alignment padding) and decoded values."""
    assert len(replayed) == len(original), f"{topic}: {len(replayed)} replayed of {len(original)}"
    cls = message_class(type_name)
    for k, (a, b) in enumerate(zip(original, replayed)):
        assert b.data == padded(a.data), f"{topic}[{k}]: CDR bytes differ"
        if len(a.data) % 4 == 0:
            assert b.data == a.data
        assert deserialize_message(b.data, cls) == deserialize_message(a.data, cls), f"{topic}[{k}]"


def gap_errors(original: list[Msg], replayed: list[Msg], rate: float) -> np.ndarray:
    """Replayed inter-message log-time gaps minus the original ones divided by the rate (s)."""
    return (np.diff([m.log_time for m in replayed]) - np.diff([m.log_time for m in original]) / rate) * 1e-9


def assert_timing(original: list[Msg], replayed: list[Msg], rate: float) -> dict[str, float]:
    """Gaps: median and 95th percentile of |replayed gap - original gap / rate|. Schedule:
    each message's log time against the original's scaled by the rate, less the median
    offset (the replay's start): 95th percentile of its magnitude; span: the error on the
    first-to-last interval (s). Rate: the playback rate fitted to the log times."""
    errors = np.abs(gap_errors(original, replayed, rate))
    offsets = np.array([b.log_time - a.log_time / rate for a, b in zip(original, replayed)]) * 1e-9
    schedule = np.abs(offsets - np.median(offsets))
    span = ((replayed[-1].log_time - replayed[0].log_time)
            - (original[-1].log_time - original[0].log_time) / rate) * 1e-9
    t_original = np.array([m.log_time - original[0].log_time for m in original]) * 1e-9
    t_replayed = np.array([m.log_time - replayed[0].log_time for m in replayed]) * 1e-9
    i, j = np.triu_indices(len(t_original), k=len(t_original) // 4)   # pairs far apart: Theil-Sen slope
    slope = float(np.median((t_replayed[j] - t_replayed[i]) / (t_original[j] - t_original[i])))
    stats = {"gap_median": float(np.median(errors)), "gap_p95": float(np.percentile(errors, 95)),
             "gap_max": float(errors.max()), "schedule_p95": float(np.percentile(schedule, 95)),
             "schedule_max": float(schedule.max()), "span": float(span), "rate": 1.0 / slope,
             "duration": float(t_replayed[-1])}
    assert stats["gap_median"] <= GAP_MEDIAN_S and stats["gap_p95"] <= GAP_P95_S, stats
    assert stats["schedule_p95"] <= SCHEDULE_P95_S, stats
    # the rate's error, or on a replay this short (a 0.3 s lockstep run is logged over 0.05-0.2 s of
    # wall time) the drift it makes over the whole replay
    assert abs(slope * rate - 1.0) <= max(RATE_ERROR, RATE_DRIFT_S / stats["duration"]), stats
    return stats


def assert_merged_order(original: dict[str, list[Msg]], replayed: dict[str, list[Msg]]) -> int:
    """Across topics: taken in the order the player published them, the replayed messages come
    in the original's log-time order. The player publishes every topic from one thread, so the
    DDS source timestamps of its messages (the replayed bag's publish times) give that order
    exactly; the replayed log times (the recorder's receive times, one reader per topic) do not,
    and no timing tolerance is needed. Ties are allowed on both sides (two messages published
    within the clock's resolution, or logged at the same time in the original: the recorder
    holds log times non-decreasing across topics, so equal ones occur). ``replayed[t][k]`` is
    ``original[t][k]`` (the caller checked counts and bytes). Returns the number of ties."""
    pairs = sorted((b.publish_time, a.log_time) for topic, messages in replayed.items()
                   for a, b in zip(original.get(topic, []), messages))
    assert len(pairs) == sum(len(v) for v in replayed.values())
    backwards = [(k, pairs[k], pairs[k + 1]) for k in range(len(pairs) - 1) if pairs[k + 1][1] < pairs[k][1]]
    assert not backwards, f"{len(backwards)} messages published before one logged earlier: {backwards[:3]}"
    return sum(a[0] == b[0] for a, b in zip(pairs, pairs[1:]))


def events_of(messages: list[Msg], nodes: set[str] | None = None) -> list[Msg]:
    """The /parameter_events messages of ``nodes`` (None: of any node)."""
    return [m for m in messages if nodes is None or deserialize_message(m.data, ParameterEvent).node in nodes]


# --------------------------------------------------------------------------- playback


def test_replay_publishes_every_message_as_recorded_with_its_qos_and_timing(original: Path, tmp_path: Path) -> None:
    recorded, recorded_qos, types = load(original)
    with session(original, tmp_path, "--wait-for-subscribers", "1") as s:
        s.wait_subscribed(list(types))
        replayed = s.finish()
    _, replayed_qos, replayed_types = load(s.output)
    event_nodes = {deserialize_message(m.data, ParameterEvent).node for m in recorded["/parameter_events"]}
    replayed["/parameter_events"] = events_of(replayed.get("/parameter_events", []), event_nodes)
    for topic, type_name in types.items():
        assert replayed_types[topic] == type_name
        assert_same_messages(recorded.get(topic, []), replayed.get(topic, []), type_name, topic)
        # The recorded offer is offered again: transient-local stays transient-local.
        for key in ("reliability", "durability"):
            assert {p[key] for p in replayed_qos[topic]} == {p[key] for p in recorded_qos[topic]}, (topic, key)
    assert {p["durability"] for p in replayed_qos["/robot_description"]} == {"transient_local"}
    ties = assert_merged_order(recorded, {t: replayed.get(t, []) for t in types})
    stats = assert_timing(recorded["/joint_states"], replayed["/joint_states"], rate=1.0)
    print(f"rate 1 /joint_states gap error: {stats}; {ties} ties in publish time across topics")


def test_replay_at_rate_2_with_start_paused_play_next_and_resume(original: Path, tmp_path: Path) -> None:
    """``--start-paused --topics``: nothing plays until asked; ``~/play_next`` plays one
    message; the ``rate`` parameter (rosbag2's ~/set_rate) is set live to 2; ``~/resume``
    plays the rest at rate 2."""
    recorded, _, types = load(original)
    played = ["/joint_states", "/rpp/effort_command", "/rpp/contact_wrench"]
    with session(original, tmp_path, "--start-paused", "--topics", *played, "--wait-for-subscribers", "1",
                 record_topics=list(types)) as s:
        s.wait_subscribed(played)
        assert s.trigger("is_paused").success
        time.sleep(0.3)
        s.spin_until(lambda: True)
        assert sum(s.recorder.message_counts().get(t, 0) for t in played) == 0, "nothing plays while paused"
        for _ in range(3):
            assert s.trigger("play_next").success
        s.spin_until(lambda: sum(s.recorder.message_counts().get(t, 0) for t in played) == 3, what="3 steps")
        time.sleep(0.2)
        s.spin_until(lambda: True)
        stepped = {t: s.recorder.message_counts().get(t, 0) for t in played}
        result = s.call(SetParameters, f"{PLAYER}/set_parameters",
                        SetParameters.Request(parameters=[Parameter("rate", value=2.0).to_parameter_msg()]))
        assert result.results[0].successful
        rate = s.call(GetParameters, f"{PLAYER}/get_parameters", GetParameters.Request(names=["rate"]))
        assert parameter_value_to_python(rate.values[0]) == 2.0
        assert not s.trigger("resume").message == "" and s.trigger("is_paused").success is False
        replayed = s.finish()
    first_three = [t for _, t in sorted((m.log_time, t) for t in played for m in recorded[t])[:3]]
    assert stepped == {t: first_three.count(t) for t in played}, "play_next plays the next messages, one each"
    for topic in played:
        assert_same_messages(recorded[topic], replayed[topic], types[topic], topic)
    # --topics: nothing else was played (the player's own parameter events aside).
    others = {t: v for t, v in replayed.items() if t not in played and v}
    assert set(others) <= {"/parameter_events"}, set(others)
    assert not events_of(others.get("/parameter_events", []), {"/rpp_controller", "/rpp_sim", "/rpp_recorder"})
    # Timing at rate 2, after the three steps.
    k = stepped["/joint_states"]
    stats = assert_timing(recorded["/joint_states"][k:], replayed["/joint_states"][k:], rate=2.0)
    print(f"rate 2 /joint_states gap error: {stats}")


def test_replay_from_a_start_offset_without_excluded_topics_and_paused_midway(original: Path,
                                                                             tmp_path: Path) -> None:
    """``--start-offset S`` counts from the bag's start, its first message: the latched ones and
    the recorder's start-up come about 1 s before the simulation, so S is measured from there,
    here to the middle of the run's /joint_states. Exactly the messages logged at or after start
    + S are played, each topic's as recorded, and none of the ``--exclude-topics``. ``~/pause``
    once playing (at rate 0.02, the 60 ms left last 3 s): ``~/is_paused`` says so and nothing
    plays for 0.5 s; ``~/resume`` plays the rest, and the pause is a gap of its length between
    two replayed states on top of the scaled recorded one."""
    recorded, _, types = load(original)
    start = min(m.log_time for v in recorded.values() for m in v)
    states = recorded["/joint_states"]
    offset_s = round((states[len(states) // 2].log_time - start) * 1e-9, 6)
    first = start + int(round(offset_s * 1e9))
    assert offset_s > 0.5 and states[0].log_time < first < states[-1].log_time, offset_s
    excluded = ["/rpp/ee_pose", "/rpp/controller/error"]
    played = [t for t in types if t not in excluded]
    expected = {t: [m for m in recorded.get(t, []) if m.log_time >= first] for t in played}
    total = sum(len(v) for v in expected.values())
    assert 100 < total < sum(len(v) for v in recorded.values()) and expected["/robot_description"] == []
    rate = 0.02
    with session(original, tmp_path, "--start-offset", str(offset_s), "--exclude-topics", *excluded,
                 "--rate", str(rate), "--wait-for-subscribers", "1", record_topics=list(types)) as s:
        s.wait_subscribed(played)
        s.spin_until(lambda: s.counts(["/joint_states"])["/joint_states"] > 0, what="the first state")
        assert s.trigger("pause").success
        assert s.trigger("is_paused").success
        s.spin_for(0.3)                        # what was in flight arrives
        paused = s.counts(played)
        s.spin_for(0.5)
        assert s.counts(played) == paused, "nothing plays while paused"
        assert sum(paused.values()) < total
        assert s.trigger("resume").success and not s.trigger("is_paused").success
        replayed = s.finish()
    replayed["/parameter_events"] = events_of(replayed.get("/parameter_events", []),
                                              {"/rpp_controller", "/rpp_sim", "/rpp_recorder"})
    for topic in played:
        assert_same_messages(expected[topic], replayed.get(topic, []), types[topic], topic)
    for topic in excluded:
        assert not replayed.get(topic), f"{topic} was excluded"
    pause = max(gap_errors(expected["/joint_states"], replayed["/joint_states"], rate))
    assert pause >= 0.75, f"the pause (>= 0.8 s) shows as a gap: {pause:.3f} s"


def test_replay_clock_and_remap(original: Path, tmp_path: Path) -> None:
    """``--clock 200``: /clock from the bag's time, the recorded /clock not played;
    ``--remap``: /joint_states goes out as /replay/joint_states."""
    recorded, _, types = load(original)
    with session(original, tmp_path, "--clock", "200", "--topics", "/joint_states", "/clock",
                 "--remap", "/joint_states:=/replay/joint_states", "--wait-for-subscribers", "1") as s:
        s.wait_subscribed(["/replay/joint_states"])
        replayed = s.finish()
    assert "/joint_states" not in replayed
    assert_same_messages(recorded["/joint_states"], replayed["/replay/joint_states"], types["/joint_states"],
                         "/replay/joint_states")
    start = min(m.log_time for v in recorded.values() for m in v)
    end = max(m.log_time for v in recorded.values() for m in v)
    clock = [deserialize_message(m.data, Clock).clock for m in replayed["/clock"]]
    stamps = [c.sec * 1_000_000_000 + c.nanosec for c in clock]
    # The bag's time: from its start, past its end only by how late the player woke up.
    assert stamps == sorted(stamps) and start <= stamps[0] and stamps[-1] <= end + 50_000_000, (start, end, stamps)
    assert 0.6 * 200 * (end - start) * 1e-9 <= len(stamps) <= 1.4 * 200 * (end - start) * 1e-9 + 2
    sim_clock = {m.data for m in recorded["/clock"]}
    assert not sim_clock & {m.data[: len(m.data)] for m in replayed["/clock"]}, "the recorded /clock is not played"


def test_replay_loops_until_stopped(original: Path, tmp_path: Path) -> None:
    recorded, _, _ = load(original)
    n = len(recorded["/rpp/sim/status"])
    with session(original, tmp_path, "--loop", "--rate", "5", "--topics", "/rpp/sim/status",
                 "--wait-for-subscribers", "1") as s:
        s.wait_subscribed(["/rpp/sim/status"])
        s.spin_until(lambda: s.recorder.message_counts().get("/rpp/sim/status", 0) >= 3 * n, what="three loops")
        assert s.trigger("stop").success
        replayed = s.finish()
    statuses = replayed["/rpp/sim/status"]
    assert [m.data for m in statuses[: 3 * n]] == [padded(m.data) for m in recorded["/rpp/sim/status"]] * 3


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_looping_replay_stopped_by_a_signal_twice_in_a_row_ends_cleanly(original: Path, tmp_path: Path,
                                                                        signum: int) -> None:
    """``rpp replay --loop`` stopped by Ctrl-C pressed twice (or a supervisor's SIGTERM sent
    twice): the player stops after its first full loop at least, exit code 0, its summary line,
    no traceback; the second signal only repeats the request."""
    recorded, _, _ = load(original)
    n = len(recorded["/rpp/sim/status"])
    with session(original, tmp_path, "--loop", "--rate", "5", "--topics", "/rpp/sim/status",
                 "--wait-for-subscribers", "1") as s:
        s.wait_subscribed(["/rpp/sim/status"])
        s.spin_until(lambda: s.counts(["/rpp/sim/status"])["/rpp/sim/status"] >= n, what="one loop")
        s.player.send_signal(signum)
        s.player.send_signal(signum)
        s.spin_until(lambda: s.player.poll() is not None, timeout=20, what="the player to stop")
    log = s.log.read_text()
    assert s.player.returncode == 0, log
    assert "published /rpp/sim/status: " in log and "Traceback" not in log, log


def test_rpp_replay_command_takes_ros_args_after_its_options(original: Path, tmp_path: Path) -> None:
    """``rpp replay BAG --rate 1 ... --ros-args -p rate:=5.0`` (the ``rpp`` command, as a process):
    the ROS parameter reaches the player and wins over ``--rate`` (the ``rate`` it reports, and a
    span of a fifth of the recorded one, within 0.8-1 x plus 0.15 s for lateness), and every
    message of the topics played is published, as recorded."""
    recorded, _, types = load(original)
    played = ["/rosout", "/rpp/sim/status", "/diagnostics", "/joint_states"]
    with session(original, tmp_path, "--topics", *played, "--rate", "1", "--start-paused",
                 "--wait-for-subscribers", "1", "--ros-args", "-p", "rate:=5.0", command=RPP_REPLAY) as s:
        s.wait_subscribed(played)
        rate = s.call(GetParameters, f"{PLAYER}/get_parameters", GetParameters.Request(names=["rate"]))
        assert parameter_value_to_python(rate.values[0]) == 5.0
        assert s.trigger("resume").success
        replayed = s.finish()
    assert "at rate 5:" in s.log.read_text()
    assert {t: len(replayed.get(t, [])) for t in played} == {t: len(recorded[t]) for t in played}
    for topic in played:
        assert_same_messages(recorded[topic], replayed[topic], types[topic], topic)
    sent = sorted(m.publish_time for t in played for m in replayed[t])
    logged = sorted(m.log_time for t in played for m in recorded[t])
    span, scaled = (sent[-1] - sent[0]) * 1e-9, (logged[-1] - logged[0]) * 1e-9 / 5.0
    assert 0.8 * scaled <= span <= scaled + 0.15, (span, scaled)


def test_replay_of_a_broken_bag_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 100)
    assert replay_main([str(bad)]) == 1
    assert "truncated" in capsys.readouterr().err
    assert replay_main([str(bad), "--set", "rpp_controller.joint_pd.kp=[1]"]) == 2


# --------------------------------------------------------------------------- regression


def run_bag(tmp_path: Path, scenario: str, duration: float = 0.5) -> Path:
    with Harness(workdir=tmp_path) as harness:
        return harness.run(Scenario.load(scenario), duration=duration).bag


def recorded_commands(bag: Path) -> int:
    return len(read_bag(bag, ["/rpp/effort_command"])["/rpp/effort_command"])


def test_exp1_is_reproduced_bit_for_bit_and_a_gain_change_shows_where_it_acts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = run_bag(tmp_path, "exp1_joint_pd_step")
    report = assert_controller_unchanged(bag)
    assert report.compared == recorded_commands(bag) >= 500 and report.unmatched == 0
    assert report.max_difference == {"theta1": 0.0, "d2": 0.0, "d3": 0.0}
    assert check_main([str(bag)]) == 0
    assert "identical" in capsys.readouterr().out
    assert replay_main([str(bag), "--check"]) == 0, "rpp replay BAG --check"
    capsys.readouterr()

    changed = check_bag(bag, ["rpp_controller.joint_pd.kp=[500,380,250]"])
    assert not changed.identical and changed.compared == report.compared
    diff = changed.max_difference
    assert diff["theta1"] > 1.0 and diff["d2"] == 0.0 and diff["d3"] == 0.0, diff
    assert changed.first_difference_t == 0.0
    assert replay_main([str(bag), "--check", "--set", "rpp_controller.joint_pd.kp=[500,380,250]"]) == 1
    out = capsys.readouterr().out
    assert "different" in out and "theta1" in out
    with pytest.raises(AssertionError, match="does not reproduce"):
        assert_controller_unchanged(bag, ["rpp_controller.joint_pd.kp=[500,380,250]"])
    # another law: different from the first command on, on every joint, each in the report
    law = check_bag(bag, ["rpp_controller.controller=inverse_dynamics"])
    assert not law.identical and law.compared == report.compared and law.first_difference_t == 0.0
    assert min(law.max_difference.values()) > 1.0, law.max_difference
    assert replay_main([str(bag), "--check", "--set", "rpp_controller.controller=inverse_dynamics"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == "different (first at t = 0.000 s)"
    per_joint = {line.split()[0]: float(line.split()[1]) for line in lines[3:6]}
    assert per_joint == pytest.approx(law.max_difference, rel=1e-5)
    with pytest.raises(ValueError, match="no parameter"):
        check_bag(bag, ["rpp_controller.joint_pd.nonsense=1"])
    assert check_main([str(bag), "--set", "rpp_sim.dt=0.002"]) == 2


def test_live_gain_change_and_law_switch_are_replayed_at_their_time(tmp_path: Path) -> None:
    """A kp change and a law switch, each made with the simulator paused (where the pause lands:
    an in-process lockstep run goes on at thousands of steps a second while a service answers),
    are replayed where they were made: both are applied, the commands are reproduced, and
    keeping the start-up kp differs from the first command after the kp change on."""
    paused_at = []
    with Harness(workdir=tmp_path) as harness:
        with harness.start(Scenario.load("exp1_joint_pd_step"), duration=3.0) as live:
            for t, change in ((0.15, {"joint_pd.kp": [600.0, 380.0, 250.0]}), (0.3, {"controller": "inverse_dynamics"})):
                live.spin_until_sim_time(t)
                assert live.trigger("/rpp_sim/pause").success
                live.spin_until(lambda: live.status["status"] == "paused")
                paused_at.append(float(live.status["t"]))
                assert live.set_parameters("rpp_controller", **change)[0].successful
                assert live.trigger("/rpp_sim/resume").success
            bag = live.finish().bag
    report = assert_controller_unchanged(bag)
    assert report.changes_applied == 2
    # Keeping the start-up kp through the live change: identical until the change took effect.
    kept = check_bag(bag, ["rpp_controller.joint_pd.kp=[400,380,250]"])
    print(f"paused at {paused_at}, first difference at {kept.first_difference_t}")
    assert not kept.identical and paused_at[0] <= kept.first_difference_t <= paused_at[0] + 0.002
    assert kept.max_difference["d2"] == kept.max_difference["d3"] == 0.0 < kept.max_difference["theta1"]


@pytest.mark.parametrize("scenario", ["exp12a_adaptive_link_cubic", "exp13_compliance_soft_wall",
                                      "exp15a_impedance_soft_wall", "exp16a_admittance_soft_wall"])
def test_adaptive_interaction_and_outer_loop_runs_are_reproduced_bit_for_bit(tmp_path: Path, scenario: str) -> None:
    bag = run_bag(tmp_path, scenario)
    report: RegressionReport = assert_controller_unchanged(bag)
    assert report.compared == recorded_commands(bag) >= 500
    if scenario in ("exp13_compliance_soft_wall", "exp15a_impedance_soft_wall"):
        forces = [abs(m.wrench.force.x) for _, m in read_bag(bag, ["/rpp/contact_wrench"])["/rpp/contact_wrench"]]
        assert max(forces) > 0.01, "the run touches the wall: h_e is not zero"
    if scenario == "exp16a_admittance_soft_wall":
        assert read_bag(bag, ["/rpp/cartesian_reference_command"])["/rpp/cartesian_reference_command"]
