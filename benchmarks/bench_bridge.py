"""Realtime through the hardware bridge and the rig emulator at 1 kHz, per topology: does the
leg walk the whole trial, the command round trip at the rig, missed periods, and tracking
(Table II at the rig) against the lockstep sim's; a soak for the stack's memory and the bag.

    .venv/bin/python benchmarks/bench_bridge.py [--trials 10] [--duration 60]
                                                [--topology composed,distributed] [--gains paper]
                                                [--rt-priority N] [--cpu-latency US]
                                                [--domain-id 150] [--json]
    .venv/bin/python benchmarks/bench_bridge.py --soak 600 [--topology ...] [--rss-every 5]
                                                [--warm-up S] [--json]
    .venv/bin/python benchmarks/bench_bridge.py --delay-study      # offline, no ROS

Each trial is ``ros2_ws/launch.sh --plant hardware --topology T`` (recorder, reference,
controller, bridge, emulator; composed: the bridge and the controller in one process). The
trials alternate the topologies (and gain sets) one by one — composed, distributed,
composed, ... — so a drift of the machine's load hits each alike. A topology launch.sh
refuses (exit 2) is reported with its reason and not tried again. RIG_EMULATOR_ARGS from the
environment reach the emulator too (e.g. ``--on-own-stall catch-up``).

Per trial:

* walked the whole duration, or where and why it stopped: the bridge's BRIDGE_SUMMARY
  (``steps`` against duration x rate, ``end_reason``, ``latched_fault``, watchdog trips), the
  launch's exit status and the reason it printed, and from the rig's record the first state
  outside the bridge's position limits (what latches it; after it the leg is at zero effort)
  or at the rig's end stop;
* a stop is *preceded by a rig stall/fault* when, in the ``PRECEDES_S`` before it, the rig's
  record shows a stall longer than the rig's 10 ms watchdog (ticks that far apart on the
  rig's own clock, whether the emulator catches the periods up or freezes over them) or a
  ``bad_packet`` flag, or the bridge counted a rig restart; otherwise it was *stopped by the
  stack*. Neither the rig's watchdog flag (the rig answering the stack's silence) nor its end
  stop (the leg falling, which is the stop itself) is a rig fault, and a stall whose time is
  not recorded (the soak keeps no record) explains nothing. The emulator's own stall
  counters (``rig_stalls``, ``rig_stall_periods`` in its ``--stats``) are printed where it
  has them;
* at the rig (its clock, its record, its stats): missed periods, the command round trip
  (the state handed to the socket → the kernel's arrival stamp of the command answering it)
  p50/p99 and the emulator's own part beside it (tick → state out, arrival → read), and
  Table II of what the leg did — samples x_k with the effort applied over [t_k, t_k+1]
  against the gait at t_k, the accumulator of ``tuner evaluate`` — with its deviation from
  the lockstep sim's (``tuner evaluate --duration D --gains FILE``, equal to the lockstep
  sim's bag) in percent, RMSE per joint and Cost (and CostE, CostU), for a trial that walked
  the whole duration; and how late the commands were that the rig applied over the table's
  periods (the periods it held a stale one, the worst and when: a Cost below the
  lockstep's follows such holds, which raise an error maximum in CostE's denominator);
* at the bridge: late commands, lost states, state → command latency;
* the machine over the launch (/proc/stat, ``timer_floor.machine_cpu_s``): steal time (a
  vCPU that wanted to run while the hypervisor ran something else); busy and idle in the
  JSON only (tick-sampled, aliased by the 1 kHz loop).

Per topology and gain set, a summary and its targets, each PASS or FAIL beside the figure:
the rig's round trip p99 <= 0.3 ms in every trial; every trial walks the whole duration
unless its stop is preceded by a rig stall or fault; Table II at the rig within 5 % of the
lockstep sim's (RMSE per joint and Cost, every trial that walked).

``--soak S``: instead of the trials, one trial of S seconds per topology (and gain set),
without the rig's record (it grows by a tick's worth every period): the resident memory
(/proc/PID/status VmRSS) of every process of the stack (the launch's descendants started as
``python -m MODULE``) every ``--rss-every`` seconds, start / end / max and the growth per
minute after ``--warm-up`` (default a quarter of the soak, at most 60 s), whether it walked,
and the bag: ``recorder.summary``'s samples, answered or not, == S x rate with none lost
(states the controller did not answer counted apart).

Timings depend on the machine's load: run it on a quiet machine. The machine's own floor
(benchmarks/timer_floor.py at the same settings, 60 s or the trial if shorter) is measured
right before the trials, then the rig round trip's (benchmarks/rig_floor.py, ``--rig-floor
S``: the emulator answered at once by a bare link peer, 20 s), the figure the trials' round
trip is read against.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import rig_floor  # noqa: E402
from benchmarks.timer_floor import describe, machine_cpu_s, measure_in_subprocess  # noqa: E402
from hardware_bridge import protocol  # noqa: E402
from hardware_bridge.safety import SafetyLayer  # noqa: E402
from prosthesis_core.cost import TableII, accumulate_sample, new_accumulator  # noqa: E402
from prosthesis_core.gait import load_gait  # noqa: E402
from rig_emulator.emulator import EmulatorConfig  # noqa: E402
from stack_common import cpu_latency  # noqa: E402
from stack_common.cli_args import (  # noqa: E402
    CommandLine,
    int_in,
    json_text,
    non_negative_float,
    off_or,
    positive_float,
    positive_int,
)

PY = REPO / ".venv" / "bin" / "python"
LAUNCH = REPO / "ros2_ws" / "launch.sh"
PAPER = REPO / "ros2_ws" / "config" / "paper_gains.yaml"
DELAY_TUNED = REPO / "ros2_ws" / "config" / "delay_tolerant_gains.yaml"  # tuner pso --command-delay 0,1,2
TOLERANT = {"Kd": [30.0, 30.0, 30.0], "lambda": [30.0, 30.0, 30.0]}  # hand-picked, low gains
GAIN_SETS = ("paper", "delay_tuned", "delay_tuned_unbounded", "tolerant")
TOPOLOGIES = ("composed", "distributed", "single-process")  # launch.sh --topology
RATE_HZ = 1000.0  # the gains files' rate_hz
FLOOR_MAX_S = 60.0  # the timer floor: 60 s, or the trial if shorter
STALL_S = EmulatorConfig.watchdog_s  # a rig stall: longer than the rig's own watchdog (zero effort)
RIG_FAULTS = ("bad_packet",)  # the rig's flags that explain a stop (not "watchdog": the rig's
# watchdog answers the stack's silence; not "end_stop": the leg falling is the stop itself;
# "overrun" is a missed period, a stall when > STALL_S)
PRECEDES_S = 1.0  # a stall or fault this long before a stop explains it (the leg falls within it)
TARGET_ROUND_TRIP_P99_US = 300.0
TARGET_TABLE_II_PERCENT = 5.0

WALKED = "walked"
RIG_STOP = "preceded by a rig stall/fault"
STACK_STOP = "stopped by the stack"
NOT_RUN = "not run: launch.sh refused it"


def gains_file(kind: str, tmp: Path) -> Path:
    """The gains file of a gain set: ``delay_tuned_unbounded`` is the delay-tuned file with
    its adaptation bound off (what the bound buys), ``tolerant`` the paper's file with
    TOLERANT's gains."""
    if kind in ("paper", "delay_tuned"):
        return PAPER if kind == "paper" else DELAY_TUNED
    out = tmp / f"{kind}_gains.yaml"
    if not out.exists():
        source, change = ((DELAY_TUNED, {"adaptation_bound": 0.0}) if kind == "delay_tuned_unbounded"
                          else (PAPER, TOLERANT))
        doc = yaml.safe_load(source.read_text())
        doc["controller_node"]["ros__parameters"].update(change)
        out.write_text(yaml.safe_dump(doc))
    return out


