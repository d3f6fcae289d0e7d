"""``rpp bag info BAG`` and ``rpp bag recover IN OUT``.

``info`` prints what ``ros2 bag info`` prints (rosbag2 Jazzy's layout: files, bag size,
storage id, ROS distro, duration, start and end, message count, one line per topic with
type, count and serialization format, sorted by name; ``--verbose`` adds each topic's
size contribution), then what rosbag2 keeps but does not show, and what only an rpp bag
has:

- ``Offered QoS:`` per topic, the reliability, durability, history (depth) and lifespan
  the publishers offered (the channel's ``offered_qos_profiles``), and how many
  publishers offered it: what ``rpp replay`` offers again;
- ``Scenario:`` the run's scenario (the ``rpp.scenario`` metadata record);
- ``Lost:`` per topic, the messages the recorder lost (the ``rpp.lost`` record; only then);
- ``Nodes:`` every node whose parameters the recorder stored;
- ``Controller:`` the law ``rpp_controller`` started with and its gains, then each
  switch and gain change recorded on /parameter_events, at its time from the bag start
  and the sim time of the first command computed with it; when the admittance outer
  loop ran, a line for ``rpp_admittance`` too (its compliant frame's M_t, K_Dt or zeta_t,
  K_Pt, its rate and reference), then its live changes, each with the sim time of the
  first compliant frame computed with it;
- ``Live changes:`` the other nodes' recorded parameter changes.

A file that is not MCAP, truncated (a recorder killed by SIGKILL) or corrupt gives one
line on stderr, ``error: ...`` with the command that recovers it, and exit code 1. Corrupt
means a summary section that fails the footer's CRC, or any chunk that fails its own: every
chunk is checked, one pass over the file (25-60 ms for the 62 MB of a 120 s run in the page
cache on a shared 2-core machine, a few per cent of the command's 0.8-2.4 s). ``rpp bag
recover IN OUT`` rewrites the complete, intact chunks of a truncated or corrupt bag into a
valid one (:func:`rpp_msgs_py.bag.recover`).

Wiring: ``main(argv)`` / ``recover_main(argv)`` parse their own arguments;
``add_arguments(parser)`` / ``add_recover_arguments(parser)`` add them to a subcommand
parser, whose namespace :func:`run` / :func:`run_recover` then take.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import yaml

from .bag import LOST_METADATA, ROSBAG2_METADATA, BagError, recover
from .bag_reader import (ParameterChange, RawBagReader, open_summary, read_metadata, read_parameter_changes,
                         run_metadata_from_records)
from .topics import CARTESIAN_REFERENCE_COMMAND, EFFORT_COMMAND

INDENT = 19  # rosbag2: "the longest info field plus one space"
CONTROLLER_NODE = "/rpp_controller"
ADMITTANCE_NODE = "/rpp_admittance"
INFINITE_SEC = 9223372036
MAX_CHANGE_LINES = 30
SORT_KEYS = ("name", "type", "count")


def format_duration_ns(ns: int) -> str:
    """rosbag2's ``time_in_sec``: seconds, a dot, nine digits of nanoseconds."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def format_time_point(ns: int) -> str:
    """rosbag2's time point: local date and time with nanoseconds, then epoch seconds."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    local = time.localtime(sec)
    day = f"{local.tm_mday:2d}"
    return f"{time.strftime('%b', local)} {day} {local.tm_year} {time.strftime('%H:%M:%S', local)}.{nsec:09d} " \
           f"({format_duration_ns(ns)})"


def format_file_size(size: int) -> str:
    """rosbag2's file size: B, KiB, MiB, ... with one decimal above bytes."""
    value, units, index = float(size), ("B", "KiB", "MiB", "GiB", "TiB"), 0
    while value >= 1024 and index < 4:
        value /= 1024
        index += 1
    return f"{value:.0f} {units[index]}" if index == 0 else f"{value:.1f} {units[index]}"


def _rows(label: str, lines: Sequence[str]) -> list[str]:
    """A rosbag2-style field: the label padded to the indent, continuation lines indented."""
    if not lines:
        return [label.ljust(INDENT).rstrip() + " " if label else ""]
    return [label.ljust(INDENT) + lines[0]] + [" " * INDENT + line for line in lines[1:]]


def _qos_text(profile: dict[str, Any]) -> str:
    def duration(value: Any) -> str:
        if not isinstance(value, dict):
            return "?"
        if value.get("sec") == INFINITE_SEC:
            return "infinite"
        return f"{value.get('sec', 0) + 1e-9 * value.get('nsec', 0):g} s"

    return (f"Reliability: {profile.get('reliability', '?')} | Durability: {profile.get('durability', '?')} | "
            f"History (Depth): {profile.get('history', '?')} ({profile.get('depth', '?')}) | "
            f"Lifespan: {duration(profile.get('lifespan'))}")


