"""ROS parameter glue: typed descriptors built from the core's ranges, and the three set callbacks.

Each node lists its parameters as :class:`Spec` (default, description, and a
:class:`prosthesis_core.bounds.Bound` for a number: unit, range, why); :func:`declare`
declares them with typed ``ParameterDescriptor`` s (type, description with the unit, range,
``read_only`` for what may not change while the node runs) and :func:`install_callbacks`
registers, as ROS recommends:

* the **pre-set** callback, which only makes an integer a double where the parameter is a
  double (``ros2 param set ... Kd "[90, 110, 100]"``: the same numbers, never other ones);
* the **set** (validation) callback, which checks each value against its spec and the
  node's merged values against the core's dataclasses; a set that fails is refused with
  the reason, the node keeps its old values, nothing is applied;
* the **post-set** callback, which applies the validated values.

rclpy refuses a set of a read-only parameter, or of the wrong type, before the validation.
rclpy's own parameters (``use_sim_time``, ``start_type_description_service``) are its.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from prosthesis_core.bounds import Bound, NotANumber

RCLPY_PARAMETERS = ("use_sim_time", "start_type_description_service")

# Ranges of the node settings several nodes share (the physical ones are the core's).
WAIT_FOR_SUBSCRIBERS = Bound(0, 64, "", "matched readers to wait for before the first message; a leg's "
                             "topics have a handful (controller, recorder, a viewer)", integer=True)
FIFO_PRIORITY = Bound(0, 99, "", "Linux SCHED_FIFO priorities are 1-99; 0 leaves the normal scheduler",
                      integer=True)
CLOCK_EVERY = Bound(1, 1_000_000, "samples", "/clock carries every n-th sample's time; sim time "
                    "advancing less often than every 1000 s at 1 kHz is no clock", integer=True)
WAIT_TIMEOUT_S = Bound(0.0, 3600.0, "s", "how long start-up waits for its peers (discovery, a slow "
                       "machine); beyond an hour nothing is coming", low_open=True)


@dataclass(frozen=True)
class Spec:
    """One ROS parameter of a node.

    ``bound``: a number's (a vector's, or with a list default each entry's) unit and range;
    ``choices``: the values a string may take; ``read_only``: set at start-up (YAML, ``-p``), fixed while the
    node runs. The type follows from the bound, or else from the default.
    """

    name: str
    default: object
    description: str
    bound: Bound | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False
    constraints: str = ""  # a rule the type and range do not say (e.g. "[0.0] or 6 numbers")

    @property
    def type(self) -> Parameter.Type:
        if self.bound is not None:
            if self.bound.length is not None or isinstance(self.default, (list, tuple)):
                return Parameter.Type.DOUBLE_ARRAY
            return Parameter.Type.INTEGER if self.bound.integer else Parameter.Type.DOUBLE
        return Parameter.Type.from_parameter_value(_ros_value(self.default))

    def descriptor(self) -> ParameterDescriptor:
        unit = f" [{self.bound.unit}]" if self.bound is not None and self.bound.unit else ""
        rules = []
        if self.bound is not None:
            rules.append(f"{self.bound.describe()}: {self.bound.why}")
        if self.choices:
            rules.append("one of: " + ", ".join(self.choices))
        if self.constraints:
            rules.append(self.constraints)
        if self.read_only:
            rules.append("read-only: fixed while the node runs")
        d = ParameterDescriptor(name=self.name, type=self.type.value, description=self.description + unit,
                                additional_constraints="; ".join(rules), read_only=self.read_only)
        if self.bound is not None and self.bound.integer:
            d.integer_range = [IntegerRange(from_value=int(self.bound.low), to_value=int(self.bound.high),
                                            step=1)]
        elif self.bound is not None:
            d.floating_point_range = [FloatingPointRange(from_value=self.bound.low, to_value=self.bound.high,
                                                         step=0.0)]
        return d

    def check(self, value):
        """The value as the node uses it, or ValueError naming the parameter and the rule."""
        value = _plain(value)
        kind = self.type
        if self.bound is not None and (self.bound.length is not None or kind != Parameter.Type.DOUBLE_ARRAY):
            return self.bound.check(self.name, value)
        if kind == Parameter.Type.BOOL:
            if not isinstance(value, bool):
                raise NotANumber(f"{self.name} must be true or false, got {value!r}")
        elif kind == Parameter.Type.STRING:
            if not isinstance(value, str):
                raise NotANumber(f"{self.name} must be a string, got {value!r}")
            if self.choices and value not in self.choices:
                raise ValueError(f"{self.name} must be one of {', '.join(self.choices)}, got {value!r}")
        elif kind == Parameter.Type.STRING_ARRAY:
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise NotANumber(f"{self.name} must be a list of strings, got {value!r}")
        elif kind == Parameter.Type.DOUBLE_ARRAY:
            if not isinstance(value, list) or not value:
                raise NotANumber(f"{self.name} must be a list of numbers, got {value!r}")
            if self.bound is not None:  # any length, each entry in the bound
                return [self.bound.check_scalar(f"{self.name}[{i}]", v) for i, v in enumerate(value)]
            for i, v in enumerate(value):
                if isinstance(v, bool) or not isinstance(v, numbers.Real):
                    raise NotANumber(f"{self.name}[{i}] must be a number, got {v!r}")
                if not math.isfinite(v):
                    raise ValueError(f"{self.name}[{i}] must be finite, got {v!r}")
            value = [float(v) for v in value]
        else:  # pragma: no cover - every spec of the stack is one of the above
            raise TypeError(f"{self.name}: no rule for parameters of type {kind.name}")
        return value


def _plain(value):
    """ROS parameter values as plain Python (arrays as lists)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def _ros_value(value):
    """A checked value as a ROS parameter holds it (vectors as lists)."""
    return list(value) if isinstance(value, tuple) else value