# --- the rig's record -----------------------------------------------------------------------
def rig_table(record: dict, rate_hz: float, n_samples: int | None = None) -> dict:
    """Table II of the rig's own record, from sample 0 (the last held state) to the end of
    the trial (``n_samples``), the first state outside the bridge's position limits (the
    bridge latches on it: zero effort after it) or the rig's end stop, whichever comes first.
    Also what the rig's record shows over the trial: its stalls (ticks more than ``STALL_S``
    apart on its clock) and its fault flags, each at trial time k / rate."""
    faults, steps, clock_ns = record["faults"], record["step"], record["rig_time_ns"]
    running = np.flatnonzero((faults & protocol.RIG_HELD) == 0)
    if running.size == 0:
        return {"samples": 0, "limit_at_s": None, "limit": None, "end_stop_at_s": None,
                "rig_stalls": [], "rig_flags": {}}
    start = int(running[0]) - 1  # sample 0: the leg on its stand, answered by the command applied next
    k = steps - steps[start]
    end = len(steps) if n_samples is None else start + int(np.searchsorted(k[start:], n_samples))
    safety = SafetyLayer()  # the bridge's rule, at its default limits (launch.sh sets none)
    limit_row = None
    for row in range(start, end):
        if not safety.on_state(record["x"][row][:3], record["x"][row][3:]):
            limit_row = row
            break
    flags: dict[str, dict] = {}
    end_stop_row = None
    for row in np.flatnonzero(faults[start + 1:end] & ~protocol.RIG_HELD) + start + 1:
        for name in protocol.fault_names(int(faults[row]) & ~protocol.RIG_HELD):
            seen = flags.setdefault(name, {"first_at_s": float(k[row] / rate_hz), "states": 0})
            seen["states"] += 1
        if end_stop_row is None and faults[row] & protocol.FAULT_END_STOP:
            end_stop_row = int(row)
    held_again = np.flatnonzero(faults[start + 1:end] & protocol.RIG_HELD)  # the bridge closed its session
    stop = end  # the first row not in the table: its state is outside the limits, or its effort is the stop's
    if limit_row is not None:
        stop = min(stop, limit_row)
    for row in (end_stop_row, int(held_again[0]) + start + 1 if held_again.size else None):
        if row is not None:
            stop = min(stop, row - 1)
    gait = load_gait()
    acc = new_accumulator()
    rows = []
    for row in range(start, min(stop, len(steps) - 1)):
        if k[row + 1] != k[row] + 1:
            continue  # a missed period: this sample's effort span is not one period
        accumulate_sample(acc, record["x"][row], gait.sample(k[row] / rate_hz), record["effort"][row + 1])
        rows.append(row)
    gaps = np.flatnonzero(np.diff(clock_ns[start:end]) > STALL_S * 1e9) + start
    stalls = [{"at_s": float(k[g] / rate_hz), "ms": float((clock_ns[g + 1] - clock_ns[g]) / 1e6),
               "periods": int(k[g + 1] - k[g])} for g in gaps]
    return {"samples": len(rows), "commands": command_lateness(record, np.array(rows, dtype=int), k, rate_hz),
            "limit_at_s": None if limit_row is None else float(k[limit_row] / rate_hz),
            "limit": safety.latched,
            "end_stop_at_s": None if end_stop_row is None else float(k[end_stop_row - 1] / rate_hz),
            "rig_stalls": stalls, "rig_flags": flags, **TableII.from_accumulator(acc).to_dict()}


def command_lateness(record: dict, rows: np.ndarray, k: np.ndarray, rate_hz: float) -> dict | None:
    """How late the commands were that the rig applied over the table's periods (the period
    after each row): ``late_periods``, those whose command answered an older state than the
    row's (the rig held a stale command: the stack's delay, or a lost command), and the
    worst, ``worst_periods_late`` behind at ``worst_at_s``. Periods without a command (the
    rig's watchdog) are not counted here. None for a record without ``cmd_answers_step``."""
    if "cmd_answers_step" not in record or rows.size == 0:
        return None
    answered = record["cmd_answers_step"][rows + 1]
    late = np.where(answered >= 0, record["step"][rows] - answered, 0)  # 0: it answered the row's state
    worst = int(np.argmax(late))
    return {"late_periods": int(np.count_nonzero(late > 0)), "worst_periods_late": int(late[worst]),
            "worst_at_s": float(k[rows[worst]] / rate_hz) if late[worst] > 0 else None}


