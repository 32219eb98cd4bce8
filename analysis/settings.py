"""A trial's settings (the keys of ``tuner evaluate --json``) and where each came from.

In this order of precedence: the command line; the bag's metadata (``custom_data`` in
metadata.yaml, or the ``rosbag2`` metadata record inside the MCAP; values as JSON
text); the plant's ``/diagnostics`` key/values of the same names; what the caller
assumes (robustness.sh knows the scale it ran); else inferred from the data, or
unknown (None).
"""

from __future__ import annotations

import math

import numpy as np

from stack_contract.names import SIM_NODE

from .bag import Bag, parse_custom_value

SETTING_KEYS = ("rate_hz", "scale", "duration_s", "substeps", "scale_geometry", "x0", "command_delay")
PLANT_NODE = SIM_NODE  # the node that owns the trial's settings


class SettingsReader:
    """``values`` (key -> value) and ``source`` (key -> where it came from)."""

    def __init__(self, bag: Bag, overrides: dict) -> None:
        self.values: dict = {}
        self.source: dict = {}
        found: dict = {}
        for key, value in bag.custom_data.items():
            value = parse_custom_value(value)
            if isinstance(value, dict):
                found.update({k: v for k, v in value.items() if k in SETTING_KEYS or k == "phi"})
            elif key in SETTING_KEYS or key == "phi":
                found[key] = value
        for key, value in found.items():
            self.values[key] = value
            self.source[key] = "metadata"
        for key, value in overrides.items():
            if value is not None:
                self.values[key] = value
                self.source[key] = "command line"

    def get(self, key):
        return self.values.get(key)

    def from_diagnostics(self, diagnostics: dict) -> None:
        """Settings the plant reported in /diagnostics, where the metadata is silent.

        Only ``sim_node``: it owns the trial; other nodes' ``rate_hz`` is a measured rate.
        """
        if PLANT_NODE in diagnostics:
            for key in SETTING_KEYS:
                if key in diagnostics[PLANT_NODE] and key not in self.values:
                    self.values[key] = parse_custom_value(diagnostics[PLANT_NODE][key])
                    self.source[key] = f"/diagnostics of {PLANT_NODE}"

    def assume(self, assumed: dict) -> None:
        for key, value in assumed.items():
            if key not in self.values and value is not None:
                self.values[key] = value
                self.source[key] = "assumed by the caller"

    def infer(self, key, value) -> None:
        if key not in self.values:
            self.values[key] = value
            self.source[key] = "inferred" if value is not None else "unknown"

    def settings(self) -> dict:
        """Every key of SETTING_KEYS, typed as ``tuner evaluate --json`` prints them."""
        return {k: coerce(k, self.values.get(k)) for k in SETTING_KEYS}

    def sources(self) -> dict:
        return {k: self.source.get(k, "unknown") for k in SETTING_KEYS}


def coerce(key: str, value):
    """Metadata strings to the types of `tuner evaluate --json`; anything odd is kept as it is."""
    if value is None:
        return None
    try:
        if key in ("rate_hz", "scale", "duration_s"):
            return float(value)
        if key in ("substeps", "command_delay"):
            return int(value)
        if key == "scale_geometry":
            return value if isinstance(value, bool) else {"true": True, "false": False}[str(value).lower()]
    except (TypeError, ValueError, KeyError):
        return value
    return value


def rate_from_stamps(stamps_ns) -> float | None:
    """The sample rate of a topic's stamps: 1 / the median spacing of the distinct stamps,
    rounded to a whole number of Hz when within 1 ppm of one; None for fewer than two."""
    diffs = np.diff(np.unique(np.asarray(stamps_ns, dtype=np.int64)))
    if len(diffs) == 0:
        return None
    rate = 1e9 / float(np.median(diffs))
    if abs(rate - round(rate)) < 1e-6 * rate:
        rate = float(round(rate))
    return rate


def usable_rate(rate) -> bool:
    return isinstance(rate, (int, float)) and not isinstance(rate, bool) and math.isfinite(rate) and rate > 0
