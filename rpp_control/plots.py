"""``rpp plot BAG [-o FILE]``: the report's figure grid for the run a bag holds.

:func:`plot_run` reads a run's MCAP bag (:func:`~rpp_control.results.load_signals` plus a few
side topics) and returns a :class:`matplotlib.figure.Figure` (built without pyplot: no global
state, any process, the Agg canvas when saved) laid out as the report's figures are: one column
per joint (or per frame-0 axis), sim time on every x axis, one row per quantity:

- joint-space reference: q and q_d, the error q_d - q, the applied torque (``/joint_states``
  effort; the commanded one dashed where it differs, e.g. under saturation), per joint;
- operational-space reference: x vs x_d per frame-0 axis (x from ``/rpp/ee_pose``, or the
  FK of q), the error x_d - x, the applied torques;
- interaction (a wall, a law that reads h_e, the admittance loop): x vs x_d with the wall
  (force control: x vs x_F, the position the inner loop tracks), for admittance the compliant
  frame x_t, the law's error, the contact force h_e with f_d (force laws) and the analytic rest
  force (:mod:`rpp_control.rest_points`), the torques;
- adaptive: the estimate pi_hat in one panel below, the true values dashed on the 1-DoF link.

What kind of run a bag holds is read from its topics (the names of the controller's reference
and state, the admittance state, the contact force); parameters (law, gains, wall) come, in
increasing priority, from the nodes' defaults, the scenario (given, in the run metadata, or the
built-in one the bag is named after), the run metadata
(``rpp_msgs_py.bag_reader.read_run_metadata``) and the ``/parameter_events`` the
recorder kept (the live changes, and any declaration it received), so that live gain changes
show as final values.
"""

from __future__ import annotations

import argparse
import re
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence, cast

import numpy as np

if TYPE_CHECKING:      # matplotlib is imported where a figure is drawn: ``rpp run`` and the rest never load it
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: Output formats by file extension.
FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
FRAME0_AXES = ("x", "y", "z")
JOINT_LAWS = ("joint_pd", "inverse_dynamics", "adaptive")
OPERATIONAL_LAWS = ("operational_pd", "operational_inverse_dynamics")
INTERACTION_LAWS = ("compliance", "impedance", "force", "parallel")
FORCE_LAWS = ("force", "parallel")
#: Fallback joint types (the bag's /robot_description says, when it is there).
_JOINT_TYPES = {"theta1": "revolute", "d2": "prismatic", "d3": "prismatic", "q": "revolute"}
MIN_SPAN = 1e-6        # smallest y range shown (m, rad, N, N m): thinner ones are flat lines
MAX_POINTS = 4000      # per line: longer signals are decimated by min/max buckets (envelopes kept)

_MEASURED: dict[str, Any] = dict(color="C0", lw=1.4)
_REFERENCE: dict[str, Any] = dict(color="C1", lw=1.2, ls="--")
_EXTRA: dict[str, Any] = dict(color="C2", lw=1.1, ls="-.")
_WALL: dict[str, Any] = dict(color="0.35", lw=1.0, ls=":")


# --- what a bag holds ----------------------------------------------------------------------------

