"""Realtime through the hardware bridge and the rig emulator at 1 kHz: missed periods,
command round trip, and tracking (Table II) against the lockstep sim's.

    .venv/bin/python benchmarks/bench_bridge.py [--duration 60] [--gains paper,delay_tuned,tolerant]
                                                [--rt-priority N] [--cpu-latency US]
                                                [--domain-id 150] [--json]

Each run is ``ros2_ws/launch.sh --plant hardware`` (recorder, reference, controller, bridge,
emulator as separate processes). Figures:

* rig side (the emulator's clock and record): missed periods (a tick more than one period
  late), the command round trip (state packet sent → the command answering it received),
  and Table II of what the leg really did, samples x_k with the effort applied over
  [t_k, t_k+1], against the gait at t_k = k / rate — the same accumulator as
  ``tuner evaluate``;
* bridge side (its BRIDGE_SUMMARY): late commands, lost states, state→command latency
  (state published → command received, paired by /controller/state), the safety layer's
  verdict;
* the lockstep reference: ``tuner evaluate --duration D`` (equal to the lockstep sim's bag).

Timings depend on the machine's load: run it on a quiet machine; the machine's own floor
(benchmarks/timer_floor.py at the same settings) is measured right before the runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.timer_floor import describe, measure_in_subprocess  # noqa: E402
from hardware_bridge import protocol  # noqa: E402
from prosthesis_core.cost import TableII, accumulate_sample, new_accumulator  # noqa: E402
from prosthesis_core.gait import load_gait  # noqa: E402
from stack_common import cpu_latency  # noqa: E402

PY = REPO / ".venv" / "bin" / "python"
PAPER = REPO / "ros2_ws" / "config" / "paper_gains.yaml"
DELAY_TUNED = REPO / "ros2_ws" / "config" / "delay_tolerant_gains.yaml"  # tuner pso --command-delay 0,1,2
TOLERANT = {"Kd": [30.0, 30.0, 30.0], "lambda": [30.0, 30.0, 30.0]}  # hand-picked, low gains
GAIN_SETS = ("paper", "delay_tuned", "tolerant")


def gains_file(kind: str, tmp: Path) -> Path:
    if kind in ("paper", "delay_tuned"):
        return PAPER if kind == "paper" else DELAY_TUNED
    doc = yaml.safe_load(PAPER.read_text())
    doc["controller_node"]["ros__parameters"].update(TOLERANT)
    out = tmp / "tolerant_gains.yaml"
    out.write_text(yaml.safe_dump(doc))
    return out


def rig_table(record: dict, rate_hz: float, n_samples: int | None = None) -> dict:
    """Table II of the rig's own record, from sample 0 (the last held state) to the end of
    the trial (``n_samples``; after it the bridge has stopped and the leg falls on its own)."""
    faults, steps = record["faults"], record["step"]
    running = np.flatnonzero((faults & protocol.RIG_HELD) == 0)
    if running.size == 0:
        return {"samples": 0}
    first = int(running[0])
    start = first - 1  # sample 0: the leg on its stand, answered by the command applied next
    k = steps - steps[start]
    gait = load_gait()
    acc = new_accumulator()
    stop_k = None
    n = 0
    for row in range(start, len(steps) - 1):
        if n_samples is not None and k[row] >= n_samples:
            break
        if k[row + 1] != k[row] + 1:
            continue  # a missed period: this sample's effort span is not one period
        if faults[row + 1] & protocol.FAULT_END_STOP:
            stop_k = int(k[row])
            break
        accumulate_sample(acc, record["x"][row], gait.sample(k[row] / rate_hz), record["effort"][row + 1])
        n += 1
    table = TableII.from_accumulator(acc).to_dict()
    # The rig's own stalls longer than its 10 ms watchdog, before the stop: ticks it missed in a row.
    gaps = np.flatnonzero(np.diff(k[start:]) > 10) + start
    end_k = stop_k if stop_k is not None else n_samples  # the loop above stops at the first
    if end_k is not None:
        gaps = gaps[k[gaps] < end_k]
    stalls = [{"at_s": float(k[g] / rate_hz), "periods": int(k[g + 1] - k[g])} for g in gaps]
    return {"samples": n, "end_stop_at_s": None if stop_k is None else stop_k / rate_hz,
            "rig_stalls_over_10ms": stalls, **table}


def delay_study(duration_s: float = 2.0, seed: int = 0) -> list[dict]:
    """Offline (no ROS): the core's closed loop with commands applied ``delay`` periods late,
    and with probability ``p_late`` the previous command held one period longer; or on time
    with a ``gap_ms`` stall at 1 s (zero effort, no controller samples: what a rig stall and
    its watchdog do). Efforts clamped as the bridge clamps them. Reports how long the leg
    stays inside the bridge's position limits."""
    from hardware_bridge.safety import SafetyConfig
    from prosthesis_core.controller import (
        PAPER_GAINS,
        AdaptiveImpedanceController,
        ControllerConfig,
        ControllerGains,
    )
    from prosthesis_core.gains_file import load_parameters
    from prosthesis_core.params import LegParams, TreadmillParams
    from prosthesis_core.plant import PlantConfig, PlantSimulator

    limits = SafetyConfig()
    lo, hi = np.array(limits.position_lower), np.array(limits.position_upper)
    clamp = np.array(limits.effort_limit)  # the bridge clamps every command to these
    gait = load_gait()
    tolerant = ControllerGains(Kd=TOLERANT["Kd"], lam=TOLERANT["lambda"], mu=PAPER_GAINS.mu)
    n = int(duration_s * 1000)
    rows = []
    delay_tuned = load_parameters(DELAY_TUNED).gains
    for name, gains in (("paper", PAPER_GAINS), ("delay_tuned", delay_tuned), ("tolerant", tolerant)):
        for delay, p_late, gap_ms in ((0, 0.0, 0), (0, 0.3, 0), (1, 0.0, 0), (1, 0.5, 0), (2, 0.0, 0),
                                      (3, 0.3, 0), (0, 0.0, 10), (0, 0.0, 20)):
            gap = range(1000, 1000 + gap_ms)
            rng = np.random.default_rng(seed)
            ctl = AdaptiveImpedanceController(ControllerConfig(gains=gains))
            plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), gait.sample(0.0)[:6])
            history = [np.zeros(3)] * (delay + 1)
            applied = np.zeros(3)
            k_out = None
            for k in range(n):
                if k in gap:
                    plant.step(np.zeros(3))
                    continue
                r = gait.sample(k / 1000.0)
                u = ctl.step(plant.state[:3], plant.state[3:], plant.grf, r[:3], r[3:6], r[6:9])
                history.append(np.clip(u, -clamp, clamp))
                history.pop(0)
                if rng.random() >= p_late:
                    applied = history[0]
                plant.step(applied)
                q = plant.state[:3]
                if not (np.all(np.isfinite(q)) and np.all(q >= lo) and np.all(q <= hi)):
                    k_out = k + 1
                    break
            rows.append({"gains": name, "delay_periods": delay, "p_late": p_late, "gap_ms": gap_ms,
                         "limits_left_at_s": None if k_out is None else k_out / 1000.0})
    return rows


