"""Study specifications (``tuner study SPEC.yaml``): which gains, over which scenarios.

A spec is a YAML mapping. Every key and value is checked before any rollout, and an
unknown key is an error; messages name the file and the key path.

    description: free text (figure titles)
    gains: paper | FILE.yaml | [paper, FILE.yaml, ...] | {label: paper | FILE.yaml, ...}
    draws: 10000          # Monte Carlo draws: needed by any drawn axis
    seed: 1               # seed of the draws: needed with draws
    axes:                 # each one a grid (every value) or drawn once per draw
      m1: [0.7, 1.0, 1.3]                          # grid: these values
      I3z: {linspace: [0.7, 1.3, 13]}              # grid: evenly spaced
      m2: {uniform: [0.7, 1.3]}                    # drawn
      c3: {loguniform: [0.7, 1.3]}
      b: {normal: [1.0, 0.1], within: [0.7, 1.3]}  # redrawn outside ``within``
      command_delay: [0, 1, 2]                     # or {choice: [0, 1, 2]}
      rate_hz: 1000                                # one value: a one-value grid
    substeps: 4
    x0: desired | paper
    scale_geometry: false
    map: [I3z, command_delay]                      # the stability map's two axes

Axes: the per-parameter factors m1 m2 m3 c2 c3 I2z I3z f b (the plant's parameter is
the model's times the factor), ``scale`` (every uncertain parameter, like
``tuner evaluate --scale``; the plant is model × factor × scale), ``command_delay``
(periods), ``rate_hz``, ``duration_s`` and ``gait`` (CSV files; ``default`` is the
bundled CSU gait). Factors and scale may be grids or any distribution; the others grids
or ``choice``. Files are relative to the spec's directory. An axis left out takes its
default (factor 1, delay 0, 1000 Hz, 4 s, the CSU gait).

Scenarios: every draw of the drawn axes is crossed with every cell of the grid axes, so
all grid cells (e.g. each command delay) and all gains see the same drawn population.
Each drawn axis has its own random stream, ``numpy.random.default_rng([seed, i])``
with i the axis's place in ``AXES``: adding or removing another axis leaves its draws
as they were.
"""

from __future__ import annotations

import itertools
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from prosthesis_core.bounds import SCALE
from prosthesis_core.closed_loop import X0_CHOICES, ClosedLoopSettings
from prosthesis_core.controller import PAPER_GAINS, ControllerGains
from prosthesis_core.gains_file import ParameterFileError, load_parameters
from prosthesis_core.gait import GaitFileError, GaitReference, load_gait
from prosthesis_core.impedance import ImpedanceModel
from prosthesis_core.params import UNCERTAIN_FIELDS
from prosthesis_core.plant import last_sample_time
from prosthesis_core.text_file import read_text, yaml_problem

FACTOR_AXES = UNCERTAIN_FIELDS  # m1 m2 m3 c2 c3 I2z I3z f b
AXES = FACTOR_AXES + ("scale", "command_delay", "rate_hz", "duration_s", "gait")
CONTINUOUS_AXES = FACTOR_AXES + ("scale",)
AXIS_DEFAULTS = {**{a: 1.0 for a in CONTINUOUS_AXES}, "command_delay": 0, "rate_hz": 1000.0,
                 "duration_s": 4.0, "gait": "default"}
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")
GRID_FORMS = ("linspace",)
TOP_KEYS = ("description", "gains", "draws", "seed", "axes", "substeps", "x0", "scale_geometry", "map")
DEFAULT_GAIT = "default"
MAX_ROLLOUTS = 50_000_000  # beyond this the per-rollout table alone outgrows a workstation