@dataclass
class RunData:
    """A run read back from its bag: signals (as :func:`~rpp_control.results.load_signals`),
    topic names, end-effector positions, and what is known of its scenario and parameters.

    ``params`` maps node name (``rpp_sim``, ``rpp_controller``, ``rpp_admittance``) to its
    parameter values (the nodes' defaults, overlaid by the scenario's, the run metadata's and the
    recorded /parameter_events); ``sources`` says which of those the bag had (``scenario: given``,
    ``scenario: run metadata``, ``scenario: built-in <name> (by the bag's name)``, ``parameters: run
    metadata``, ``parameters: parameter events``, or ``topics only``); ``laws`` every law the
    controller ran, in order.
    """

    bag: Path
    name: str
    description: str
    signals: dict[str, dict[str, np.ndarray]]
    joint_names: tuple[str, ...]
    joint_types: dict[str, str]
    reference_names: tuple[str, ...]
    state_names: tuple[str, ...]
    x_t: np.ndarray                       # times of x (s)
    x: np.ndarray                         # end-effector position in frame 0 (N x 3), empty for the link
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)
    laws: list[str] = field(default_factory=list)
    scenario: Any = None                  # a Scenario with the parameters above, for rest_points

    # -- parameters ---
    def param(self, node: str, name: str, default: Any = None) -> Any:
        return self.params.get(node, {}).get(name, default)

    @property
    def law(self) -> str | None:
        return self.param("rpp_controller", "controller") or (self.laws[-1] if self.laws else None)

    @property
    def robot(self) -> str:
        return "link1dof" if self.joint_names == ("q",) else str(self.param("rpp_sim", "robot", "rpp"))

    @property
    def duration(self) -> float:
        """Sim time the run covered: the last state's stamp plus one step."""
        t = self.signals["joint_states"]["t"]
        return float(t[-1] + float(self.param("rpp_sim", "dt", 1e-3))) if len(t) else 0.0

    # -- the kind of run, from the topics first ---
    @property
    def space(self) -> str:
        """``joint`` or ``operational``: the space of the controller's reference and error."""
        if self.reference_names:
            return "operational" if tuple(self.reference_names) == FRAME0_AXES else "joint"
        law = self.law
        if law in OPERATIONAL_LAWS + INTERACTION_LAWS:
            return "operational"
        return "joint"

    @property
    def force_law(self) -> bool:
        return bool(self.state_names) and all(n.startswith("x_F.") for n in self.state_names) \
            or self.law in FORCE_LAWS

    @property
    def adaptive(self) -> bool:
        return bool(self.state_names) and not self.force_law or self.law == "adaptive"

    @property
    def admittance(self) -> bool:
        return len(self.signals["admittance_state"]["t"]) > 0 or "rpp_admittance" in self.params

    @property
    def wall(self) -> dict[str, Any] | None:
        if not self.param("rpp_sim", "wall.enabled", False):
            return None
        return {k: self.param("rpp_sim", f"wall.{k}") for k in ("axis", "position", "side", "stiffness")}

    @property
    def interaction(self) -> bool:
        force = self.signals["contact_wrench"]["force"]
        touched = force.size > 0 and bool(np.any(np.abs(force) > 0.0))
        return (self.law in INTERACTION_LAWS or self.admittance or self.wall is not None or touched
                or self.force_law)

    @property
    def link(self) -> bool:
        return self.robot == "link1dof"

    def unit(self, joint: str) -> str:
        return "m" if self.joint_types.get(joint) == "prismatic" else "rad"

    def torque_unit(self, joint: str) -> str:
        return "N" if self.joint_types.get(joint) == "prismatic" else "N m"


def _run_metadata(bag: Path) -> dict[str, Any] | None:
    """:func:`rpp_msgs_py.bag_reader.read_run_metadata` of a complete bag, ``{"scenario":
    dict | None, "parameters": {node: {param: value}}, ...}``; None when its records do not
    decode (a bag another tool wrote), so that the scenario and /parameter_events stand alone."""
    from rpp_msgs_py.bag_reader import read_run_metadata

    try:
        return read_run_metadata(bag)
    except ValueError:         # BagError, or a parameter value that is not JSON
        return None


def _scenario_from(spec: Any) -> Any:
    """A Scenario from a Scenario, a name or path, or a mapping (the run metadata's)."""
    from .scenario import Scenario

    if spec is None or isinstance(spec, Scenario):
        return spec
    if isinstance(spec, Mapping):
        data = dict(spec)
        try:
            return Scenario.from_mapping(data, default_name=str(data.get("name", "scenario")))
        except (ValueError, TypeError):      # a mapping the Scenario schema refuses: keep what reads
            params: dict[str, dict[str, Any]] = {"rpp_sim": {}, "rpp_controller": {}}
            for node in ("rpp_sim", "rpp_controller", "rpp_admittance"):
                section = data.get(node)
                values = section.get("ros__parameters") if isinstance(section, Mapping) else None
                if isinstance(values, Mapping):
                    params[node] = dict(values)
            try:
                duration = float(data.get("duration") or 1.0)
            except (TypeError, ValueError):
                duration = 1.0
            return Scenario(str(data.get("name", "scenario")), duration, str(data.get("description", "")), params)
    return Scenario.load(spec)


