"""Controller regression on a recorded run: ``rpp replay BAG --check [--set rpp_controller.<p>=<v>]``.

A fresh controller, configured from the bag's metadata (the ``rpp.parameters./rpp_controller``
record: its start-up parameters; see :func:`rpp_msgs_py.bag_reader.read_run_metadata`), is fed the
recorded inputs open loop, without DDS, and its commands are compared with the recorded
``/rpp/effort_command``. The computation is the controller node's control step
(:meth:`~rpp_control.controller_node.ControllerNode._control`) on the pure core:
:func:`~rpp_control.controller_node.controller_config`, ``law.initial_state`` at the first
state and after every switch or re-seeding gain change, the reference from the generator
(``reference.sample(t)``) or the recorded reference topic, :func:`~rpp_control.trajectory.in_space`,
``law.compute``. Inputs, decoded as the node decodes them:

- ``/joint_states`` (every state that a recorded command answers, matched by stamp);
- ``/rpp/contact_wrench`` for laws that read h_e (the wrench stamped like the state; when
  none was recorded, the last one, as the node's watchdog does);
- ``/rpp/reference_command`` and ``/rpp/cartesian_reference_command`` for ``reference.type:
  topic``: synchronised (``reference.topic_rate`` > 0 in lockstep, with an outer loop such as
  rpp_admittance: ``reference.topic_sync``) the reference stamped like the state that opens each
  period, exactly as the node; free-running (rate 0, or the simulator in real time) the last
  reference the recorder received before the command was sent, an approximation of what the
  node had received;
- live parameter changes of ``/rpp_controller`` recorded on /parameter_events, applied in the
  order the node made them: a change whose event was sent (publish time) before a command
  was in force for it. The node is single-threaded, so this order is exact.

Identical means bit for bit: every recomputed command serializes to the recorded CDR bytes.
``--set`` changes start-up parameters (``rpp_controller.joint_pd.kp=[500,380,250]``: YAML
values); a changed parameter keeps its new value through recorded live changes of it. The
report gives, per joint, the largest |recomputed - recorded| torque.

API: :func:`check_bag` -> :class:`RegressionReport`; :func:`check_main` (``argv``) and
:func:`add_arguments` / :func:`run_check` for the command line; the pytest helper
:func:`assert_controller_unchanged`.
"""

from __future__ import annotations

import argparse
import sys
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import yaml
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import MultiDOFJointTrajectory

from rpp_msgs_py import cdr, convert, topics
from rpp_msgs_py.bag import BagError
from rpp_msgs_py.bag_reader import (iter_bag_messages, open_summary, read_metadata, read_parameter_changes,
                                    run_metadata_from_records)

from .controller_node import controller_config, controller_model, parameter_specs, waits_for_reference
from .laws import RobotState
from .trajectory import CartesianReference, JointReference, Reference, check_reachable, in_space

CONTROLLER = "rpp_controller"
CONTROLLER_NODE = "/" + CONTROLLER
INPUT_TOPICS = (topics.JOINT_STATES, topics.EFFORT_COMMAND, topics.CONTACT_WRENCH, topics.REFERENCE_COMMAND,
                topics.CARTESIAN_REFERENCE_COMMAND)


class RegressionError(ValueError):
    """The bag cannot be checked (no controller parameters, a bad override, no data)."""


@dataclass
class RegressionReport:
    """The comparison of recomputed and recorded commands.

    ``max_abs_difference``: per joint (``joints``), the largest |recomputed - recorded|
    torque; ``compared``: commands recomputed; ``identical``: every one serializes to the
    recorded bytes (and at least one was compared); ``first_difference_t``: sim time of the
    first differing command; ``unanswered``: recorded states without a recorded command;
    ``unmatched``: recorded commands without a recorded state; ``changes_applied``: live
    parameter changes replayed; ``notes``: what the check could not do exactly."""

    bag: Path
    joints: tuple[str, ...]
    compared: int
    max_abs_difference: np.ndarray
    identical: bool
    first_difference_t: float | None = None
    unanswered: int = 0
    unmatched: int = 0
    changes_applied: int = 0
    overrides: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)

    @property
    def max_difference(self) -> dict[str, float]:
        return {joint: float(d) for joint, d in zip(self.joints, self.max_abs_difference)}

    def format(self) -> str:
        head = (f"{self.bag.name}: {self.compared} commands recomputed"
                + (f" with {', '.join(self.overrides)}" if self.overrides else "")
                + (f", {self.changes_applied} live parameter changes applied" if self.changes_applied else ""))
        if self.identical:
            verdict = "identical: every command reproduced bit for bit"
        elif self.compared == 0:
            verdict = "nothing compared"
        else:
            first = f" (first at t = {self.first_difference_t:.3f} s)" if self.first_difference_t is not None else ""
            verdict = f"different{first}"
        lines = [head, verdict, "max |recomputed - recorded| torque per joint:"]
        width = max((len(j) for j in self.joints), default=1)
        lines += [f"  {joint:<{width}}  {d:.6g}" for joint, d in self.max_difference.items()]
        if self.unanswered or self.unmatched:
            lines.append(f"{self.unanswered} states without a command, {self.unmatched} commands without a state")
        lines += [f"note: {note}" for note in self.notes]
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()