class StudySpecError(ValueError):
    """A spec that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class GainsEntry:
    """One gains set of the study: a label, where it came from, the gains and impedance."""

    label: str
    source: str  # "paper" or the file as written in the spec
    gains: ControllerGains
    impedance: ImpedanceModel


@dataclass(frozen=True)
class Axis:
    """One scenario axis: a grid (``values``) or a distribution drawn per draw."""

    name: str
    values: tuple = ()  # grid values, or choice's values
    distribution: str | None = None  # None: a grid
    parameters: tuple[float, ...] = ()  # uniform/loguniform (low, high); normal (mean, sd)
    within: tuple[float, float] | None = None  # normal: redraw outside

    @property
    def drawn(self) -> bool:
        return self.distribution is not None

    @property
    def varies(self) -> bool:
        return self.drawn or len(self.values) > 1

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n values (choice: indices into ``values``)."""
        if self.distribution == "choice":
            return rng.integers(len(self.values), size=n)
        if self.distribution == "uniform":
            return rng.uniform(self.parameters[0], self.parameters[1], size=n)
        if self.distribution == "loguniform":
            low, high = np.log(self.parameters[0]), np.log(self.parameters[1])
            return np.exp(rng.uniform(low, high, size=n))
        mean, sd = self.parameters
        low, high = self.within
        out = rng.normal(mean, sd, size=n)
        bad = (out < low) | (out > high)
        while bad.any():  # the stream decides, so the same seed redraws the same values
            out[bad] = rng.normal(mean, sd, size=int(bad.sum()))
            bad = (out < low) | (out > high)
        return out

    def describe(self) -> str:
        if not self.drawn:
            return f"{self.name}: " + ", ".join(f"{v:g}" if isinstance(v, float) else str(v)
                                                 for v in self.values)
        if self.distribution == "choice":
            return f"{self.name}: choice of " + ", ".join(str(v) for v in self.values)
        text = f"{self.name}: {self.distribution}({', '.join(f'{p:g}' for p in self.parameters)})"
        return text + (f" within [{self.within[0]:g}, {self.within[1]:g}]" if self.within else "")


@dataclass(frozen=True)
class ScenarioTable:
    """One row per scenario (a plant and trial, gains apart), in study order.

    Scenario s = cell × draws + draw, cells enumerating the grid axes in ``AXES`` order
    with the last one fastest.
    """

    draw: np.ndarray  # (n,) int
    factors: np.ndarray  # (n, 9) in FACTOR_AXES order
    scale: np.ndarray  # (n,)
    command_delay: np.ndarray  # (n,) int
    rate_hz: np.ndarray  # (n,)
    duration_s: np.ndarray  # (n,)
    gait: np.ndarray  # (n,) int, index into StudySpec.gaits

    def __len__(self) -> int:
        return len(self.draw)


@dataclass(frozen=True)
class StudySpec:
    path: Path
    description: str
    gains: tuple[GainsEntry, ...]
    axes: dict[str, Axis]  # every axis of AXES, defaults filled in
    draws: int  # 1 when nothing is drawn
    seed: int | None
    substeps: int
    x0: str
    scale_geometry: bool
    map_axes: tuple[str, str] | None
    gaits: tuple[GaitReference, ...] = field(repr=False)  # in the order of axes["gait"].values

    @property
    def grid_axes(self) -> list[Axis]:
        return [self.axes[a] for a in AXES if not self.axes[a].drawn]

    @property
    def drawn_axes(self) -> list[Axis]:
        return [self.axes[a] for a in AXES if self.axes[a].drawn]

    @property
    def varying_axes(self) -> list[str]:
        return [a for a in AXES if self.axes[a].varies]

    @property
    def cells(self) -> int:
        return math.prod(len(a.values) for a in self.grid_axes)

    @property
    def scenarios(self) -> int:
        return self.cells * self.draws

    @property
    def rollouts(self) -> int:
        return self.scenarios * len(self.gains)

    def settings(self, rate_hz: float, duration_s: float, command_delay: int = 0) -> ClosedLoopSettings:
        return ClosedLoopSettings(rate_hz=float(rate_hz), duration_s=float(duration_s),
                                  substeps=self.substeps, x0=self.x0, scale_geometry=self.scale_geometry,
                                  command_delay=int(command_delay))

    def scenario_table(self) -> ScenarioTable:
        grid = self.grid_axes
        shape = [len(a.values) for a in grid]
        n_cells = math.prod(shape)
        cell = np.repeat(np.arange(n_cells), self.draws)
        draw = np.tile(np.arange(self.draws), n_cells)
        digits = dict(zip([a.name for a in grid], np.unravel_index(cell, shape) if grid else (), strict=True))

        def column(name: str) -> np.ndarray:
            """Grid and choice axes: the value index of each scenario; others the value."""
            axis = self.axes[name]
            if not axis.drawn:
                return digits[name]
            return axis.draw(np.random.default_rng([self.seed, AXES.index(name)]), self.draws)[draw]

        def values(name: str, dtype) -> np.ndarray:
            axis, col = self.axes[name], column(name)
            if axis.drawn and axis.distribution != "choice":
                return col.astype(dtype)
            return np.asarray(axis.values, dtype=dtype)[col]

        return ScenarioTable(
            draw=draw,
            factors=np.stack([values(a, np.float64) for a in FACTOR_AXES], axis=1).reshape(-1, 9),
            scale=values("scale", np.float64),
            command_delay=values("command_delay", np.int64),
            rate_hz=values("rate_hz", np.float64),
            duration_s=values("duration_s", np.float64),
            gait=column("gait").astype(np.int64))

    def plant_rows(self) -> np.ndarray:
        """Scenario ids (m, d): each row one plant, each column one of the grid's command
        delays (one column when the delay is fixed or drawn)."""
        ids = np.arange(self.scenarios)
        axis = self.axes["command_delay"]
        if axis.drawn or len(axis.values) == 1:
            return ids[:, None]
        names = [a.name for a in self.grid_axes]
        shape = [len(a.values) for a in self.grid_axes] + [self.draws]
        k = names.index("command_delay")
        return np.moveaxis(ids.reshape(shape), k, -1).reshape(-1, shape[k])

    def to_dict(self) -> dict:
        """What summary.json records of the spec."""
        return {"spec": str(self.path), "description": self.description,
                "gains": {g.label: g.source for g in self.gains},
                "draws": self.draws, "seed": self.seed, "cells": self.cells,
                "axes": [self.axes[a].describe() for a in self.varying_axes],
                "substeps": self.substeps, "x0": self.x0, "scale_geometry": self.scale_geometry,
                "map": list(self.map_axes) if self.map_axes else None}