def _scenario_named_like(bag: Path) -> Any:
    """The built-in scenario a bag is named after (``runs/<name>.mcap``, the harness's
    ``<name>_<n>.mcap``), or None."""
    from .scenario import Scenario, available_scenarios

    names = set(available_scenarios())
    for candidate in (bag.stem, re.sub(r"_\d+$", "", bag.stem)):
        if candidate in names:
            return Scenario.load(candidate)
    return None


def _defaults(nodes: Sequence[str]) -> dict[str, dict[str, Any]]:
    from rpp_sim.sim_node import parameter_specs as sim_specs

    from .admittance_node import parameter_specs as admittance_specs
    from .controller_node import parameter_specs as controller_specs

    specs = {"rpp_sim": sim_specs, "rpp_controller": controller_specs, "rpp_admittance": admittance_specs}
    return {node: {s.name: s.default for s in specs[node]()} for node in nodes if node in specs}


def _parameter_events(messages: Sequence[Any]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Final parameter values per node from /parameter_events, and the controller's laws in order."""
    from rclpy.parameter import parameter_value_to_python

    values: dict[str, dict[str, Any]] = {}
    laws: list[str] = []
    for _, event in messages:
        node = event.node.lstrip("/")
        for p in list(event.new_parameters) + list(event.changed_parameters):
            value = parameter_value_to_python(p.value)
            if isinstance(value, tuple):
                value = list(value)
            values.setdefault(node, {})[p.name] = value
            if node == "rpp_controller" and p.name == "controller" and (not laws or laws[-1] != value):
                laws.append(str(value))
    return values, laws


def _joint_types(urdf: str) -> dict[str, str]:
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError:
        return {}
    return {j.get("name", ""): j.get("type", "") for j in root.iter("joint") if j.get("type") != "fixed"}


def load_run(bag: str | Path, scenario: Any = None, *,
             signals: dict[str, dict[str, np.ndarray]] | None = None) -> RunData:
    """Read a run's bag. ``scenario`` (a Scenario, name or path) supplies the description and
    parameters where the bag's metadata does not; ``signals``, when the caller already has
    them (a :class:`~rpp_control.results.RunResult`'s), saves reading them again. A bag
    that is truncated or whose bytes do not read back (a chunk failing its CRC) raises
    :class:`~rpp_msgs_py.bag.BagError`, one line with the recovery command."""
    from rpp_msgs_py import topics
    from rpp_msgs_py.bag import BagError
    from rpp_msgs_py.bag_reader import first_messages, read_bag

    from .results import RunError, load_signals
    from .scenario import Scenario

    bag = Path(bag)
    if not bag.is_file():
        raise FileNotFoundError(f"no bag {bag}")
    if signals is None:
        try:
            signals = load_signals(bag)
        except RunError as error:        # the bag's own error, rather than the harness's wrapping of it
            if isinstance(error.__cause__, BagError):
                raise error.__cause__ from None
            raise
    side = read_bag(bag, topics=[topics.PARAMETER_EVENTS, topics.ROBOT_DESCRIPTION])   # a few messages
    first = first_messages(bag, [topics.CONTROLLER_REFERENCE, topics.CONTROLLER_STATE])

    def names(topic: str) -> tuple[str, ...]:
        return tuple(first[topic].name) if topic in first else ()

    meta = _run_metadata(bag)
    sources: list[str] = []
    scen = _scenario_from(scenario)
    if scen is not None:
        sources.append("scenario: given")
    elif meta and meta.get("scenario"):
        scen = _scenario_from(meta["scenario"])
        sources.append("scenario: run metadata")
    else:
        scen = _scenario_named_like(bag)
        if scen is not None:
            sources.append(f"scenario: built-in {scen.name} (by the bag's name)")

    events, laws = _parameter_events(side.get(topics.PARAMETER_EVENTS, []))
    # node names: "/rpp_controller" in the metadata records, "rpp_controller" in a scenario
    meta_params = {str(n).lstrip("/"): dict(v) for n, v in ((meta or {}).get("parameters") or {}).items()
                   if isinstance(v, Mapping)}
    nodes = ["rpp_sim", "rpp_controller"]
    if ((scen is not None and "rpp_admittance" in scen.nodes) or "rpp_admittance" in meta_params
            or "rpp_admittance" in events or len(signals["admittance_state"]["t"])):
        nodes.append("rpp_admittance")
    params = _defaults(nodes)
    for layer in ((scen.parameters if scen is not None else {}), meta_params, events):
        for node, values in layer.items():
            if node in params:
                params[node].update(values)
    if meta_params:
        sources.append("parameters: run metadata")
    if events:
        sources.append("parameters: parameter events")
    if not (scen is not None or meta_params or events):
        sources.append("topics only")
        params["rpp_controller"].pop("controller", None)     # a default would be a guess: tell by the topics

    urdf = side.get(topics.ROBOT_DESCRIPTION, [])
    types = _joint_types(urdf[0][1].data) if urdf else {}
    n_joints = signals["joint_states"]["position"].shape[1] if signals["joint_states"]["position"].ndim == 2 else 0
    joint_names = tuple(types)[:n_joints] if len(types) >= n_joints > 0 else ()
    reference_names = names(topics.CONTROLLER_REFERENCE)
    if not joint_names:
        joint_names = (reference_names if reference_names and reference_names != FRAME0_AXES
                       else (("q",) if n_joints == 1 else ("theta1", "d2", "d3")[:n_joints]))
    joint_types = {j: types.get(j) or _JOINT_TYPES.get(j, "revolute") for j in joint_names}

    poses = signals["ee_pose"] if "ee_pose" in signals else {"t": np.zeros(0)}
    if len(poses["t"]) >= 2:
        x_t, x = poses["t"], poses["position"]
    elif n_joints == 3 and len(signals["joint_states"]["t"]):
        from rpp_sim.model import RppModel, load_model

        model = cast(RppModel, load_model("rpp", params["rpp_sim"].get("robot_parameters_file") or None))
        x_t = signals["joint_states"]["t"]
        x = np.array([model.ee_position(q) for q in signals["joint_states"]["position"]])
    else:
        x_t, x = np.zeros(0), np.zeros((0, 3))

    name = scen.name if scen is not None else bag.stem
    description = scen.description if scen is not None else ""
    full = Scenario(name, scen.duration if scen is not None else 1.0, description,
                    {node: dict(values) for node, values in params.items()})
    controller = full.parameters["rpp_controller"].get("controller")
    return RunData(bag, name, description, signals, joint_names, joint_types, reference_names,
                   names(topics.CONTROLLER_STATE), x_t, x, params, sources,
                   laws or ([str(controller)] if controller else []), full)


# --- numbers shown on the figure -------------------------------------------------------------------

def _fmt(value: Any) -> str:
    if isinstance(value, (list, tuple, np.ndarray)):
        v = list(np.asarray(value, dtype=float).reshape(-1)) if len(value) else []
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def key_parameters(run: RunData) -> list[str]:
    """The law and its main gains and options (what the figure title shows), then the
    simulator's and outer loop's settings that shape the run."""
    law = run.law
    out: list[str] = []
    if not law:
        out.append(f"law unknown (no parameters in the bag: a {run.space}-space reference"
                   + (", adaptive" if run.adaptive else "") + (", contact" if run.interaction else "") + ")")
    else:
        from .laws import LAWS

        spec = LAWS.get(law)
        head = f"law {law}" + (f" (switched: {' -> '.join(run.laws)})" if len(run.laws) > 1 else "")
        out.append(head)
        if spec is not None:
            options = {o.name: run.param("rpp_controller", f"{law}.{o.name}", o.default) for o in spec.options}
            by_frequency = options.get("tuning") == "natural_frequency"
            by_ratio = options.get("damping") == "ratio"
            for g in spec.gains:
                if g.name in ("pi_initial", "integral_limit"):
                    continue
                if g.name in ("omega_n",) and not by_frequency:
                    continue
                if g.name == "zeta" and not (by_frequency or by_ratio):
                    continue
                if g.name == "kd" and by_ratio or g.name in ("kp", "kd") and by_frequency:
                    continue
                value = run.param("rpp_controller", f"{law}.{g.name}", g.default)
                if g.name in ("f_d", "kf", "ki") and not np.any(np.asarray(value, dtype=float)):
                    continue
                out.append(f"{g.name} {_fmt(value)}")
            for o in spec.options:
                if options[o.name] != o.default or o.name == "gravity_compensation":
                    out.append(f"{o.name} {_fmt(options[o.name])}")
    scale = run.param("rpp_controller", "model_mass_scale") or []
    if len(scale) and np.any(np.asarray(scale, dtype=float) != 1.0):
        out.append(f"model mass scale {_fmt(scale)}")
    limit = run.param("rpp_sim", "torque_limit") or []
    if len(limit) and np.any(np.asarray(limit, dtype=float) > 0):
        out.append(f"torque limit {_fmt(limit)}")
    if run.param("rpp_sim", "disturbance.kind", "none") not in ("none", None):
        out.append(f"disturbance {run.param('rpp_sim', 'disturbance.kind')} "
                   f"{_fmt(run.param('rpp_sim', 'disturbance.amplitude'))} at "
                   f"{_fmt(run.param('rpp_sim', 'disturbance.omega'))} rad/s")
    wall = run.wall
    if wall is not None:
        side = ">=" if wall["side"] == "above" else "<="
        out.append(f"wall {wall['axis']} {side} {_fmt(wall['position'])} m, K {_fmt(wall['stiffness'])} N/m")
    if run.admittance:
        out.append("outer loop " + ", ".join(f"{k} {_fmt(run.param('rpp_admittance', k))}"
                                             for k in ("m_t", "k_dt", "k_pt") if run.param("rpp_admittance", k)
                                             is not None))
    return out


def true_link_parameters(run: RunData) -> dict[str, float]:
    """The 1-DoF link's dynamic parameters, by the adaptive law's names: I, F, G = m g d."""
    from rpp_sim.description import Link1DofParameters

    link = Link1DofParameters.from_yaml(run.param("rpp_sim", "robot_parameters_file") or None)
    return {"I": link.inertia, "F": link.viscous, "G": link.mass * link.g * link.com_distance}


def predicted_rest(run: RunData) -> Any:
    """:func:`rpp_control.rest_points.predict_run` for this run (None when it has no balance)."""
    if not run.interaction or run.link:
        return None
    try:
        from .rest_points import predict_run

        return predict_run(run.scenario, run.duration)
    except Exception:       # parameters the prediction cannot read (a bag of topics only)
        return None


# --- drawing ------------------------------------------------------------------------------------

def _decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most about ``max_points`` samples, keeping each bucket's min and max (a spike survives)."""
    n = len(t)
    if n <= max_points:
        return t, y
    size = int(np.ceil(2 * n / max_points))
    m = n // size * size
    blocks = y[:m].reshape(-1, size)
    base = np.arange(0, m, size)
    idx = np.unique(np.concatenate([[0], base + blocks.argmin(axis=1), base + blocks.argmax(axis=1),
                                    np.arange(m, n), [n - 1]]).astype(int))
    return t[idx], y[idx]


def _line(ax: Axes, t: np.ndarray, y: np.ndarray, label: str, style: Mapping[str, Any]) -> None:
    if len(t) == 0 or len(y) == 0:
        return
    td, yd = _decimate(np.asarray(t, dtype=float), np.asarray(y, dtype=float))
    ax.plot(td, yd, label=label, **style)


def _finish(ax: Axes, title: str, ylabel: str, legend: bool = True) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if not ax.lines:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="0.5")
    elif legend:
        ax.legend(fontsize=8, loc="best")
    _min_span(ax)


