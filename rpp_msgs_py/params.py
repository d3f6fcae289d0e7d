"""Declaring and validating node parameters from one table of specs.

Each node lists its parameters as :class:`ParamSpec` (type, default, bounds,
read-only, description) and gives a ``build`` function that turns a complete
mapping of values into its configuration (raising ValueError with a reason).
:class:`ParameterTable` declares them with descriptors, checks the start-up
values, and installs the on-set callback that reuses the same checks for live
changes: a rejected change says why and leaves every old value in place.

Numeric parameters accept integers where floats are meant (``kp: [400, 380, 250]``
from YAML or ``ros2 param set``) and are converted here; anything else of the
wrong type is rejected with the expected type.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

KINDS = ("float", "floats", "int", "bool", "str")


@dataclass(frozen=True)
class ParamSpec:
    name: str
    kind: str
    default: Any
    description: str = ""
    read_only: bool = False
    minimum: float | None = None
    maximum: float | None = None
    length: int | None = None          # for "floats": exact length required (None = any)
    choices: tuple[str, ...] = ()      # for "str": allowed values (empty = any)

    def descriptor(self) -> ParameterDescriptor:
        text = self.description
        if self.choices:
            text += f" (one of: {', '.join(self.choices)})"
        if self.length is not None:
            text += f" ({self.length} values)"
        d = ParameterDescriptor(name=self.name, description=text, read_only=self.read_only, dynamic_typing=True)
        if self.kind == "float" and self.minimum is not None and self.maximum is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.minimum), to_value=float(self.maximum))]
        if self.kind == "int" and self.minimum is not None and self.maximum is not None:
            d.integer_range = [IntegerRange(from_value=int(self.minimum), to_value=int(self.maximum))]
        if self.minimum is not None or self.maximum is not None:
            d.additional_constraints = f"each value in [{self.minimum}, {self.maximum}]"
        return d

    def coerce(self, value: Any) -> Any:
        """The value as this spec's Python type, or ValueError saying what is wrong."""
        def bad(why: str) -> ValueError:
            return ValueError(f"parameter '{self.name}': {why}")

        def number(x: Any) -> float:
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise bad(f"expected a number, got {x!r}")
            x = float(x)
            if not math.isfinite(x):
                raise bad(f"must be finite, got {x}")
            if self.minimum is not None and x < self.minimum:
                raise bad(f"must be >= {self.minimum}, got {x}")
            if self.maximum is not None and x > self.maximum:
                raise bad(f"must be <= {self.maximum}, got {x}")
            return x

        if self.kind == "float":
            return number(value)
        if self.kind == "floats":
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                raise bad(f"expected a list of numbers, got {value!r}")
            values = [number(x) for x in value]
            if self.length is not None and len(values) != self.length:
                raise bad(f"expected {self.length} values, got {len(values)}")
            return values
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad(f"expected an integer, got {value!r}")
            return int(number(value))
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise bad(f"expected true or false, got {value!r}")
            return value
        if not isinstance(value, str):
            raise bad(f"expected a string, got {value!r}")
        if self.choices and value not in self.choices:
            raise bad(f"must be one of {list(self.choices)}, got {value!r}")
        return value


class ParameterTable:
    """The declared parameters of one node, their current (validated) values, and
    the ``build`` function turning values into the node's configuration.

    ``on_change(config, changed_names)`` is called after an accepted live change.
    """

    def __init__(self, node: Node, specs: Sequence[ParamSpec], build: Callable[[Mapping[str, Any]], Any],
                 on_change: Callable[[Any, set[str]], None] | None = None) -> None:
        self.node, self.specs, self.build, self.on_change = node, {s.name: s for s in specs}, build, on_change
        values = {}
        for spec in specs:
            param = node.declare_parameter(spec.name, spec.default, spec.descriptor())
            values[spec.name] = spec.coerce(param.value)
        self.values: dict[str, Any] = values
        self.config = build(values)   # a bad start-up value fails here, naming the field
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        try:
            for p in params:
                spec = self.specs.get(p.name)
                if spec is None:        # e.g. use_sim_time: not ours to judge
                    continue
                candidate[p.name] = spec.coerce(p.value)
            config = self.build(candidate)
        except ValueError as exc:
            self.node.get_logger().warning(f"rejected parameter change: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        changed = {n for n in candidate if candidate[n] != self.values.get(n)}
        self.values, self.config = candidate, config
        if self.on_change is not None and changed:
            self.on_change(config, changed)
        return SetParametersResult(successful=True)


def float_spec(name: str, default: float, description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name, "float", float(default), description, **kw)


def floats_spec(name: str, default: Sequence[float], description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name, "floats", [float(x) for x in default], description, **kw)