def lockstep_table(duration_s: float) -> dict:
    out = subprocess.run([str(PY), "-m", "tuner", "evaluate", "--duration", str(duration_s), "--json"],
                         cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def run(kind: str, args, tmp: Path) -> dict:
    record, stats = tmp / f"rig_{kind}.npz", tmp / f"rig_{kind}.json"
    env = dict(os.environ, RIG_EMULATOR_ARGS=f"--record {record} --stats {stats}")
    cmd = ["bash", str(REPO / "ros2_ws" / "launch.sh"), "--plant", "hardware",
           "--duration", str(args.duration),
           "--params", str(gains_file(kind, tmp)), "--domain-id", str(args.domain_id),
           "--bag", str(tmp / f"bag_{kind}"), "--rt-priority", str(args.rt_priority)]
    if args.cpu_latency is not None:
        cmd += ["--cpu-latency", str(args.cpu_latency)]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=args.duration * 3 + 120)
    logs = re.search(r"logs (\S+)", out.stdout)
    bridge_log = Path(logs[1]) / "hardware_bridge.log" if logs else None
    bridge = {}
    if bridge_log and bridge_log.exists():
        line = [x for x in bridge_log.read_text().splitlines() if x.startswith("BRIDGE_SUMMARY ")]
        bridge = json.loads(line[-1].split(" ", 1)[1]) if line else {}
    rig = json.loads(stats.read_text()) if stats.exists() else {}
    n_samples = int(round(args.duration * 1000.0))
    table = rig_table(dict(np.load(record)), 1000.0, n_samples) if record.exists() else {"samples": 0}
    ticks = max(rig.get("ticks", 0) + rig.get("missed_periods", 0), 1)
    lat = rig.get("latency_ns", {})
    return {
        "gains": kind, "launch_exit": out.returncode,
        "rig": {"periods": ticks, "missed_periods": rig.get("missed_periods"),
                "missed_fraction": rig.get("missed_periods", 0) / ticks,
                "round_trip_us": {k: lat[k] / 1e3 for k in ("p50", "p99", "max") if k in lat},
                "watchdog_trips": rig.get("watchdog_trips"), "end_stops": rig.get("end_stops"),
                "max_abs_effort": rig.get("max_abs_effort")},
        "bridge": {k: bridge.get(k) for k in ("steps", "missed_periods", "late_commands", "states_lost",
                                              "watchdog_trips", "latched_fault", "p50_us", "p99_us", "max_us",
                                              "round_trip_p50_us", "round_trip_p99_us", "round_trip_max_us")},
        "table_ii_rig": table,
    }