def _min_span(ax: Axes, span: float = MIN_SPAN) -> None:
    """Widen a y range thinner than ``span`` (a constant, or rounding noise of 1e-17) around
    its middle, so that a flat signal reads as flat instead of as magnified noise."""
    lo, hi = ax.get_ylim()
    mid = 0.5 * (lo + hi)
    span = max(span, 1e-3 * abs(mid))          # and a thousandth of the value itself
    if hi - lo < span:
        mid = 0.0 if abs(mid) < span else mid
        ax.set_ylim(mid - span / 2, mid + span / 2)
    ax.ticklabel_format(axis="y", useOffset=False)


def _column(a: np.ndarray, i: int) -> np.ndarray:
    return a[:, i] if a.ndim == 2 and a.shape[1] > i else np.zeros(0)


@dataclass
class Row:
    """A row of the grid: ``draw(ax, i)`` for each column i, or ``wide`` (one panel, ``draw(ax, 0)``)."""

    key: str
    draw: Callable[[Axes, int], None]
    wide: bool = False


def _rows(run: RunData) -> list[Row]:
    s = run.signals
    js, ref, err = s["joint_states"], s["controller_reference"], s["controller_error"]
    joints = run.joint_names
    law = run.law or "?"
    rows: list[Row] = []
    operational = run.space == "operational"
    wall = run.wall
    rest = predicted_rest(run)
    wall_axis = FRAME0_AXES.index(wall["axis"]) if wall is not None else None

    # reference x_d of the motion (admittance: the outer loop's nominal x_d = x_t + z)
    x_d_t, x_d = ref["t"], ref["position"]
    frames = s["cartesian_reference"]
    if run.admittance and len(frames["t"]) and len(s["admittance_state"]["t"]):
        z = s["admittance_state"]
        x_d_t = frames["t"]
        x_d = frames["x"] + np.column_stack([np.interp(frames["t"], z["t"], z["position"][:, i]) for i in range(3)])

    def joint_q(ax: Axes, i: int) -> None:
        j = joints[i]
        _line(ax, js["t"], _column(js["position"], i), "q", _MEASURED)
        _line(ax, ref["t"], _column(ref["position"], i), "q_d", _REFERENCE)
        _finish(ax, f"{j}: q and q_d", f"{j} [{run.unit(j)}]")

    def joint_error(ax: Axes, i: int) -> None:
        j = joints[i]
        _line(ax, err["t"], _column(err["position"], i), "q_d - q", _MEASURED)
        ax.axhline(0.0, **_WALL)
        _finish(ax, f"{j}: error q_d - q", f"q_d - q [{run.unit(j)}]", legend=False)

    def x_panel(ax: Axes, i: int) -> None:
        a = FRAME0_AXES[i]
        _line(ax, run.x_t, _column(run.x, i), "x", _MEASURED)
        if run.force_law and law == "force":
            state = s["controller_state"]
            _line(ax, state["t"], _column(state["position"], i), "x_F", _REFERENCE)
            title = f"{a}: x vs x_d = x_F"
        else:
            _line(ax, x_d_t, _column(x_d, i), "x_d", _REFERENCE)
            if run.force_law:       # parallel: the inner loop rests at x_d + x_F
                state = s["controller_state"]
                x_f = np.interp(state["t"], ref["t"], _column(ref["position"], i)) + _column(state["position"], i) \
                    if len(ref["t"]) and len(state["t"]) else np.zeros(0)
                _line(ax, state["t"], x_f, "x_d + x_F", _EXTRA)
            title = f"{a}: x vs x_d"
        if wall is not None and wall_axis == i:
            ax.axhline(float(wall["position"]), label="wall", **_WALL)
        if rest is not None and FRAME0_AXES.index(rest.axis) == i:
            ax.axhline(rest.position, color="C3", lw=0.9, ls=(0, (1, 2)), label="predicted rest")
        _finish(ax, title, f"{a} [m]")

    def x_t_panel(ax: Axes, i: int) -> None:
        a = FRAME0_AXES[i]
        _line(ax, frames["t"], _column(frames["x"], i), "x_t", _MEASURED)
        _line(ax, x_d_t, _column(x_d, i), "x_d", _REFERENCE)
        _line(ax, run.x_t, _column(run.x, i), "x", dict(color="0.55", lw=0.9))
        _finish(ax, f"{a}: compliant frame x_t", f"x_t,{a} [m]")

    def x_error(ax: Axes, i: int) -> None:
        a = FRAME0_AXES[i]
        what = "x_F - x" if law == "force" else ("x_t - x" if run.admittance else "x_d - x")
        _line(ax, err["t"], _column(err["position"], i), what, _MEASURED)
        ax.axhline(0.0, **_WALL)
        _finish(ax, f"{a}: error {what}", f"{what} [m]", legend=False)

    def force_panel(ax: Axes, i: int) -> None:
        a = FRAME0_AXES[i]
        h = s["contact_wrench"]
        _line(ax, h["t"], _column(h["force"], i), "h_e", _MEASURED)
        if law in FORCE_LAWS:
            f_d = np.asarray(run.param("rpp_controller", f"{law}.f_d", [0.0, 0.0, 0.0]), dtype=float).reshape(-1)
            value = float(f_d[0] if f_d.size == 1 else f_d[i]) if f_d.size else 0.0
            ax.axhline(value, label="f_d", **_REFERENCE)
        if rest is not None and FRAME0_AXES.index(rest.axis) == i:
            ax.axhline(rest.force, color="C3", lw=0.9, ls=(0, (1, 2)), label="predicted rest")
        _finish(ax, f"{a}: contact force h_e" + (" vs f_d" if law in FORCE_LAWS else ""), f"h_e,{a} [N]")

    effort, command = js["effort"], s["effort_command"]

    def torque(ax: Axes, i: int) -> None:
        j = joints[i]
        applied = _column(effort, i)
        name = "tau" if run.torque_unit(j) == "N m" else "F"   # F: not f_d, the desired contact force
        _line(ax, js["t"], applied, f"{name} applied", _MEASURED)
        cmd = _column(command["effort"], i)
        if len(cmd) > 1 and len(applied) > 1:   # the command at t_k is applied over (t_k, t_k+1]
            n = min(len(cmd) - 1, len(applied) - 1)
            if np.max(np.abs(cmd[:n] - applied[1:n + 1])) > 1e-6 * (1.0 + np.max(np.abs(applied))):
                _line(ax, command["t"], cmd, f"{name} commanded", dict(color="C3", lw=0.9, ls="--"))
        kind = "torque" if name == "tau" else "force"
        _finish(ax, f"{j}: applied {kind}", f"{name}_{j} [{run.torque_unit(j)}]")

    def pi_hat(ax: Axes, _: int) -> None:
        state = s["controller_state"]
        names = run.state_names
        truth = true_link_parameters(run) if run.link else {}
        many = len(names) > 10                   # the arm's 33: distinct colours from a colour map
        from matplotlib import colormaps

        cmap = colormaps["turbo"]
        for k, n in enumerate(names):
            color = cmap(0.05 + 0.9 * k / max(1, len(names) - 1)) if many else f"C{k % 10}"
            _line(ax, state["t"], _column(state["position"], k), f"{n}_hat", dict(color=color, lw=1.3))
            if n in truth:
                ax.axhline(truth[n], color=color, lw=1.0, ls="--", label=f"{n} true = {truth[n]:g}")
        if run.link:
            unit = "I: kg m^2, F: N m s, G: N m"
        else:
            unit = "kg, kg m, kg m^2, N s/m"
        title = "pi_hat: adaptive parameter estimate" + (" (dashed: true values)" if truth else
                                                         f" ({len(names)} parameters)")
        _finish(ax, title, f"pi_hat [{unit}]", legend=len(names) <= 12)
        values = _column(state["position"], 0)
        if len(names) > 12 and len(values):      # a legend for the estimates that moved most
            change = np.abs(state["position"][-1] - state["position"][0])
            top = [int(k) for k in np.argsort(-change)[:8]]
            ax.legend([ax.lines[k] for k in top], [f"{names[k]}_hat" for k in top], fontsize=7, loc="upper left",
                      bbox_to_anchor=(1.0, 1.0), title=f"the 8 of {len(names)} that moved most", title_fontsize=7)

    if operational:
        rows.append(Row("x", x_panel))
        if run.admittance:
            rows.append(Row("x_t", x_t_panel))
        rows.append(Row("error", x_error))
        if run.interaction:
            rows.append(Row("h_e", force_panel))
    else:
        rows += [Row("q", joint_q), Row("error", joint_error)]
        if run.interaction and len(run.x):       # a joint-space law against a wall: show x and h_e too
            rows += [Row("x", x_panel), Row("h_e", force_panel)]
    rows.append(Row("torque", torque))
    if run.adaptive and run.state_names:
        rows.append(Row("pi_hat", pi_hat, wide=True))
    return rows


