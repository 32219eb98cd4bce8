"""ROS parameter glue: declare a flat mapping, read it back, validate every set.

The validation itself belongs to the core (frozen dataclasses); a node passes a
``validate(values) -> object`` that raises ``ValueError`` with the reason. A set that
fails is refused with that reason and the node keeps its old values.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

DYNAMIC = ParameterDescriptor(dynamic_typing=True)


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


def _plain(value):
    """ROS parameter values as plain Python (arrays as lists)."""
    if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
        return list(value.tolist() if hasattr(value, "tolist") else value)
    return value


def declare_mapping(node: Node, defaults: dict) -> None:
    """Declare each key with its default (YAML overrides apply); types may vary, validation decides."""
    for name, default in defaults.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, default, DYNAMIC)


def read_mapping(node: Node, names) -> dict:
    return {name: _plain(node.get_parameter(name).value) for name in names}


def install_validation(node: Node, names, validate: Callable[[dict], object],
                       apply: Callable[[object], None]) -> None:
    """On every set touching ``names``: validate the merged values; apply or refuse."""
    names = tuple(names)

    def on_set(params: list[Parameter]) -> SetParametersResult:
        touched = {p.name: _plain(p.value) for p in params if p.name in names}
        if not touched:
            return SetParametersResult(successful=True)
        merged = {**read_mapping(node, names), **touched}
        try:
            validated = validate(merged)
        except (TypeError, ValueError) as exc:
            reason = str(exc)
            node.get_logger().warning(f"parameter set refused, old values kept: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        apply(validated)
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
