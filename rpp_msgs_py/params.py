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

Unknown names are errors, as the style asks (a misspelled parameter silently ignored
is a classic): a parameter override (params file, ``--ros-args -p``,
``parameter_overrides=``) whose name the node does not declare stops the node at
construction, and a live set of an undeclared name is refused with the name and the
closest declared one (:func:`refuse_unknown_parameters`, which ParameterTable applies).

Values that are inconsistent only with each other (a trajectory's times and waypoints
of different lengths) cannot be changed one at a time, and ``ros2 param load`` and the
``~/set_parameters`` service do exactly that: a build function raises
:class:`PendingChange` for them, and ParameterTable then accepts the value, keeps the
previous configuration in force and warns that it waits for the matching value.

The module imports no ROS at import time (rclpy is imported where a node is at hand), so
that pure code may check values with :meth:`ParamSpec.coerce`; the core raises its own
exceptions with :class:`PendingChange`'s protocol (:func:`is_pending`), so it needs nothing
from here.
"""

from __future__ import annotations

import difflib
import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, Sequence

if TYPE_CHECKING:
    from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
    from rclpy.node import Node
    from rclpy.parameter import Parameter

KINDS = ("float", "floats", "int", "bool", "str")


class ParameterError(ValueError):
    """A parameter name or value refused. ``name`` is the parameter (without the node)."""

    def __init__(self, message: str, name: str = "") -> None:
        super().__init__(message)
        self.name = name


class PendingChange(ValueError):
    """Raised by a build function for values whose only fault is that they do not match
    each other yet, e.g. ``reference.times`` and ``reference.waypoints`` of different
    lengths: ``names`` are the parameters involved. At start-up it is an error like any
    other; live, :class:`ParameterTable` accepts such a change of one of ``names``, keeps
    the previous values of ``names`` in force and waits for the value that completes it."""

    def __init__(self, message: str, names: Sequence[str]) -> None:
        super().__init__(message)
        self.names = tuple(names)


def is_pending(exc: BaseException) -> bool:
    """Whether ``exc`` is a :class:`PendingChange` or follows its protocol: a ValueError with
    a tuple ``names`` of the parameters that must change together (the rclpy-free core
    raises its own, e.g. :class:`rpp_control.trajectory.ValuesOutOfStep`)."""
    return isinstance(exc, ValueError) and isinstance(getattr(exc, "names", None), tuple)


def did_you_mean(name: str, known: Iterable[str], prefix: str = "") -> str:
    """`` (did you mean 'x'?)`` with the closest of ``known`` (difflib), or ''."""
    match = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f" (did you mean '{prefix}{match[0]}'?)" if match else ""


def unknown_parameters_message(names: Sequence[str], node: str, known: Iterable[str]) -> str:
    """``unknown parameter 'joint_pd.kpp' of rpp_controller (did you mean 'joint_pd.kp'?)``."""
    known = sorted(known)
    if len(names) == 1:
        return f"unknown parameter '{names[0]}' of {node}{did_you_mean(names[0], known)}"
    return f"unknown parameters of {node}: " + ", ".join(f"'{n}'{did_you_mean(n, known)}" for n in names)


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

    def descriptor(self) -> "ParameterDescriptor":
        from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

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
        """The value as this spec's Python type (integers become floats where floats are
        meant), or :class:`ParameterError` naming the parameter and what is wrong."""
        def bad(why: str) -> ParameterError:
            return ParameterError(f"parameter '{self.name}': {why}", self.name)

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


@functools.cache
def _unknown_parameter_error() -> type:
    """ParameterError that is also rclpy's ParameterNotDeclaredException: what rclpy's
    parameter services turn into a refused result carrying its message."""
    from rclpy.exceptions import ParameterNotDeclaredException

    class UnknownParameterError(ParameterNotDeclaredException, ParameterError):
        def __init__(self, message: str, name: str) -> None:
            Exception.__init__(self, message)
            self.name = name

    return UnknownParameterError


def _check_overrides(node: "Node", known: Iterable[str]) -> None:
    """Raise ParameterError naming every parameter override of ``node`` (params files,
    ``-p``, ``parameter_overrides=``: rclpy keeps them all in ``_parameter_overrides``) that
    is neither in ``known`` nor declared already (rclpy's own: use_sim_time,
    start_type_description_service)."""
    declared = set(known) | set(node._parameters)
    unknown = [name for name in node._parameter_overrides if name not in declared]
    if unknown:
        raise ParameterError(unknown_parameters_message(unknown, node.get_name(), declared), unknown[0])


def refuse_unknown_parameters(node: "Node") -> None:
    """Make undeclared names errors on ``node``, after it declared its parameters: an
    override of an undeclared name raises :class:`ParameterError` now, and a live set of one
    (``ros2 param set``, the parameter services, ``node.set_parameters``) is refused with
    ``unknown parameter 'x' of node (did you mean 'y'?)`` as its reason.

    rclpy refuses such a set by itself, but its reason names nothing (rclpy 7 consumes the
    generator of undeclared names with ``any()`` before listing it:
    ``Invalid access to undeclared parameter(s): []``). A pre-set callback runs before that
    check and raises the same exception type (a ParameterNotDeclaredException, which the
    services turn into the refused result), with the name and the suggestion."""
    _check_overrides(node, ())
    node.add_pre_set_parameters_callback(functools.partial(_refuse_undeclared, node))


def _refuse_undeclared(node: "Node", params: list["Parameter"]) -> list["Parameter"]:
    unknown = [p.name for p in params if not node.has_parameter(p.name)]
    if unknown:
        raise _unknown_parameter_error()(unknown_parameters_message(unknown, node.get_name(), node._parameters),
                                         unknown[0])
    return params


class ParameterTable:
    """The declared parameters of one node, their current (validated) values, and
    the ``build`` function turning values into the node's configuration.

    ``values`` and ``config`` are what is in force. ``staged`` holds the values accepted
    live whose configuration waits for a matching value (see :class:`PendingChange`);
    ``pending`` is then that PendingChange, else None.

    ``on_change(config, changed_names)`` is called after an accepted live change that
    changes what is in force.
    """

    def __init__(self, node: "Node", specs: Sequence[ParamSpec], build: Callable[[Mapping[str, Any]], Any],
                 on_change: Callable[[Any, set[str]], None] | None = None) -> None:
        from rclpy.exceptions import InvalidParameterValueException

        self.node, self.specs, self.build, self.on_change = node, {s.name: s for s in specs}, build, on_change
        self.node_name = node.get_name()
        _check_overrides(node, self.specs)      # a misspelled name first: it is usually why a value is missing
        values = {}
        for spec in specs:
            override = node._parameter_overrides.get(spec.name)
            try:
                # Checked by the spec before rclpy's descriptor sees it, and declared converted
                # (an integer list given for floats is stored as floats).
                value = spec.default if override is None else spec.coerce(override.value)
                param = node.declare_parameter(spec.name, value, spec.descriptor(), ignore_override=True)
            except ParameterError as exc:
                raise ParameterError(f"{self.node_name}: {exc}", spec.name) from exc
            except InvalidParameterValueException as exc:
                raise ParameterError(f"{self.node_name}: parameter '{spec.name}': {exc}", spec.name) from exc
            values[spec.name] = spec.coerce(param.value)
        self.values: dict[str, Any] = values
        try:
            self.config = build(values)   # a bad start-up value fails here, naming the field
        except ValueError as exc:
            raise ParameterError(f"{self.node_name}: {exc}", getattr(exc, "name", "")) from exc
        self.staged: dict[str, Any] = {}
        self.pending: ValueError | None = None
        refuse_unknown_parameters(node)
        node.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params: list["Parameter"]) -> "SetParametersResult":
        from rcl_interfaces.msg import SetParametersResult

        changes: dict[str, Any] = {}
        try:
            for p in params:
                spec = self.specs.get(p.name)
                if spec is None:        # e.g. use_sim_time: not ours to judge
                    continue
                changes[p.name] = spec.coerce(p.value)
            candidate = {**self.values, **self.staged, **changes}
            try:
                config = self.build(candidate)
                staged: dict[str, Any] = {}
            except ValueError as exc:
                if not is_pending(exc):
                    raise
                candidate, config, staged = self._pending(candidate, exc)
        except ValueError as exc:
            self.node.get_logger().warning(f"rejected parameter change: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        changed = {n for n in candidate if candidate[n] != self.values.get(n)}
        if self.staged and not staged:
            self.node.get_logger().info(f"{', '.join(sorted(self.staged))}: now in force")
        self.values, self.config, self.staged = candidate, config, staged
        if not staged:
            self.pending = None
        if self.on_change is not None and changed:
            self.on_change(config, changed)
        return SetParametersResult(successful=True)

    def _pending(self, candidate: dict[str, Any], exc: ValueError) -> tuple[dict[str, Any], Any, dict[str, Any]]:
        """For a candidate whose only fault is ``exc``: the values to put in force (the
        candidate with the previous values of ``exc.names``), their configuration, and the
        values staged until a matching one comes. Raises ValueError if that is no
        valid configuration either, or if nothing of ``exc.names`` is being changed
        (the mismatch is not the change's to wait out)."""
        group = [n for n in exc.names if n in self.values]  # type: ignore[attr-defined]
        staged = {n: candidate[n] for n in group if candidate[n] != self.values[n]}
        if not staged:
            raise exc
        in_force = {**candidate, **{n: self.values[n] for n in group}}
        config = self.config if in_force == self.values else self.build(in_force)   # PendingChange: refused
        waiting = [n for n in group if n not in staged] or group
        self.pending = exc
        self.node.get_logger().warning(
            f"accepted {', '.join(sorted(staged))}, not yet in force: {exc}; waiting for a matching "
            f"{' or '.join(waiting)}, the previous {' and '.join(group)} stay in force (set them together "
            "with set_parameters_atomically to change them at once)")
        return in_force, config, staged


def float_spec(name: str, default: float, description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name, "float", float(default), description, **kw)


def floats_spec(name: str, default: Sequence[float], description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name, "floats", [float(x) for x in default], description, **kw)