def plot_loaded(run: RunData, *, width_per_column: float = 5.0, height_per_row: float = 2.5) -> Figure:
    """The figure grid for an already loaded run (see :func:`plot_run`)."""
    from matplotlib.figure import Figure      # no pyplot: no global state, Agg for the file

    rows = _rows(run)
    ncols = len(run.joint_names) if run.space == "joint" else 3
    fig = Figure(figsize=(max(7.5, width_per_column * ncols), 1.3 + height_per_row * len(rows)), layout="constrained")
    gs = fig.add_gridspec(len(rows), ncols)
    first: Axes | None = None
    for r, row in enumerate(rows):
        for c in ([0] if row.wide else range(ncols)):
            ax = fig.add_subplot(gs[r, :] if row.wide else gs[r, c], sharex=first)
            first = first or ax
            ax.set_gid(row.key)                # for tests and tools: which quantity the panel shows
            row.draw(ax, c)
            ax.set_xlabel("t [s]")             # sim time, on every panel
    title = run.name + (f": {run.description}" if run.description else "")
    params = key_parameters(run)
    lines = [title]
    line = ""
    for item in params:                        # wrap the parameters at a readable width
        if line and len(line) + len(item) > 20 * ncols + 40:
            lines.append(line)
            line = ""
        line = f"{line}; {item}" if line else item
    if line:
        lines.append(line)
    fig.suptitle("\n".join(lines), fontsize=11)
    fig.rpp_run = run                          # type: ignore[attr-defined]
    return fig


