"""What a run returns: :class:`RunResult`, its signals read back from the run's MCAP bag as
numpy arrays (:func:`load_signals`, lazily through :class:`RunSignals`), and
:class:`RunError` for a run that did not complete or a bag that does not read back.

Reading a run back costs time and memory in proportion to what is asked: only the topics
of the signals used are read, chunk by chunk, straight from their CDR bytes into arrays
allocated once (issue 12, "Lockstep under load and at length").
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np

from rpp_msgs_py import cdr, convert, topics
from rpp_msgs_py.bag_reader import RawBagReader, RawMessages

from .scenario import Scenario


class RunError(RuntimeError):
    """A run that did not complete: the simulator failed, timed out, or a node died."""


@dataclass
class RunResult:
    """What a run produced: the bag, the simulator's final status, the wall time of the
    stepping (from t = 0 to the end, start-up excluded) and the signals as arrays (one row
    per message; t in sim seconds). ``signals`` defaults to the bag's, each read on first
    use (:class:`RunSignals`). ``warnings``: what went wrong without ending the run (in real
    time, the death of the admittance outer loop: the inner loop holds its last frame)."""

    scenario: Scenario
    bag: Path
    status: dict[str, Any]
    wall_time: float
    signals: Mapping[str, dict[str, np.ndarray]] = None  # type: ignore[assignment]  # None: the bag's
    warnings: list[str] = dataclass_field(default_factory=list)

    def __post_init__(self) -> None:
        if self.signals is None:
            self.signals = RunSignals(self.bag) if self.bag is not None else {}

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
        """Final and max |error| per axis, max |torque| per joint, steps, real-time factor
        (reads only the controller error and the effort commands)."""
        if isinstance(self.signals, RunSignals):
            self.signals.load(["controller_error", "effort_command"])    # one pass over the bag for both
        err, tau = np.abs(self.error), np.abs(self.command)
        sim_time = self.steps * float(self.scenario.parameters["rpp_sim"].get("dt", 1e-3))
        return {
            "scenario": self.scenario.name, "status": self.status["status"], "steps": self.steps,
            "sim_time_s": sim_time, "wall_time_s": self.wall_time,
            "real_time_factor": sim_time / self.wall_time if self.wall_time > 0 else float("nan"),
            "final_error": err[-1].tolist(), "max_error": err.max(axis=0).tolist(),
            "max_torque": tau.max(axis=0).tolist(), "dropped_commands": self.status.get("dropped_commands", 0),
            "bag": str(self.bag), **({"warnings": list(self.warnings)} if self.warnings else {}),
        }


#: The JointState topics of a run and their keys in :attr:`RunResult.signals`.
JOINT_SIGNALS = {topics.JOINT_STATES: "joint_states", topics.EFFORT_COMMAND: "effort_command",
                 topics.CONTROLLER_REFERENCE: "controller_reference", topics.CONTROLLER_ERROR: "controller_error",
                 topics.CONTROLLER_STATE: "controller_state", topics.ADMITTANCE_STATE: "admittance_state"}


#: Every signal key of :attr:`RunResult.signals` and the topic it is read from.
SIGNAL_TOPICS = {**{key: topic for topic, key in JOINT_SIGNALS.items()},
                 "cartesian_reference": topics.CARTESIAN_REFERENCE_COMMAND, "contact_wrench": topics.CONTACT_WRENCH,
                 "ee_pose": topics.EE_POSE}
#: Columns of the N x k arrays of a signal with no message (N = 0): the arm's three joints or axes.
EMPTY_COLUMNS = 3


class _Rows:
    """One signal's rows, filled chunk by chunk into arrays allocated once from the bag's
    message count (grown if it was short): messages laid out as one already seen are
    decoded together straight from the chunk's bytes (:func:`~rpp_msgs_py.cdr.decode_batch`),
    any other one by itself, and one that is not CDR this codec reads through rclpy, as
    :func:`~rpp_msgs_py.bag_reader.read_bag` does. Rows end in read_bag's order (log time, then
    file order: sorted at the end only if the bag's chunks overlap in time, else they come
    so); a message a subclass rejects leaves no row."""

    fields: tuple[str, ...] = ()
    layout_of: Callable[[bytes], cdr.CdrLayout] = staticmethod(cdr.joint_state_layout)
    message_type = "sensor_msgs/msg/JointState"

    def __init__(self, topic: str, capacity: int, in_order: bool = True) -> None:
        self.topic, self.n, self.capacity = topic, 0, max(int(capacity), 0)
        self.t = np.empty(self.capacity)
        # the log times, only to sort the rows when the batches do not come in log-time order
        self.log_time = None if in_order else np.empty(self.capacity, dtype=np.int64)
        self.valid = np.ones(self.capacity, dtype=bool)
        self.columns: dict[str, np.ndarray | None] = dict.fromkeys(self.fields)
        self.layouts: dict[int, cdr.CdrLayout] = {}
        self.decoded_together = self.decoded_alone = 0

    def _reserve(self, k: int) -> None:
        if self.n + k <= self.capacity:
            return
        capacity = max(2 * self.capacity, self.n + k)

        def grow(a: np.ndarray) -> np.ndarray:
            b = np.empty((capacity,) + a.shape[1:], dtype=a.dtype)
            b[:self.n] = a[:self.n]
            return b

        self.t, self.valid = grow(self.t), grow(self.valid)
        self.log_time = None if self.log_time is None else grow(self.log_time)
        self.valid[self.n:] = True
        self.columns = {f: None if c is None else grow(c) for f, c in self.columns.items()}
        self._grow_extra(grow)
        self.capacity = capacity

    def _grow_extra(self, grow: Callable[[np.ndarray], np.ndarray]) -> None:
        pass

    def add(self, batch: RawMessages) -> None:
        """Decode one chunk's messages of the topic into the next rows."""
        k = batch.starts.size
        self._reserve(k)
        rows = np.arange(self.n, self.n + k)
        if self.log_time is not None:
            self.log_time[rows] = batch.log_times
        done = np.zeros(k, dtype=bool)
        for size in np.unique(batch.sizes):
            members = np.flatnonzero(batch.sizes == size)
            layout = self.layouts.get(int(size))
            if layout is not None:
                matches, t, values = cdr.decode_batch(layout, batch.buffer, batch.starts[members])
                if not matches.any():      # laid out otherwise from now on (e.g. other names)? Take a new sample.
                    layout = None
            if layout is None:
                try:
                    layout = self.layouts[int(size)] = self.layout_of(batch.data(int(members[0])))
                except cdr.MessageError:
                    continue
                matches, t, values = cdr.decode_batch(layout, batch.buffer, batch.starts[members])
            if matches.all():
                self._store(rows[members], t, values, layout)
            elif matches.any():
                self._store(rows[members[matches]], t[matches],
                            {f: None if v is None else v[matches] for f, v in values.items()}, layout)
            done[members[matches]] = True
            self.decoded_together += int(matches.sum())
        for i in np.flatnonzero(~done):
            data = batch.data(int(i))
            self.decoded_alone += 1
            try:
                layout = self.layout_of(data)
            except cdr.MessageError:
                self._store_message(int(rows[i]), data)
                continue
            start = np.zeros(1, dtype=np.int64)
            self._store(rows[i:i + 1], *cdr.decode_batch(layout, np.frombuffer(data, dtype=np.uint8), start)[1:],
                        layout)
        self.n += k

    def _column(self, field: str, width: int) -> np.ndarray:
        column = self.columns[field]
        if column is None:
            column = self.columns[field] = np.empty((self.capacity, width))
        elif column.shape[1] != width:
            raise ValueError(f"{self.topic}: {field} has {column.shape[1]} values in some messages and {width} "
                             "in others")
        return column

    def _store(self, rows: np.ndarray, t: np.ndarray, values: dict[str, np.ndarray | None],
               layout: cdr.CdrLayout) -> None:
        self.t[rows] = t
        for field in self.fields:
            v = values[field]
            assert v is not None          # JointState and wrench fields are never absent
            self._column(field, v.shape[1])[rows] = v

    def _store_message(self, row: int, data: bytes) -> None:
        """A message the codec does not read (e.g. big-endian CDR): through rclpy."""
        from rclpy.serialization import deserialize_message

        from rpp_msgs_py.interfaces import message_class

        msg = deserialize_message(data, message_class(self.message_type))
        self.t[row] = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        self._store_object(row, msg)

    def _store_object(self, row: int, msg: Any) -> None:
        for field in self.fields:
            values = np.array(list(getattr(msg, field)), dtype=float)
            self._column(field, values.size)[row] = values

    def result(self) -> dict[str, np.ndarray]:
        """The signal's arrays (N x k, or N for t), in read_bag's order."""
        n = self.n
        order = None
        if self.log_time is not None and n > 1 and (np.diff(self.log_time[:n]) < 0).any():
            order = np.argsort(self.log_time[:n], kind="stable")
        keep = self.valid[:n] if order is None else self.valid[:n][order]
        every = bool(keep.all())

        def final(a: np.ndarray | None) -> np.ndarray:
            if a is None:
                return np.empty((0, EMPTY_COLUMNS))
            a = a[:n] if order is None else a[order]
            if not every:
                return a[keep]
            return a if order is not None or n == len(a) else a.copy()

        return {"t": final(self.t), **self._extra(final), **{f: final(c) for f, c in self.columns.items()}}

    def _extra(self, final: Callable[[np.ndarray | None], np.ndarray]) -> dict[str, np.ndarray]:
        return {}