def parse_overrides(overrides: Iterable[str]) -> dict[str, Any]:
    """``rpp_controller.<param>=<yaml>`` assignments as ``{param: value}``."""
    out = {}
    for item in overrides:
        key, sep, raw = item.partition("=")
        node, _, name = key.partition(".")
        if not sep or node != CONTROLLER or not name:
            raise RegressionError(f"override {item!r}: expected {CONTROLLER}.<parameter>=<value>")
        try:
            out[name] = yaml.safe_load(raw)
        except yaml.YAMLError as error:
            raise RegressionError(f"override {item!r}: the value is not YAML: {error}") from None
    return out


def _simulator_steps_in_real_time(run: Mapping[str, Any]) -> bool:
    """Whether the recorded simulator stepped in real time (its recorded ``mode``, else the scenario's)."""
    recorded = run["parameters"].get("/rpp_sim")
    if recorded is None:
        recorded = ((run["scenario"] or {}).get("rpp_sim") or {}).get("ros__parameters") or {}
    return recorded.get("mode", "lockstep") == "realtime"


def _start_values(run: Mapping[str, Any], notes: list[str]) -> dict[str, Any]:
    """The controller's start-up parameter values: the recorded ones, else the scenario's."""
    recorded = run["parameters"].get(CONTROLLER_NODE)
    if recorded is not None:
        return dict(recorded)
    scenario = run["scenario"] or {}
    section = (scenario.get(CONTROLLER) or {}).get("ros__parameters")
    if section is None:
        raise RegressionError(f"the bag has no parameters of {CONTROLLER_NODE} (no rpp.parameters.{CONTROLLER_NODE} "
                              "record, no scenario): record it with this project's recorder")
    notes.append(f"no rpp.parameters.{CONTROLLER_NODE} record: the scenario's values over the defaults")
    return dict(section)


class _Config:
    """The controller's parameter values and configuration, updated like ParameterTable."""

    def __init__(self, values: Mapping[str, Any], overrides: Mapping[str, Any]) -> None:
        self.specs = {s.name: s for s in parameter_specs()}
        unknown = sorted(set(overrides) - set(self.specs))
        if unknown:
            raise RegressionError(f"{CONTROLLER} has no parameter {unknown[0]!r}")
        self.overridden = set(overrides)
        merged = {**values, **overrides}
        try:
            self.values = {name: spec.coerce(merged.get(name, spec.default)) for name, spec in self.specs.items()}
            self.model = controller_model(self.values)
            self.config = controller_config(self.values, self.model)
        except (ValueError, LookupError, OSError) as error:
            raise RegressionError(f"cannot configure {CONTROLLER}: {error}") from None

    def apply(self, change: Mapping[str, Any]) -> set[str] | None:
        """A recorded live change (overridden parameters keep their value): the names
        changed, or None if the node would have refused it."""
        candidate = dict(self.values)
        try:
            for name, value in change.items():
                if name in self.specs and name not in self.overridden:
                    candidate[name] = self.specs[name].coerce(value)
            config = controller_config(candidate, self.model)
        except ValueError:
            return None
        changed = {n for n in candidate if candidate[n] != self.values[n]}
        self.values, self.config = candidate, config
        return changed


@dataclass
class _Command:
    stamp: int
    publish_time: int
    data: bytes