def _value_text(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=1 << 20).strip().removesuffix("...").strip()


def _effective_sim_times(path: Path, changes: list[ParameterChange],
                         topic: str = EFFORT_COMMAND) -> list[float | None]:
    """For each change of a node, the sim time (stamp) of the first message it sent on
    ``topic`` after it (the controller's commands, the outer loop's compliant frames): when
    the change took effect (None: nothing sent after it). The messages are read chunk by
    chunk and only their header stamps decoded (commands are checked to be JointStates laid
    out as the codec writes them); for each gap between two change times only the first
    message sent in it is kept, so memory does not grow with the run's length."""
    import numpy as np

    from .bag_reader import RawBagReader
    from .cdr import MessageError, decode_joint_state, joint_state_layout, layout_matches, stamps_ns

    order = sorted(range(len(changes)), key=lambda k: changes[k].publish_time)
    times = np.array([changes[k].publish_time for k in order], dtype=np.int64)
    # first[b]: the first (publish time, stamp) of the messages sent after exactly b changes (times < it)
    first: list[tuple[int, int] | None] = [None] * (len(changes) + 1)
    layouts: dict[int, Any] = {}
    joint_states = topic == EFFORT_COMMAND
    with RawBagReader(path) as reader:
        for batch in reader.batches([topic]):
            stamps = np.zeros(batch.starts.size, dtype=np.int64)
            stamped = batch.sizes >= 12                  # (shorter: malformed, no stamp to read)
            stamps[stamped] = stamps_ns(batch.buffer, batch.starts[stamped])
            readable = np.zeros(batch.starts.size, dtype=bool) if joint_states else stamped.copy()
            if joint_states:
                for size in np.unique(batch.sizes):
                    members = np.flatnonzero(batch.sizes == size)
                    layout = layouts.get(int(size))
                    if layout is None:
                        try:
                            layout = layouts[int(size)] = joint_state_layout(batch.data(int(members[0])))
                        except MessageError:
                            continue
                    readable[members] = layout_matches(layout, batch.buffer, batch.starts[members])
                for i in np.flatnonzero(~readable):      # laid out otherwise: decoded alone, skipped if malformed
                    try:
                        stamps[i] = decode_joint_state(batch.data(int(i))).stamp_ns
                        readable[i] = True
                    except MessageError:
                        continue
            sent, stamps = batch.publish_times[readable], stamps[readable]
            gaps = np.searchsorted(times, sent, side="left")
            for gap in np.unique(gaps):
                inside = np.flatnonzero(gaps == gap)
                k = inside[np.lexsort((stamps[inside], sent[inside]))[0]]
                candidate, known = (int(sent[k]), int(stamps[k])), first[gap]
                if known is None or candidate < known:
                    first[gap] = candidate
    out: list[float | None] = [None] * len(changes)
    best: tuple[int, int] | None = None
    for j in range(len(changes) - 1, -1, -1):      # change j (in time order) took effect with the first after it
        after = first[j + 1]
        if after is not None and (best is None or after < best):
            best = after
        out[order[j]] = best[1] * 1e-9 if best is not None else None
    return out


def _live_change_lines(changes: list[ParameterChange], start_ns: int, sim_times: Sequence[float | None],
                       node_label: str = "") -> list[str]:
    """One line per parameter a change set: its time from the bag start, ``node_label``,
    what was set, and the sim time from which it acted (when known)."""
    lines = []
    for k, change in enumerate(changes):
        offset = (change.log_time - start_ns) * 1e-9
        effective = sim_times[k] if k < len(sim_times) else None
        when = f" (from sim t = {effective:.3f} s)" if effective is not None else ""
        for name, value in change.values.items():
            what = f"switched to {value}" if name == "controller" else f"{name} = {_value_text(value)}"
            lines.append(f"+{offset:.3f} s: {node_label}{what}{when}")
    return lines


def _controller_lines(parameters: dict[str, Any] | None, changes: list[ParameterChange], start_ns: int,
                      sim_times: Sequence[float | None] = ()) -> list[str]:
    """The controller's law and gains at start-up, then its live changes."""
    lines = []
    if parameters:
        law = parameters.get("controller", "?")
        gains = ", ".join(f"{name.split('.', 1)[1]} {_value_text(value)}" for name, value in sorted(parameters.items())
                          if name.startswith(f"{law}."))
        reference = parameters.get("reference.type")
        lines.append(f"{law} at start-up" + (f" ({gains})" if gains else "")
                     + (f", reference {reference}" if reference else ""))
    return lines + _live_change_lines(changes, start_ns, sim_times)


