"""One recorded trial, analysed in a single streaming pass: Table II (Eqs. 30–34) and figure data.

Samples are paired by stamp as ``ros2_ws/INTERFACES.md`` defines them: sample k of
``/joint_states`` (x_k, stamp t_k), ``/reference`` (r_k, stamp t_k), ``/controller/state``
(t_s = t_k, the effort u_k computed for that state, qr, s, s∆, p̂) and ``/grf`` (stamp t_k).
Completed samples are fed, in order of k and in blocks, to the core's streaming
accumulator (:func:`prosthesis_core.cost.accumulate_chunk`), so the numbers are the
ones ``tuner evaluate`` computes and memory does not grow with the bag's length:
only samples still waiting for a partner, one block, and a decimated copy for the
figures are held.

Divergence is judged as the offline closed loop judges it (ClosedLoopSettings):
a non-finite state, the hip beyond ±hip_travel_bound_m, or an effort beyond
effort_bound; samples from the first such one on are not counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.cost import EFFORT_UNITS, STATE_UNITS, TableII, accumulate_chunk, new_accumulator
from prosthesis_core.gait import HEEL_STRIKE_THRESHOLD_N
from prosthesis_core.params import PAPER_X0
from stack_contract.names import JOINT_NAMES, SIM_NODE, sample_from_ns

from . import cdr
from .bag import Bag, BagError, parse_custom_value

JOINTS = JOINT_NAMES
STATE_NAMES = ("q1 hip", "q2 thigh", "q3 knee", "q̇1 hip", "q̇2 thigh", "q̇3 knee")
EFFORT_NAMES = ("f hip", "τ thigh", "τ knee")

CONTRACT = {
    "/joint_states": cdr.JOINT_STATE,
    "/grf": cdr.WRENCH_STAMPED,
    "/effort_controller/commands": cdr.FLOAT64_MULTI_ARRAY,
    "/reference": cdr.JOINT_TRAJECTORY,
    "/controller/state": cdr.FLOAT64_MULTI_ARRAY,
    "/diagnostics": cdr.DIAGNOSTIC_ARRAY,
    "/clock": cdr.CLOCK,
}
REQUIRED_TOPICS = ("/joint_states", "/reference", "/controller/state")

# Paper Table II, nominal column: the scale at which a tracking error is "large" when
# naming the state that ran away in a diverged run.
PAPER_NOMINAL_RMSE = (0.0014, 0.0078, 0.0049, 0.0089, 0.0683, 0.0317)

# One row per sample: [t, x(6), r(9), u(3), grf Fx Fz (2), qr(3), dqr(3), s(3), s∆(3), p̂(8), T̂e(3),
# u applied (3)]; u is the effort Table II uses (the command, or the applied effort).
COLUMNS = {"t": slice(0, 1), "x": slice(1, 7), "ref": slice(7, 16), "u": slice(16, 19),
           "grf": slice(19, 21), "qr": slice(21, 24), "dqr": slice(24, 27), "s": slice(27, 30),
           "s_delta": slice(30, 33), "p_hat": slice(33, 41), "te_hat": slice(41, 44),
           "u_applied": slice(44, 47)}
ROW = 47
EFFORT_SOURCES = {
    "command": "the command for sample k (u of /controller/state)",
    "applied": "the effort applied over [t_k, t_k+1) (effort of /joint_states at k+1)",
}
STATE_GROUPS = (("qr", 3), ("dqr", 3), ("s_delta", 3), ("s", 3), ("p_hat", 8), ("u", 3), ("te_hat", 3))

BLOCK = 4096  # samples per accumulate_chunk call
PAIRING_WINDOW = 5000  # samples: a sample still incomplete this far behind the newest is dropped
PLOT_POINTS = 20000  # at most this many samples kept for the figures (decimated beyond)
RATE_LOOKAHEAD = 64  # /joint_states messages used to infer the rate when the bag does not say
RATE_LOOKAHEAD_MESSAGES = 20000  # ... read from at most this many first messages

PLANT_NODE = SIM_NODE  # the node that owns the trial's settings
SETTING_KEYS = ("rate_hz", "scale", "duration_s", "substeps", "scale_geometry", "x0", "command_delay")


class TrialError(BagError):
    """The bag is readable but is not a trial this analysis understands."""


def state_layout(label: str) -> dict[str, slice]:
    """Where each /controller/state quantity sits, from ``layout.dim[0].label``."""
    names = [n.strip() for n in label.split(",")]
    if "t_s" not in names:
        raise ValueError(f"label has no 't_s' entry: {label!r}")
    layout = {"t": slice(names.index("t_s"), names.index("t_s") + 1)}
    for group, size in STATE_GROUPS:
        prefix = group + "_"
        idx = [i for i, n in enumerate(names) if n.startswith(prefix)
               and not (group == "s" and n.startswith("s_delta_"))]
        if len(idx) != size or idx != list(range(idx[0], idx[0] + size)):
            raise ValueError(f"label needs {size} consecutive '{prefix}*' entries: {label!r}")
        layout[group] = slice(idx[0], idx[0] + size)
    return layout


@dataclass
class Rejections:
    """Messages that could not be used, counted by topic and reason."""

    counts: dict[str, int] = field(default_factory=dict)

    def add(self, topic: str, reason: str) -> None:
        key = f"{topic}: {reason}"
        self.counts[key] = self.counts.get(key, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())


@dataclass
class Divergence:
    t: float
    reason: str
    state_errors: np.ndarray  # (6,) x − r at that sample (NaN when not finite)
    worst_state: int  # index into STATE_NAMES
    p_hat_change: np.ndarray | None  # (8,) relative change of p̂ from p̂(0)

    def describe(self) -> str:
        i = self.worst_state
        err = self.state_errors[i]
        text = (f"diverged at t = {self.t:.3f} s: {self.reason}; largest tracking error in "
                f"x{i + 1} ({STATE_NAMES[i]}): {err:.3g} {STATE_UNITS[i]}")
        if self.p_hat_change is not None and np.all(np.isfinite(self.p_hat_change)):
            j = int(np.argmax(np.abs(self.p_hat_change)))
            text += f"; p̂{j + 1} moved most ({100 * self.p_hat_change[j]:+.0f}% from p̂(0))"
        return text


class _Decimated:
    """A bounded copy of the sample rows: every ``stride``-th sample, stride doubling when full."""

    def __init__(self, capacity: int) -> None:
        self.rows = np.empty((capacity, ROW))
        self.n = 0
        self.stride = 1
        self.seen = 0

    def extend(self, rows: np.ndarray) -> None:
        index = self.seen + np.arange(len(rows))
        self.seen += len(rows)
        while True:
            chosen = rows[index % self.stride == 0]
            if self.n + len(chosen) <= len(self.rows):
                break
            keep = self.rows[:self.n:2].copy()
            self.n = len(keep)
            self.rows[:self.n] = keep
            self.stride *= 2
        self.rows[self.n:self.n + len(chosen)] = chosen
        self.n += len(chosen)

    def column(self, name: str) -> np.ndarray:
        return self.rows[:self.n, COLUMNS[name]]


@dataclass
class TrialAnalysis:
    """Everything the report needs from one bag (see :func:`analyse`)."""

    path: str
    table: TableII
    settings: dict  # the settings keys of `tuner evaluate --json`
    settings_source: dict  # key -> "metadata" | "command line" | "inferred" | "unknown"
    divergence: Divergence | None
    samples: int  # counted in Table II
    paired: int  # complete samples seen (including any after a divergence)
    incomplete: int
    rejections: Rejections
    heel_strikes: np.ndarray  # s
    series: dict  # name -> (n, k) decimated arrays for the figures
    plot_stride: int
    phi: tuple[float, float, float]
    phi_source: str
    topic_counts: dict
    diagnostics: dict  # node -> {key: value} of its last DiagnosticStatus
    warnings: list[str]
    effort: str = "command"  # a key of EFFORT_SOURCES
    ended_early: float | None = None  # t of the last sample when the bag stops short of duration_s

    def summary(self) -> dict:
        """The keys and meaning of ``tuner evaluate --json``."""
        div = self.divergence
        return {**self.table.to_dict(), "diverged": div is not None,
                "diverged_at": None if div is None else div.t, **self.settings}


def _reference_values(msg: cdr.Trajectory) -> np.ndarray | str:
    if len(msg.points) != 1:
        return f"{len(msg.points)} trajectory points (expected 1)"
    point = msg.points[0]
    try:
        order = [msg.joint_names.index(j) for j in JOINTS]
    except ValueError:
        return f"joint_names {list(msg.joint_names)} lack one of {list(JOINTS)}"
    n = len(msg.joint_names)
    if len(point.positions) != n or len(point.velocities) != n:
        return "positions/velocities do not match joint_names"
    acc = point.accelerations if len(point.accelerations) == n else np.zeros(n)
    values = np.concatenate([point.positions[order], point.velocities[order], acc[order]])
    if not np.all(np.isfinite(values)):
        return "non-finite reference"
    return values


class _Settings:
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

    def from_diagnostics(self, diagnostics: dict) -> None:
        """Settings the plant reported in /diagnostics, where the metadata is silent.

        Only ``sim_node``: it owns the trial; other nodes' ``rate_hz`` is a measured rate.
        """
        for node in [n for n in diagnostics if n == PLANT_NODE]:
            for key in SETTING_KEYS:
                if key in diagnostics[node] and key not in self.values:
                    self.values[key] = parse_custom_value(diagnostics[node][key])
                    self.source[key] = f"/diagnostics of {node}"

    def get(self, key):
        return self.values.get(key)

    def infer(self, key, value) -> None:
        if key not in self.values:
            self.values[key] = value
            self.source[key] = "inferred" if value is not None else "unknown"


def _check_topics(bag: Bag, required) -> None:
    declared = bag.metadata.get("topics_with_message_count")
    if not isinstance(declared, list):
        return
    names = {}
    for entry in declared:
        meta = entry.get("topic_metadata", {}) if isinstance(entry, dict) else {}
        names[meta.get("name")] = (meta.get("type"), entry.get("message_count"))
    missing = [t for t in required if t not in names]
    if missing:
        raise TrialError(f"{bag.path}: missing topic(s) {', '.join(missing)} (metadata.yaml lists "
                         f"{', '.join(sorted(n for n in names if n))}); need {', '.join(required)}")
    for topic, msgtype in CONTRACT.items():
        if topic in names and names[topic][0] not in (None, msgtype):
            raise TrialError(f"{bag.path}: topic {topic} has type {names[topic][0]}, "
                             f"the contract says {msgtype}")


def analyse(bag: Bag, *, scale: float | None = None, scale_geometry: bool | None = None,
            closed_loop: ClosedLoopSettings | None = None, assumed: dict | None = None,
            effort: str = "command") -> TrialAnalysis:
    """Stream the bag once and return its Table II, divergence and figure data.

    ``scale``/``scale_geometry`` override the bag; ``assumed`` settings apply only where
    the bag says nothing (robustness.sh knows the scale it ran). ``closed_loop`` supplies
    the divergence bounds (default: ClosedLoopSettings()). ``effort`` picks u_k for
    Table II (EFFORT_SOURCES): the same in lockstep; in a realtime run the plant applies
    the newest command, which ``applied`` follows and ``command`` does not.
    """
    if effort not in EFFORT_SOURCES:
        raise ValueError(f"effort must be one of {tuple(EFFORT_SOURCES)}, got {effort!r}")
    applied_mode = effort == "applied"
    required = REQUIRED_TOPICS[:2] if applied_mode else REQUIRED_TOPICS
    closed_loop = closed_loop or ClosedLoopSettings()
    _check_topics(bag, required)
    settings = _Settings(bag, {"scale": scale, "scale_geometry": scale_geometry})
    rejections = Rejections()
    topic_counts: dict[str, int] = {}
    diagnostics: dict[str, dict] = {}
    checked_types: set[str] = set()
    layouts: dict[str, dict] = {}
    warnings = list(bag.warnings)

    stream = bag.messages()
    lookahead: list = []
    rate = settings.get("rate_hz")
    if rate is None:
        stamps: dict[str, list[int]] = {"/joint_states": [], "/reference": []}
        decoders = {"/joint_states": cdr.decode_joint_state, "/reference": cdr.decode_joint_trajectory}
        for item in stream:
            lookahead.append(item)
            name = item[0].name
            if name in stamps and item[0].msgtype == CONTRACT[name]:
                try:
                    stamps[name].append(decoders[name](item[2]).stamp_ns)
                except cdr.CdrError:
                    continue
            if len(stamps["/joint_states"]) >= RATE_LOOKAHEAD or len(lookahead) >= RATE_LOOKAHEAD_MESSAGES:
                break
        rate = None
        for name in ("/joint_states", "/reference"):  # the reference too, for a run cut very short
            diffs = np.diff(np.unique(stamps[name]))
            if len(diffs):
                rate = 1e9 / float(np.median(diffs))
                break
        if rate is not None and abs(rate - round(rate)) < 1e-6 * rate:
            rate = float(round(rate))
        settings.infer("rate_hz", rate)
    if rate is None or not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        cut = f"; {bag.warnings[-1]}" if bag.truncated else ""
        raise TrialError(f"{bag.path}: cannot tell the sample rate (fewer than two /joint_states "
                         f"or /reference samples, and no rate_hz in the bag's metadata){cut}")
    rate = float(rate)
    settings.values["rate_hz"] = rate

    pending: dict[int, list] = {}  # k -> [row, have x, have ref, have state, have grf, have applied]
    state = {"next_k": None, "max_k": -1, "first_k": None, "last_js_k": None}
    acc = new_accumulator()
    block = np.empty((BLOCK, ROW))
    n_block = 0
    plots = _Decimated(PLOT_POINTS)
    counters = {"paired": 0, "incomplete": 0, "late": 0, "counted": 0, "reference_only": 0}
    heel: list[float] = []
    last_fz = [math.nan]
    divergence: list[Divergence] = []
    p_hat0: list[np.ndarray] = []
    first_x: list[np.ndarray] = []
    bound_u = np.asarray(closed_loop.effort_bound)
    hip_bound = closed_loop.hip_travel_bound_m

    declared = {(e.get("topic_metadata") or {}).get("name")
                for e in (bag.metadata.get("topics_with_message_count") or []) if isinstance(e, dict)}

    def expects(topic: str) -> bool:
        """Wait for this topic's part of a sample: the bag declares it, or it has been seen.

        (The first /controller/state can come hundreds of messages after the first state,
        behind the reference published ahead; seen-so-far alone would close sample 0 early.)
        """
        return topic in declared or topic in bag.topics

    def slot(k: int) -> list | None:
        if state["next_k"] is not None and k < state["next_k"]:
            counters["late"] += 1
            return None
        entry = pending.get(k)
        if entry is None:
            row = np.full(ROW, np.nan)
            row[0] = k / rate
            entry = pending[k] = [row, False, False, False, False, False]
        if k > state["max_k"]:
            state["max_k"] = k
        return entry

    def flush_block() -> None:
        nonlocal n_block
        if n_block == 0:
            return
        rows = block[:n_block]
        plots.extend(rows)
        fz = rows[:, 20]
        prev = np.concatenate([[last_fz[0]], fz[:-1]])
        rising = (prev < HEEL_STRIKE_THRESHOLD_N) & (fz >= HEEL_STRIKE_THRESHOLD_N)
        heel.extend(rows[rising, 0].tolist())
        last_fz[0] = fz[-1]
        if not divergence:
            x = rows[:, COLUMNS["x"]]
            u = rows[:, COLUMNS["u"]]
            bad_x = ~np.all(np.isfinite(x), axis=1) | ~(np.abs(x[:, 0]) <= hip_bound)
            # |u| at the bound: the controller node clamped an effort the closed loop
            # would have refused (its effort_limit defaults to the same 1e4)
            bad_u = ~np.all(np.abs(u) < bound_u, axis=1)
            bad = bad_x | bad_u
            stop = int(np.argmax(bad)) if bad.any() else n_block
            if stop:
                accumulate_chunk(acc, np.ascontiguousarray(x[:stop]),
                                 np.ascontiguousarray(rows[:stop, COLUMNS["ref"]]),
                                 np.ascontiguousarray(u[:stop]))
                counters["counted"] += stop
            if stop < n_block:
                divergence.append(_divergence(rows[stop], bad_x[stop], bound_u, hip_bound,
                                              p_hat0[0] if p_hat0 else None))
        n_block = 0

    def emit(entry: list) -> None:
        nonlocal n_block
        row, have_x, have_ref, have_state, _, have_applied = entry
        if applied_mode and have_applied:
            row[COLUMNS["u"]] = row[COLUMNS["u_applied"]]
        if not (have_x and have_ref and (have_state or (applied_mode and have_applied))):
            beyond = state["last_js_k"] is None or round(row[0] * rate) > state["last_js_k"]
            if have_ref and not (have_x or have_state) and beyond:
                counters["reference_only"] += 1  # published ahead of a run that ended: expected
            else:
                counters["incomplete"] += 1
            return
        counters["paired"] += 1
        if not p_hat0:
            p_hat0.append(row[COLUMNS["p_hat"]].copy())
            first_x.append(np.concatenate([row[COLUMNS["x"]], row[COLUMNS["ref"]][:6]]))
        block[n_block] = row
        n_block += 1
        if n_block == BLOCK:
            flush_block()

    def advance(final: bool = False) -> None:
        if state["next_k"] is None:
            if not pending:
                return
            state["next_k"] = min(pending)
        while pending:
            k = state["next_k"]
            entry = pending.get(k)
            if entry is None:
                if final or state["max_k"] - k > PAIRING_WINDOW:
                    following = min(pending)
                    last_state = state["last_js_k"]
                    if last_state is not None and k <= last_state:  # no message at all for these
                        counters["incomplete"] += min(following, last_state + 1) - k
                    state["next_k"] = following
                    continue
                return
            complete = (entry[1] and entry[2] and (entry[3] or not expects("/controller/state"))
                        and (entry[4] or not expects("/grf")) and (entry[5] or not applied_mode))
            if not complete and not final and state["max_k"] - k <= PAIRING_WINDOW:
                return
            emit(pending.pop(k))
            state["next_k"] = k + 1

    def k_of_ns(stamp_ns: int) -> int:
        return sample_from_ns(stamp_ns, rate)

    def handle(topic, log_time, data) -> None:
        name = topic.name
        topic_counts[name] = topic_counts.get(name, 0) + 1
        expected = CONTRACT.get(name)
        if expected is None:
            return
        if name not in checked_types:
            if topic.msgtype != expected:
                raise TrialError(f"{bag.path}: topic {name} has message type '{topic.msgtype}', "
                                 f"the contract (INTERFACES.md) says {expected}")
            if topic.encoding != "cdr":
                raise TrialError(f"{bag.path}: topic {name} is encoded as '{topic.encoding}', "
                                 "only ROS 2 'cdr' is supported")
            checked_types.add(name)
        if name in ("/clock", "/effort_controller/commands"):
            return
        try:
            msg = cdr.DECODERS[expected](data)
        except cdr.CdrError as exc:
            rejections.add(name, f"undecodable ({exc})")
            return
        if name == "/joint_states":
            try:
                order = [msg.name.index(j) for j in JOINTS]
            except ValueError:
                rejections.add(name, "joint names do not include hip_vertical, thigh, knee")
                return
            if len(msg.position) != len(msg.name) or len(msg.velocity) != len(msg.name):
                rejections.add(name, "position/velocity length does not match name")
                return
            k = k_of_ns(msg.stamp_ns)
            entry = slot(k)
            if entry is None:
                return
            if entry[1]:
                rejections.add(name, "re-sent state (same stamp), ignored")
                return
            entry[0][COLUMNS["x"]] = np.concatenate([msg.position[order], msg.velocity[order]])
            entry[1] = True
            if applied_mode and len(msg.effort) == len(msg.name) and k > 0:
                before = pending.get(k - 1) if state["next_k"] is not None and k - 1 < state["next_k"] \
                    else slot(k - 1)
                if before is not None:
                    before[0][COLUMNS["u_applied"]] = msg.effort[order]
                    before[5] = True
            state["last_js_k"] = k if state["last_js_k"] is None else max(state["last_js_k"], k)
            state["first_k"] = k if state["first_k"] is None else min(state["first_k"], k)
        elif name == "/reference":
            values = _reference_values(msg)
            if isinstance(values, str):
                rejections.add(name, values)
                return
            entry = slot(k_of_ns(msg.stamp_ns))
            if entry is None:
                return
            entry[0][COLUMNS["ref"]] = values
            entry[2] = True
        elif name == "/controller/state":
            label = msg.labels[0] if msg.labels else ""
            layout = layouts.get(label)
            if layout is None:
                try:
                    layout = layouts[label] = state_layout(label)
                except ValueError as exc:
                    rejections.add(name, f"unusable layout ({exc})")
                    return
            needed = max(s.stop for s in layout.values())
            if len(msg.data) < needed:
                rejections.add(name, f"{len(msg.data)} values, the label lists {needed}")
                return
            t_s = msg.data[layout["t"]][0]
            if not math.isfinite(t_s):
                rejections.add(name, "non-finite t_s")
                return
            entry = slot(int(round(t_s * rate)))
            if entry is None:
                return
            row = entry[0]
            for group, _size in STATE_GROUPS:
                row[COLUMNS[group]] = msg.data[layout[group]]
            entry[3] = True
        elif name == "/grf":
            entry = slot(k_of_ns(msg.stamp_ns))
            if entry is None:
                return
            entry[0][COLUMNS["grf"]] = (-msg.force[0], msg.force[2])  # paper's (Fx, Fz)
            entry[4] = True
        elif name == "/diagnostics":
            for status in msg.status:
                diagnostics[status.name] = {"level": status.level, "message": status.message,
                                            **dict(status.values)}
            return
        if len(pending) > 64:
            advance()

    for item in lookahead:
        handle(*item)
    for item in stream:
        handle(*item)
    advance(final=True)
    flush_block()
    warnings.extend(w for w in bag.warnings if w not in warnings)

    missing = [t for t in required if t not in topic_counts]
    if missing:
        present = ", ".join(sorted(topic_counts)) or "none"
        raise TrialError(f"{bag.path}: missing topic(s) {', '.join(missing)} (topics with messages: "
                         f"{present}); need {', '.join(required)}")
    if "/controller/state" not in topic_counts:
        warnings.append("no /controller/state: Figs. 9-10 (p̂, s, s∆) have no data")
    if counters["paired"] == 0:
        cut = f"; {bag.warnings[-1]}" if bag.truncated else ""
        raise TrialError(f"{bag.path}: no sample has all of {', '.join(required)} with the same "
                         f"stamp ({rejections.total} messages rejected){cut}")
    if counters["incomplete"]:
        hint = "" if applied_mode else (" (a realtime run? --effort applied counts every state with the "
                                         "effort the plant applied)")
        warnings.append(f"{counters['incomplete']} sample(s) lacked a partner on one of "
                        f"{', '.join(required)} and were skipped{hint}")
    if counters["late"]:
        warnings.append(f"{counters['late']} message(s) arrived after their sample was closed")
    if rejections.total:
        warnings.append(f"{rejections.total} message(s) rejected: " + "; ".join(
            f"{k} ×{v}" for k, v in sorted(rejections.counts.items())))
    if "/grf" in bag.topics and np.all(np.isnan(plots.column("grf"))):
        warnings.append("no /grf sample matched a state; Fig. 7 is empty")

    samples_seen = 0 if state["first_k"] is None else state["last_js_k"] - state["first_k"] + 1
    # A bare .mcap carries its metadata at the end: read the settings again now.
    inferred_rate = settings.source.get("rate_hz") == "inferred"
    settings = _Settings(bag, {"scale": scale, "scale_geometry": scale_geometry})
    settings.from_diagnostics(diagnostics)
    for key, value in (assumed or {}).items():
        if key not in settings.values and value is not None:
            settings.values[key] = value
            settings.source[key] = "assumed by the caller"
    if "rate_hz" not in settings.values:
        settings.infer("rate_hz", rate)
    elif inferred_rate and float(settings.values["rate_hz"]) != rate:
        warnings.append(f"rate_hz {settings.values['rate_hz']} in the metadata differs from the "
                        f"{rate:g} Hz of the stamps; samples were indexed at {rate:g} Hz")
    settings.infer("duration_s", samples_seen / rate if samples_seen else None)
    settings.infer("substeps", None)
    settings.infer("scale", None)
    settings.infer("scale_geometry", None)
    settings.infer("x0", _infer_x0(first_x[0]) if first_x else None)
    settings.infer("command_delay", None)  # a realtime plant's delay varies: unknown unless stated
    requested = settings.get("duration_s")
    table = TableII.from_accumulator(acc)
    ended_early = None
    if not divergence and isinstance(requested, (int, float)) and requested > 0:
        expected = int(round(requested * rate))
        if samples_seen < expected:
            ended_early = state["last_js_k"] / rate
            warnings.append(f"the bag holds {samples_seen} states, the trial asked for "
                            f"{expected} ({requested:g} s at {rate:g} Hz): the run ended early")

    phi, phi_source = _boundary_layer(settings.get("phi"), plots)
    series = {name: plots.column(name).copy() for name in COLUMNS}
    return TrialAnalysis(
        path=str(bag.path), table=table,
        settings={k: _coerce(k, settings.values.get(k)) for k in SETTING_KEYS},
        settings_source={k: settings.source.get(k, "unknown") for k in SETTING_KEYS},
        divergence=divergence[0] if divergence else None, samples=table.samples,
        paired=counters["paired"], incomplete=counters["incomplete"], rejections=rejections,
        heel_strikes=np.array(heel), series=series, plot_stride=plots.stride,
        phi=phi, phi_source=phi_source, topic_counts=topic_counts, diagnostics=diagnostics,
        warnings=warnings, effort=effort, ended_early=ended_early)


def _divergence(row, bad_x: bool, bound_u, hip_bound: float, p_hat0) -> Divergence:
    x = row[COLUMNS["x"]]
    errors = x - row[COLUMNS["ref"]][:6]
    u = row[COLUMNS["u"]]
    if bad_x:
        nonfinite = [i for i in range(6) if not np.isfinite(x[i])]
        if nonfinite:
            reason = f"state x{nonfinite[0] + 1} ({STATE_NAMES[nonfinite[0]]}) is not finite"
            worst = nonfinite[0]
        else:
            reason = f"hip travel |q1| = {abs(x[0]):.3g} m beyond ±{hip_bound:g} m"
            worst = 0
    else:
        j = int(np.argmax(np.where(np.isfinite(u), np.abs(u) / bound_u, np.inf)))
        reason = (f"effort u{j + 1} ({EFFORT_NAMES[j]}) = {u[j]:.4g} {EFFORT_UNITS[j]} "
                  f"{'at' if abs(u[j]) == bound_u[j] else 'beyond'} the bound ±{bound_u[j]:g}")
    if not bad_x or np.all(np.isfinite(x)):
        scaled = np.abs(errors) / np.asarray(PAPER_NOMINAL_RMSE)
        worst = int(np.argmax(np.where(np.isfinite(scaled), scaled, -1.0)))
    change = None
    if p_hat0 is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            change = row[COLUMNS["p_hat"]] / p_hat0 - 1.0
    return Divergence(float(row[0]), reason, errors, worst, change)


def _coerce(key: str, value):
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


def _infer_x0(first: np.ndarray) -> str:
    x, r = first[:6], first[6:]
    if np.allclose(x, r, rtol=0, atol=1e-12):
        return "desired"
    if np.allclose(x, PAPER_X0, rtol=0, atol=1e-9):
        return "paper"
    return "measured"


def _boundary_layer(meta_phi, plots: _Decimated) -> tuple[tuple[float, float, float], str]:
    """φ from the metadata, else read off the data (s − s∆ = ±φ outside the layer, Eq. 24)."""
    if isinstance(meta_phi, (list, tuple)) and len(meta_phi) == 3:
        return tuple(float(v) for v in meta_phi), "metadata"
    s, sd = plots.column("s"), plots.column("s_delta")
    phi = []
    for i in range(3):
        outside = np.isfinite(sd[:, i]) & (sd[:, i] != 0)
        phi.append(float(np.median(np.abs(s[outside, i] - sd[outside, i]))) if outside.any() else math.nan)
    if all(math.isfinite(v) for v in phi):
        return tuple(phi), "inferred from s − s∆"
    default = PAPER_GAINS.phi
    phi = tuple(v if math.isfinite(v) else d for v, d in zip(phi, default, strict=True))
    return phi, "paper's φ = 0.5 (not in the bag)"