def gain_sets(text: str) -> tuple[str, ...]:
    kinds = tuple(text.split(","))
    unknown = [k for k in kinds if k not in GAIN_SETS]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(f"unknown gain set(s) {unknown}; choose from {GAIN_SETS}")
    return kinds


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--gains", type=gain_sets, default=("paper", "delay_tuned"),
                   help=f"comma-separated, of {','.join(GAIN_SETS)} (default paper,delay_tuned)")
    p.add_argument("--rt-priority", type=int, default=0)
    p.add_argument("--cpu-latency", type=int, default=None,
                   help="launch.sh --cpu-latency for every run (and the timer floor); default: not held")
    p.add_argument("--domain-id", type=int, default=150)
    p.add_argument("--json", action="store_true")
    p.add_argument("--delay-study", action="store_true",
                   help="only the offline study: how late commands destabilise the 1 kHz loop")
    args = p.parse_args()
    if args.delay_study:
        rows = delay_study()
        if args.json:
            print(json.dumps(rows))
        for r in rows if not args.json else ():
            left = r["limits_left_at_s"]
            case = (f"{r['gap_ms']} ms stall at 1 s" if r["gap_ms"]
                    else f"delay {r['delay_periods']} periods, p_late {r['p_late']:.1f}")
            print(f"{r['gains']:11s} {case}: "
                  + ("inside the limits for 2 s" if left is None
                     else f"left the position limits at {left:.3f} s"))
        return 0
    if not args.duration > 0:
        p.error("--duration must be > 0")
    if args.cpu_latency is not None:
        if not 0 <= args.cpu_latency <= cpu_latency.MAX_US:
            p.error(f"--cpu-latency must be in 0..{cpu_latency.MAX_US}, got {args.cpu_latency}")
        try:  # launch.sh would only warn, and the runs would be untuned
            with cpu_latency.held(args.cpu_latency):
                pass
        except cpu_latency.CpuLatencyRefused as exc:
            p.error(f"--cpu-latency: {exc}")
    kinds = args.gains
    with tempfile.TemporaryDirectory(prefix="bench_bridge_") as tmp:
        results = {"duration_s": args.duration, "load_average": os.getloadavg(),
                   "lockstep_table_ii_paper_gains": lockstep_table(args.duration),
                   "timer_floor": measure_in_subprocess(args.duration, args.rt_priority, args.cpu_latency),
                   "runs": [run(kind, args, Path(tmp)) for kind in kinds]}
    if args.json:
        print(json.dumps(results))
        return 0
    lock = results["lockstep_table_ii_paper_gains"]
    held = "" if args.cpu_latency is None else f", CPU latency {args.cpu_latency} us"
    print(f"bridge + emulator, realtime 1 kHz, {args.duration:g} s{held}, "
          f"load average {results['load_average']}")
    print(f"lockstep (tuner evaluate, paper gains): Cost {lock['Cost']:.4f}  RMSE1 {lock['RMSE'][0]:.3g} m  "
          f"RMSE2 {lock['RMSE'][1]:.3g} rad  RMSE3 {lock['RMSE'][2]:.3g} rad")
    print(describe(results["timer_floor"]) + "  (just before the runs)")
    for r in results["runs"]:
        rig, br, t = r["rig"], r["bridge"], r["table_ii_rig"]
        rt = rig["round_trip_us"]
        print(f"[{r['gains']} gains] launch exit {r['launch_exit']}")
        print(f"  rig: missed {rig['missed_periods']} of {rig['periods']} periods "
              f"({100 * rig['missed_fraction']:.2f} %), round trip p50 {rt.get('p50', float('nan')):.0f} us, "
              f"p99 {rt.get('p99', float('nan')):.0f} us, max {rt.get('max', float('nan')):.0f} us, "
              f"watchdog trips {rig['watchdog_trips']}, end stops {rig['end_stops']}")
        print(f"  bridge: late commands {br['late_commands']}, lost states {br['states_lost']}, "
              f"state->command p50 {br['p50_us']} us p99 {br['p99_us']} us, latched: {br['latched_fault']}")
        if t.get("samples"):
            stop = t.get("end_stop_at_s")
            print(f"  Table II at the rig over {t['samples']} samples"
                  + (f" (end stop at {stop:.3f} s)" if stop is not None else "")
                  + f": Cost {t['Cost']:.4f}  RMSE1 {t['RMSE'][0]:.3g} m  RMSE2 {t['RMSE'][1]:.3g} rad  "
                  f"RMSE3 {t['RMSE'][2]:.3g} rad  RMSU {np.round(t['RMSU'], 1).tolist()}")
            stalls = t["rig_stalls_over_10ms"]
            first = f", first at {stalls[0]['at_s']:.3f} s ({stalls[0]['periods']} periods)" if stalls else ""
            print(f"  rig stalls > 10 ms before the stop: {len(stalls)}{first}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
