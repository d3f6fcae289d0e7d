"""Bags that know what ran, and ``rpp bag info`` / ``rpp bag recover``.

- A harness run's bag carries the scenario (``rpp.scenario``) and every node's start-up
  parameters (``rpp.parameters./<node>``) as MCAP Metadata records, read back with the plain
  ``mcap`` reader and with :func:`rpp_msgs_py.bag_reader.read_run_metadata`; the bag still passes
  :func:`test_bag.check_bag` (items 1-25, the metadata index item by item).
- Recovery keeps the metadata records; an empty bag keeps them too.
- ``rpp bag info`` (:func:`rpp_msgs_py.bag_info.main`) prints what ``ros2 bag info`` prints,
  with counts checked against an independent count of the bag's messages, plus QoS, the
  scenario and the controller (with its live switches), and the admittance outer loop with its
  live changes (exp16a); a truncated copy gives one error line and exit code 1, and ``rpp bag
  recover`` (:func:`~rpp_msgs_py.bag_info.recover_main`) repairs it.
- Damage in place: 5 kB zeroed in the middle of a chunk, or 64 bytes of the summary section,
  make ``rpp bag info``, ``rpp replay --check``, ``rpp plot`` and ``rpp replay`` (playing) end
  with one error line naming the file and the ``rpp bag recover`` command; recovery keeps every
  message but the damaged chunk's (and a damaged chunk in the middle of many is skipped, the
  chunks after it kept).
"""

from __future__ import annotations

import io
import json
import shutil
import struct
import sys
from pathlib import Path
from typing import Callable, Iterator

import pytest
import yaml
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from rcl_interfaces.msg import ParameterEvent
from rclpy.serialization import deserialize_message, serialize_message

from rpp_control.harness import Harness
from rpp_control.plots import plot_main
from rpp_control.regression import check_main
from rpp_control.scenario import Scenario
from rpp_msgs_py.bag import BagWriter, recover
from rpp_msgs_py.bag_reader import read_run_metadata
from rpp_msgs_py.bag_info import format_file_size
from rpp_msgs_py.bag_info import main as info_main
from rpp_msgs_py.bag_info import recover_main
from rpp_msgs_py.dds import DomainLease
from rpp_msgs_py.player_node import main as replay_main

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bag import PROFILE, T0_NS, TopicSpec, check_bag, joint_state  # noqa: E402

RUN_S = 0.3
LATCHED = {"/robot_description", "/rpp/contact_wrench", "/rpp/sim/status", "/rosout"}
TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/rpp/effort_command": "sensor_msgs/msg/JointState",
    "/rpp/contact_wrench": "geometry_msgs/msg/WrenchStamped",
    "/rpp/ee_pose": "geometry_msgs/msg/PoseStamped",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/robot_description": "std_msgs/msg/String",
    "/rpp/controller/reference": "sensor_msgs/msg/JointState",
    "/rpp/controller/error": "sensor_msgs/msg/JointState",
    "/rpp/controller/state": "sensor_msgs/msg/JointState",
    "/rpp/sim/status": "std_msgs/msg/String",
    "/parameter_events": "rcl_interfaces/msg/ParameterEvent",
    "/rosout": "rcl_interfaces/msg/Log",
}


def expected_topics(path: Path) -> dict[str, TopicSpec]:
    """check_bag's expectation: the topics above with their type and QoS, all present; a
    topic the stack may have gained since is checked for format only."""
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    found = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert set(TYPES) <= set(found), sorted(set(TYPES) - set(found))
    return {topic: TopicSpec(TYPES[topic], "reliable", "transient_local" if topic in LATCHED else "volatile")
            if topic in TYPES else TopicSpec(type_name) for topic, type_name in found.items()}