def _read_inputs(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """(log_time, publish_time, bytes) per input topic, in log-time order. Every chunk is
    checked against its CRC first: a damaged bag raises :class:`~rpp_msgs_py.bag.BagError`
    naming the chunk, with the recovery command."""
    out: dict[str, list[tuple[int, int, bytes]]] = {topic: [] for topic in INPUT_TOPICS}
    with open(path, "rb") as stream:
        summary = open_summary(stream, path, check_chunks=True)
        present = [c.topic for c in summary.channels.values() if c.topic in out]
        if present:
            for _, channel, message in iter_bag_messages(stream, path, topics=present, log_time_order=True):
                out[channel.topic].append((message.log_time, message.publish_time, message.data))
    return out


def _topic_references(inputs: Mapping[str, list[tuple[int, int, bytes]]], cfg: _Config,
                      notes: list[str]) -> list[tuple[int, int, Reference]]:
    """(log_time, stamp, reference) of both reference topics, decoded and checked as the node does."""
    model, dropped = cfg.model, 0
    out: list[tuple[int, int, Reference]] = []
    zero = np.zeros(model.nq)
    for log_time, _, data in inputs[topics.REFERENCE_COMMAND]:
        msg = deserialize_message(data, JointState)
        try:
            a = convert.joint_arrays(msg, model.joint_names, ("position",), optional=("velocity", "effort"))
        except convert.MessageError:
            dropped += 1
            continue
        out.append((log_time, convert.time_ns(msg.header.stamp), JointReference(
            a["position"], zero if a["velocity"] is None else a["velocity"], zero if a["effort"] is None else a["effort"])))
    for log_time, _, data in inputs[topics.CARTESIAN_REFERENCE_COMMAND]:
        msg = deserialize_message(data, MultiDOFJointTrajectory)
        try:
            x, xdot, xddot = convert.cartesian_arrays(msg, topics.FRAME0)
            check_reachable(model, x[None, :], "the Cartesian reference")  # type: ignore[arg-type]
        except (convert.MessageError, ValueError):
            dropped += 1
            continue
        out.append((log_time, convert.time_ns(msg.header.stamp), CartesianReference(x, xdot, xddot)))
    if dropped:
        notes.append(f"{dropped} recorded references were malformed or unreachable (the node drops them too)")
    out.sort(key=lambda item: item[0])
    return out


def check_bag(bag: str | Path, overrides: Sequence[str] = ()) -> RegressionReport:
    """Recompute the recorded run's commands with a fresh controller (see the module
    docstring) and compare. Raises :class:`RegressionError` (a ``ValueError``) when the
    bag cannot be checked, :class:`~rpp_msgs_py.bag.BagError` (one line, with the recovery
    command) when it is not a complete bag or its bytes do not read back."""
    path = Path(bag)
    notes: list[str] = []
    run = run_metadata_from_records(read_metadata(path))
    cfg = _Config(_start_values(run, notes), parse_overrides(overrides))
    model = cfg.model
    codec = cdr.JointStateCodec(model.joint_names)
    inputs = _read_inputs(path)
    if not inputs[topics.JOINT_STATES] or not inputs[topics.EFFORT_COMMAND]:
        raise RegressionError(f"{path} has no {topics.JOINT_STATES} or no {topics.EFFORT_COMMAND} messages")

    commands: dict[int, deque[_Command]] = {}
    for _, publish_time, data in inputs[topics.EFFORT_COMMAND]:
        stamp, _ = codec.arrays(data, fields=("effort",))
        commands.setdefault(stamp, deque()).append(_Command(stamp, publish_time, data))
    wrenches: dict[int, np.ndarray] = {}
    for _, _, data in inputs[topics.CONTACT_WRENCH]:
        msg = deserialize_message(data, WrenchStamped)
        wrenches[convert.time_ns(msg.header.stamp)] = convert.wrench_force(msg)
    references = _topic_references(inputs, cfg, notes)
    reference_times = [r[0] for r in references]
    references_by_stamp = {stamp: ref for _, stamp, ref in references}
    changes = sorted(read_parameter_changes(path, CONTROLLER_NODE), key=lambda c: c.publish_time)
    times = run["parameter_times"].get(CONTROLLER_NODE, {})
    if changes and times and changes[0].publish_time < times.get("requested_ns", 0):
        notes.append("a live change came before the recorder asked for the start-up parameters: the commands "
                     "before it are recomputed with the changed values")

    seed = True
    law_state: Any = None
    last_h_e: np.ndarray | None = None
    topic_reference: Reference | None = None
    throttle = topics.SimTimeThrottle(cfg.values["reference.topic_rate"])
    next_change = applied = compared = unanswered = 0
    identical = True
    first_difference: float | None = None
    max_diff = np.zeros(model.nq)
    free_running_used = False
    sim_realtime = _simulator_steps_in_real_time(run)
    for _, _, data in inputs[topics.JOINT_STATES]:
        stamp, a = codec.arrays(data)
        synced = waits_for_reference(cfg.values, cfg.config.reference, sim_realtime)
        needs_reference = synced and throttle.due(stamp)
        queue = commands.get(stamp)
        if not queue:
            unanswered += 1
            continue
        command = queue.popleft()
        # Live changes the node made before computing this command.
        while next_change < len(changes) and changes[next_change].publish_time < command.publish_time:
            before = cfg.config.law
            changed = cfg.apply(changes[next_change].values)
            next_change += 1
            if changed is None or not changed:
                continue
            applied += 1
            law = cfg.config.law
            if "reference.topic_rate" in changed:
                throttle = topics.SimTimeThrottle(cfg.values["reference.topic_rate"])
            if "controller" in changed or changed & {f"{law.name}.{n}" for n in law.reseed_on}:
                seed = True
            if "controller" in changed and before.needs_wrench and not law.needs_wrench:
                last_h_e = None
        law = cfg.config.law
        q, qdot, t = a["position"], a["velocity"], stamp * 1e-9
        h_e = None
        if law.needs_wrench:
            h_e = wrenches.get(stamp, last_h_e if last_h_e is not None else np.zeros(3))
            last_h_e = h_e
        state = RobotState(t, q, qdot, np.zeros(3) if h_e is None else h_e)
        if seed:
            law_state = law.initial_state(model, state, cfg.config.gains, cfg.config.options)
            seed = False
        if cfg.config.reference is None:
            if needs_reference:
                if stamp not in references_by_stamp:
                    notes.append(f"no recorded reference stamped t = {t:.3f} s for a synchronised state: "
                                 "the last one is used")
                else:
                    topic_reference = references_by_stamp[stamp]
            elif not synced:
                k = bisect_left(reference_times, command.publish_time)
                if k:
                    topic_reference = references[k - 1][2]
                    free_running_used = True
            if topic_reference is None:
                topic_reference = JointReference(q.copy(), np.zeros_like(q), np.zeros_like(q))   # hold
        ref = in_space(model, topic_reference if cfg.config.reference is None else cfg.config.reference.sample(t),
                       law.space)
        out = law.compute(model, state, ref, cfg.config.gains, cfg.config.options, law_state)
        law_state = out.internal
        compared += 1
        _, recorded = codec.arrays(command.data, fields=("effort",))
        difference = np.abs(np.asarray(out.tau, dtype=float) - recorded["effort"])
        max_diff = np.fmax(max_diff, np.where(np.isnan(difference), np.inf, difference))
        if codec.encode(stamp, effort=out.tau) != command.data:
            identical = False
            if first_difference is None:
                first_difference = t
    if free_running_used:
        notes.append("free-running reference topic: the reference in force is matched by time (approximate)")
    unmatched = sum(len(q) for q in commands.values())
    return RegressionReport(path, tuple(model.joint_names), compared, max_diff, identical and compared > 0,
                            first_difference, unanswered, unmatched, applied, tuple(overrides), notes)


def assert_controller_unchanged(bag: str | Path, overrides: Sequence[str] = ()) -> RegressionReport:
    """pytest helper: fail (AssertionError with the report) unless the controller, with
    ``overrides``, reproduces the bag's commands bit for bit. Returns the report."""
    report = check_bag(bag, list(overrides))
    assert report.identical, f"the controller does not reproduce {bag}:\n{report.format()}"
    return report


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp replay BAG --check`` on their own (then :func:`run_check`)."""
    parser.add_argument("bag", help="a recorded run (.mcap)")
    parser.add_argument("--set", action="append", default=[], metavar=f"{CONTROLLER}.PARAM=VALUE",
                        help=f"change a {CONTROLLER} parameter (YAML value), e.g. {CONTROLLER}.joint_pd.kp=[500,380,250]")
    return parser


def run_check(args: argparse.Namespace) -> int:
    """Print the report: exit code 0 when identical, 1 when different, 2 when the bag cannot be
    checked (then one ``error:`` line on stderr: for a damaged bag, the recovery command)."""
    try:
        report = check_bag(args.bag, list(args.set))
    except (BagError, RegressionError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(report.format())
    return 0 if report.identical else 1


def check_main(argv: list[str] | None = None) -> int:
    """``rpp replay BAG --check [--set rpp_controller.PARAM=VALUE ...]`` (``--check`` optional here)."""
    parser = add_arguments(argparse.ArgumentParser(
        prog="rpp replay --check", description="Recompute a recorded run's commands with a fresh controller "
        "configured from the bag, open loop, and compare them with the recorded ones."))
    parser.add_argument("--check", action="store_true", help=argparse.SUPPRESS)
    return run_check(parser.parse_args(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(check_main())