def _admittance_lines(parameters: dict[str, Any] | None, changes: list[ParameterChange], start_ns: int,
                      sim_times: Sequence[float | None] = ()) -> list[str]:
    """The admittance outer loop's compliant frame at start-up (M_t, K_Dt or, with
    ``damping: ratio``, zeta_t, and K_Pt per frame-0 axis), its rate (0: an update per contact
    wrench) and nominal reference, then its live changes; nothing when the bag has no record
    of the node."""
    label = ADMITTANCE_NODE.lstrip("/")
    lines = []
    if parameters:
        ratio = parameters.get("damping") == "ratio"
        names = ("m_t", "zeta_t", "k_pt") if ratio else ("m_t", "k_dt", "k_pt")
        gains = ", ".join(f"{name} {_value_text(parameters[name])}" for name in names if name in parameters)
        line = f"{label} (admittance outer loop) at start-up" + (f" ({gains})" if gains else "")
        if ratio:
            line += ", damping ratio"
        rate = parameters.get("rate")
        if isinstance(rate, (int, float)):
            line += f", rate {rate:g} Hz" if rate > 0 else ", rate: every contact wrench"
        if parameters.get("reference.type"):
            line += f", reference {parameters['reference.type']}"
        lines.append(line)
    return lines + _live_change_lines(changes, start_ns, sim_times, f"{label} ")


def _change_lines(changes: list[ParameterChange], start_ns: int) -> list[str]:
    lines = [f"+{(c.log_time - start_ns) * 1e-9:.3f} s: {c.node} {name} = {_value_text(value)}"
             for c in changes for name, value in c.values.items()]
    if len(lines) > MAX_CHANGE_LINES:
        lines = lines[:MAX_CHANGE_LINES] + [f"... and {len(lines) - MAX_CHANGE_LINES} more"]
    return lines


def resolve_bag(path: str | Path) -> Path:
    """The .mcap file: ``path`` itself, or the only .mcap in a bag directory."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            raise BagError(f"{path} is a directory with {len(files)} .mcap files: name one of them")
        return files[0]
    if not path.exists():
        raise BagError(f"{path}: no such file")
    return path


def info(path: str | Path, *, verbose: bool = False, sort: str = "name") -> str:
    """The text ``rpp bag info`` prints (see the module docstring). Raises BagError."""
    path = resolve_bag(path)
    with open(path, "rb") as stream:
        summary = open_summary(stream, path, check_chunks=True)
    sizes: dict[str, int] = {}     # by topic: the messages' bytes, from the chunks' records (none decoded)
    if verbose:
        with RawBagReader(path) as reader:
            for batch in reader.batches(sorted({c.topic for c in summary.channels.values()})):
                sizes[batch.topic] = sizes.get(batch.topic, 0) + int(batch.sizes.sum())
    records = read_metadata(path)
    rosbag2 = yaml.safe_load(records.get(ROSBAG2_METADATA, {}).get("serialized_metadata", "")) or {}
    run = run_metadata_from_records(records)
    stats = summary.statistics
    start = stats.message_start_time if stats and stats.message_count else 0
    end = stats.message_end_time if stats and stats.message_count else 0
    counts = dict(stats.channel_message_counts) if stats else {}
    schemas = summary.schemas
    topics = []
    for channel in summary.channels.values():
        schema = schemas.get(channel.schema_id)
        topics.append((channel, schema.name if schema else "?", counts.get(channel.id, 0)))
    key = {"name": lambda t: t[0].topic, "type": lambda t: (t[1], t[0].topic), "count": lambda t: (t[2], t[0].topic)}
    topics.sort(key=key[sort])

    topic_lines, qos_lines = [], []
    for channel, type_name, count in topics:
        size = f"Size Contribution: {format_file_size(sizes.get(channel.topic, 0))} | " if verbose else ""
        topic_lines.append(f"Topic: {channel.topic} | Type: {type_name} | Count: {count} | {size}"
                           f"Serialization Format: {channel.message_encoding}")
        try:
            profiles = yaml.safe_load(channel.metadata.get("offered_qos_profiles", "")) or []
        except yaml.YAMLError:
            profiles = []
        distinct: dict[str, int] = {}
        for profile in profiles if isinstance(profiles, list) else []:
            text = _qos_text(profile) if isinstance(profile, dict) else "?"
            distinct[text] = distinct.get(text, 0) + 1
        if not distinct:
            qos_lines.append(f"Topic: {channel.topic} | (none recorded)")
        for text, n in distinct.items():
            qos_lines.append(f"Topic: {channel.topic} | {text} | Publishers: {n}")

    out = [""]
    out += _rows("Files:", [path.name])
    out += _rows("Bag size:", [format_file_size(path.stat().st_size)])
    out += _rows("Storage id:", ["mcap"])
    out += _rows("ROS Distro:", [str(rosbag2.get("ros_distro") or "unknown")])
    out += _rows("Duration:", [format_duration_ns(end - start) + "s"])
    out += _rows("Start:", [format_time_point(start)])
    out += _rows("End:", [format_time_point(end)])
    out += _rows("Messages:", [str(stats.message_count if stats else 0)])
    out += _rows("Topic information:", topic_lines)
    out += _rows("Service:", ["0"])
    out.append("Service information: ")
    out += _rows("Offered QoS:", qos_lines)

    scenario = run["scenario"]
    if scenario is not None:
        described = f": {scenario['description']}" if scenario.get("description") else ""
        duration = f" ({scenario['duration']:g} s)" if isinstance(scenario.get("duration"), (int, float)) else ""
        out += _rows("Scenario:", [f"{scenario.get('name', '?')}{duration}{described}"])
    else:
        out += _rows("Scenario:", ["(none recorded)"])
    lost = records.get(LOST_METADATA)
    if lost:
        out += _rows("Lost:", [f"{topic}: {count} messages published but not recorded"
                               for topic, count in sorted(lost.items())])
    nodes = [f"{node} ({len(values)} parameters)" for node, values in sorted(run["parameters"].items())]
    out += _rows("Nodes:", nodes or ["(no parameters recorded)"])
    changes = read_parameter_changes(path)
    controller = [c for c in changes if c.node == CONTROLLER_NODE]
    admittance = [c for c in changes if c.node == ADMITTANCE_NODE]
    others = [c for c in changes if c.node not in (CONTROLLER_NODE, ADMITTANCE_NODE)]
    sim_times = _effective_sim_times(path, controller) if controller else []
    controller_lines = _controller_lines(run["parameters"].get(CONTROLLER_NODE), controller, start, sim_times)
    outer_times = _effective_sim_times(path, admittance, CARTESIAN_REFERENCE_COMMAND) if admittance else []
    controller_lines += _admittance_lines(run["parameters"].get(ADMITTANCE_NODE), admittance, start, outer_times)
    out += _rows("Controller:", controller_lines or ["(no rpp_controller recorded)"])
    if others:
        out += _rows("Live changes:", _change_lines(others, start))
    return "\n".join(out) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp bag info`` (for a subcommand parser; then call :func:`run`)."""
    parser.add_argument("bag", help="the bag: a .mcap file (or a directory holding one)")
    parser.add_argument("-v", "--verbose", action="store_true", help="add each topic's size contribution")
    parser.add_argument("--sort", choices=SORT_KEYS, default="name", help="order of the topics, ascending as rosbag2 (default: name)")
    return parser