class _JointRows(_Rows):
    """A JointState topic: t, position, velocity, effort (no check of the values, as before)."""

    fields = ("position", "velocity", "effort")


class _WrenchRows(_Rows):
    """The contact wrench: t and force."""

    fields = ("force",)
    layout_of = staticmethod(cdr.wrench_stamped_layout)
    message_type = "geometry_msgs/msg/WrenchStamped"

    def _store_object(self, row: int, msg: Any) -> None:
        f = msg.wrench.force
        self._column("force", 3)[row] = (f.x, f.y, f.z)


class _PoseRows(_Rows):
    """A pose topic (the end effector's): t and position."""

    fields = ("position",)
    layout_of = staticmethod(cdr.pose_stamped_layout)
    message_type = "geometry_msgs/msg/PoseStamped"

    def _store_object(self, row: int, msg: Any) -> None:
        p = msg.pose.position
        self._column("position", 3)[row] = (p.x, p.y, p.z)


class _CartesianRows(_Rows):
    """Cartesian references as published, each in its own frame: t, frame_id, x, xdot,
    xddot (:func:`~rpp_msgs_py.convert.cartesian_arrays`: absent velocity or acceleration
    is zero; a reference it rejects, e.g. without a point or not finite, has no row)."""

    fields = ("x", "xdot", "xddot")
    layout_of = staticmethod(cdr.cartesian_reference_layout)
    message_type = "trajectory_msgs/msg/MultiDOFJointTrajectory"

    def __init__(self, topic: str, capacity: int, in_order: bool = True) -> None:
        super().__init__(topic, capacity, in_order)
        self.frame = np.zeros(self.capacity, dtype=np.int32)
        self.frame_names: dict[str, int] = {}

    def _grow_extra(self, grow: Callable[[np.ndarray], np.ndarray]) -> None:
        self.frame = grow(self.frame)

    def _frame_code(self, frame_id: str) -> int:
        return self.frame_names.setdefault(frame_id, len(self.frame_names))

    def _store(self, rows: np.ndarray, t: np.ndarray, values: dict[str, np.ndarray | None],
               layout: cdr.CdrLayout) -> None:
        arrays = {f: np.zeros((rows.size, 3)) if v is None else v for f, v in values.items()}
        self.t[rows] = t
        finite = np.ones(rows.size, dtype=bool)
        for field in self.fields:
            self._column(field, 3)[rows] = arrays[field]
            finite &= np.isfinite(arrays[field]).all(axis=1)
        self.valid[rows] = finite
        self.frame[rows] = self._frame_code(layout.frame_id)

    def _store_object(self, row: int, msg: Any) -> None:
        try:
            values = convert.cartesian_arrays(msg, msg.header.frame_id)
        except convert.MessageError:
            self.valid[row] = False
            return
        for field, v in zip(self.fields, values):
            self._column(field, 3)[row] = v
        self.frame[row] = self._frame_code(msg.header.frame_id)

    def _extra(self, final: Callable[[np.ndarray | None], np.ndarray]) -> dict[str, np.ndarray]:
        codes = final(self.frame)
        names = list(self.frame_names)
        if codes.size == 0:
            return {"frame_id": np.empty(0, dtype="<U1")}
        used = [names[c] for c in np.unique(codes)]
        table = np.array(names, dtype=f"<U{max(1, max(len(s) for s in used))}")
        return {"frame_id": table[codes]}


