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
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rpp_sim.description import config_dir

NODES = ("rpp_sim", "rpp_controller")          # every run has them
OPTIONAL_NODES = ("rpp_admittance",)           # a run has them when its scenario names them
DEFAULT_SCENARIO = "exp1_joint_pd_step"
_TOP_KEYS = {"name", "description", "duration", *NODES, *OPTIONAL_NODES}


def scenario_dir() -> Path:
    return config_dir() / "scenarios"


def available_scenarios() -> list[str]:
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


@dataclass
class Scenario:
    name: str
    duration: float
    description: str = ""
    parameters: dict[str, dict[str, Any]] = field(default_factory=lambda: {n: {} for n in NODES})

    @classmethod
    def load(cls, name_or_path: str | Path | None = None) -> "Scenario":
        """A scenario by name (``config/scenarios/<name>.yaml``) or path; None = the default."""
        text = str(name_or_path or DEFAULT_SCENARIO)
        path = Path(text)
        if not path.is_file():
            path = scenario_dir() / f"{text}.yaml"
        if not path.is_file():
            raise FileNotFoundError(f"no scenario '{text}': not a file, and not one of {available_scenarios()}")
        return cls.from_mapping(yaml.safe_load(path.read_text()) or {}, default_name=path.stem, source=str(path))

    @classmethod
    def from_mapping(cls, data: dict, default_name: str = "scenario", source: str = "scenario") -> "Scenario":
        unknown = sorted(set(data) - _TOP_KEYS)
        if unknown:
            raise ValueError(f"{source}: unknown keys {unknown}; a scenario has {sorted(_TOP_KEYS)}")
        params = {}
        for node in NODES + tuple(n for n in OPTIONAL_NODES if n in data):
            section = data.get(node) or {}
            if set(section) - {"ros__parameters"}:
                raise ValueError(f"{source}: '{node}' must hold only 'ros__parameters'")
            params[node] = dict(section.get("ros__parameters") or {})
        duration = float(data.get("duration", 4.0))
        if not duration > 0:
            raise ValueError(f"{source}: duration must be > 0 s, got {duration}")
        return cls(str(data.get("name", default_name)), duration, str(data.get("description", "")), params)

    def with_overrides(self, assignments: list[str]) -> "Scenario":
        """A copy with ``node.param=value`` (or ``duration=value``) assignments applied."""
        out = copy.deepcopy(self)
        for item in assignments:
            key, sep, raw = item.partition("=")
            if not sep:
                raise ValueError(f"override '{item}' is not key=value")
            value = yaml.safe_load(raw)
            if key == "duration":
                out.duration = float(value)
                continue
            node, _, param = key.partition(".")
            if node not in out.parameters or not param:
                raise ValueError(f"override '{item}': the key must be duration or <node>.<param> "
                                 f"with node one of {list(out.parameters)} (the nodes this scenario runs)")
            out.parameters[node][param] = value
        return out

    @property
    def nodes(self) -> tuple[str, ...]:
        """The nodes this scenario runs besides the recorder: always rpp_sim and
        rpp_controller, and the optional ones it names."""
        return tuple(self.parameters)

    def node_parameters(self, node: str) -> dict[str, Any]:
        return dict(self.parameters.get(node, {}))
