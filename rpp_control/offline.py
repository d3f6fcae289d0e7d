"""Closed-loop runs without DDS: the lockstep loop in plain Python (issue 12, "Sweeps").

``run_offline(scenario)`` builds the simulator, the controller and, when the scenario
names it, the admittance outer loop exactly as the nodes build them (the scenario
checked by :func:`rpp_control.harness.check_parameters`, every parameter coerced by its node's
spec, defaults filled in, then ``sim_config`` / ``controller_model`` / ``controller_config``
/ ``admittance_config``) and runs the lockstep loop of ``rpp_sim`` and ``rpp_controller``
step by step, doing in order what the nodes do for each state:

1. ``rpp_sim`` publishes state k (t_k = k dt; the torque applied over the last step, zeros
   at t = 0) and its contact wrench (at ``publish_rate.contact_wrench``);
2. ``rpp_admittance`` (if any) takes that wrench at its ``rate``, integrates its compliant
   frame and publishes it stamped t_k; ``rpp_controller`` takes the frame if reachable;
3. ``rpp_controller`` answers state k: its law state seeded at the first state
   (``law.initial_state``), the reference from its generator at the stamp's time, or the
   synchronised topic reference stamped t_k, or held at the first measured q; ``law.compute``;
   the command, and reference, error and law state at ``state_publish_rate``;
4. ``rpp_sim`` applies the command (a non-finite one is dropped: the safe behaviour runs,
   counted), steps, and publishes state k + 1; the answer to the state at t = duration
   ends the run ("done"); a diverging step ends it "failed" (the state not advanced).

The values are the nodes' to the bit: the same float64 arithmetic on the same inputs
(stamps rounded to the nanosecond, t = stamp * 1e-9, as on the graph), so q, qdot,
commands and every recorded signal equal a lockstep DDS run's (``test/test_sweep.py``
asserts it). The signals are the arrays :func:`rpp_control.results.load_signals` reads from
a run's bag, with the same keys and shapes.

Refused, with a one-line ValueError saying why (nothing offline could be exact about them):
``rpp_sim.mode: realtime`` (the stepping follows the wall clock), a law or an outer loop
that reads h_e while ``rpp_sim.publish_rate.contact_wrench`` skips states (the DDS run then
answers after a wall-time wait), and a controller synchronised with a reference topic
(``reference.topic_rate`` > 0) that no node of the scenario publishes. Scenarios hold no
mid-run parameter changes (a scenario is start-up values only): live changes through
:class:`~rpp_control.harness.LiveRun` have no offline counterpart.

This module uses no DDS: no rclpy context, node or participant (rclpy is imported as a
module only, by the node modules that own the parameter specs). Used by
:mod:`rpp_control.sweep` for many runs in parallel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from rpp_msgs_py import topics
from rpp_msgs_py.convert import sim_time_ns
from rpp_sim.model import ArmModel, RppModel, load_model
from rpp_sim.sim_node import check_step_related, sim_config
from rpp_sim.sim_node import parameter_specs as sim_specs
from rpp_sim.simulator import DivergenceError, Simulation

from .admittance import AdmittanceState, admittance_step, compliant_frame
from .admittance_node import AdmittanceConfig, admittance_config
from .admittance_node import parameter_specs as admittance_specs
from .controller_node import ControllerConfig, controller_config, controller_model, waits_for_reference
from .controller_node import parameter_specs as controller_specs
from .harness import check_parameters
from .results import RunResult
from .laws import RobotState
from .scenario import Scenario
from .trajectory import CartesianReference, JointReference, Reference, check_reachable, in_space


@dataclass
class OfflineCore:
    """The pieces of a run, built as the nodes build them from a checked scenario:
    each node's complete parameter values (defaults + scenario, coerced by the specs),
    the simulator, the controller's own model and configuration, and the admittance
    outer loop's (None when the scenario runs none)."""

    scenario: Scenario
    duration: float
    sim_values: dict[str, Any]
    controller_values: dict[str, Any]
    sim_model: ArmModel
    sim: Simulation
    controller_model: ArmModel
    config: ControllerConfig
    admittance_values: dict[str, Any] | None = None
    admittance_model: RppModel | None = None
    admittance: AdmittanceConfig | None = None

    @property
    def steps(self) -> int:
        """The steps of the run: N = round(duration / dt), N + 1 states (``rpp_sim``'s count)."""
        return int(round(self.duration / self.sim.config.dt))