def plot_run(bag: str | Path, scenario: Any = None) -> Figure:
    """The report's figure grid for the run in ``bag`` (see the module docstring for the panels).
    ``scenario`` (Scenario, name or path) supplies the description and parameters when the bag
    carries none. Each panel's ``get_gid()`` names its quantity (q, x, x_t, error, h_e, torque,
    pi_hat); :func:`run_data` gives the RunData it was drawn from."""
    return plot_loaded(load_run(bag, scenario))


def run_data(fig: Figure) -> RunData:
    """The :class:`RunData` a figure of :func:`plot_run` was drawn from."""
    run = getattr(fig, "rpp_run", None)
    if not isinstance(run, RunData):
        raise ValueError("not a figure of rpp_control.plots.plot_run")
    return run


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Save by extension (.png, .svg, .pdf); ValueError for another one."""
    path = Path(path)
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"cannot write {path}: the extension must be one of {', '.join(FORMATS)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format=fmt, dpi=dpi)
    return path


# --- command line --------------------------------------------------------------------------------

def add_plot_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments of ``rpp plot`` (for cli.py's subparser)."""
    parser.add_argument("bag", help="the run's MCAP bag")
    parser.add_argument("-o", "--output", default=None,
                        help="figure to write, PNG, SVG or PDF by extension (default: BAG with .png)")
    parser.add_argument("--scenario", default=None,
                        help="scenario name or YAML the run used, for its description and parameters when the bag "
                             "does not carry them (default: the run metadata, or the built-in scenario the bag is "
                             "named after)")
    parser.add_argument("--dpi", type=int, default=110, help="resolution of a PNG (default: 110)")
    return parser