_ROWS: dict[str, type[_Rows]] = {**dict.fromkeys(JOINT_SIGNALS.values(), _JointRows),
                                 "cartesian_reference": _CartesianRows, "contact_wrench": _WrenchRows,
                                 "ee_pose": _PoseRows}


def load_signals(bag: Path, keys: Iterable[str] | None = None) -> dict[str, dict[str, np.ndarray]]:
    """The numeric topics of a run's bag as arrays, for the signal ``keys`` asked for (all
    of :data:`SIGNAL_TOPICS` by default): for the JointState topics t (sim time of the
    header stamp), position, velocity, effort (N x k); for the contact wrench t and force
    (N x 3); for the Cartesian references t, frame_id, x, xdot, xddot (N x 3); for the end
    effector's pose t and position (N x 3). A signal with
    no message has N = 0 (and k = :data:`EMPTY_COLUMNS`).

    Only the requested topics are read, chunk by chunk, straight from the CDR bytes into
    arrays allocated once: time and memory follow what is asked, not the bag's length
    times its topics. The values equal those of the message objects :func:`read_bag`
    gives. A bag that cannot be read (cut short, or written over by another run) raises
    RunError naming it; an unknown key, KeyError."""
    wanted = list(SIGNAL_TOPICS) if keys is None else list(dict.fromkeys(keys))
    unknown = [key for key in wanted if key not in SIGNAL_TOPICS]
    if unknown:
        raise KeyError(f"unknown signal {unknown[0]!r}: the signals are {', '.join(SIGNAL_TOPICS)}")
    try:
        with RawBagReader(bag) as reader:
            counts, in_order = reader.message_counts(), reader.chunks_in_time_order
            rows = {key: _ROWS[key](SIGNAL_TOPICS[key], counts.get(SIGNAL_TOPICS[key], 0), in_order)
                    for key in wanted}
            by_topic = {r.topic: r for r in rows.values()}
            for batch in reader.batches(list(by_topic)):
                by_topic[batch.topic].add(batch)
            return {key: r.result() for key, r in rows.items()}
    except Exception as exc:   # mcap, struct and decoding errors alike: the bag is the problem
        raise RunError(f"cannot read the bag {bag}: {type(exc).__name__}: {exc}") from exc