def _node_values(specs: list[Any], given: Mapping[str, Any]) -> dict[str, Any]:
    """Every parameter of a node: the given value or the default, coerced by its spec
    (what the node's ParameterTable holds after start-up)."""
    return {s.name: s.coerce(given[s.name] if s.name in given else s.default) for s in specs}


def build_core(checked: Scenario, run_duration: float) -> OfflineCore:
    """The pieces of a run of ``checked`` (a scenario through
    :func:`~rpp_control.harness.check_parameters`) for ``run_duration`` s, built by the
    nodes' own builders from each node's complete values, as each node builds them at
    start-up: what makes a node exit at once (a gain list of the wrong size, a reference
    out of reach) raises here. Raises ValueError, one line naming the scenario and the node."""
    sim_values = _node_values(sim_specs(), checked.node_parameters("rpp_sim"))
    sim_values["duration"] = run_duration          # as the harness sets it
    ctrl_values = _node_values(controller_specs(), checked.node_parameters("rpp_controller"))
    try:                      # the nodes' builders: their errors name the node, as ParameterTable's do
        node = "rpp_sim"
        check_step_related(sim_values)
        sim_model = load_model(sim_values["robot"], sim_values["robot_parameters_file"] or None)
        sim = Simulation(sim_model, sim_config(sim_values, sim_model).validate(sim_model))
        node = "rpp_controller"
        model = controller_model(ctrl_values)
        config = controller_config(ctrl_values, model)
        core = OfflineCore(checked, run_duration, sim_values, ctrl_values, sim_model, sim, model, config)
        if "rpp_admittance" in checked.nodes:
            node = "rpp_admittance"
            adm_values = _node_values(admittance_specs(), checked.node_parameters("rpp_admittance"))
            adm_model = load_model("rpp", adm_values["robot_parameters_file"] or None)
            assert isinstance(adm_model, RppModel)
            core.admittance_values, core.admittance_model = adm_values, adm_model
            core.admittance = admittance_config(adm_values, adm_model)
    except (ValueError, LookupError, OSError) as exc:
        raise ValueError(f"scenario '{checked.name}': {node}: {exc}") from None
    return core


def build_offline(scenario: Scenario | str, duration: float | None = None) -> OfflineCore:
    """The simulator, controller and outer loop of ``scenario`` (a Scenario or a name),
    for ``duration`` s (default: the scenario's). Checks as the harness does
    (:func:`~rpp_control.harness.check_parameters`: unknown names with the closest known
    one, bad values), then as the nodes' builders do (:func:`build_core`); then refuses what
    cannot be reproduced offline (see the module docstring). Raises ValueError, one line
    naming the reason."""
    if isinstance(scenario, str):
        scenario = Scenario.load(scenario)
    checked, run_duration = check_parameters(scenario, duration)
    core = build_core(checked, run_duration)
    sim_values, ctrl_values, config = core.sim_values, core.controller_values, core.config
    name = f"scenario '{checked.name}'"
    if sim_values["mode"] != "lockstep":
        raise ValueError(f"{name}: rpp_sim.mode is {sim_values['mode']}: a real-time run follows the wall clock "
                         "and cannot be reproduced offline (run it over DDS with rpp run)")
    wrench_every_step = sim_values["publish_rate.contact_wrench"] * sim_values["dt"] > 1.0 - 1e-9 \
        or sim_values["publish_rate.contact_wrench"] == 0.0
    readers = ([f"rpp_controller's law '{config.law.name}'"] if config.law.needs_wrench else []) \
        + (["rpp_admittance"] if core.admittance is not None else [])
    if readers and not wrench_every_step:
        raise ValueError(f"{name}: {' and '.join(readers)} read{'s' if len(readers) == 1 else ''} h_e, but "
                         f"rpp_sim.publish_rate.contact_wrench = {sim_values['publish_rate.contact_wrench']:g} Hz "
                         "skips states (the DDS run then answers after a wall-time wait): offline runs need the "
                         "wrench every step (0)")
    synced = waits_for_reference(ctrl_values, config.reference, sim_realtime=False)   # lockstep only
    if synced and core.admittance is None:
        raise ValueError(f"{name}: rpp_controller waits for a reference on {topics.REFERENCE_COMMAND} or "
                         f"{topics.CARTESIAN_REFERENCE_COMMAND} (reference.topic_rate > 0) that no node of the "
                         "scenario publishes: an offline run has no such publisher")
    if core.steps < 1:
        raise ValueError(f"{name}: the run of {run_duration:g} s is shorter than half a step "
                         f"(dt = {sim_values['dt']:g} s)")
    return core