@pytest.fixture(scope="module")
def exp1_bag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A 0.3 s run of exp1 (what ``rpp_harness.run(Scenario.load("exp1_joint_pd_step"),
    duration=0.3)`` gives), shared by the tests of this module; in chunks of 64 KiB, so that a
    damaged chunk leaves others to recover."""
    with Harness(workdir=tmp_path_factory.mktemp("exp1")) as harness:
        yield harness.run(Scenario.load("exp1_joint_pd_step"), duration=RUN_S,
                          recorder_parameters={"chunk_size": 65536}).bag


def independent_counts(path: Path) -> tuple[dict[str, int], int, int]:
    """Messages per topic, min and max log time, by iterating every message."""
    counts: dict[str, int] = {}
    times = []
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            times.append(message.log_time)
    return counts, min(times), max(times)


# --------------------------------------------------------------------------- metadata


def test_run_bag_carries_the_scenario_and_every_nodes_parameters(exp1_bag: Path) -> None:
    with open(exp1_bag, "rb") as stream:
        reader = make_reader(stream)
        records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        indexed = [index.name for index in reader.get_summary().metadata_indexes]
    assert sorted(indexed) == sorted(records), "a MetadataIndex per record"
    for name in ("rosbag2", "rpp.scenario", "rpp.parameters./rpp_controller", "rpp.parameters./rpp_sim",
                 "rpp.parameters./rpp_recorder"):
        assert name in records, f"{name} missing from {sorted(records)}"

    # The plain reader: JSON values per parameter, YAML/JSON text for the scenario.
    controller = {k: json.loads(v) for k, v in records["rpp.parameters./rpp_controller"].items() if k[0] != "~"}
    assert controller["controller"] == "joint_pd"
    assert controller["joint_pd.kp"] == [400.0, 380.0, 250.0]
    assert controller["joint_pd.kd"] == [30.0, 40.0, 15.0]
    assert controller["reference.q_final"] == [0.3, -0.1, 0.1]
    assert controller["state_publish_rate"] == 100.0, "defaults are recorded too"
    sim = {k: json.loads(v) for k, v in records["rpp.parameters./rpp_sim"].items() if k[0] != "~"}
    assert sim["dt"] == 0.001 and sim["duration"] == RUN_S and sim["q0"] == [0.0, 0.0, 0.0]
    scenario = yaml.safe_load(records["rpp.scenario"]["scenario"])
    assert scenario["name"] == "exp1_joint_pd_step" and scenario["duration"] == RUN_S
    assert scenario["rpp_controller"]["ros__parameters"]["joint_pd.kp"] == [400.0, 380.0, 250.0]
    assert Scenario.from_mapping(scenario).parameters == Scenario.load("exp1_joint_pd_step").parameters

    run = read_run_metadata(exp1_bag)
    assert run["scenario"] == scenario
    assert run["parameters"]["/rpp_controller"] == controller
    assert run["parameters"]["/rpp_sim"]["dt"] == 0.001
    times = run["parameter_times"]["/rpp_controller"]
    assert 0 < times["requested_ns"] <= times["received_ns"]
    assert run["parameters"]["/rpp_recorder"]["output"] == str(exp1_bag)
    assert run["parameters"]["/rpp_recorder"]["idle_priority"] is False, "the default"

    check_bag(exp1_bag, expected_topics(exp1_bag))   # items 1-25 still hold, metadata index item by item


def test_harness_passes_recorder_parameters_and_keeps_its_own(tmp_path: Path) -> None:
    """``recorder_parameters`` reach rpp_recorder (its parameters record shows them); the ones
    the harness sets itself are refused before anything starts."""
    with Harness(workdir=tmp_path) as harness:
        with pytest.raises(ValueError, match=r"\['output', 'topics'\] are set by the harness"):
            harness.start(Scenario.load("exp1_joint_pd_step"), recorder_parameters={"topics": [], "output": "x"})
        assert not list(tmp_path.glob("*.mcap")), "nothing written"
        result = harness.run(Scenario.load("exp1_joint_pd_step"), duration=0.05,
                             recorder_parameters={"idle_priority": True, "chunk_size": 65536})
    recorder = read_run_metadata(result.bag)["parameters"]["/rpp_recorder"]
    assert recorder["idle_priority"] is True and recorder["chunk_size"] == 65536
    assert result.steps == 50


def _write_with_metadata(path: Path, n: int) -> None:
    with BagWriter(path, chunk_size=4 * 1024) as bag:
        bag.add_metadata("rpp.scenario", {"scenario": json.dumps({"name": "unit", "duration": 1.0})})
        bag.add_topic("/joint_states", "sensor_msgs/msg/JointState", offered_qos=[PROFILE])
        bag.add_metadata("rpp.parameters./rpp_controller", {"joint_pd.kp": "[400.0, 380.0, 250.0]"})
        for i in range(n):
            t = T0_NS + (i + 1) * 1_000_000
            bag.write("/joint_states", serialize_message(joint_state(i)), log_time_ns=t, publish_time_ns=t - 1)


def test_metadata_survives_recovery_and_empty_bags(tmp_path: Path) -> None:
    spec = {"/joint_states": TopicSpec("sensor_msgs/msg/JointState", "reliable", "volatile")}
    complete = tmp_path / "complete.mcap"
    _write_with_metadata(complete, 500)
    expected = {"scenario": {"name": "unit", "duration": 1.0},
                "parameters": {"/rpp_controller": {"joint_pd.kp": [400.0, 380.0, 250.0]}},
                "parameter_times": {"/rpp_controller": {}}}
    assert read_run_metadata(complete) == expected
    check_bag(complete, spec)
    blob = complete.read_bytes()
    cut, repaired = tmp_path / "cut.mcap", tmp_path / "repaired.mcap"
    cut.write_bytes(blob[: len(blob) * 2 // 3])
    counts = recover(cut, repaired)
    assert 0 < counts["/joint_states"] < 500
    assert read_run_metadata(repaired) == expected
    check_bag(repaired, spec)
    empty = tmp_path / "empty.mcap"
    _write_with_metadata(empty, 0)
    assert read_run_metadata(empty) == expected
    check_bag(empty, spec)
    with pytest.raises(ValueError):
        BagWriter(tmp_path / "x.mcap").add_metadata("rosbag2", {})


# --------------------------------------------------------------------------- rpp bag info


def test_info_prints_what_ros2_bag_info_prints_plus_qos_scenario_and_controller(
    exp1_bag: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert info_main([str(exp1_bag)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    counts, start, end = independent_counts(exp1_bag)
    assert counts["/joint_states"] >= RUN_S * 1000 - 1, counts
    assert counts["/joint_states"] == counts["/rpp/effort_command"] == counts["/rpp/contact_wrench"]

    def field(label: str) -> str:
        (line,) = [line for line in lines if line.startswith(label)]
        return line[19:]

    assert field("Files:") == exp1_bag.name
    assert field("Storage id:") == "mcap" and field("ROS Distro:") == "jazzy"
    assert field("Messages:") == str(sum(counts.values()))
    sec, nsec = divmod(end - start, 1_000_000_000)
    assert field("Duration:") == f"{sec}.{nsec:09d}s"
    assert field("Start:").endswith(f"({start // 1_000_000_000}.{start % 1_000_000_000:09d})")
    assert field("End:").endswith(f"({end // 1_000_000_000}.{end % 1_000_000_000:09d})")
    topic_lines = [line[19:] for line in lines[lines.index(next(l for l in lines if l.startswith("Topic information:"))):]
                   if line[19:].startswith("Topic: ") and "Serialization Format" in line]
    assert [line.split(" | ")[0][7:] for line in topic_lines] == sorted(expected_topics(exp1_bag)), \
        "one line per topic, by name"
    for topic, type_name in TYPES.items():
        assert f"Topic: {topic} | Type: {type_name} | Count: {counts.get(topic, 0)} | Serialization Format: cdr" \
            in topic_lines
    qos = {line[19:].split(" | ")[0][7:]: line for line in lines if "Reliability:" in line}
    assert set(qos) == set(expected_topics(exp1_bag))
    for topic in TYPES:
        durability = "transient_local" if topic in LATCHED else "volatile"
        assert f"Reliability: reliable | Durability: {durability}" in qos[topic]
    assert "Lifespan: 10 s" in qos["/rosout"]
    assert field("Scenario:").startswith(f"exp1_joint_pd_step ({RUN_S:g} s): Joint-space PD")
    controller = field("Controller:")
    assert controller.startswith("joint_pd at start-up") and "kp [400.0, 380.0, 250.0]" in controller
    assert "/rpp_controller (" in out and "/rpp_sim (" in out

    assert info_main([str(exp1_bag), "--verbose", "--sort", "count"]) == 0
    verbose = capsys.readouterr().out
    sizes: dict[str, int] = {}          # each topic's bytes, by the mcap library's own reader
    with open(exp1_bag, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            sizes[channel.topic] = sizes.get(channel.topic, 0) + len(message.data)
    assert sizes["/joint_states"] > 10_000
    for topic, size in sizes.items():
        (line,) = [line for line in verbose.splitlines() if f"Topic: {topic} | Type:" in line]
        assert f"| Size Contribution: {format_file_size(size)} |" in line, (line, size)
    first = [line for line in verbose.splitlines() if line.startswith("Topic information:")][0]
    fewest = min(expected_topics(exp1_bag), key=lambda t: (counts.get(t, 0), t))   # ascending, as rosbag2 does
    assert first[19:].startswith(f"Topic: {fewest} |")


def test_info_shows_controller_switches_from_parameter_events(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    with Harness(workdir=tmp_path) as harness:
        # long enough that both changes land while the loop still runs, however loaded the machine
        with harness.start(Scenario.load("exp1_joint_pd_step"), duration=3.0) as live:
            live.spin_until_sim_time(0.1)
            assert live.set_parameters("rpp_controller", **{"joint_pd.kp": [600.0, 380.0, 250.0]})[0].successful
            live.spin_until_sim_time(0.2)
            assert live.set_parameters("rpp_controller", controller="inverse_dynamics")[0].successful
            bag = live.finish().bag
    assert info_main([str(bag)]) == 0
    lines = capsys.readouterr().out.splitlines()
    start = lines.index(next(line for line in lines if line.startswith("Controller:")))
    controller = [line[19:] for line in lines[start:start + 3]]
    assert controller[0].startswith("joint_pd at start-up")
    assert "joint_pd.kp = [600.0, 380.0, 250.0] (from sim t = " in controller[1]
    assert "switched to inverse_dynamics (from sim t = " in controller[2]
    t_gain = float(controller[1].split("sim t = ")[1].split(" s")[0])
    t_switch = float(controller[2].split("sim t = ")[1].split(" s")[0])
    assert 0.1 <= t_gain < t_switch <= 3.0


def test_info_shows_the_admittance_outer_loop_and_its_live_changes(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """exp16a: the outer loop's start-up gains, rate and reference under ``Controller:``, and a
    live K_Pt change with the sim time of the first compliant frame sent after it, which is
    found here independently, from the bag's /parameter_events and frames."""
    with Harness(workdir=tmp_path) as harness:
        with harness.start(Scenario.load("exp16a_admittance_soft_wall"), duration=2.0) as live:
            live.spin_until_sim_time(0.1)
            assert live.set_parameters("rpp_admittance", k_pt=[2.0, 1.0, 1.0])[0].successful
            bag = live.finish().bag
    assert info_main([str(bag)]) == 0
    lines = capsys.readouterr().out.splitlines()
    start = lines.index(next(line for line in lines if line.startswith("Controller:")))
    controller = [line[19:] for line in lines[start:] if line[:19].strip() in ("", "Controller:")]
    assert controller[0].startswith("impedance at start-up") and "reference topic" in controller[0]
    assert controller[1] == ("rpp_admittance (admittance outer loop) at start-up (m_t [1.0, 1.0, 1.0], "
                             "k_dt [2.0, 1.0, 2.0], k_pt [1.0, 1.0, 1.0]), rate 1000 Hz, reference cubic")
    (change,) = [line for line in controller if "rpp_admittance k_pt" in line]
    assert " rpp_admittance k_pt = [2.0, 1.0, 1.0] (from sim t = " in change
    assert not [line for line in lines if line.startswith("Live changes:") and "rpp_admittance" in line]

    with open(bag, "rb") as stream:
        messages = [(c.topic, m) for _, c, m in make_reader(stream).iter_messages()]
    (sent,) = [m.publish_time for topic, m in messages if topic == "/parameter_events"
               and deserialize_message(m.data, ParameterEvent).node == "/rpp_admittance"
               and deserialize_message(m.data, ParameterEvent).changed_parameters]
    frames = [m for topic, m in messages if topic == "/rpp/cartesian_reference_command" and m.publish_time > sent]
    first = min(frames, key=lambda m: m.publish_time)
    sec, nsec = struct.unpack_from("<iI", first.data, 4)           # the header stamp, after the CDR header
    t_effect = float(change.split("sim t = ")[1].split(" s")[0])
    assert t_effect == pytest.approx(sec + nsec * 1e-9, abs=5e-4) and 0.1 <= t_effect < 2.0