def plot_main(argv: list[str]) -> int:
    """``rpp plot BAG [-o FILE]``: write the figure; 0 on success, 1 if the bag cannot be read
    (one ``rpp plot: error:`` line; for a truncated or corrupt bag, with the recovery command),
    2 for bad arguments."""
    parser = add_plot_arguments(argparse.ArgumentParser(prog="rpp plot", description="plot a run's bag as the "
                                                        "report's figure grid"))
    return plot_command(parser.parse_args(argv))


def plot_command(args: argparse.Namespace) -> int:
    """``rpp plot`` on parsed arguments (:func:`add_plot_arguments`): for ``set_defaults(func=...)``."""
    bag = Path(args.bag)
    out = Path(args.output) if args.output else bag.with_suffix(".png")
    if out.suffix.lower() not in FORMATS:
        print(f"rpp plot: error: {out}: the extension must be one of {', '.join(FORMATS)}", file=sys.stderr)
        return 2
    from rpp_msgs_py.bag import BagError

    try:
        fig = plot_run(bag, args.scenario)
    except FileNotFoundError as exc:
        print(f"rpp plot: error: {exc}", file=sys.stderr)
        return 2
    except BagError as exc:               # truncated or corrupt: the message carries the recovery command
        print(f"rpp plot: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:              # RunError (a bag the harness cannot read) and the like
        print(f"rpp plot: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    save_figure(fig, out, dpi=args.dpi)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(plot_main(sys.argv[1:]))