@dataclass
class OfflineResult(RunResult):
    """What an offline run produced: the RunResult of a DDS run without a bag (``bag`` is
    None): ``status`` as the simulator reports it (status, steps, t, reason, counts; the
    real-time factor of the offline loop), the wall time of the loop, and the signals as
    :func:`~rpp_control.results.load_signals` reads them from a bag (``t``, ``q``,
    ``qdot``, ``effort``, ``command``, ``error``, ``q_d`` as properties). ``joint_names``
    and ``error_axes`` (the joints, or frame 0's x, y, z for an operational-space law) name
    the columns of the per-axis figures."""

    joint_names: tuple[str, ...] = ()
    error_axes: tuple[str, ...] = ()

    def summary(self) -> dict[str, Any]:
        """:meth:`RunResult.summary`'s keys and values (no ``bag``), with the reason of a
        failed run and the saturation and safe-behaviour counts. A run that answered no state
        has NaN figures."""
        if len(self.command) and len(self.error):
            out = super().summary()
        else:
            sim_time = self.steps * float(self.scenario.parameters["rpp_sim"].get("dt", 1e-3))
            out = {"scenario": self.scenario.name, "status": self.status["status"], "steps": self.steps,
                   "sim_time_s": sim_time, "wall_time_s": self.wall_time,
                   "real_time_factor": sim_time / self.wall_time if self.wall_time > 0 else float("nan"),
                   "final_error": [], "max_error": [], "max_torque": [],
                   "dropped_commands": self.status.get("dropped_commands", 0)}
        out.pop("bag", None)
        out.update(reason=self.status.get("reason", ""), saturated_steps=self.status.get("saturated_steps", 0),
                   safe_behavior_steps=self.status.get("safe_behavior_steps", 0))
        return out


def _times(stamps: list[int]) -> np.ndarray:
    """Stamps' times as :func:`rpp_control.results.load_signals` reads them, sec + 1e-9 nanosec
    (the same float64 operations, vectorised)."""
    sec, nanosec = np.divmod(np.array(stamps, dtype=np.int64), 1_000_000_000)
    return sec.astype(float) + 1e-9 * nanosec.astype(float) if stamps else np.array([])


class _Recorded:
    """One JointState topic as the bag gives it back: per message the stamp and the
    position, velocity and effort fields (each present in every message of the topic, or
    empty in all)."""

    def __init__(self, stamps: list[int] | None = None, position: list[Any] | None = None,
                 velocity: list[Any] | None = None, effort: list[Any] | None = None) -> None:
        self.stamps: list[int] = stamps or []
        self.fields: tuple[list[Any], list[Any], list[Any]] = (position or [], velocity or [], effort or [])

    def add(self, stamp: int, position: Any = (), velocity: Any = (), effort: Any = ()) -> None:
        self.stamps.append(stamp)
        self.fields[0].append(position)
        self.fields[1].append(velocity)
        self.fields[2].append(effort)

    def arrays(self) -> dict[str, np.ndarray]:
        """t and the fields, shaped as load_signals shapes them: (messages, values), (messages, 0)
        for an empty field, (0, 3) without messages."""
        def column(rows: list[Any]) -> np.ndarray:
            if not rows:
                return np.empty((0, 3))
            if len(rows[0]) == 0:
                return np.empty((len(rows), 0))
            return np.array(rows, dtype=float)
        return {"t": _times(self.stamps),
                **{name: column(rows) for name, rows in zip(("position", "velocity", "effort"), self.fields)}}


def _columns(rows: list[tuple[Any, ...]], n: int) -> list[list[Any]]:
    """The n columns of a list of n-tuples."""
    return [list(column) for column in zip(*rows)] if rows else [[] for _ in range(n)]


def run_offline(scenario: Scenario | str, duration: float | None = None) -> OfflineResult:
    """Run ``scenario`` (a Scenario or a name) for ``duration`` s of sim time (default: the
    scenario's) as the lockstep DDS graph runs it, without DDS (see the module docstring);
    bit for bit the same signals. Raises ValueError (one line) for a scenario refused by
    :func:`build_offline`; a run that diverges returns with status "failed" and the reason."""
    return run_core(build_offline(scenario, duration))