class RunSignals(Mapping[str, dict[str, np.ndarray]]):
    """The signals of a run's bag (the keys of :data:`SIGNAL_TOPICS`), each read on first
    access by :func:`load_signals` and kept: a run's result costs nothing until a signal
    is used, and then only that signal. :meth:`load` reads several in one pass over the
    bag; ``items()`` and ``values()`` read every one that is missing at once."""

    def __init__(self, bag: str | Path, loaded: Mapping[str, dict[str, np.ndarray]] | None = None) -> None:
        self.bag = Path(bag)
        self._loaded: dict[str, dict[str, np.ndarray]] = dict(loaded or {})

    def load(self, keys: Iterable[str] | None = None) -> "RunSignals":
        """Read the signals ``keys`` (default: all) not read yet, in one pass; returns self."""
        missing = [k for k in (SIGNAL_TOPICS if keys is None else keys) if k not in self._loaded]
        if missing:
            self._loaded.update(load_signals(self.bag, missing))
        return self

    @property
    def loaded(self) -> list[str]:
        """The keys read so far."""
        return list(self._loaded)

    def __getitem__(self, key: str) -> dict[str, np.ndarray]:
        if key not in self._loaded:
            if key not in SIGNAL_TOPICS:
                raise KeyError(key)
            self.load([key])
        return self._loaded[key]

    def __contains__(self, key: object) -> bool:
        return key in SIGNAL_TOPICS

    # identity, not Mapping's item by item comparison (which would read every signal)
    __eq__ = object.__eq__
    __hash__ = object.__hash__

    def __iter__(self) -> Iterator[str]:
        return iter(SIGNAL_TOPICS)

    def __len__(self) -> int:
        return len(SIGNAL_TOPICS)

    def items(self) -> Any:
        return {key: self[key] for key in self.load()}.items()

    def values(self) -> Any:
        return {key: self[key] for key in self.load()}.values()

    def __repr__(self) -> str:
        return f"RunSignals({str(self.bag)!r}, loaded={self.loaded})"


#: The signals of the runs returned and still held, to read before a harness deletes their bags.
_HELD_SIGNALS: "weakref.WeakSet[RunSignals]" = weakref.WeakSet()


def run_signals(bag: Path) -> RunSignals:
    """A finished run's signals, read on first use; a bag that cannot be read is a
    RunError now, as when every signal was read at the end of the run."""
    try:
        RawBagReader(bag).close()
    except Exception as exc:
        raise RunError(f"cannot read the bag {bag}: {type(exc).__name__}: {exc}") from exc
    signals = RunSignals(bag)
    _HELD_SIGNALS.add(signals)
    return signals


def load_signals_under(directory: Path) -> None:
    """Read every signal not yet read of the results still held whose bag is in
    ``directory`` (a harness's temporary directory, about to be deleted)."""
    for signals in list(_HELD_SIGNALS):
        if signals.bag.is_relative_to(directory) and signals.bag.exists():
            signals.load()
