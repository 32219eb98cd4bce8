"""Controller parameter files in the ROS 2 ``ros__parameters`` YAML format.

One schema for the controller node (``--params-file``), ``tuner evaluate --gains``
and the files ``tuner pso`` writes. Unknown keys are an error.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

from .bounds import RATE_HZ, Bound, bound_of, bounded, check_fields
from .controller import PAPER_GAINS, ControllerGains
from .impedance import ImpedanceModel
from .text_file import read_text, yaml_problem

NODE_KEY = "controller_node"  # rcl matches it at the root namespace only
ANY_NAMESPACE_KEY = "/**/controller_node"  # the controller in any namespace

_WATCHDOG = ("10 s: a watchdog slower than that protects nothing (a released leg falls its "
             "0.5 m hip travel in 0.3 s)")


@dataclass(frozen=True)
class ControllerNodeSettings:
    """What the controller node adds to the core's gains and impedance model."""

    rate_hz: float = bounded(1000.0, bound=RATE_HZ)
    effort_limit: tuple[float, float, float] = bounded(
        (10000.0, 10000.0, 10000.0), low=0, low_open=True, high=1e4, unit="N | N·m", length=3,
        why="clamps every command (and is reported); above 1e4 N, N·m a closed loop counts as "
            "diverged (ClosedLoopSettings.effort_bound), so a higher limit would never clamp")
    state_timeout_s: float = bounded(0.05, low=0, low_open=True, high=10, unit="s",
                                     why=f"no valid state this long: zero effort; at most {_WATCHDOG}")
    max_state_age_s: float = bounded(0.05, low=0, low_open=True, high=10, unit="s",
                                     why=f"a state older than this (vs. the newest) is stale; at most "
                                         f"{_WATCHDOG}")
    reference_timeout_s: float = bounded(0.05, low=0, low_open=True, high=10, unit="s",
                                         why=f"a state waiting this long for its GRF or reference gets "
                                             f"zero effort; at most {_WATCHDOG}")
    use_sim_time: bool = False

    def __post_init__(self) -> None:
        check_fields(self, {f: f for f in NODE_PARAMETER_BOUNDS})
        if not isinstance(self.use_sim_time, bool):
            raise ValueError(f"use_sim_time must be true or false, got {self.use_sim_time!r}")

    def as_dict(self) -> dict:
        values = asdict(self)
        values["effort_limit"] = list(self.effort_limit)
        return values


NODE_PARAMETER_BOUNDS = ("rate_hz", "effort_limit", "state_timeout_s", "max_state_age_s",
                         "reference_timeout_s")
NODE_PARAMETER_DEFAULTS = ControllerNodeSettings().as_dict()
GAIN_KEYS = ("Kd", "lambda", "mu", "phi", "adaptation_bound")
IMPEDANCE_KEYS = ("impedance_mass", "impedance_damping", "impedance_stiffness")
ALL_KEYS = GAIN_KEYS + IMPEDANCE_KEYS + tuple(NODE_PARAMETER_DEFAULTS)

# Every numeric key of a gains file / the controller node, with its range (one rule: the
# dataclasses' own bounds).
PARAMETER_BOUNDS: dict[str, Bound] = {
    "Kd": bound_of(ControllerGains, "Kd"), "lambda": bound_of(ControllerGains, "lam"),
    "mu": bound_of(ControllerGains, "mu"), "phi": bound_of(ControllerGains, "phi"),
    "adaptation_bound": bound_of(ControllerGains, "adaptation_bound"),
    "impedance_mass": bound_of(ImpedanceModel, "mass"),
    "impedance_damping": bound_of(ImpedanceModel, "damping"),
    "impedance_stiffness": bound_of(ImpedanceModel, "stiffness"),
    **{key: bound_of(ControllerNodeSettings, key) for key in NODE_PARAMETER_BOUNDS},
}


class ParameterFileError(ValueError):
    """A parameter file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class ControllerParameters:
    gains: ControllerGains = PAPER_GAINS
    impedance: ImpedanceModel = field(default_factory=ImpedanceModel)
    node: dict = field(default_factory=lambda: ControllerNodeSettings().as_dict())

    def to_ros_parameters(self) -> dict:
        imp = self.impedance
        gains = self.gains.to_dict()
        return {**{k: [float(v) for v in vals] for k, vals in gains.items() if k != "adaptation_bound"},
                "adaptation_bound": float(gains["adaptation_bound"]),
                "impedance_mass": list(imp.mass), "impedance_damping": list(imp.damping),
                "impedance_stiffness": list(imp.stiffness), **self.node}


def parameters_from_mapping(values: dict, origin: str = "parameters") -> ControllerParameters:
    """Validate a flat ``{name: value}`` mapping (as in ros__parameters): every key known,
    every value of its type and in its range (prosthesis_core.bounds), named when not."""
    unknown = sorted(set(values) - set(ALL_KEYS))
    if unknown:
        raise ParameterFileError(f"{origin}: unknown parameter(s) {unknown}; known: {', '.join(ALL_KEYS)}")
    defaults = ControllerParameters().to_ros_parameters()
    merged = {**defaults, **values}
    try:
        for key, value in values.items():  # each key by its own name, before the dataclasses
            if key in PARAMETER_BOUNDS:
                PARAMETER_BOUNDS[key].check(key, value)
        gains = ControllerGains(Kd=merged["Kd"], lam=merged["lambda"], mu=merged["mu"], phi=merged["phi"],
                                adaptation_bound=merged["adaptation_bound"])
        impedance = ImpedanceModel(merged["impedance_mass"], merged["impedance_damping"],
                                   merged["impedance_stiffness"])
        node = ControllerNodeSettings(**{k: merged[k] for k in NODE_PARAMETER_DEFAULTS})
    except (TypeError, ValueError) as exc:
        raise ParameterFileError(f"{origin}: {exc}") from None
    return ControllerParameters(gains, impedance, node.as_dict())


def load_parameters(path) -> ControllerParameters:
    path = Path(path)
    try:
        document = yaml.safe_load(read_text(path, ParameterFileError))
    except yaml.YAMLError as exc:
        raise ParameterFileError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    if not isinstance(document, dict):
        raise ParameterFileError(f"{path}: expected a mapping with a 'controller_node' key")
    # The controller's section: controller_node, /**/controller_node, /<namespace>/controller_node
    # (rcl's fully qualified names and wildcards), or /** (every node).
    node_key = next((k for k in document if isinstance(k, str) and (k == "/**" or k.rsplit("/", 1)[-1]
                                                                   == NODE_KEY)), None)
    if node_key is None or not isinstance(document[node_key], dict) \
            or "ros__parameters" not in document[node_key]:
        raise ParameterFileError(f"{path}: expected controller_node: ros__parameters: {{...}}")
    values = document[node_key]["ros__parameters"]
    if not isinstance(values, dict):
        raise ParameterFileError(f"{path}: ros__parameters must be a mapping")
    return parameters_from_mapping(values, origin=str(path))


def dump_parameters(parameters: ControllerParameters, path, comment: str = "",
                    node_key: str = NODE_KEY) -> None:
    """Write a parameter file; ``node_key`` ANY_NAMESPACE_KEY makes it apply in every namespace."""
    text = yaml.safe_dump({node_key: {"ros__parameters": parameters.to_ros_parameters()}},
                          sort_keys=False, default_flow_style=None)
    header = "".join(f"# {line}\n" for line in comment.splitlines())
    Path(path).write_text(header + text)