def run_core(core: OfflineCore) -> OfflineResult:
    """Run a freshly built :class:`OfflineCore` to its end (once: the simulator is stepped)."""
    sim, model, cfg = core.sim, core.controller_model, core.config
    law, gains, options, generator = cfg.law, cfg.gains, cfg.options, cfg.reference
    sv, cv = core.sim_values, core.controller_values
    nq, n_steps = sim.model.nq, core.steps
    wrench_throttle = topics.SimTimeThrottle(sv["publish_rate.contact_wrench"])
    state_throttle = topics.SimTimeThrottle(cv["state_publish_rate"])
    reference_throttle = topics.SimTimeThrottle(cv["reference.topic_rate"])
    synced = waits_for_reference(cv, generator, sim_realtime=False)
    needs_wrench = law.needs_wrench
    adm, adm_model, adm_values = core.admittance, core.admittance_model, core.admittance_values or {}
    adm_throttle = topics.SimTimeThrottle(adm_values.get("rate", 0.0))
    adm_state_throttle = topics.SimTimeThrottle(adm_values.get("state_publish_rate", 0.0))
    adm_state: AdmittanceState | None = None
    adm_nominal: CartesianReference | None = None

    references, errors, law_states, adm_states = _Recorded(), _Recorded(), _Recorded(), _Recorded()
    wrench_stamps: list[int] = []
    wrench_forces: list[np.ndarray] = []
    frame_stamps: list[int] = []
    frames: list[CartesianReference] = []
    topic_references: dict[int, Reference] = {}
    status: dict[str, Any] = {"status": "running", "reason": "", "dropped_commands": 0, "safe_behavior_steps": 0}

    law_state: Any = None
    seeded = False
    topic_reference: Reference | None = None
    tau_applied = np.zeros(nq)
    brake = sv["timeout_behavior"] == "brake"
    # The hot path, lean: a step costs some 40 us, most of it Simulation.step; the states and
    # commands are kept as tuples (stamp, fields) and turned into arrays at the end.
    states: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
    answers: list[tuple[int, np.ndarray]] = []
    add_state, add_answer = states.append, answers.append
    wrench_every = sv["publish_rate.contact_wrench"] == 0.0
    wrench_due, state_due, compute, space = wrench_throttle.due, state_throttle.due, law.compute, law.space
    started = time.perf_counter()
    while True:
        # rpp_sim: the state (and its wrench)
        stamp = sim_time_ns(sim.t)
        q, qdot = sim.q, sim.qdot
        add_state((stamp, q, qdot, tau_applied))
        h_e_published: np.ndarray | None = None
        if wrench_every or wrench_due(stamp):
            h_e_published = sim.contact_wrench()
            wrench_stamps.append(stamp)
            wrench_forces.append(h_e_published)
        t = stamp * 1e-9
        # rpp_admittance: the compliant frame answering this wrench
        if adm is not None and h_e_published is not None and adm_throttle.due(stamp):
            assert adm_model is not None
            if adm_state is None or t < adm_state.t:
                adm_state = AdmittanceState(t, np.zeros(3), np.zeros(3))
            nominal = adm.reference.sample(t) if adm.reference is not None else adm_nominal
            if nominal is None:      # AdmittanceNode._hold_nominal: the home pose
                adm_nominal = nominal = CartesianReference(adm_model.ee_position(np.zeros(3)).copy(), np.zeros(3),
                                                           np.zeros(3))
            x_d = in_space(adm_model, nominal, "operational")
            assert isinstance(x_d, CartesianReference)
            adm_state = admittance_step(adm.gains, adm_state, t, h_e_published)
            x_t = compliant_frame(x_d, adm_state, adm.gains, h_e_published)
            frame = CartesianReference(np.array([float(v) for v in x_t.x]), np.array([float(v) for v in x_t.xdot]),
                                       np.array([float(v) for v in x_t.xddot]))
            frame_stamp = sim_time_ns(t)
            frame_stamps.append(frame_stamp)
            frames.append(frame)
            if adm_state_throttle.due(stamp):
                adm_states.add(stamp, adm_state.z, adm_state.zdot)
            try:                 # ControllerNode._on_cartesian_reference
                check_reachable(model, frame.x[None, :], "the Cartesian reference")  # type: ignore[arg-type]
                topic_references[frame_stamp] = frame
            except ValueError as exc:
                status["dropped_reference"] = str(exc)
        # rpp_controller: the answer to this state
        if synced and reference_throttle.due(stamp):
            if stamp not in topic_references:
                why = status.pop("dropped_reference", "")
                status.update(status="failed", reason=f"no reference on {topics.CARTESIAN_REFERENCE_COMMAND} answering "
                              f"the state at t = {t:.3f} s" + (f" (dropped: {why})" if why else "")
                              + ": the DDS run stops for want of a command")
                break
            topic_reference = topic_references.pop(stamp)
        state = RobotState(t, q, qdot, h_e_published if needs_wrench and h_e_published is not None else np.zeros(3))
        if not seeded:
            law_state, seeded = law.initial_state(model, state, gains, options), True
        if generator is not None:
            ref = in_space(model, generator.sample(t), space)
        else:
            if topic_reference is None:
                topic_reference = JointReference(q.copy(), np.zeros_like(q), np.zeros_like(q))   # hold
            ref = in_space(model, topic_reference, space)
        try:
            out = compute(model, state, ref, gains, options, law_state)
        except Exception as exc:  # noqa: BLE001 - the DDS run stops without a command too
            status.update(status="failed", reason=f"rpp_controller: {type(exc).__name__}: {exc}")
            break
        law_state = out.internal
        tau = np.ascontiguousarray(out.tau, dtype="<f8")       # the command's CDR float64
        add_answer((stamp, tau))
        if state_due(stamp):
            p, v, a = (ref.q, ref.qdot, ref.qddot) if isinstance(ref, JointReference) else (ref.x, ref.xdot, ref.xddot)
            references.add(stamp, p, v, a)
            errors.add(stamp, out.error, out.error_dot)
            own = law.published_state(model, options, law_state)
            if own is not None:
                law_states.add(stamp, own[1])
        # rpp_sim: the command taken (a malformed one is dropped), applied, the step
        if sim.step_count >= n_steps:
            status["dropped_commands"] += int(tau.shape != (nq,) or not np.isfinite(tau).all())
            status["status"] = "done"          # the answer to the state at t = duration ends the run
            break
        try:
            try:
                tau_applied = sim.step(tau)    # refuses a command of the wrong size or not finite, changing nothing
            except ValueError:                 # dropped: this step runs the safe behaviour
                status["dropped_commands"] += 1
                status["safe_behavior_steps"] += 1
                tau_applied = sim.step(-sv["brake_damping"] * sim.qdot if brake else np.zeros(nq))
        except DivergenceError as exc:         # the state was not advanced: nothing more is published
            status.update(status="failed", reason=str(exc))
            break
    wall = time.perf_counter() - started
    joint_states = _Recorded(*_columns(states, 4))
    command_stamps, efforts = _columns(answers, 2)
    commands = _Recorded(command_stamps, [()] * len(efforts), [()] * len(efforts), efforts)   # efforts only
    status.pop("dropped_reference", None)
    status.update(steps=sim.step_count, t=sim.t, saturated_steps=sim.saturated_steps, stale_command_steps=0,
                  stale_commands=0,
                  real_time_factor=round(sim.step_count * sim.config.dt / wall, 4) if wall > 0 else 0.0)
    signals = {"joint_states": joint_states.arrays(), "effort_command": commands.arrays(),
               "controller_reference": references.arrays(), "controller_error": errors.arrays(),
               "controller_state": law_states.arrays(), "admittance_state": adm_states.arrays()}
    signals["cartesian_reference"] = {
        "t": _times(frame_stamps), "frame_id": np.array([topics.FRAME0] * len(frames)),
        **{key: np.array([getattr(f, key) for f in frames]).reshape(-1, 3) for key in ("x", "xdot", "xddot")}}
    signals["contact_wrench"] = {"t": _times(wrench_stamps),
                                 "force": np.array(wrench_forces).reshape(-1, 3)}
    joint_names = tuple(sim.model.joint_names)
    return OfflineResult(core.scenario, None, status, wall, signals,  # type: ignore[arg-type]  # no bag
                         joint_names=joint_names,
                         error_axes=joint_names if law.space == "joint" else tuple(topics.FRAME0_AXES))
