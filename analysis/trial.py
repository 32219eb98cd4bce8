"""One recorded trial, analysed in a single streaming pass: Table II (Eqs. 30–34) and figure data.

The bag is read chunk by chunk (:mod:`analysis.bag`), each chunk's messages decoded
topic by topic with the contract's batch readers (:mod:`analysis.decode`: a message
the nodes would reject is counted under the same reason and not used), paired into
samples by stamp (:mod:`analysis.pairing`) and the complete samples fed, in order of
k, to the core's streaming accumulator (:func:`prosthesis_core.cost.accumulate_chunk`),
so the numbers are the ones ``tuner evaluate`` computes and memory does not grow with
the bag's length: only samples still waiting for a partner, one chunk, and a
decimated copy for the figures are held.

Divergence is judged as the offline closed loop judges it (ClosedLoopSettings): the
hip beyond ±hip_travel_bound_m or an effort at or beyond effort_bound (a non-finite
state is no valid message: it is rejected, as the nodes reject it); samples from the
first such one on are not counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.cost import EFFORT_UNITS, STATE_UNITS, TableII, accumulate_chunk, new_accumulator
from prosthesis_core.gait import HEEL_STRIKE_THRESHOLD_N
from prosthesis_core.params import PAPER_X0
from stack_contract.names import (
    CONTROLLER_STATE,
    GRF,
    JOINT_NAMES,
    JOINT_STATES,
    REFERENCE,
    REFERENCE_NODE,
    samples_from_ns,
    samples_from_seconds,
)

from .bag import Bag, parse_custom_value
from .decode import CONTRACT, FutureStamps, Rejections, TopicDecoder, TrialError
from .pairing import COLUMNS, PAIRING_WINDOW, ROW, Completeness, SamplePairer
from .settings import SETTING_KEYS, SettingsReader, rate_from_stamps, usable_rate

__all__ = ["COLUMNS", "CONTRACT", "EFFORT_SOURCES", "PAIRING_WINDOW", "ROW", "SETTING_KEYS", "Decimated",
           "Divergence", "TrialAnalysis", "TrialAnalyser", "TrialError", "analyse"]

JOINTS = JOINT_NAMES
STATE_NAMES = ("q1 hip", "q2 thigh", "q3 knee", "q̇1 hip", "q̇2 thigh", "q̇3 knee")
EFFORT_NAMES = ("f hip", "τ thigh", "τ knee")
REQUIRED_TOPICS = (JOINT_STATES, REFERENCE, CONTROLLER_STATE)

# Paper Table II, nominal column: the scale at which a tracking error is "large" when
# naming the state that ran away in a diverged run.
PAPER_NOMINAL_RMSE = (0.0014, 0.0078, 0.0049, 0.0089, 0.0683, 0.0317)

EFFORT_SOURCES = {
    "command": "the command for sample k (u of /controller/state)",
    "applied": "the effort applied over [t_k, t_k+1) (effort of /joint_states at k+1)",
}

PLOT_POINTS = 20000  # at most this many samples kept for the figures (decimated beyond)
RATE_LOOKAHEAD = 64  # /joint_states messages used to infer the rate when the bag does not say
RATE_LOOKAHEAD_MESSAGES = 20000  # ... read from at most this many first messages


@dataclass
class Divergence:
    t: float
    reason: str
    state_errors: np.ndarray  # (6,) x − r at that sample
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


class Decimated:
    """A bounded copy of the sample rows: every ``stride``-th sample, stride doubling when full.

    ``capacity`` None keeps every sample.
    """

    def __init__(self, capacity: int | None) -> None:
        self.capacity = capacity
        self.rows = np.empty((capacity if capacity is not None else 1024, ROW))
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
            if self.capacity is None:
                self.rows = np.concatenate([self.rows, np.empty((max(len(self.rows), len(chosen)), ROW))])
                continue
            keep = self.rows[:self.n:2].copy()
            self.n = len(keep)
            self.rows[:self.n] = keep
            self.stride *= 2
        self.rows[self.n:self.n + len(chosen)] = chosen
        self.n += len(chosen)

    def column(self, name: str) -> np.ndarray:
        return self.rows[:self.n, COLUMNS[name]]


class TrialAccumulator:
    """The complete samples in order of k: Table II up to any divergence, heel strikes,
    the first sample's p̂ and state, the figure data."""

    def __init__(self, closed_loop: ClosedLoopSettings, plot_points: int | None) -> None:
        self.acc = new_accumulator()
        self.counted = 0
        self.divergence: Divergence | None = None
        self.heel_strikes: list[float] = []
        self.plots = Decimated(plot_points)
        self.p_hat0: np.ndarray | None = None
        self.first: np.ndarray | None = None  # [x(0), r(0)[:6]]
        self._last_fz = math.nan
        self._bound_u = np.asarray(closed_loop.effort_bound)
        self._hip_bound = closed_loop.hip_travel_bound_m

    def add(self, ks: np.ndarray, rows: np.ndarray) -> None:
        if self.p_hat0 is None:
            self.p_hat0 = rows[0, COLUMNS["p_hat"]].copy()
            self.first = np.concatenate([rows[0, COLUMNS["x"]], rows[0, COLUMNS["ref"]][:6]])
        self.plots.extend(rows)
        fz = rows[:, COLUMNS["grf"].start + 1]
        previous = np.concatenate([[self._last_fz], fz[:-1]])
        rising = (previous < HEEL_STRIKE_THRESHOLD_N) & (fz >= HEEL_STRIKE_THRESHOLD_N)
        self.heel_strikes.extend(rows[rising, 0].tolist())
        self._last_fz = fz[-1]
        if self.divergence is not None:
            return
        x, u = rows[:, COLUMNS["x"]], rows[:, COLUMNS["u"]]
        bad_x = ~(np.abs(x[:, 0]) <= self._hip_bound)
        # |u| at the bound: the controller node clamped an effort the closed loop would
        # have refused (its effort_limit defaults to the same 1e4)
        bad_u = ~np.all(np.abs(u) < self._bound_u, axis=1)
        bad = bad_x | bad_u
        stop = int(np.argmax(bad)) if bad.any() else len(rows)
        if stop:
            accumulate_chunk(self.acc, np.ascontiguousarray(x[:stop]),
                             np.ascontiguousarray(rows[:stop, COLUMNS["ref"]]),
                             np.ascontiguousarray(u[:stop]))
            self.counted += stop
        if stop < len(rows):
            self.divergence = _divergence(rows[stop], bool(bad_x[stop]), self._bound_u, self._hip_bound,
                                          self.p_hat0)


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
    completeness: Completeness | None = None  # every sample's fate (the launch summary's counts)

    def summary(self) -> dict:
        """The keys and meaning of ``tuner evaluate --json`` (``gait``: what the bag's reference
        node reported of where its reference came from, None if it did not)."""
        div = self.divergence
        gait = parse_custom_value(self.diagnostics.get(REFERENCE_NODE, {}).get("gait"))
        return {**self.table.result_dict(div is not None), "diverged": div is not None,
                "diverged_at": None if div is None else div.t, **self.settings,
                "gait": gait if isinstance(gait, dict) else None}


