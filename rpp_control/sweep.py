"""Sweeps: many variants of a scenario without DDS, one row of figures each (issue 12, "Sweeps").

A variant is a mapping of ``node.param`` (or ``duration``) to a value, applied on top of a
scenario as ``rpp run --set`` would; :func:`grid` makes the cartesian product of
alternatives. :func:`sweep` runs each variant offline (:func:`rpp_control.offline.run_offline`:
the nodes' laws and simulator step in a plain loop, bit for bit a lockstep DDS run) and
returns one row per variant, in the variants' order: the variant's values, then the
figures of :meth:`~rpp_control.results.RunResult.summary` flattened per axis
(``final_error.theta1``, ``max_torque.d2``, ``final_q.d3``; ``final_error.x`` for an
operational-space law), with ``status`` and ``reason``. A variant that fails (a diverging
run, a refused value) gives a row with status ``failed``, the reason and NaN figures, and
the others go on; a parameter name that no node of the scenario has is refused for all
variants before anything runs (ValueError naming the closest known one).

Where the runs go: any :class:`concurrent.futures.Executor` (``executor=``): by default a
:class:`~concurrent.futures.ProcessPoolExecutor` of ``jobs`` workers (default: the CPUs this
process may use; ``jobs=1``: in this process), forked from a ``forkserver`` that imported
the offline core once. What is submitted is the top-level :func:`run_variant` with plain
arguments (a :class:`~rpp_control.scenario.Scenario`, a dict, a float), so an executor of
another machine's workers takes it as it is: Dask's ``Client.get_executor()``, or a Ray
adapter (README, "Sweeps"). The workers need this package installed.

:func:`write_csv` writes the rows (list values as JSON, e.g. ``[10.0, 10.0, 10.0]``);
:func:`plot` draws figures against a parameter (a Matplotlib Figure without pyplot, Agg: PNG,
SVG or PDF by the file's extension), units on the axes. The command line is ``rpp sweep``
(:mod:`rpp_control.cli`).
"""

from __future__ import annotations

import copy
import csv
import itertools
import json
import math
import multiprocessing
import os
import re
import textwrap
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from rpp_msgs_py.params import did_you_mean

from .scenario import HARNESS_PARAMETERS, NODES, OPTIONAL_NODES, Scenario, check_duration

#: The summary columns of a row, in this order (per-axis figures as ``<figure>.<axis>``).
SUMMARY_COLUMNS = ("scenario", "status", "reason", "steps", "sim_time_s", "wall_time_s", "real_time_factor",
                   "final_error", "max_error", "max_torque", "final_q", "dropped_commands", "saturated_steps",
                   "safe_behavior_steps")
#: The per-axis figures: summary key -> what the axes are (``error``: the law's, ``joint``: the robot's).
PER_AXIS = {"final_error": "error", "max_error": "error", "max_torque": "joint", "final_q": "joint"}
#: Labels of the summary columns a plot may show (the unit follows from the axis).
FIGURE_LABELS = {"final_error": "final |error|", "max_error": "max |error|", "max_torque": "max |torque|",
                 "final_q": "final q", "steps": "steps", "sim_time_s": "sim time", "wall_time_s": "wall time",
                 "real_time_factor": "real-time factor", "dropped_commands": "dropped commands",
                 "saturated_steps": "saturated steps", "safe_behavior_steps": "safe-behaviour steps"}
_SCALAR_UNITS = {"sim_time_s": "s", "wall_time_s": "s"}
_INDEXED = re.compile(r"^(?P<key>.+)\[(?P<index>\d+)\]$")
#: Characters per line of an axis label under the 7.5 in wide sweep figure.
_LABEL_WIDTH = 88