# --- a trial's outcome (pure: tests/test_bench_bridge.py) ---------------------------------------
def stop_time(launch_exit: int, bridge: dict, table: dict, n_samples: int,
              rate_hz: float) -> tuple[bool, float | None]:
    """(walked the whole duration, when the leg stopped being walked in trial seconds: None
    if it walked, or if the run failed with no stop on record)."""
    stops = [t for t in (table.get("limit_at_s"), table.get("end_stop_at_s")) if t is not None]
    steps = bridge.get("steps")
    if steps is not None and steps < n_samples:
        stops.append(steps / rate_hz)
    walked = (launch_exit == 0 and steps is not None and steps >= n_samples and not stops
              and bridge.get("latched_fault") is None and bridge.get("end_reason") is None)
    return walked, (None if walked or not stops else min(stops))


def rig_events(table: dict, bridge: dict) -> list[tuple[float | None, str]]:
    """The rig's stalls and faults over a trial, (trial seconds or None if unknown, what)."""
    events: list[tuple[float | None, str]] = [
        (s["at_s"], f"rig stall {s['ms']:.0f} ms at {s['at_s']:.3f} s") for s in table.get("rig_stalls", [])]
    for name in RIG_FAULTS:
        seen = table.get("rig_flags", {}).get(name)
        if seen:
            events.append((seen["first_at_s"], f"rig {name} at {seen['first_at_s']:.3f} s"))
    if bridge.get("rig_restarts"):
        events.append((None, f"{bridge['rig_restarts']} rig restart(s)"))
    return events


def classify_stop(walked: bool, stop_s: float | None,
                  events: list[tuple[float | None, str]]) -> tuple[str, list[str]]:
    """WALKED, RIG_STOP (a rig stall or fault within ``PRECEDES_S`` before the stop, or a rig
    restart, whose time the bridge does not give) or STACK_STOP; and those events."""
    if walked:
        return WALKED, []
    before = [what for at, what in events
              if at is None or (stop_s is not None and stop_s - PRECEDES_S <= at <= stop_s)]
    return (RIG_STOP if before else STACK_STOP), before


def deviation_percent(rig: dict, lockstep: dict) -> dict:
    """Table II at the rig against the lockstep sim's, in percent: RMSE per joint, Cost, and
    the largest of them in magnitude; and Cost's two parts, CostE and CostU (where it moved)."""
    def percent(r: float, s: float) -> float:
        return 100.0 * (r - s) / s
    rmse = [percent(r, s) for r, s in zip(rig["RMSE"][:3], lockstep["RMSE"][:3], strict=True)]
    cost = percent(rig["Cost"], lockstep["Cost"])
    return {"RMSE": rmse, "Cost": cost, "worst": float(max(abs(v) for v in (*rmse, cost))),
            **{part: percent(rig[part], lockstep[part]) for part in ("CostE", "CostU")}}


def summarise(trials: list[dict]) -> dict:
    """One topology's (and gain set's) trials: counts, worst and median figures, the targets
    (a trial not run, or one without the figure, fails the target: no evidence is no pass)."""
    ran = [t for t in trials if t["outcome"] != NOT_RUN]
    all_ran = bool(ran) and len(ran) == len(trials)
    outcomes = [t["outcome"] for t in ran]
    p99 = [t["rig"]["round_trip_us"]["p99"] for t in ran if "p99" in t["rig"]["round_trip_us"]]
    p50 = [t["rig"]["round_trip_us"]["p50"] for t in ran if "p50" in t["rig"]["round_trip_us"]]
    dev = [t["table_ii_deviation_percent"]["worst"] for t in ran if t["table_ii_deviation_percent"]]
    missed = [t["rig"]["missed_fraction"] for t in ran if t["rig"]["missed_periods"] is not None]
    walked = outcomes.count(WALKED)
    return {
        "trials": len(trials), "walked": walked, "stops_after_rig_stall_or_fault": outcomes.count(RIG_STOP),
        "stops_unexplained": outcomes.count(STACK_STOP), "not_run": len(trials) - len(ran),
        "round_trip_p99_us": {"worst": max(p99), "median": float(np.median(p99))} if p99 else None,
        "round_trip_p50_us_median": float(np.median(p50)) if p50 else None,
        "table_ii_deviation_percent_worst": max(dev) if dev else None,
        "missed_periods": sum(t["rig"]["missed_periods"] or 0 for t in ran),
        "missed_fraction_worst": max(missed) if missed else None,
        "targets": {
            "round_trip_p99": all_ran and len(p99) == len(ran) and max(p99) <= TARGET_ROUND_TRIP_P99_US,
            "walks": all_ran and outcomes.count(STACK_STOP) == 0,
            "table_ii": walked > 0 and len(dev) == walked and max(dev) <= TARGET_TABLE_II_PERCENT,
        },
    }


def rss_growth(samples: list[tuple[float, int]], warm_up_s: float) -> dict:
    """One process's resident memory over a soak, samples (seconds since the launch, kB):
    start, end, max, and the growth per minute after the warm-up (a least-squares line)."""
    t = np.array([s[0] for s in samples])
    kb = np.array([s[1] for s in samples], dtype=float)
    after = t >= warm_up_s
    slope = float(np.polyfit(t[after], kb[after], 1)[0] * 60.0) if np.count_nonzero(after) >= 2 else None
    return {"samples": len(samples), "start_kb": int(kb[0]), "end_kb": int(kb[-1]), "max_kb": int(kb.max()),
            "growth_kb_per_min": slope}


def study_gain_sets() -> tuple:
    """The offline studies' gain sets, (name, ControllerGains): the paper's, the delay-tuned
    file's (with its adaptation bound) and TOLERANT."""
    from prosthesis_core.controller import PAPER_GAINS, ControllerGains
    from prosthesis_core.gains_file import load_parameters

    tolerant = ControllerGains(Kd=TOLERANT["Kd"], lam=TOLERANT["lambda"], mu=PAPER_GAINS.mu)
    return (("paper", PAPER_GAINS), ("delay_tuned", load_parameters(DELAY_TUNED).gains),
            ("tolerant", tolerant))