def declare(node: Node, specs: Iterable[Spec]) -> dict:
    """Declare every spec with its typed descriptor; returns the checked values by name.

    The value given at start-up (parameter file, ``-p``, overrides) is read first, checked
    against the spec (an integer where a double belongs is the same number as a double), then
    declared with the typed descriptor; a value that fails raises ValueError naming it.
    """
    values = {}
    for spec in specs:
        given = node.declare_parameter(spec.name, _ros_value(spec.default),
                                       ParameterDescriptor(dynamic_typing=True)).value
        node.undeclare_parameter(spec.name)
        values[spec.name] = spec.check(given)
        node.declare_parameter(spec.name, _ros_value(values[spec.name]), spec.descriptor(),
                               ignore_override=True)
    return values


def read(node: Node, names: Iterable[str]) -> dict:
    return {name: _plain(node.get_parameter(name).value) for name in names}


def _as_double(parameter: Parameter, kind: Parameter.Type) -> Parameter:
    """An integer (array) given for a double (array) parameter, as the same numbers in doubles."""
    if kind == Parameter.Type.DOUBLE and parameter.type_ == Parameter.Type.INTEGER:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    if kind == Parameter.Type.DOUBLE_ARRAY and parameter.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in parameter.value])
    return parameter


def install_callbacks(node: Node, specs: Iterable[Spec], validate: Callable[[dict], object],
                      apply: Callable[[object], None]) -> None:
    """The pre-set (integers as doubles), set (validate, refuse with the reason) and post-set
    (apply) callbacks for ``specs``. ``validate(values)`` gets every spec's current value with
    the set's applied and raises ValueError to refuse; ``apply`` gets what it returned."""
    by_name = {spec.name: spec for spec in specs}

    def pre_set(params: list[Parameter]) -> list[Parameter]:
        return [_as_double(p, by_name[p.name].type) if p.name in by_name else p for p in params]

    def on_set(params: list[Parameter]) -> SetParametersResult:
        touched = [p for p in params if p.name in by_name]
        if not touched:
            return SetParametersResult(successful=True)
        try:
            checked = {p.name: by_name[p.name].check(p.value) for p in touched}
            validate({**read(node, by_name), **checked})
        except ValueError as exc:
            reason = str(exc)
            node.get_logger().warning(f"parameter set refused, old values kept: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def post_set(params: list[Parameter]) -> None:
        if any(p.name in by_name for p in params):
            apply(validate(read(node, by_name)))

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def positive_number(name: str, value) -> float:
    """A parameter that must be a finite number > 0 (ValueError naming it otherwise)."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def integer_at_least(name: str, value, minimum: int) -> int:
    """A parameter that must be an integer >= ``minimum`` (ValueError naming it otherwise)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def markdown_table(specs_by_node: dict[str, Iterable[Spec]]) -> str:
    """The parameters of every node as the Markdown table of ros2_ws/INTERFACES.md."""
    rows = ["| node | parameter | type | unit | range | settable while running | why |",
            "|---|---|---|---|---|---|---|"]
    for node, specs in specs_by_node.items():
        for s in specs:
            b = s.bound
            kind = s.type.name.lower()
            if b is not None:
                span = b.describe().removesuffix(f" {b.unit}" if b.unit else "")
                why = b.why
            else:
                span = ("one of " + ", ".join(f"`{c}`" for c in s.choices)) if s.choices else s.constraints
                why = s.description
            cells = [f"`{node}`", f"`{s.name}`", kind, b.unit if b is not None else "", span,
                     "no" if s.read_only else "yes", why]
            rows.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(rows)


def stack_specs() -> dict[str, tuple[Spec, ...]]:
    """Every node's parameter specs, by node name."""
    from controller_node.node import GAIN_SPECS, NODE_SPECS
    from hardware_bridge.hold import HOLD_SPECS
    from hardware_bridge.node import BRIDGE_SPECS
    from recorder.node import RECORDER_SPECS
    from reference_node.node import REFERENCE_SPECS
    from sim_node.node import SIM_SPECS
    from stack_contract import names

    return {names.CONTROLLER_NODE: GAIN_SPECS + NODE_SPECS, names.SIM_NODE: SIM_SPECS,
            names.REFERENCE_NODE: REFERENCE_SPECS, names.RECORDER_NODE: RECORDER_SPECS,
            names.BRIDGE_NODE: BRIDGE_SPECS, names.HOLD_NODE: HOLD_SPECS}


if __name__ == "__main__":  # python -m stack_common.parameters: the table of INTERFACES.md
    print(markdown_table(stack_specs()))