# --- variants ------------------------------------------------------------------------------
def grid(spec: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the alternatives in ``spec`` (``node.param`` -> list of values),
    the last key varying fastest: ``grid({"a": [1, 2], "b": [3, 4]})`` is
    ``[{a: 1, b: 3}, {a: 1, b: 4}, {a: 2, b: 3}, {a: 2, b: 4}]``. A list-valued parameter's
    alternatives are lists: ``{"rpp_controller.joint_pd.kp": [[10, 10, 10], [50, 50, 50]]}``."""
    for key, alternatives in spec.items():
        if isinstance(alternatives, (str, bytes)) or not isinstance(alternatives, Sequence):
            raise ValueError(f"grid: {key} needs a list of alternatives, got {alternatives!r}")
        if not alternatives:
            raise ValueError(f"grid: {key} has no alternatives")
    keys = list(spec)
    return [dict(zip(keys, combination)) for combination in itertools.product(*(spec[k] for k in keys))]


def _known_parameters(scenario: Scenario) -> dict[str, Any]:
    """``node.param`` -> ParamSpec for every node the scenario runs."""
    from .harness import node_specs

    return {f"{node}.{name}": spec for node in scenario.nodes for name, spec in node_specs(node).items()}


def check_variants(scenario: Scenario, variants: Sequence[Mapping[str, Any]]) -> None:
    """Refuse, before anything runs, a variant key that names no parameter of the
    scenario's nodes (with the closest known one), a node the scenario does not run, or a
    parameter the harness owns. Values are checked per variant, when it runs."""
    if not variants:
        raise ValueError("the sweep has no variants")
    known = _known_parameters(scenario)
    for i, variant in enumerate(variants):
        if not isinstance(variant, Mapping):
            raise ValueError(f"variant {i}: a variant maps node.param to a value, got {variant!r}")
        for key in variant:
            if key == "duration":
                continue
            if key in HARNESS_PARAMETERS:
                raise ValueError(f"variant {i}: {key} cannot be swept: {HARNESS_PARAMETERS[key]}")
            node = str(key).partition(".")[0]
            if key not in known and node in NODES + OPTIONAL_NODES and node not in scenario.nodes:
                raise ValueError(f"variant {i}: {key}: scenario '{scenario.name}' runs no {node} "
                                 f"(its nodes: {', '.join(scenario.nodes)})")
            if key not in known:
                raise ValueError(f"variant {i}: unknown parameter '{key}' of scenario '{scenario.name}'"
                                 + did_you_mean(str(key), sorted(known) + ["duration"]))


def apply_variant(scenario: Scenario, variant: Mapping[str, Any]) -> Scenario:
    """A copy of ``scenario`` with the variant's values set, as ``--set`` overrides (an
    error about one names it: ``override 'rpp_controller.joint_pd.kp=[-1]'``)."""
    out = copy.deepcopy(scenario)
    for key, value in variant.items():
        text = f"{key}={json.dumps(value)}"
        if key == "duration":
            out.duration = check_duration(value, f"override '{text}'")
            continue
        node, _, param = key.partition(".")
        out.parameters[node][param] = copy.deepcopy(value)
        out.overridden[key] = text
    return out


# --- one variant ----------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python floats and lists (rows pickle and print plainly)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def summary_row(result: Any) -> dict[str, Any]:
    """The row of an offline run: its summary with the per-axis figures flattened
    (``final_error.<axis>``), the final q per joint; NaN figures for a failed run."""
    s = result.summary()
    failed = s["status"] != "done"
    row: dict[str, Any] = {key: _plain(s[key]) for key in ("scenario", "status", "reason", "steps", "sim_time_s",
                                                           "wall_time_s", "real_time_factor")}
    axes = {"error": result.error_axes, "joint": result.joint_names}
    values = {**s, "final_q": result.q[-1].tolist() if len(result.q) else []}
    for figure, kind in PER_AXIS.items():
        for i, axis in enumerate(axes[kind]):
            given = values[figure]
            row[f"{figure}.{axis}"] = math.nan if failed or i >= len(given) else float(given[i])
    for key in ("dropped_commands", "saturated_steps", "safe_behavior_steps"):
        row[key] = _plain(s[key])
    return row


def _failed_row(scenario: Scenario, reason: str) -> dict[str, Any]:
    return {"scenario": scenario.name, "status": "failed", "reason": " ".join(reason.split()), "steps": 0}


def run_variant(scenario: Scenario, variant: Mapping[str, Any], duration: float | None = None) -> dict[str, Any]:
    """One row: ``variant`` applied to ``scenario`` and run offline for ``duration`` s (default:
    the variant's ``duration``, else the scenario's). Never raises for the run's sake: a
    refused value or a diverging run gives status ``failed`` and the reason. Top-level and
    with plain arguments, so that any executor (process pools, Dask, Ray) can run it."""
    from .offline import run_offline

    row: dict[str, Any] = {key: copy.deepcopy(value) for key, value in variant.items()}
    try:
        result = run_offline(apply_variant(scenario, variant), None if "duration" in variant else duration)
    except ValueError as exc:
        return {**row, **_failed_row(scenario, str(exc))}
    except Exception as exc:  # noqa: BLE001 - one variant's error must not lose the others
        return {**row, **_failed_row(scenario, f"{type(exc).__name__}: {exc}")}
    return {**row, **summary_row(result)}


# --- many -----------------------------------------------------------------------------------
def available_jobs() -> int:
    """The CPUs this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:      # not Linux
        return max(1, os.cpu_count() or 1)


