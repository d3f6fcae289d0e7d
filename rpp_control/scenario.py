"""Scenarios: a run of the graph described in one YAML file.

Schema (files in ``config/scenarios/`` or any path)::

    name: exp1_joint_pd_step           # defaults to the file name
    description: free text
    duration: 4.0                      # sim seconds
    rpp_sim:                           # parameters of each node, in the standard layout
      ros__parameters: {dt: 0.001, q0: [0.0, 0.0, 0.0], ...}
    rpp_controller:
      ros__parameters: {controller: joint_pd, joint_pd.kp: [400.0, 380.0, 250.0], ...}
    rpp_admittance:                    # optional: the admittance outer loop runs only if named
      ros__parameters: {k_pt: [1.0, 1.0, 1.0], ...}

Overrides (``rpp run --set``) are ``node.param=value`` with a YAML value, e.g.
``rpp_controller.joint_pd.kp=[500,380,250]``, or ``duration=2``.

Nested mappings under ``ros__parameters`` are flattened with dots, as rcl reads params
files (``joint_pd: {kp: [...]}`` is ``joint_pd.kp``). The run's length is the top-level
``duration`` (> 0 s) and nothing else: the parameters the harness sets itself
(:data:`HARNESS_PARAMETERS`, e.g. ``rpp_sim.duration``) are refused here. Parameter names
and values are checked against the nodes' own specs by the harness
(:func:`rpp_control.harness.check_run`), which knows the nodes; this module stays free of ROS.
"""

from __future__ import annotations

import copy
import difflib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rpp_sim.description import config_dir

NODES = ("rpp_sim", "rpp_controller")          # every run has them
OPTIONAL_NODES = ("rpp_admittance",)           # a run has them when its scenario names them
DEFAULT_SCENARIO = "exp1_joint_pd_step"
_TOP_KEYS = {"name", "description", "duration", *NODES, *OPTIONAL_NODES}
#: Parameters the harness sets for every run, and why a scenario may not: ``node.param`` -> reason.
HARNESS_PARAMETERS = {
    "rpp_sim.duration": "the run's length is the scenario's top-level duration: set duration "
                        "(--set duration=S or rpp run --duration S) instead",
    "rpp_sim.start_paused": "the harness starts the simulator paused and resumes it once the recorder is ready",
    "rpp_sim.exit_on_done": "the harness sets it (a node process ends with its run)",
}


def _yaml(text: str, source: str) -> Any:
    """``yaml.safe_load(text)``, a syntax error as one-line ValueError naming ``source``."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ValueError(f"{source}: invalid YAML{where}: {what}") from None


def check_duration(value: Any, source: str) -> float:
    """A run's duration: a finite number of sim seconds > 0, or ValueError naming ``source``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{source}: duration must be a finite number of seconds > 0, got {value!r}")
    return float(value)