class TrialAnalyser:
    """One bag through decoder, pairer and accumulator (the steps of :func:`analyse`)."""

    def __init__(self, bag: Bag, *, scale: float | None = None, scale_geometry: bool | None = None,
                 closed_loop: ClosedLoopSettings | None = None, assumed: dict | None = None,
                 effort: str = "command", plot_points: int | None = PLOT_POINTS,
                 progress: Callable[[int, int], None] | None = None) -> None:
        if effort not in EFFORT_SOURCES:
            raise ValueError(f"effort must be one of {tuple(EFFORT_SOURCES)}, got {effort!r}")
        self.bag = bag
        self.overrides = {"scale": scale, "scale_geometry": scale_geometry}
        self.assumed = assumed or {}
        self.effort = effort
        self.applied = effort == "applied"
        self.required = REQUIRED_TOPICS[:2] if self.applied else REQUIRED_TOPICS
        self.decoder = TopicDecoder(bag.path)
        self.accumulator = TrialAccumulator(closed_loop or ClosedLoopSettings(), plot_points)
        self.progress = progress
        self.declared = _declared_topics(bag)

    def expects(self, topic: str) -> bool:
        """Wait for this topic's part of a sample: the bag declares it, or it has been seen.

        (The first /controller/state can come hundreds of messages after the first state,
        behind the reference published ahead; seen-so-far alone would close sample 0 early.)
        """
        return topic in self.declared or topic in self.bag.topics

    def run(self) -> TrialAnalysis:
        bag = self.bag
        _check_declared_topics(bag, self.required)
        settings = SettingsReader(bag, self.overrides)
        chunks = self._decoded_chunks()
        rate, lookahead = settings.get("rate_hz"), []
        if rate is None:
            rate, lookahead = self._infer_rate(chunks)
            settings.infer("rate_hz", rate)
        if not usable_rate(rate):
            cut = f"; {bag.warnings[-1]}" if bag.truncated else ""
            raise TrialError(f"{bag.path}: cannot tell the sample rate (fewer than two /joint_states "
                             f"or /reference samples, and no rate_hz in the bag's metadata){cut}")
        rate = float(rate)
        pairer = SamplePairer(rate, self.accumulator.add, self.expects, applied=self.applied)
        future = FutureStamps(self.decoder.rejections, rate)
        for batches in lookahead:
            self._pair(pairer, future.filter(batches), rate)
        for batches in chunks:
            self._pair(pairer, future.filter(batches), rate)
        completeness = pairer.finish()
        return self._result(settings, rate, pairer, completeness)

    def _decoded_chunks(self):
        total = self.bag.size_bytes
        for chunk in self.bag.chunks():
            yield self.decoder.decode(chunk)
            if self.progress is not None:
                self.progress(self.bag.bytes_read, total)

    def _infer_rate(self, chunks) -> tuple[float | None, list]:
        stamps: dict[str, list] = {JOINT_STATES: [], REFERENCE: []}
        lookahead, messages = [], 0
        for batches in chunks:
            lookahead.append(batches)
            for topic, batch, _ in batches:
                messages += len(batch.index) + len(batch.rejected)
                if topic in stamps:
                    stamps[topic].extend(batch.stamp_ns.tolist())
            if len(stamps[JOINT_STATES]) >= RATE_LOOKAHEAD or messages >= RATE_LOOKAHEAD_MESSAGES:
                break
        for topic in (JOINT_STATES, REFERENCE):  # the reference too, for a run cut very short
            rate = rate_from_stamps(stamps[topic][:RATE_LOOKAHEAD])
            if rate is not None:
                return rate, lookahead
        return None, lookahead

    def _pair(self, pairer: SamplePairer, batches, rate: float) -> None:
        for topic, batch, _ in batches:
            if topic == CONTROLLER_STATE:
                pairer.add_controller_states(samples_from_seconds(batch.values[:, 0], rate), batch.values)
                continue
            ks = samples_from_ns(batch.stamp_ns, rate)
            if topic == JOINT_STATES:
                pairer.add_states(ks, batch.values, batch.present)
            elif topic == REFERENCE:
                pairer.add_references(ks, batch.values)
            elif topic == GRF:
                pairer.add_grfs(ks, batch.values)
        pairer.advance()

    def _result(self, settings: SettingsReader, rate: float, pairer: SamplePairer,
                completeness: Completeness) -> TrialAnalysis:
        bag, decoder, acc = self.bag, self.decoder, self.accumulator
        rejections = decoder.rejections
        if completeness.resent:
            rejections.add(JOINT_STATES, "re-sent (same stamp), ignored", n=completeness.resent)
        warnings = list(bag.warnings)
        missing = [t for t in self.required if t not in decoder.topic_counts]
        if missing:
            present = ", ".join(sorted(decoder.topic_counts)) or "none"
            raise TrialError(f"{bag.path}: missing topic(s) {', '.join(missing)} (topics with messages: "
                             f"{present}); need {', '.join(self.required)}")
        if CONTROLLER_STATE not in decoder.topic_counts:
            warnings.append("no /controller/state: Figs. 9-10 (p̂, s, s∆) have no data")
        if completeness.paired == 0:
            cut = f"; {bag.warnings[-1]}" if bag.truncated else ""
            raise TrialError(f"{bag.path}: no sample has all of {', '.join(self.required)} with the same "
                             f"stamp ({rejections.total} messages rejected){cut}")
        if completeness.incomplete:
            hint = "" if self.applied else (" (a realtime run? --effort applied counts every state with "
                                            "the effort the plant applied)")
            warnings.append(f"{completeness.incomplete} sample(s) lacked a partner on one of "
                            f"{', '.join(self.required)} and were skipped{hint}")
        if completeness.late:
            warnings.append(f"{completeness.late} message(s) arrived after their sample was closed")
        if rejections.total:
            warnings.append(f"{rejections.total} message(s) rejected: {rejections.describe()}")
        if GRF in bag.topics and np.all(np.isnan(acc.plots.column("grf"))):
            warnings.append("no /grf sample matched a state; Fig. 7 is empty")

        first, last = pairer.first_state, pairer.last_state
        samples_seen = 0 if first is None else last - first + 1
        # A bare .mcap carries its metadata at the end: read the settings again now.
        inferred_rate = settings.source.get("rate_hz") == "inferred"
        settings = SettingsReader(bag, self.overrides)
        settings.from_diagnostics(decoder.diagnostics)
        settings.assume(self.assumed)
        if "rate_hz" not in settings.values:
            settings.infer("rate_hz", rate)
        elif inferred_rate and float(settings.values["rate_hz"]) != rate:
            warnings.append(f"rate_hz {settings.values['rate_hz']} in the metadata differs from the "
                            f"{rate:g} Hz of the stamps; samples were indexed at {rate:g} Hz")
        settings.infer("duration_s", samples_seen / rate if samples_seen else None)
        settings.infer("substeps", None)
        settings.infer("scale", None)
        settings.infer("scale_geometry", None)
        settings.infer("x0", _infer_x0(acc.first) if acc.first is not None else None)
        settings.infer("command_delay", None)  # a realtime plant's delay varies: unknown unless stated
        requested = settings.get("duration_s")
        table = TableII.from_accumulator(acc.acc)
        ended_early = None
        if acc.divergence is None and isinstance(requested, (int, float)) and requested > 0:
            expected = int(round(requested * rate))
            if samples_seen < expected:
                ended_early = last / rate
                warnings.append(f"the bag holds {samples_seen} states, the trial asked for "
                                f"{expected} ({requested:g} s at {rate:g} Hz): the run ended early")

        phi, phi_source = _boundary_layer(settings.get("phi"), acc.plots)
        series = {name: acc.plots.column(name).copy() for name in COLUMNS}
        return TrialAnalysis(
            path=str(bag.path), table=table, settings=settings.settings(), settings_source=settings.sources(),
            divergence=acc.divergence, samples=table.samples, paired=completeness.paired,
            incomplete=completeness.incomplete, rejections=rejections,
            heel_strikes=np.array(acc.heel_strikes), series=series, plot_stride=acc.plots.stride,
            phi=phi, phi_source=phi_source, topic_counts=decoder.topic_counts,
            diagnostics=decoder.diagnostics, warnings=warnings, effort=self.effort,
            ended_early=ended_early, completeness=completeness)