def default_executor(jobs: int) -> ProcessPoolExecutor:
    """The local pool of ``jobs`` worker processes: forked from a ``forkserver`` that imported
    the offline core once (cheap workers, and safe whatever threads this process runs, e.g.
    an rclpy context's)."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["rpp_control.offline"])
    return ProcessPoolExecutor(max_workers=jobs, mp_context=context)


def sweep(scenario: Scenario | str, variants: Iterable[Mapping[str, Any]], *, executor: Executor | None = None,
          jobs: int | None = None, duration: float | None = None) -> list[dict[str, Any]]:
    """Run every variant of ``scenario`` (a Scenario, a name or a path) offline for
    ``duration`` s (default: the scenario's) and return one row per variant, in order:
    ``variant`` (its index), the variant's values, the figures (see the module docstring).

    Up front, for all variants: the scenario (:func:`rpp_control.offline.build_offline`:
    the same checks as ``rpp run``, and what offline runs refuse) and every variant's
    parameter names (:func:`check_variants`); a ValueError then, and nothing has run.
    ``executor``: where the runs go (left running when done: it is the caller's); else a
    process pool of ``jobs`` workers (default :func:`available_jobs`; 1: in this process)."""
    from .offline import build_offline

    base = scenario if isinstance(scenario, Scenario) else Scenario.load(scenario)
    given: list[Any] = [dict(v) if isinstance(v, Mapping) else v for v in variants]
    check_variants(base, given)
    build_offline(base, duration)
    if executor is not None and jobs is not None:
        raise ValueError("give jobs or executor, not both: an executor brings its own workers")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    tasks: list[tuple[Scenario, dict[str, Any], float | None]] = [(base, variant, duration) for variant in given]
    if executor is not None:
        rows = _collect(executor, tasks)
    else:
        workers = min(jobs or available_jobs(), len(tasks))
        if workers == 1:
            rows = [run_variant(*task) for task in tasks]
        else:
            with default_executor(workers) as pool:
                rows = _collect(pool, tasks)
    return [{"variant": i, **row} for i, row in enumerate(rows)]


def _collect(executor: Executor, tasks: list[tuple[Scenario, dict[str, Any], float | None]]) -> list[dict[str, Any]]:
    """Submit every task, then the rows in order; a task whose future fails (a worker that
    died, a task that did not pickle) gives a failed row with the reason."""
    futures: list[Future | None] = []
    errors: dict[int, str] = {}
    for i, task in enumerate(tasks):
        try:
            futures.append(executor.submit(run_variant, *task))
        except Exception as exc:  # noqa: BLE001 - e.g. a pool already broken
            futures.append(None)
            errors[i] = f"{type(exc).__name__}: {exc}"
    rows = []
    for i, (future, (scenario, variant, _)) in enumerate(zip(futures, tasks)):
        try:
            if future is None:
                raise RuntimeError(errors[i])
            rows.append(future.result())
        except Exception as exc:  # noqa: BLE001
            reason = errors.get(i) or f"{type(exc).__name__}: {exc}"
            rows.append({**variant, **_failed_row(scenario, f"the executor could not run it: {reason}")})
    return rows


# --- CSV ------------------------------------------------------------------------------------
def _rank(key: str) -> tuple[int, int]:
    """Where a column goes: 0 ``variant``, 1 a swept parameter, 2 a summary column (in order)."""
    head = key.partition(".")[0]
    if key == "variant":
        return (0, 0)
    if key in SUMMARY_COLUMNS:
        return (2, SUMMARY_COLUMNS.index(key))
    if head in PER_AXIS and "." in key:
        return (2, SUMMARY_COLUMNS.index(head))
    return (1, 0)


def columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every column of ``rows``: ``variant``, the variants' keys (in order of first
    appearance), then the summary columns in :data:`SUMMARY_COLUMNS` order."""
    seen = list(dict.fromkeys(key for row in rows for key in row))
    return sorted(seen, key=lambda key: (_rank(key), seen.index(key)))


def variant_keys(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The swept parameters' columns of ``rows``."""
    return [key for key in columns(rows) if _rank(key)[0] == 1]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)                  # every digit: the CSV holds the run's figures exactly
    if isinstance(value, (list, tuple, dict, bool)):
        return json.dumps(_plain(value))
    return str(value)


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Write the rows to ``path`` (one line per row, a header of :func:`columns`; list
    values as JSON, floats with every digit, missing cells empty). Returns the path."""
    path = Path(path)
    if path.parent != Path():
        path.parent.mkdir(parents=True, exist_ok=True)
    names = columns(rows)
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(names)
        for row in rows:
            writer.writerow([_cell(row.get(name)) for name in names])
    return path


# --- plots ----------------------------------------------------------------------------------
def _joint_units() -> dict[str, str]:
    """rad or m for every joint of the robots the simulator knows (by the URDF's joint kind),
    and m for frame 0's axes."""
    from rpp_sim.model import ROBOTS, load_model

    units = {axis: "m" for axis in ("x", "y", "z")}
    for robot in ROBOTS:
        model = load_model(robot)
        for i, name in enumerate(model.joint_names):
            units[name] = "m" if "JointModelP" in model.model.joints[i + 1].shortname() else "rad"
    return units


def _unit(column: str, joint_units: Mapping[str, str]) -> str:
    """The unit of a summary column ('' for counts and ratios)."""
    figure, _, axis = column.partition(".")
    if figure in ("final_error", "max_error", "final_q"):
        return joint_units.get(axis, "")
    if figure == "max_torque":
        return {"rad": "N m", "m": "N"}.get(joint_units.get(axis, ""), "")
    return _SCALAR_UNITS.get(column, "")


def _text(value: Any) -> str:
    """A value as a label: text as it is, anything else as JSON."""
    return value if isinstance(value, str) else json.dumps(_plain(value))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _x_values(rows: Sequence[Mapping[str, Any]], key: str) -> list[Any]:
    """The x of each row: a column, ``column[i]`` (element i of a list value), or a list
    column whose elements are equal in each row (``kp = [k, k, k]``: k; other values are
    categories). ValueError naming the columns there are."""
    names = columns(rows)
    match = _INDEXED.match(key)
    column, index = (match["key"], int(match["index"])) if match and match["key"] in names else (key, None)
    if column not in names:
        raise ValueError(f"plot: no column '{key}'" + did_you_mean(key, names) + f"; columns: {', '.join(names)}")
    out = []
    for row in rows:
        value = row.get(column)
        if index is not None and value is not None:
            if not isinstance(value, (list, tuple)) or index >= len(value):
                raise ValueError(f"plot: {column} = {value!r} has no element {index}")
            value = value[index]
        elif isinstance(value, (list, tuple)) and value and all(_is_number(v) for v in value) \
                and len(set(map(float, value))) == 1:
            value = value[0]              # anything else (lists that differ per axis, text) is drawn as categories
        out.append(value)
    return out


def _y_columns(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> list[str]:
    """The columns ``keys`` name: a column, or a per-axis figure (``max_error``: every axis)."""
    names = columns(rows)
    out: list[str] = []
    for key in keys:
        found = [key] if key in names else [n for n in names if n.startswith(f"{key}.") and key in PER_AXIS]
        if not found:
            figures = [n for n in names if _rank(n)[0] == 2]
            raise ValueError(f"plot: no column '{key}'" + did_you_mean(key, names + list(PER_AXIS))
                             + f"; figures: {', '.join(list(PER_AXIS) + figures)}")
        out += [n for n in found if n not in out]
    return out


def _parameter_label(key: str) -> str:
    """A swept parameter's axis label: its name and its spec's description (which gives the
    unit), wrapped to the figure's width."""
    from .harness import node_specs

    column = _INDEXED.sub(r"\g<key>", key)
    node, _, name = column.partition(".")
    if column == "duration":
        return "duration (s)"
    try:
        description = node_specs(node)[name].description
    except (KeyError, ValueError):
        return key
    return "\n".join([key, *textwrap.wrap(f"({description})", width=_LABEL_WIDTH)])


def plot(rows: Sequence[Mapping[str, Any]], x_key: str, y_keys: str | Sequence[str], path: str | Path) -> Path:
    """Draw ``y_keys`` (columns, or per-axis figures such as ``max_error``: one line per
    axis) against ``x_key`` (a swept parameter or any column; ``key[i]`` takes element i of
    a list value) for the rows that ran to the end, into ``path`` (PNG, SVG or PDF by its
    extension). One panel per figure and unit; one line per combination of the other swept
    parameters; a logarithmic x axis when x spans more than two decades. Returns the path."""
    from matplotlib.figure import Figure      # no pyplot: no global state, Agg for the file

    path = Path(path)
    if path.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise ValueError(f"plot: {path}: the file must end in .png, .svg or .pdf")
    if not rows:
        raise ValueError("plot: no rows")
    y_columns = _y_columns(rows, [y_keys] if isinstance(y_keys, str) else list(y_keys))
    xs = _x_values(rows, x_key)
    done = [i for i, row in enumerate(rows) if row.get("status") == "done"]
    match = _INDEXED.match(x_key)
    x_column = match["key"] if match and match["key"] in columns(rows) else x_key
    others = [k for k in variant_keys(rows) if k != x_column and len({json.dumps(_plain(r.get(k))) for r in rows}) > 1]
    joint_units = _joint_units()
    panels: dict[tuple[str, str], list[str]] = {}
    for column in y_columns:
        panels.setdefault((column.partition(".")[0], _unit(column, joint_units)), []).append(column)
    numeric = all(_is_number(xs[i]) for i in done)
    categories = list(dict.fromkeys(_text(x) for x in xs))
    fig = Figure(figsize=(7.5, 2.2 + 2.6 * len(panels)))
    axes = fig.subplots(len(panels), 1, squeeze=False, sharex=True)
    groups: dict[str, list[int]] = {}
    for i in done:
        label = ", ".join(f"{k.rpartition('.')[2]}={_text(rows[i].get(k))}" for k in others)
        groups.setdefault(label, []).append(i)
    for ax, ((figure, unit), panel_columns) in zip(axes[:, 0], panels.items()):
        for column in panel_columns:
            axis = column.partition(".")[2]
            for label, members in groups.items():
                order = sorted(members, key=lambda i: xs[i] if numeric else categories.index(_text(xs[i])))
                x = [xs[i] if numeric else categories.index(_text(xs[i])) for i in order]
                y = [float(rows[i][column]) if _is_number(rows[i].get(column)) else math.nan for i in order]
                name = ", ".join(part for part in (axis, label) if part)
                ax.plot(x, y, marker="o", markersize=3, label=name or None)
        ax.set_ylabel(FIGURE_LABELS.get(figure, figure) + (f" ({unit})" if unit else ""))
        ax.grid(True, alpha=0.3)
        if (any(len(panel) > 1 for panel in panels.values()) or len(groups) > 1) and groups:
            ax.legend(fontsize=7, ncol=2 if len(panel_columns) * len(groups) > 6 else 1)
    bottom = axes[-1, 0]
    if numeric:
        positive = [float(xs[i]) for i in done if float(xs[i]) > 0]
        if positive and len(positive) == len(done) and max(positive) / min(positive) > 100:
            bottom.set_xscale("log")
    else:
        bottom.set_xticks(range(len(categories)), categories, rotation=30, fontsize=7)
    bottom.set_xlabel(_parameter_label(x_key))
    failed = len(rows) - len(done)
    scenario = next((str(r["scenario"]) for r in rows if r.get("scenario")), "")
    fig.suptitle(f"sweep of {scenario}: {len(rows)} variants" + (f" ({failed} failed, not shown)" if failed else ""),
                 fontsize=10)
    fig.tight_layout()
    if path.parent != Path():
        path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def check_plot_keys(x_key: str, y_keys: Sequence[str], swept: Sequence[str]) -> None:
    """Before a sweep runs: ValueError unless ``x_key`` is a swept parameter (or ``key[i]``
    of one) or a summary column and every y key a summary column or per-axis figure."""
    match = _INDEXED.match(x_key)
    x = match["key"] if match else x_key
    figure_columns = [c for c in SUMMARY_COLUMNS if c not in ("scenario", "status", "reason")]

    def summary(key: str) -> bool:
        head, dot, _ = key.partition(".")
        return key in figure_columns or key in PER_AXIS or (bool(dot) and head in PER_AXIS)
    if x not in swept and not summary(x) and x != "variant":
        raise ValueError(f"--x {x_key}: neither a swept parameter nor a figure"
                         + did_you_mean(x, list(swept) + figure_columns) + f"; swept: {', '.join(swept) or 'none'}")
    for key in y_keys:
        if not summary(key):
            raise ValueError(f"--y {key}: not a figure" + did_you_mean(key, figure_columns + list(PER_AXIS))
                             + f"; figures: {', '.join(list(PER_AXIS) + figure_columns)}")


# --- the command line's grid syntax -----------------------------------------------------------
def parse_grid_assignment(item: str) -> tuple[str, list[Any]]:
    """``node.param=ALTERNATIVES`` of ``rpp sweep --set-grid``: ALTERNATIVES is a YAML list,
    each element one value of the parameter, so a list-valued parameter's alternatives are
    lists: ``rpp_controller.joint_pd.kp=[[10,10,10],[50,50,50]]`` is two variants,
    ``rpp_sim.wall.stiffness=[5,50,500]`` three. Outer brackets may be left out
    (``kp=[10,10,10],[50,50,50]``, ``wall.stiffness=5,50,500``). An alternative given twice
    is refused (``kp=[10,10,10]`` is three times the value 10, not one list)."""
    import yaml

    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--set-grid '{item}': expected node.param=[alternative, ...]")

    def load(text: str) -> Any:
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError:
            return None
    value = load(raw)
    if not isinstance(value, list):
        value = load(f"[{raw}]")
    if value == []:
        raise ValueError(f"--set-grid '{item}': no alternatives")
    if not isinstance(value, list):
        raise ValueError(f"--set-grid '{item}': the alternatives must be a YAML list, e.g. {key}=[a, b] "
                         f"(a list-valued parameter: {key}=[[1, 2, 3], [4, 5, 6]])")
    texts = [json.dumps(v, sort_keys=True) for v in value]
    repeated = sorted({t for t in texts if texts.count(t) > 1})
    if repeated:
        raise ValueError(f"--set-grid '{item}': alternative {repeated[0]} is given {texts.count(repeated[0])} times; "
                         f"a list-valued alternative needs its own brackets: {key}=[{raw.strip()}]")
    return key, value