def run(args: argparse.Namespace) -> int:
    """``rpp bag info`` on parsed arguments: 0, or 1 with one error line on stderr."""
    try:
        text = info(args.bag, verbose=args.verbose, sort=args.sort)
    except BagError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        print(f"error: {args.bag}: {error.strerror or error}", file=sys.stderr)
        return 1
    sys.stdout.write(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``rpp bag info BAG [-v] [--sort name|type|count]``."""
    parser = add_arguments(argparse.ArgumentParser(prog="rpp bag info", description="Show what a bag holds "
                                                   "(as ros2 bag info), its QoS, the scenario and controller that ran."))
    return run(parser.parse_args(sys.argv[1:] if argv is None else argv))


def add_recover_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp bag recover`` (then call :func:`run_recover`)."""
    parser.add_argument("input", help="the truncated .mcap (e.g. of a recorder killed by SIGKILL)")
    parser.add_argument("output", help="the complete .mcap to write (must differ from the input)")
    return parser


def run_recover(args: argparse.Namespace) -> int:
    """``rpp bag recover`` on parsed arguments: 0 and the counts, or 1 with one error line."""
    source, target = Path(args.input), Path(args.output)
    try:
        if not source.is_file():
            raise BagError(f"{source}: no such file")
        if target.exists() and target.resolve() == source.resolve():
            raise BagError("the output must be another file than the input")
        counts = recover(source, target)
    except (BagError, ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    listing = ", ".join(f"{topic}: {n}" for topic, n in counts.items())
    print(f"recovered {sum(counts.values())} messages into {target}" + (f" ({listing})" if listing else ""))
    return 0


def recover_main(argv: list[str] | None = None) -> int:
    """``rpp bag recover IN OUT``."""
    parser = add_recover_arguments(argparse.ArgumentParser(
        prog="rpp bag recover", description="Rewrite the complete chunks of a truncated bag into a valid one."))
    return run_recover(parser.parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