def analyse(bag: Bag, *, scale: float | None = None, scale_geometry: bool | None = None,
            closed_loop: ClosedLoopSettings | None = None, assumed: dict | None = None,
            effort: str = "command", plot_points: int | None = PLOT_POINTS,
            progress: Callable[[int, int], None] | None = None) -> TrialAnalysis:
    """Stream the bag once and return its Table II, divergence and figure data.

    ``scale``/``scale_geometry`` override the bag; ``assumed`` settings apply only where
    the bag says nothing (robustness.sh knows the scale it ran). ``closed_loop`` supplies
    the divergence bounds (default: ClosedLoopSettings()). ``effort`` picks u_k for
    Table II (EFFORT_SOURCES): the same in lockstep; in a realtime run the plant applies
    the newest command, which ``applied`` follows and ``command`` does not.
    ``plot_points``: samples kept for the figures (None: all). ``progress(done, total)``
    is called after each chunk with the bytes of the bag read so far.
    """
    return TrialAnalyser(bag, scale=scale, scale_geometry=scale_geometry, closed_loop=closed_loop,
                         assumed=assumed, effort=effort, plot_points=plot_points, progress=progress).run()


def _declared_topics(bag: Bag) -> set:
    return {(e.get("topic_metadata") or {}).get("name")
            for e in (bag.metadata.get("topics_with_message_count") or []) if isinstance(e, dict)}