def test_truncated_or_foreign_file_is_one_error_line_and_recover_repairs_it(
    exp1_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = tmp_path / "cut.mcap"
    blob = exp1_bag.read_bytes()
    cut.write_bytes(blob[: len(blob) // 2])
    assert info_main([str(cut)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    (line,) = captured.err.splitlines()
    assert line.startswith(f"error: {cut} is truncated") and f"rpp bag recover {cut} " in line

    repaired = tmp_path / "repaired.mcap"
    assert recover_main([str(cut), str(repaired)]) == 0
    assert capsys.readouterr().out.startswith("recovered ")
    assert info_main([str(repaired)]) == 0
    out = capsys.readouterr().out
    assert "Storage id:        mcap" in out and "Scenario:          exp1_joint_pd_step" in out

    foreign = tmp_path / "notes.mcap"
    foreign.write_text("not a bag\n")
    assert info_main([str(foreign)]) == 1
    (line,) = capsys.readouterr().err.splitlines()
    assert line == f"error: {foreign} is not an MCAP file (it does not start with the MCAP magic)"
    assert info_main([str(tmp_path / "missing.mcap")]) == 1
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'missing.mcap'}: no such file"
    assert recover_main([str(foreign), str(tmp_path / "out.mcap")]) == 1
    assert len(capsys.readouterr().err.splitlines()) == 1
    shutil.copy(exp1_bag, tmp_path / "same.mcap")
    assert recover_main([str(tmp_path / "same.mcap"), str(tmp_path / "same.mcap")]) == 1


# --------------------------------------------------------------------------- damage in place


def chunk_spans(blob: bytes) -> list[tuple[int, int, int]]:
    """(offset, length, messages) of every chunk, in file order, by mcap's own reader and parser."""
    summary = make_reader(io.BytesIO(blob)).get_summary()
    spans = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        stream = io.BytesIO(blob)
        stream.seek(index.chunk_start_offset + 9)            # past the opcode and record length
        records = breakup_chunk(Chunk.read(ReadDataStream(stream)), validate_crc=True)
        spans.append((index.chunk_start_offset, index.chunk_length, sum(isinstance(r, Message) for r in records)))
    return spans


def one_error_line(capsys: pytest.CaptureFixture[str], call: Callable[[], int], code: int) -> str:
    """Run ``call``: its exit code must be ``code``, with one line on stderr and no traceback."""
    assert call() == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = err.strip().splitlines()
    return line


def test_a_damaged_chunk_or_summary_is_one_error_line_in_every_reader_and_recover_keeps_the_rest(
    exp1_bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    blob = exp1_bag.read_bytes()
    total = sum(independent_counts(exp1_bag)[0].values())
    spans = chunk_spans(blob)
    # The run's data: the biggest chunk after the first (which defines the channels).
    offset, length, lost = max(spans[1:], key=lambda span: span[1])
    middle = offset + length // 2
    assert offset + 100 < middle - 2500 and middle + 2500 < offset + length, "inside the chunk's records"
    damaged = bytearray(blob)
    damaged[middle - 2500:middle + 2500] = bytes(5000)
    chunk_bad = tmp_path / "chunk.mcap"
    chunk_bad.write_bytes(bytes(damaged))

    footer_start = len(blob) - 8 - 29               # the Footer record, before the closing magic
    _, _, summary_start, _, _ = struct.unpack_from("<BQQQI", blob, footer_start)
    at = (summary_start + footer_start) // 2
    damaged = bytearray(blob)
    damaged[at:at + 64] = bytes(64)
    summary_bad = tmp_path / "summary.mcap"
    summary_bad.write_bytes(bytes(damaged))

    with DomainLease() as domain:            # rpp replay starts rclpy (no node: the bag is checked first)
        monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
        for bad, why in ((chunk_bad, f"the chunk at offset {offset} fails its CRC"),
                         (summary_bad, f"the summary section at offset {summary_start} fails its CRC")):
            expected = (f"{bad} is corrupt ({why}); recover its intact chunks with: "
                        f"rpp bag recover {bad} {tmp_path / (bad.stem + '_recovered.mcap')}")
            assert one_error_line(capsys, lambda: info_main([str(bad)]), 1) == f"error: {expected}"
            assert one_error_line(capsys, lambda: info_main([str(bad), "-v"]), 1) == f"error: {expected}"
            assert one_error_line(capsys, lambda: check_main([str(bad)]), 2) == f"error: {expected}"
            assert one_error_line(capsys, lambda: replay_main([str(bad), "--check"]), 2) == f"error: {expected}"
            assert one_error_line(capsys, lambda: plot_main([str(bad), "-o", str(tmp_path / "x.png")]), 1) == \
                f"rpp plot: error: {expected}"
            assert one_error_line(capsys, lambda: replay_main([str(bad), "--rate", "100"]), 1) == f"error: {expected}"
    assert not (tmp_path / "x.png").exists()

    # recovery: every message but the damaged chunk's; a damaged summary loses nothing
    for bad, expected_count in ((chunk_bad, total - lost), (summary_bad, total)):
        repaired = tmp_path / f"{bad.stem}_repaired.mcap"
        assert recover_main([str(bad), str(repaired)]) == 0
        assert capsys.readouterr().out.startswith(f"recovered {expected_count} messages into {repaired}")
        assert info_main([str(repaired)]) == 0
        out = capsys.readouterr().out
        assert f"Messages:          {expected_count}\n" in out and "Scenario:          exp1_joint_pd_step" in out
        assert sum(independent_counts(repaired)[0].values()) == expected_count
    assert 0 < lost < total


def test_recover_skips_a_damaged_chunk_in_the_middle_and_keeps_the_chunks_after_it(tmp_path: Path) -> None:
    complete = tmp_path / "complete.mcap"
    _write_with_metadata(complete, 500)
    blob = complete.read_bytes()
    spans = chunk_spans(blob)
    assert len(spans) >= 5
    offset, length, lost = spans[len(spans) // 2]
    damaged = bytearray(blob)
    damaged[offset + length // 2:offset + length // 2 + 64] = bytes(64)
    bad, repaired = tmp_path / "bad.mcap", tmp_path / "repaired.mcap"
    bad.write_bytes(bytes(damaged))
    counts = recover(bad, repaired)
    assert counts == {"/joint_states": 500 - lost} and 0 < lost < 500
    spec = {"/joint_states": TopicSpec("sensor_msgs/msg/JointState", "reliable", "volatile")}
    check_bag(repaired, spec)
    with open(complete, "rb") as stream:
        before = [m.log_time for _, _, m in make_reader(stream).iter_messages()]
    with open(repaired, "rb") as stream:
        after = [m.log_time for _, _, m in make_reader(stream).iter_messages()]
    k = sum(n for _, _, n in spans[:len(spans) // 2])
    assert after == before[:k] + before[k + lost:], "the chunks before and after the damaged one, in order"
    assert read_run_metadata(repaired)["scenario"] == {"name": "unit", "duration": 1.0}