def study_leg(gains, gait):
    """A fresh controller and plant (the nominal leg) at 1 kHz, the plant at the gait's start."""
    from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig
    from prosthesis_core.params import LegParams, TreadmillParams
    from prosthesis_core.plant import PlantConfig, PlantSimulator

    return (AdaptiveImpedanceController(ControllerConfig(gains=gains)),
            PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), gait.sample(0.0)[:6]))


class BridgeLimits:
    """The bridge's default position limits and effort clamp (SafetyConfig), for the studies."""

    def __init__(self) -> None:
        from hardware_bridge.safety import SafetyConfig

        limits = SafetyConfig()
        self.low, self.high = np.array(limits.position_lower), np.array(limits.position_upper)
        self.clamp = np.array(limits.effort_limit)  # the bridge clamps every command to these

    def inside(self, q) -> bool:
        return bool(np.all(np.isfinite(q)) and np.all(q >= self.low) and np.all(q <= self.high))


def delay_study(duration_s: float = 2.0, seed: int = 0) -> list[dict]:
    """Offline (no ROS): the core's closed loop with commands applied ``delay`` periods late,
    and with probability ``p_late`` the previous command held one period longer; or on time
    with a ``gap_ms`` stall at 1 s (zero effort, no controller samples: what a rig stall and
    its watchdog do). Efforts clamped as the bridge clamps them. Reports how long the leg
    stays inside the bridge's position limits."""
    limits = BridgeLimits()
    gait = load_gait()
    n = int(duration_s * 1000)
    rows = []
    for name, gains in study_gain_sets():
        for delay, p_late, gap_ms in ((0, 0.0, 0), (0, 0.3, 0), (1, 0.0, 0), (1, 0.5, 0), (2, 0.0, 0),
                                      (3, 0.3, 0), (0, 0.0, 10), (0, 0.0, 20)):
            gap = range(1000, 1000 + gap_ms)
            rng = np.random.default_rng(seed)
            ctl, plant = study_leg(gains, gait)
            history = [np.zeros(3)] * (delay + 1)
            applied = np.zeros(3)
            k_out = None
            for k in range(n):
                if k in gap:
                    plant.step(np.zeros(3))
                    continue
                r = gait.sample(k / 1000.0)
                u = ctl.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9])
                history.append(np.clip(u, -limits.clamp, limits.clamp))
                history.pop(0)
                if rng.random() >= p_late:
                    applied = history[0]
                plant.step(applied)
                if not limits.inside(plant.state[:3]):
                    k_out = k + 1
                    break
            rows.append({"gains": name, "delay_periods": delay, "p_late": p_late, "gap_ms": gap_ms,
                         "limits_left_at_s": None if k_out is None else k_out / 1000.0})
    return rows


STALL_PHASES = 12  # stall starts spread over one stride
STALL_MS = (10, 20, 40)
CATCH_UP = 2  # queued states the loop answers per period once awake (about what the rig's records show)
RIG_WATCHDOG_PERIODS = int(round(STALL_S * 1000))  # the rig holds a command this long, then zero


def stack_stall_run(gains, t0: int, stall: int, settle_s: float, gait, limits: BridgeLimits) -> float | None:
    """One trial of the stateful controller and plant, 1 kHz, in which the stack falls silent
    for ``stall`` periods from sample ``t0`` while the rig runs on (not a rig stall): the rig
    holds the last command for its watchdog's 10 periods, then zero; awake, the loop answers
    the states queued meanwhile in order, ``CATCH_UP`` a period, and the rig applies the
    newest answer. Returns when the leg left the bridge's position limits (trial s), or None
    if it stayed inside them ``settle_s`` after the stall."""
    n = t0 + stall + int(settle_s * 1000)
    ctl, plant = study_leg(gains, gait)
    states, grfs, answers = np.empty((n, 6)), np.empty((n, 2)), np.empty((n, 3))
    answered = -1
    for j in range(n):
        states[j], grfs[j] = plant.state, plant.grf
        if t0 <= j < t0 + stall:  # the stack silent: nothing answered
            applied = answers[t0 - 1] if j - t0 < RIG_WATCHDOG_PERIODS else np.zeros(3)
        else:
            newest = j if j < t0 else min(j, t0 - 1 + CATCH_UP * (j - t0 - stall + 1))
            while answered < newest:
                answered += 1
                x, r = states[answered], gait.sample(answered / 1000.0)
                answers[answered] = np.clip(ctl.step(x[:3], x[3:], grfs[answered], r[:3], r[3:6], r[6:9]),
                                            -limits.clamp, limits.clamp)
            applied = answers[newest]
        plant.step(applied)
        if not limits.inside(plant.state[:3]):
            return (j + 1) / 1000.0
    return None


def stack_stall_study(settle_s: float = 2.0) -> list[dict]:
    """Every gain set, with and without an adaptation bound of 0.5, against a stack stall of
    each of STALL_MS starting at each of STALL_PHASES phases of the stride from 1 s on."""
    from dataclasses import replace

    gait = load_gait()
    stride = gait.provenance.period_s or 1.0
    starts = [1000 + int(i * stride * 1000 / STALL_PHASES) for i in range(STALL_PHASES)]
    limits = BridgeLimits()
    rows = []
    for name, gains in study_gain_sets():
        for bound in (0.0, 0.5):
            for stall in STALL_MS:
                lost = [(t0 / 1000.0, out) for t0 in starts
                        if (out := stack_stall_run(replace(gains, adaptation_bound=bound), t0, stall,
                                                   settle_s, gait, limits)) is not None]
                rows.append({"gains": name, "adaptation_bound": bound, "stall_ms": stall,
                             "phases": len(starts), "lost": len(lost),
                             "lost_at": [{"stall_at_s": a, "limits_left_at_s": b} for a, b in lost]})
    return rows


