"""Physical ranges of parameters, kept in the metadata of the frozen dataclasses that use them.

A field declared with :func:`bounded` carries a :class:`Bound`: its unit, its range and
the physical reason for the range. The dataclass checks every such field in
``__post_init__`` (:func:`check_fields`), a gains file goes through the same dataclasses,
and the ROS nodes build their parameter descriptors from the same bounds
(``stack_common.parameters``), so one rule holds for a file, a command line and a runtime set.

A value is refused, naming the field, when it is not a number (``True`` is not 1.0, ``"5"``
is not 5), not finite, or outside the range; a vector also when it has the wrong length.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

import numpy as np


class NotANumber(TypeError, ValueError):
    """A value of the wrong type: a bool, a string, None where a number belongs.

    A ``ValueError`` too, so every caller that refuses bad values with the reason
    (``except ValueError``) refuses these the same way.
    """


@dataclass(frozen=True)
class Bound:
    """The range of one parameter, in ``unit``: ``low <= value <= high`` (``low < value``
    when ``low_open``); ``length`` entries when it is a vector; ``why`` says where the
    range comes from."""

    low: float
    high: float
    unit: str
    why: str
    low_open: bool = False
    integer: bool = False
    length: int | None = None

    def __post_init__(self) -> None:
        if not self.low <= self.high:
            raise ValueError(f"a bound's low {self.low!r} must not exceed its high {self.high!r}")

    def describe(self) -> str:
        """The range in words, e.g. ``0 < value <= 10000 N | N·m`` (``each of 3: ...`` for a vector)."""
        each = f"each of {self.length}: " if self.length is not None else ""
        return each + self._range()

    def _range(self) -> str:
        rel = "<" if self.low_open else "<="
        return f"{self.low:g} {rel} value <= {self.high:g}" + (f" {self.unit}" if self.unit else "")

    def check_scalar(self, name: str, value) -> float | int:
        """The value as float (int for an integer bound), or an error naming ``name``."""
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            kind = "an integer" if self.integer else "a number"
            raise NotANumber(f"{name} must be {kind} ({self._range()}), "
                             f"got {_shown(value)}{_text_hint(value)}")
        if self.integer:
            if not isinstance(value, numbers.Integral):
                raise NotANumber(f"{name} must be an integer ({self._range()}), got {_shown(value)}")
            number: float | int = int(value)
        else:
            number = float(value)
            if not math.isfinite(number):
                raise ValueError(f"{name} must be finite ({self._range()}), got {_shown(value)}")
        below = number <= self.low if self.low_open else number < self.low
        if below or number > self.high:
            raise ValueError(f"{name} must satisfy {self._range()} ({self.why}), got {_shown(value)}")
        return number

    def check(self, name: str, value):
        """A scalar as :meth:`check_scalar`; a vector as a tuple of checked entries."""
        if self.length is None:
            return self.check_scalar(name, value)
        if isinstance(value, (str, bytes)) or not _is_sequence(value):
            raise NotANumber(f"{name} must be a list of {self.length} numbers ({self._range()}), "
                             f"got {_shown(value)}{_text_hint(value)}")
        values = list(value)
        if len(values) != self.length:
            raise ValueError(f"{name} must have {self.length} entries, got {len(values)}: "
                             f"[{', '.join(_shown(v) for v in values)}]")
        return tuple(self.check_scalar(f"{name}[{i}]", v) for i, v in enumerate(values))


def _shown(value) -> str:
    """A value as the user wrote it (a numpy scalar as a plain number)."""
    return repr(value.item() if isinstance(value, np.generic) else value)


def _text_hint(value) -> str:
    """YAML 1.1 (PyYAML) reads ``1e300`` as text; say so when the text is a number."""
    if not isinstance(value, str):
        return ""
    try:
        float(value)
    except ValueError:
        return ""
    return " (text, not a number: YAML 1.1 reads an exponent without its sign, e.g. 1e3 or 1.0e3, as text; " \
           "write 1.0e+3)"


def _is_sequence(value) -> bool:
    return isinstance(value, (list, tuple, np.ndarray)) and np.ndim(value) == 1


def bounded(default=None, *, bound: Bound | None = None, no_default: bool = False, **range_):
    """A dataclass field whose metadata carries its :class:`Bound`: ``bound``, or one made
    from ``low``, ``high``, ``unit``, ``why`` (and ``low_open``, ``integer``, ``length``)."""
    if bound is None:
        range_["low"], range_["high"] = float(range_["low"]), float(range_["high"])
        bound = Bound(**range_)
    metadata = {"bound": bound}
    if no_default:
        return field(metadata=metadata)
    return field(default=default, metadata=metadata)


def bound_of(cls, name: str) -> Bound:
    """The :class:`Bound` of dataclass field ``name`` of ``cls``."""
    for f in fields(cls):
        if f.name == name and "bound" in f.metadata:
            return f.metadata["bound"]
    raise KeyError(f"{cls.__name__}.{name} has no bound")


def check_fields(instance, display: dict[str, str] | None = None) -> None:
    """Check (and normalise: floats, tuples) every bounded field of a frozen dataclass.

    ``display`` renames fields in messages (e.g. ``lam`` -> ``lambda``, the file's key).
    """
    owner = type(instance).__name__
    for f in fields(instance):
        bound = f.metadata.get("bound")
        if bound is None:
            continue
        label = (display or {}).get(f.name, f"{owner}.{f.name}")
        object.__setattr__(instance, f.name, bound.check(label, getattr(instance, f.name)))


# --- ranges shared by several dataclasses (one rule, one place) -----------------------------------
RATE_HZ = Bound(1.0, 10000.0, "Hz", "the control loop's sample rate, t_k = k / rate_hz in every stamp; "
                "up to 10 kHz, where the sampled loop behaves like the paper's continuous-time one "
                "(docs/equations.md, docs/reproduction.md)")
SUBSTEPS = Bound(1, 1000, "", "RK4 sub-steps per control period: 1000 cost ~0.3 ms of each 1 ms period "
                 "here (measured, PlantSimulator.step), a third of the real-time budget",
                 integer=True)
SCALE = Bound(0.1, 10.0, "", "the robustness study's factor on the parameters the controller does not "
              "know (docs/equations.md); beyond 10x or below 0.1x the plant is no longer this leg")
TRIAL_DURATION_S = Bound(0.0, 86400.0, "s", "a ROS trial's length, 0 running until stopped; a trial "
                         "longer than a day is a typo")