def _check_declared_topics(bag: Bag, required) -> None:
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


def _divergence(row, bad_x: bool, bound_u, hip_bound: float, p_hat0) -> Divergence:
    x = row[COLUMNS["x"]]
    errors = x - row[COLUMNS["ref"]][:6]
    u = row[COLUMNS["u"]]
    if bad_x:
        reason = f"hip travel |q1| = {abs(x[0]):.3g} m beyond ±{hip_bound:g} m"
    else:
        j = int(np.argmax(np.abs(u) / bound_u))
        reason = (f"effort u{j + 1} ({EFFORT_NAMES[j]}) = {u[j]:.4g} {EFFORT_UNITS[j]} "
                  f"{'at' if abs(u[j]) == bound_u[j] else 'beyond'} the bound ±{bound_u[j]:g}")
    scaled = np.abs(errors) / np.asarray(PAPER_NOMINAL_RMSE)
    worst = int(np.argmax(scaled))
    change = None
    if p_hat0 is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            change = row[COLUMNS["p_hat"]] / p_hat0 - 1.0
    return Divergence(float(row[0]), reason, errors, worst, change)


def _infer_x0(first: np.ndarray) -> str:
    x, r = first[:6], first[6:]
    if np.allclose(x, r, rtol=0, atol=1e-12):
        return "desired"
    if np.allclose(x, PAPER_X0, rtol=0, atol=1e-9):
        return "paper"
    return "measured"


def _boundary_layer(meta_phi, plots: Decimated) -> tuple[tuple[float, float, float], str]:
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