# --- the stack's processes and their memory ------------------------------------------------------
def stack_processes(root: int) -> dict[int, str]:
    """The descendants of process ``root`` started as ``python -m MODULE``: pid -> MODULE."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
            children.setdefault(ppid, []).append(int(entry.name))
    found = {}
    todo = list(children.get(root, ()))
    while todo:
        pid = todo.pop()
        todo += children.get(pid, ())
        try:
            argv = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"-m" in argv[:-1]:
            found[pid] = argv[argv.index(b"-m") + 1].decode(errors="replace")
    return found


def rss_kb(pid: int) -> int | None:
    """VmRSS of a process in kB; None once it is gone."""
    try:
        for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


class RssLog:
    """The resident memory of the stack's processes, sampled while the launch runs; a
    process is named by its module (a second one of the same module by its pid too)."""

    def __init__(self) -> None:
        self.samples: dict[str, list[tuple[float, int]]] = {}
        self._names: dict[int, str] = {}

    def sample(self, root: int, t_s: float) -> None:
        for pid, module in stack_processes(root).items():
            if pid not in self._names:
                taken = module in self._names.values()
                self._names[pid] = f"{module} (pid {pid})" if taken else module
            kb = rss_kb(pid)
            if kb is not None:
                self.samples.setdefault(self._names[pid], []).append((t_s, kb))

    def report(self, warm_up_s: float) -> dict:
        """Per process seen in two samples or more (one seen once is a launch helper in
        passing: the preflight, the key generator, the bag's summary)."""
        return {name: rss_growth(s, warm_up_s) for name, s in sorted(self.samples.items()) if len(s) >= 2}


# --- one trial -------------------------------------------------------------------------------------
def lockstep_table(duration_s: float, gains: Path) -> dict:
    out = subprocess.run([str(PY), "-m", "tuner", "evaluate", "--duration", str(duration_s),
                          "--gains", str(gains), "--json"],
                         cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def run_launch(cmd: list[str], env: dict, out_dir: Path, timeout_s: float,
               rss: RssLog | None = None, rss_every_s: float = 5.0) -> tuple[int, str, str, bool, float]:
    """launch.sh to its end: (exit status, stdout, stderr, timed out, wall seconds). A launch
    still running after ``timeout_s`` gets SIGINT, as Ctrl-C: it stops its nodes, finalises the bag."""
    out_path, err_path = out_dir / "launch.out", out_dir / "launch.err"
    timed_out = False
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=err)
        t0 = time.monotonic()
        while True:
            try:
                proc.wait(timeout=rss_every_s if rss is not None else timeout_s)
                break
            except subprocess.TimeoutExpired:
                if rss is not None:
                    rss.sample(proc.pid, time.monotonic() - t0)
                if time.monotonic() - t0 >= timeout_s:
                    timed_out = True
                    proc.send_signal(signal.SIGINT)
                    try:
                        proc.wait(120)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                    break
    return proc.returncode, out_path.read_text(), err_path.read_text(), timed_out, time.monotonic() - t0


def bridge_summary(logs: Path | None) -> dict:
    """The last BRIDGE_SUMMARY line in the launch's logs (the bridge's own log, or the
    process it is composed into); {} if there is none."""
    for log in sorted(logs.glob("*.log")) if logs is not None else ():
        lines = [x for x in log.read_text(errors="replace").splitlines() if x.startswith("BRIDGE_SUMMARY ")]
        if lines:
            return json.loads(lines[-1].split(" ", 1)[1])
    return {}


def launch_errors(stderr: str, bag: Path) -> list[str]:
    """What the launch said went wrong: its error lines and the run's end, once each."""
    keep = []
    for line in stderr.splitlines():
        line = line.strip().replace(str(bag), "the bag")
        if ("error" in line or "the run ended" in line or "FAILED" in line) and line not in keep:
            keep.append(line[:300])
    return keep


def bag_check(bag: Path, n_samples: int) -> dict:
    """The bag read back by ``recorder.summary``: complete when it holds every sample of the
    trial, each with its state and reference (none lost between the nodes and the bag). A
    state the controller did not answer (realtime, distributed: it answers the newest state,
    one that came while it was busy is superseded) is counted apart: it is the loop's, not
    the bag's."""
    if not (bag / "metadata.yaml").is_file():
        return {"complete": False, "why": "no finalised bag"}
    out = subprocess.run([str(PY), "-m", "recorder.summary", str(bag), "--json"], cwd=REPO,
                         capture_output=True, text=True)
    try:
        s = json.loads(out.stdout)
    except ValueError:
        return {"complete": False, "why": out.stderr.strip()[-300:]}
    return {"samples": s["samples"], "lost_samples": s["lost_samples"],
            "unanswered_samples": s["unanswered_samples"], "expected": n_samples,
            "complete": s["samples"] + s["missing_samples"] == n_samples and s["lost_samples"] == 0}


def run_trial(topology: str, kind: str, duration_s: float, args, tmp: Path, number: int,
              lockstep: dict | None, soak: bool = False) -> dict:
    """One ``launch.sh --plant hardware`` run and what it shows (the module docstring). A soak
    runs without the rig's record, samples the stack's memory and reads the bag back."""
    where = tmp / f"{topology}_{kind}_{number}"
    where.mkdir()
    record, stats_file, bag = where / "rig.npz", where / "rig_stats.json", where / "bag"
    rig_args = f"--stats {stats_file}" + ("" if soak else f" --record {record}")
    env = dict(os.environ, TMPDIR=str(where),  # the launch's logs go with the trial's files
               RIG_EMULATOR_ARGS=f"{os.environ.get('RIG_EMULATOR_ARGS', '')} {rig_args}".strip())
    cmd = ["bash", str(LAUNCH), "--plant", "hardware", "--topology", topology, "--duration", str(duration_s),
           "--params", str(gains_file(kind, tmp)), "--domain-id", str(args.domain_id),
           "--bag", str(bag), "--rt-priority", str(args.rt_priority)]
    if args.cpu_latency is not None:
        cmd += ["--cpu-latency", str(args.cpu_latency)]
    else:
        cmd += ["--cpu-latency", "off"]
    rss = RssLog() if soak else None
    cpu_before = machine_cpu_s()
    code, out, err, timed_out, wall = run_launch(cmd, env, where, duration_s * 3 + 120, rss, args.rss_every)
    cpu_after = machine_cpu_s()
    n_samples = int(round(duration_s * RATE_HZ))
    result = {"topology": topology, "gains": kind, "trial": number, "duration_s": duration_s,
              "launch_exit": code, "timed_out": timed_out, "wall_s": wall,
              "machine_cpu_s": {k: round(cpu_after[k] - cpu_before[k], 3) for k in cpu_after},
              "launch_errors": launch_errors(err, bag)}
    if code == 2:  # refused before anything started (a bad option): the reason is its first line
        return {**result, "outcome": NOT_RUN, "walked": False, "stop_at_s": None,
                "stop_reason": err.strip().splitlines()[0] if err.strip() else "exit 2"}
    logs = next((Path(line.rsplit(" logs ", 1)[1].strip()) for line in out.splitlines()
                 if line.startswith("launch.sh: bag ") and " logs " in line), None)
    bridge = bridge_summary(logs)
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    table = rig_table(dict(np.load(record)), RATE_HZ, n_samples) if record.exists() else {}
    walked, stop_s = stop_time(code, bridge, table, n_samples, RATE_HZ)
    outcome, before = classify_stop(walked, stop_s, rig_events(table, bridge))
    reason = None
    if not walked:
        why = [f"timed out after {wall:.0f} s, interrupted"] if timed_out else []
        if table.get("limit"):
            why.append(f"the bridge's limit: {table['limit']}")
        elif table.get("end_stop_at_s") is not None:
            why.append("the rig's end stop")
        why += [str(bridge[key]) for key in ("latched_fault", "end_reason")
                if bridge.get(key) and str(bridge[key]) != table.get("limit")]
        reason = "; ".join(why) or "; ".join(result["launch_errors"][:2]) or f"launch exit {code}"
    missed = stats.get("rig_stall_periods")  # the deadlines the rig's own stalls covered
    ticks = max(stats.get("ticks", 0) + (missed or 0), 1)
    def us(figure: str) -> dict:
        ns = stats.get(figure, {})
        return {k: ns[k] / 1e3 for k in ("p50", "p99", "max") if k in ns}
    result.update({
        "outcome": outcome, "walked": walked, "stop_at_s": stop_s, "stop_reason": reason,
        "rig_events_before_stop": before,
        "rig": {"periods": ticks, "missed_periods": missed, "missed_fraction": (missed or 0) / ticks,
                "round_trip_us": us("latency_ns"),
                "own_us": {"tick_to_state_out": us("own_send_ns"), "arrival_to_read": us("own_read_ns")},
                "watchdog_trips": stats.get("watchdog_trips"), "end_stops": stats.get("end_stops"),
                "rig_stalls": stats.get("rig_stalls"), "rig_stall_periods": stats.get("rig_stall_periods"),
                "max_abs_effort": stats.get("max_abs_effort")},
        "bridge": {k: bridge.get(k) for k in ("steps", "missed_periods", "late_commands", "states_lost",
                                              "watchdog_trips", "latched_fault", "end_reason", "rig_restarts",
                                              "p50_us", "p99_us", "max_us")},
        "table_ii_rig": table,
        "table_ii_deviation_percent": (deviation_percent(table, lockstep)
                                       if walked and lockstep and table.get("samples") else None),
    })
    if soak:
        result["rss"] = rss.report(warm_up(args))
        result["bag"] = bag_check(bag, n_samples)
    return result


def warm_up(args) -> float:
    return args.warm_up if args.warm_up is not None else min(60.0, args.soak / 4)


# --- the report --------------------------------------------------------------------------------------
def num(value, spec: str = ".0f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def mark(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def table_text(t: dict) -> str:
    return (f"Cost {t['Cost']:.4f}  RMSE1 {t['RMSE'][0]:.3g} m  RMSE2 {t['RMSE'][1]:.3g} rad  "
            f"RMSE3 {t['RMSE'][2]:.3g} rad")


def machine_line(cpu: dict, wall_s: float) -> str:
    """The machine's steal time over the trial (timer_floor.machine_cpu_s differences; its
    tick-sampled busy time, in the JSON, is no measure of a 1 kHz run's load)."""
    return (f"  machine over the launch's {wall_s:.0f} s: steal {cpu['steal'] * 1e3:.0f} ms "
            "(vCPU time the hypervisor gave elsewhere)")


def trial_lines(t: dict) -> list[str]:
    head = f"[{t['topology']}, {t['gains']} gains, trial {t['trial']}] "
    if t["outcome"] == NOT_RUN:
        return [head + f"{NOT_RUN}: {t['stop_reason']}"]
    rig, br, tab = t["rig"], t["bridge"], t["table_ii_rig"]
    if t["walked"]:
        head += f"walked the whole {t['duration_s']:g} s ({br['steps']} steps)"
    else:
        head += (f"stopped at {t['stop_at_s']:.3f} s" if t["stop_at_s"] is not None else "failed") \
            + f" ({t['stop_reason']}): {t['outcome']}" \
            + (f" ({'; '.join(t['rig_events_before_stop'][:3])})" if t["rig_events_before_stop"] else "")
    rt = rig["round_trip_us"]
    send, read = (rig["own_us"][part] for part in ("tick_to_state_out", "arrival_to_read"))
    own = ("not counted" if rig["rig_stalls"] is None
           else f"{rig['rig_stalls']} ({num(rig['rig_stall_periods'], 'd')} periods)")
    lines = [head + f", launch exit {t['launch_exit']}",
             f"  rig: round trip p50 {num(rt.get('p50'))} us, p99 {num(rt.get('p99'))} us, "
             f"max {num(rt.get('max'))} us; missed {rig['missed_periods']} of {rig['periods']} periods "
             f"({100 * rig['missed_fraction']:.2f} %); watchdog trips {rig['watchdog_trips']}, "
             f"end stops {rig['end_stops']}, own stalls {own}",
             f"  rig's own part, outside the round trip: tick->state out p50 {num(send.get('p50'))} us "
             f"p99 {num(send.get('p99'))} us, command arrival->read p50 {num(read.get('p50'))} us "
             f"p99 {num(read.get('p99'))} us",
             f"  bridge: late commands {br['late_commands']}, lost states {br['states_lost']}, "
             f"state->command p50 {num(br['p50_us'])} us p99 {num(br['p99_us'])} us, "
             f"watchdog trips {br['watchdog_trips']}, latched: {br['latched_fault']}",
             machine_line(t["machine_cpu_s"], t["wall_s"])]
    if tab.get("samples"):
        dev = t["table_ii_deviation_percent"]
        lines.append(f"  Table II at the rig over {tab['samples']} samples: {table_text(tab)}"
                     + (f"; vs lockstep: Cost {dev['Cost']:+.1f} % (CostE {dev['CostE']:+.1f}, "
                        f"CostU {dev['CostU']:+.1f}), RMSE "
                        + " / ".join(f"{v:+.1f}" for v in dev["RMSE"]) + " %" if dev else ""))
        cmds = tab.get("commands")
        if cmds:
            worst = (f", the worst {cmds['worst_periods_late']} periods behind at {cmds['worst_at_s']:.3f} s"
                     if cmds["worst_at_s"] is not None else "")
            lines.append(f"  commands applied late at the rig: {cmds['late_periods']} periods{worst}")
        stalls = tab["rig_stalls"]
        if stalls:
            lines.append(f"  rig stalls > {STALL_S * 1e3:g} ms in the trial: {len(stalls)}, first at "
                         f"{stalls[0]['at_s']:.3f} s ({stalls[0]['ms']:.0f} ms)")
    return lines


def summary_lines(s: dict, topology: str, kind: str, duration_s: float) -> list[str]:
    rt, dev, tg = s["round_trip_p99_us"], s["table_ii_deviation_percent_worst"], s["targets"]
    not_run = f", not run {s['not_run']}" if s["not_run"] else ""
    return [
        f"{topology}, {kind} gains: {s['trials']} trial(s) of {duration_s:g} s",
        f"  walked the whole duration {s['walked']}/{s['trials']}; stops after a rig stall/fault "
        f"{s['stops_after_rig_stall_or_fault']}, unexplained {s['stops_unexplained']}{not_run}"
        f"   [target: every stop after a rig stall or fault: {mark(tg['walks'])}]",
        f"  rig round trip p99: worst {num(rt and rt['worst'])} us, median {num(rt and rt['median'])} us "
        f"(p50 median {num(s['round_trip_p50_us_median'])} us)"
        f"   [target: <= {TARGET_ROUND_TRIP_P99_US:g} us in every trial: {mark(tg['round_trip_p99'])}]",
        f"  Table II at the rig vs the lockstep sim, worst over the walked trials: {num(dev, '.2f', ' %')}"
        f"   [target: within {TARGET_TABLE_II_PERCENT:g} %: {mark(tg['table_ii'])}]",
        f"  rig missed periods: {s['missed_periods']} in all, worst trial "
        f"{num(s['missed_fraction_worst'] and 100 * s['missed_fraction_worst'], '.2f', ' %')}"]


def soak_lines(t: dict, warm_up_s: float) -> list[str]:
    bag = t["bag"]
    lines = [f"soak: {line}" if i == 0 else line for i, line in enumerate(trial_lines(t))]
    lines.append(f"  walked the whole soak: {mark(t['walked'])}")
    count = (f"{bag['samples']} answered samples of {bag['expected']}, {bag['lost_samples']} lost, "
             f"{bag['unanswered_samples']} states not answered" if "samples" in bag else bag["why"])
    lines.append(f"  bag: {count}: {mark(bag['complete'])}")
    lines.append(f"  RSS, MB: start / end / max, growth per minute after {warm_up_s:g} s")
    for name, r in t["rss"].items():
        growth = r["growth_kb_per_min"]
        lines.append(f"    {name:16s} {r['start_kb'] / 1024:7.1f} / {r['end_kb'] / 1024:7.1f} / "
                     f"{r['max_kb'] / 1024:7.1f}   {num(growth and growth / 1024, '+.3f', ' MB/min')}"
                     f"   ({r['samples']} samples)")
    return lines


# --- the command line --------------------------------------------------------------------------------
def choices_list(names: tuple[str, ...], what: str):
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(text.split(","))
        unknown = [k for k in items if k not in names]
        if unknown or len(set(items)) != len(items):
            raise argparse.ArgumentTypeError(f"{text!r}: each {what} once, of {','.join(names)}")
        return items
    return parse


def parse_args(argv=None):
    p = CommandLine(prog="bench_bridge.py", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=positive_int, default=None, help="trials per topology (default 10)")
    p.add_argument("--duration", type=positive_float, default=None, help="seconds per trial (default 60)")
    p.add_argument("--topology", type=choices_list(TOPOLOGIES, "topology"),
                   default=("composed", "distributed"),
                   help="comma-separated launch.sh topologies, alternated trial by trial "
                        "(default composed,distributed)")
    p.add_argument("--gains", type=choices_list(GAIN_SETS, "gain set"), default=("delay_tuned",),
                   help=f"comma-separated, of {','.join(GAIN_SETS)} (default delay_tuned: the "
                        "delay-tolerant gains, --plant hardware's default)")
    p.add_argument("--soak", type=positive_float, default=None, metavar="S",
                   help="instead of the trials: one trial of S seconds per topology, with the stack's memory")
    p.add_argument("--rss-every", type=positive_float, default=None, metavar="S",
                   help="--soak: sample the memory every S seconds (default 5)")
    p.add_argument("--warm-up", type=positive_float, default=None, metavar="S",
                   help="--soak: the growth per minute after S seconds "
                        "(default a quarter of the soak, at most 60)")
    # launch.sh --plant hardware's own defaults, so the figures are of the defaults
    p.add_argument("--rt-priority", type=int_in(0, 99), default=50,
                   help="launch.sh --rt-priority for every run (and the timer floor); default 50")
    p.add_argument("--cpu-latency", type=off_or(int_in(0, cpu_latency.MAX_US)),
                   default=0, help="launch.sh --cpu-latency for every run (and the timer floor); "
                                   "default 0, off: not held")
    p.add_argument("--rig-floor", type=non_negative_float, default=20.0, metavar="S",
                   help="before the trials, the rig round trip's floor for S seconds "
                        "(benchmarks/rig_floor.py: the emulator and a bare link peer; default 20, 0: none)")
    p.add_argument("--domain-id", type=int_in(0, 232), default=150)
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (progress on stderr)")
    p.add_argument("--delay-study", action="store_true",
                   help="only the offline study: how late commands destabilise the 1 kHz loop")
    args = p.parse_args(argv)
    if args.soak is not None:
        if args.trials is not None or args.duration is not None:
            p.error("--soak runs one trial of S seconds per topology: --trials and --duration do not apply")
        if args.warm_up is not None and args.warm_up >= args.soak:
            p.error(f"--warm-up {args.warm_up:g} must be shorter than --soak {args.soak:g}")
    elif args.rss_every is not None or args.warm_up is not None:
        p.error("--rss-every and --warm-up are options of --soak")
    args.trials = 10 if args.trials is None else args.trials
    args.duration = 60.0 if args.duration is None else args.duration
    args.rss_every = 5.0 if args.rss_every is None else args.rss_every
    if args.cpu_latency is not None:
        try:  # launch.sh would only warn, and the runs would be untuned
            with cpu_latency.held(args.cpu_latency):
                pass
        except cpu_latency.CpuLatencyRefused as exc:
            p.error(f"--cpu-latency: {exc}")
    return args


def print_delay_study(as_json: bool) -> None:
    rows, stalls = delay_study(), stack_stall_study()
    if as_json:
        print(json.dumps({"delays": rows, "stack_stalls": stalls}))
        return
    for r in rows:
        left = r["limits_left_at_s"]
        case = (f"{r['gap_ms']} ms stall at 1 s" if r["gap_ms"]
                else f"delay {r['delay_periods']} periods, p_late {r['p_late']:.1f}")
        outcome = "inside the limits for 2 s" if left is None else f"left the position limits at {left:.3f} s"
        print(f"{r['gains']:11s} {case}: {outcome}")
    print(f"the stack silent (the rig running on), at {STALL_PHASES} phases of a stride from 1 s; "
          f"legs lost within 2 s of the stall:")
    for r in stalls:
        bound = f"adaptation bound {r['adaptation_bound']:g}" if r["adaptation_bound"] else "p̂ unbounded"
        at = ", ".join(f"{e['stall_at_s']:.2f}->{e['limits_left_at_s']:.2f} s" for e in r["lost_at"])
        print(f"{r['gains']:11s} {bound:22s} {r['stall_ms']:3d} ms: lost {r['lost']} of {r['phases']}"
              + (f" ({at})" if at else ""))


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.delay_study:
        print_delay_study(args.json)
        return 0
    progress = sys.stderr if args.json else sys.stdout

    def say(lines) -> None:
        print("\n".join(lines), file=progress, flush=True)

    duration = args.soak if args.soak is not None else args.duration
    held = "" if args.cpu_latency is None else f", CPU latency {args.cpu_latency} us"
    results: dict = {"duration_s": duration, "topologies": list(args.topology), "gains": list(args.gains),
                     "rt_priority": args.rt_priority, "cpu_latency_us": args.cpu_latency,
                     "load_average_before": os.getloadavg()}
    say([f"bridge + emulator, realtime 1 kHz, RT priority {args.rt_priority}{held}, "
         + (f"soak of {duration:g} s" if args.soak is not None else f"{args.trials} x {duration:g} s")
         + f" per topology ({','.join(args.topology)}), load average {results['load_average_before']}"])
    with tempfile.TemporaryDirectory(prefix="bench_bridge_") as tmp_name:
        tmp = Path(tmp_name)
        lockstep = {}
        if args.soak is None:
            for kind in args.gains:
                lockstep[kind] = lockstep_table(duration, gains_file(kind, tmp))
                say([f"lockstep (tuner evaluate, {kind} gains, {duration:g} s): "
                     + table_text(lockstep[kind])])
            results["lockstep_table_ii"] = lockstep
        floor = measure_in_subprocess(min(duration, FLOOR_MAX_S), args.rt_priority, args.cpu_latency)
        results["timer_floor"] = floor
        say([describe(floor) + "  (just before the runs)"])
        if args.rig_floor:
            results["rig_floor"] = rig = rig_floor.measure_in_subprocess(args.rig_floor, args.rt_priority,
                                                                         args.cpu_latency)
            say([rig_floor.describe(rig) + "  (just before the runs)"])
        trials, refused = [], {}
        for number in range(1, (1 if args.soak is not None else args.trials) + 1):
            for kind in args.gains:
                for topology in args.topology:
                    if topology in refused:
                        continue
                    t = run_trial(topology, kind, duration, args, tmp, number, lockstep.get(kind),
                                  soak=args.soak is not None)
                    if t["outcome"] == NOT_RUN:
                        refused[topology] = t["stop_reason"]
                    trials.append(t)
                    say(soak_lines(t, warm_up(args)) if args.soak is not None and t["outcome"] != NOT_RUN
                        else trial_lines(t))
    results["load_average_after"] = os.getloadavg()
    if args.soak is not None:
        results.update(soak_s=args.soak, warm_up_s=warm_up(args), rss_every_s=args.rss_every, soaks=trials)
    else:
        results["trials"] = trials
        results["summary"] = {}
        lines = []
        for kind in args.gains:
            for topology in args.topology:
                s = summarise([t for t in trials if t["topology"] == topology and t["gains"] == kind])
                results["summary"][f"{topology}/{kind}"] = s
                lines += summary_lines(s, topology, kind, duration)
        say(["", *lines])
    say([f"load average after: {results['load_average_after']}"])
    if args.json:
        print(json_text(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
