"""Controller parameter files in the ROS 2 ``ros__parameters`` YAML format.

One schema for the controller node (``--params-file``), ``tuner evaluate --gains``
and the files ``tuner pso`` writes. Unknown keys are an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .controller import PAPER_GAINS, ControllerGains
from .impedance import ImpedanceModel

NODE_KEYS = ("controller_node", "/**")

# Parameters the controller node adds to the core's gains and impedance model.
NODE_PARAMETER_DEFAULTS = {
    "rate_hz": 1000.0,
    "effort_limit": [10000.0, 10000.0, 10000.0],  # N, N·m, N·m; clamps and is reported
    "state_timeout_s": 0.05,  # no valid state this long: zero effort
    "max_state_age_s": 0.05,  # a state older than this (vs. the newest) is stale
    "reference_timeout_s": 0.05,
    "use_sim_time": False,
}
GAIN_KEYS = ("Kd", "lambda", "mu", "phi")
IMPEDANCE_KEYS = ("impedance_mass", "impedance_damping", "impedance_stiffness")
ALL_KEYS = GAIN_KEYS + IMPEDANCE_KEYS + tuple(NODE_PARAMETER_DEFAULTS)


class ParameterFileError(ValueError):
    """A parameter file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class ControllerParameters:
    gains: ControllerGains = PAPER_GAINS
    impedance: ImpedanceModel = field(default_factory=ImpedanceModel)
    node: dict = field(default_factory=lambda: dict(NODE_PARAMETER_DEFAULTS))

    def to_ros_parameters(self) -> dict:
        imp = self.impedance
        return {**{k: [float(v) for v in vals] for k, vals in self.gains.to_dict().items()},
                "impedance_mass": list(imp.mass), "impedance_damping": list(imp.damping),
                "impedance_stiffness": list(imp.stiffness), **self.node}


def parameters_from_mapping(values: dict, origin: str = "parameters") -> ControllerParameters:
    """Validate a flat ``{name: value}`` mapping (as in ros__parameters)."""
    unknown = sorted(set(values) - set(ALL_KEYS))
    if unknown:
        raise ParameterFileError(f"{origin}: unknown parameter(s) {unknown}; known: {', '.join(ALL_KEYS)}")
    defaults = ControllerParameters().to_ros_parameters()
    merged = {**defaults, **values}
    try:
        gains = ControllerGains(Kd=merged["Kd"], lam=merged["lambda"], mu=merged["mu"], phi=merged["phi"])
        impedance = ImpedanceModel(merged["impedance_mass"], merged["impedance_damping"],
                                   merged["impedance_stiffness"])
    except (TypeError, ValueError) as exc:
        raise ParameterFileError(f"{origin}: {exc}") from None
    node = _validated_node_values({k: merged[k] for k in NODE_PARAMETER_DEFAULTS}, origin)
    return ControllerParameters(gains, impedance, node)


def _validated_node_values(node: dict, origin: str) -> dict:
    """The controller node's own parameters: rates and timeouts > 0, three effort limits > 0."""
    out = dict(node)
    for key in ("rate_hz", "state_timeout_s", "max_state_age_s", "reference_timeout_s"):
        value = node[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value) or value <= 0:
            raise ParameterFileError(f"{origin}: {key} must be a finite number > 0, got {value!r}")
        out[key] = float(value)
    limit = node["effort_limit"]
    try:
        values = [float(v) for v in limit]
    except (TypeError, ValueError):
        values = []
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values) \
            or any(isinstance(v, bool) for v in limit):
        raise ParameterFileError(f"{origin}: effort_limit must be 3 finite numbers > 0 "
                                 f"(N, N·m, N·m), got {limit!r}")
    out["effort_limit"] = values
    if not isinstance(node["use_sim_time"], bool):
        raise ParameterFileError(f"{origin}: use_sim_time must be true or false, "
                                 f"got {node['use_sim_time']!r}")
    return out


def load_parameters(path) -> ControllerParameters:
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ParameterFileError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ParameterFileError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(document, dict):
        raise ParameterFileError(f"{path}: expected a mapping with a 'controller_node' key")
    node_key = next((k for k in NODE_KEYS if k in document), None)
    if node_key is None or not isinstance(document[node_key], dict) \
            or "ros__parameters" not in document[node_key]:
        raise ParameterFileError(f"{path}: expected controller_node: ros__parameters: {{...}}")
    values = document[node_key]["ros__parameters"]
    if not isinstance(values, dict):
        raise ParameterFileError(f"{path}: ros__parameters must be a mapping")
    return parameters_from_mapping(values, origin=str(path))


def dump_parameters(parameters: ControllerParameters, path, comment: str = "") -> None:
    text = yaml.safe_dump({"controller_node": {"ros__parameters": parameters.to_ros_parameters()}},
                          sort_keys=False, default_flow_style=None)
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    Path(path).write_text(header + text)
