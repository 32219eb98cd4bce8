"""Typed, read-only ROS parameters for leg_description and live_view.

Each is declared with its type, description, unit and range (what a parameter tool shows);
a value outside them, on the command line or in a file, is an error naming the parameter
(a ValueError: the node exits 2), not rclpy's traceback.
"""

from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.node import Node

_TYPES = {str: ParameterType.PARAMETER_STRING, float: ParameterType.PARAMETER_DOUBLE,
          int: ParameterType.PARAMETER_INTEGER, bool: ParameterType.PARAMETER_BOOL}


def declare(node: Node, name: str, default, description: str, lower=None, upper=None):
    """Declare ``name`` (type of ``default``, read-only, [lower, upper] if given); its value."""
    kind = type(default)
    descriptor = ParameterDescriptor(type=_TYPES[kind], read_only=True, description=description)
    if lower is not None:
        if kind is float:
            descriptor.floating_point_range = [FloatingPointRange(from_value=lower, to_value=upper)]
        else:
            descriptor.integer_range = [IntegerRange(from_value=lower, to_value=upper, step=1)]
    try:
        return node.declare_parameter(name, default, descriptor).value
    except ParameterException as exc:
        raise ValueError(f"parameter {name}: {exc}") from None