def _flatten(params: dict, prefix: str = "") -> dict[str, Any]:
    """Nested mappings flattened with dots, as rcl does for params files."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def scenario_dir() -> Path:
    return config_dir() / "scenarios"


def available_scenarios() -> list[str]:
    """The built-in scenarios' names in the report's order: numbers compare as numbers
    (``exp2`` before ``exp10``, ``exp8`` before ``exp8b``)."""
    return sorted((p.stem for p in scenario_dir().glob("*.yaml")), key=_natural_key)


def _natural_key(name: str) -> list[tuple[int, int | str]]:
    return [(0, int(part)) if part.isdigit() else (1, part) for part in re.split(r"(\d+)", name) if part]


@dataclass
class Scenario:
    name: str
    duration: float
    description: str = ""
    parameters: dict[str, dict[str, Any]] = field(default_factory=lambda: {n: {} for n in NODES})
    source: str = "scenario"                  # where it was read from (for error messages)
    overridden: dict[str, str] = field(default_factory=dict)   # node.param -> the override that set it

    @classmethod
    def load(cls, name_or_path: str | Path | None = None) -> "Scenario":
        """A scenario by name (``config/scenarios/<name>.yaml``) or path; None = the default."""
        text = str(name_or_path or DEFAULT_SCENARIO)
        path = Path(text)
        if not path.is_file():
            path = scenario_dir() / f"{text}.yaml"
        if not path.is_file():
            raise FileNotFoundError(f"no scenario '{text}': not a file, and not one of {available_scenarios()}")
        return cls.from_mapping(_yaml(path.read_text(), str(path)) or {}, default_name=path.stem, source=str(path))

    @classmethod
    def from_mapping(cls, data: dict, default_name: str = "scenario", source: str = "scenario") -> "Scenario":
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a scenario is a mapping with keys {sorted(_TOP_KEYS)}, got {type(data).__name__}")
        unknown = sorted(map(str, set(data) - _TOP_KEYS))
        if unknown:
            matches = {k: difflib.get_close_matches(k, sorted(_TOP_KEYS), 1) for k in unknown}
            hints = "".join(f" ('{k}': did you mean '{m[0]}'?)" for k, m in matches.items() if m)
            raise ValueError(f"{source}: unknown keys {unknown}{hints}; a scenario has {sorted(_TOP_KEYS)}")
        params = {}
        for node in NODES + tuple(n for n in OPTIONAL_NODES if n in data):
            section = data.get(node) or {}
            if not isinstance(section, dict) or set(section) - {"ros__parameters"}:
                raise ValueError(f"{source}: '{node}' must hold only 'ros__parameters'")
            values = section.get("ros__parameters") or {}
            if not isinstance(values, dict):
                raise ValueError(f"{source}: {node}.ros__parameters must be a mapping of parameter names to values")
            params[node] = _flatten(values)
            for name in params[node]:
                _check_not_harness(f"{node}.{name}", source)
        duration = check_duration(data.get("duration", 4.0), source)
        return cls(str(data.get("name", default_name)), duration, str(data.get("description", "")), params,
                   source=source)

    def with_overrides(self, assignments: list[str]) -> "Scenario":
        """A copy with ``node.param=value`` (or ``duration=value``) assignments applied."""
        out = copy.deepcopy(self)
        for item in assignments:
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep:
                raise ValueError(f"override '{item}' is not key=value")
            node, _, param = key.partition(".")
            if key != "duration" and (node not in out.parameters or not param):
                hint = difflib.get_close_matches(node, list(out.parameters) + ["duration"], 1) if node else []
                raise ValueError(f"override '{item}': the key must be duration or <node>.<param> "
                                 f"with node one of {list(out.parameters)} (the nodes this scenario runs)"
                                 + (f"; did you mean '{hint[0]}'?" if hint and hint[0] != node else ""))
            value = _yaml(raw, f"override '{item}'")
            if key == "duration":
                out.duration = check_duration(value, f"override '{item}'")
                continue
            for name, v in (_flatten(value, f"{param}.") if isinstance(value, dict) else {param: value}).items():
                _check_not_harness(f"{node}.{name}", f"override '{item}'")
                out.parameters[node][name] = v
                out.overridden[f"{node}.{name}"] = item
        return out

    @property
    def nodes(self) -> tuple[str, ...]:
        """The nodes this scenario runs besides the recorder: always rpp_sim and
        rpp_controller, and the optional ones it names."""
        return tuple(self.parameters)

    def node_parameters(self, node: str) -> dict[str, Any]:
        return dict(self.parameters.get(node, {}))

    def origin(self, node: str, param: str) -> str:
        """Where ``node.param`` was set: the override, or the scenario file."""
        key = f"{node}.{param}"
        if key in self.overridden:
            return f"override '{self.overridden[key]}'"
        return f"scenario {self.source}" if self.source != "scenario" else f"scenario '{self.name}'"


def _check_not_harness(key: str, source: str) -> None:
    if key in HARNESS_PARAMETERS:
        raise ValueError(f"{source}: {key} cannot be set by a scenario: {HARNESS_PARAMETERS[key]}")