# --- parsing ------------------------------------------------------------------------


class _Checker:
    """Raises StudySpecError with the file and the key path."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, message: str):
        raise StudySpecError(f"{self.path}: {key}: {message}")

    def integer(self, key: str, value, minimum: int) -> int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            self.fail(key, f"must be a whole number, got {value!r}")
        if value < minimum:
            self.fail(key, f"must be >= {minimum}, got {value!r}")
        return int(value)

    def number(self, key: str, value, *, positive: bool = True) -> float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            self.fail(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        if positive and value <= 0:
            self.fail(key, f"must be > 0, got {value!r}")
        return value

    def pair(self, key: str, value, *, positive: bool) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            self.fail(key, f"must be a list [low, high], got {value!r}")
        low, high = (self.number(f"{key}[{i}]", v, positive=positive) for i, v in enumerate(value))
        if not low < high:
            self.fail(key, f"is empty or inverted: low {low:g} must be < high {high:g}")
        return low, high


def _axis_value(check: _Checker, name: str, key: str, value, base: Path):
    if name == "command_delay":
        return check.integer(key, value, 0)
    if name == "gait":
        if not isinstance(value, str) or not value:
            check.fail(key, f"must be a gait CSV file or {DEFAULT_GAIT!r}, got {value!r}")
        return value
    return check.number(key, value)


def _check_scale_range(check: _Checker, axis: Axis) -> None:
    """Every scale a study can run within the plant's range (ClosedLoopSettings.scale, the
    same as ``tuner evaluate --scale``): a grid's values, a distribution's support."""
    reach = {None: axis.values, "choice": axis.values, "normal": axis.within or ()}.get(
        axis.distribution, axis.parameters)
    for value in reach:
        try:
            SCALE.check_scalar("scale", value)
        except ValueError as exc:
            check.fail("axes.scale", str(exc))


def _parse_axis(check: _Checker, name: str, raw, base: Path) -> Axis:
    key = f"axes.{name}"
    if isinstance(raw, dict):
        forms = [k for k in raw if k in DISTRIBUTIONS + GRID_FORMS]
        if len(forms) != 1:
            check.fail(key, f"expected one of {', '.join(DISTRIBUTIONS + GRID_FORMS)}, "
                            f"got keys {sorted(map(str, raw))}")
        form = forms[0]
        allowed = {form, "within"} if form == "normal" else {form}
        unknown = sorted(map(str, set(raw) - allowed))
        if unknown:
            check.fail(key, f"unknown key(s) {unknown} beside {form!r}")
        if form != "choice" and name not in CONTINUOUS_AXES:
            check.fail(f"{key}.{form}", f"{name} takes a list of values or choice, "
                                        f"not {form} ({', '.join(CONTINUOUS_AXES)} take distributions)")
        body = raw[form]
        if form == "linspace":
            if not isinstance(body, list) or len(body) != 3:
                check.fail(f"{key}.linspace", f"must be [low, high, count], got {body!r}")
            low, high = check.pair(f"{key}.linspace", body[:2], positive=True)
            count = check.integer(f"{key}.linspace[2]", body[2], 2)
            return Axis(name, tuple(float(v) for v in np.linspace(low, high, count)))
        if form == "choice":
            values = _value_list(check, name, f"{key}.choice", body, base)
            return Axis(name, values, "choice")
        if form in ("uniform", "loguniform"):
            return Axis(name, (), form, check.pair(f"{key}.{form}", body, positive=True))
        if not isinstance(body, list) or len(body) != 2:
            check.fail(f"{key}.normal", f"must be [mean, sd], got {body!r}")
        mean = check.number(f"{key}.normal[0]", body[0])
        sd = check.number(f"{key}.normal[1]", body[1])
        if "within" not in raw:
            check.fail(key, "normal needs within: [low, high] (the factor must stay > 0; "
                            "draws outside are redrawn)")
        within = check.pair(f"{key}.within", raw["within"], positive=True)
        if not within[0] <= mean <= within[1]:
            check.fail(f"{key}.within", f"[{within[0]:g}, {within[1]:g}] must contain the mean {mean:g}")
        return Axis(name, (), "normal", (mean, sd), within)
    return Axis(name, _value_list(check, name, key, raw if isinstance(raw, list) else [raw], base))


def _value_list(check: _Checker, name: str, key: str, values, base: Path) -> tuple:
    if not isinstance(values, list) or not values:
        check.fail(key, f"must be a non-empty list, got {values!r}")
    out = tuple(_axis_value(check, name, f"{key}[{i}]", v, base) for i, v in enumerate(values))
    if len(set(out)) != len(out):
        check.fail(key, f"repeats a value: {list(out)}")
    return out


def _parse_gains(check: _Checker, raw, base: Path) -> tuple[GainsEntry, ...]:
    if isinstance(raw, str):
        raw = [raw]
    if isinstance(raw, list):
        if not raw:
            check.fail("gains", "must name at least one gains set")
        for i, source in enumerate(raw):
            if not isinstance(source, str) or not source:
                check.fail(f"gains[{i}]", f"must be 'paper' or a parameter file, got {source!r}")
        labels = ["paper" if source == "paper" else Path(source).stem for source in raw]
        if len(set(labels)) != len(labels):
            check.fail("gains", f"two entries have the same label {labels}; "
                                "label them: {label: FILE, ...}")
        raw = dict(zip(labels, raw, strict=True))
    if not isinstance(raw, dict) or not raw:
        check.fail("gains", f"must be 'paper', a file, a list or a mapping of labels, got {raw!r}")
    entries = []
    for label, source in raw.items():
        key = f"gains.{label}"
        if not isinstance(label, str) or not label.strip():
            check.fail("gains", f"label {label!r} must be a non-empty text")
        if not isinstance(source, str) or not source:
            check.fail(key, f"must be 'paper' or a parameter file, got {source!r}")
        if source == "paper":
            entries.append(GainsEntry(label, source, PAPER_GAINS, ImpedanceModel()))
            continue
        try:
            params = load_parameters(base / source)
        except ParameterFileError as exc:
            check.fail(key, str(exc))
        entries.append(GainsEntry(label, source, params.gains, params.impedance))
    return tuple(entries)


def load_spec(path) -> StudySpec:
    """Read and check a spec file; StudySpecError names what is wrong."""
    path = Path(path)
    try:
        document = yaml.safe_load(read_text(path, StudySpecError))
    except yaml.YAMLError as exc:
        raise StudySpecError(f"{path}: not valid YAML: {yaml_problem(exc)}") from None
    return spec_from_mapping(document, path)


def spec_from_mapping(document, path: Path) -> StudySpec:
    path = Path(path)
    check = _Checker(path)
    base = path.parent
    if not isinstance(document, dict):
        raise StudySpecError(f"{path}: expected a mapping with keys {', '.join(TOP_KEYS)}")
    unknown = sorted(str(k) for k in set(document) - set(TOP_KEYS))
    if unknown:
        raise StudySpecError(f"{path}: unknown key(s) {unknown}; known: {', '.join(TOP_KEYS)}")
    description = document.get("description", "")
    if not isinstance(description, str):
        check.fail("description", f"must be text, got {description!r}")
    raw_axes = document.get("axes", {})
    if raw_axes is None:
        raw_axes = {}
    if not isinstance(raw_axes, dict):
        check.fail("axes", f"must be a mapping of axis: values, got {raw_axes!r}")
    unknown_axes = sorted(str(k) for k in set(raw_axes) - set(AXES))
    if unknown_axes:
        check.fail("axes", f"unknown axis/axes {unknown_axes}; known: {', '.join(AXES)}")
    axes = {name: _parse_axis(check, name, raw_axes[name], base) if name in raw_axes
            else Axis(name, (AXIS_DEFAULTS[name],)) for name in AXES}
    _check_scale_range(check, axes["scale"])

    drawn = [a.name for a in axes.values() if a.drawn]
    if "draws" in document:
        draws = check.integer("draws", document["draws"], 1)
        if not drawn:
            check.fail("draws", "no axis is drawn (uniform, loguniform, normal or choice): "
                                "every draw would be the same scenario")
    elif drawn:
        check.fail("draws", f"missing: axes {drawn} are drawn, so the spec needs draws: N")
    else:
        draws = 1
    seed = None
    if "seed" in document:
        if not drawn:
            check.fail("seed", "no axis is drawn, nothing uses the seed")
        seed = check.integer("seed", document["seed"], 0)
    elif drawn:
        check.fail("seed", "missing: a drawn study needs seed: N (the same seed draws the same scenarios)")

    substeps = check.integer("substeps", document.get("substeps", 4), 1)
    x0 = document.get("x0", "desired")
    if x0 not in X0_CHOICES:
        check.fail("x0", f"must be one of {X0_CHOICES}, got {x0!r}")
    scale_geometry = document.get("scale_geometry", False)
    if not isinstance(scale_geometry, bool):
        check.fail("scale_geometry", f"must be true or false, got {scale_geometry!r}")

    gains = _parse_gains(check, document.get("gains", "paper"), base)
    gaits = []
    # Each gait serves every trial: a file reaching the longest one's last sample is followed
    # as given, a shorter one looped (prosthesis_core.gait's rules, as tuner evaluate --gait).
    longest = max((last_sample_time(float(d), float(r))
                   for r in axes["rate_hz"].values for d in axes["duration_s"].values), default=math.inf)
    for i, name in enumerate(axes["gait"].values):
        try:
            gaits.append(load_gait(None if name == DEFAULT_GAIT else base / name, last_sample_s=longest))
        except GaitFileError as exc:
            check.fail(f"axes.gait[{i}]", str(exc))

    spec = StudySpec(path, description, gains, axes, draws, seed, substeps, x0, scale_geometry,
                     None, tuple(gaits))
    for rate, duration, delay in itertools.product(axes["rate_hz"].values, axes["duration_s"].values,
                                                   axes["command_delay"].values):
        try:
            spec.settings(rate, duration, delay)
        except ValueError as exc:
            check.fail("axes", f"rate_hz {rate:g}, duration_s {duration:g}, command_delay {delay}: {exc}")

    map_axes = None
    if "map" in document:
        raw_map = document["map"]
        if not isinstance(raw_map, list) or len(raw_map) != 2 or len(set(map(str, raw_map))) != 2:
            check.fail("map", f"must be two different axes [x, y], got {raw_map!r}")
        for name in raw_map:
            if name not in AXES:
                check.fail("map", f"{name!r} is not an axis; known: {', '.join(AXES)}")
            if not axes[name].varies:
                check.fail("map", f"axis {name!r} does not vary in this study (one value)")
        map_axes = (raw_map[0], raw_map[1])
    elif len(spec.varying_axes) >= 2:
        map_axes = tuple(spec.varying_axes[:2])
    if spec.rollouts > MAX_ROLLOUTS:
        check.fail("axes", f"{spec.rollouts} rollouts, more than {MAX_ROLLOUTS}: split the study")
    return StudySpec(path, description, gains, axes, draws, seed, substeps, x0, scale_geometry,
                     map_axes, tuple(gaits))
