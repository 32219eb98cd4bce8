"""``tuner study SPEC.yaml --out DIR``: Monte Carlo and grid robustness studies.

Runs every gains set of the spec (``tuner.study_spec``) on every scenario, on the
core's batched closed loop, in this process or on a Dask cluster
(``tuner.study_backend``), and writes into DIR:

- ``rollouts.csv``: one row per rollout in rollout order: the scenario (factors,
  scale, command delay, rate, duration, gait), Table II (RMSE1..6, RMSU1..3, CostE,
  CostU, Cost; empty for a diverged rollout, whose partial trial has no Table II),
  ``diverged``, ``diverged_at`` (s, empty when stable) and ``max_G``, the sampled-data
  margin (``prosthesis_core.stability``: the largest G along the gait; stable sampling
  needs < 2; it does not see a command delay);
- ``summary.json``: fraction stable, worst Cost and its scenario, Cost percentiles,
  overall and per gains set and trial cell; how it ran (backend, workers, chunks, wall
  time). No NaN: a missing number is null with a flag that says why;
- ``stability_map.png`` (two axes of the spec's ``map``, colour the median max G of
  each cell, the divergence boundary drawn) and ``cost_histogram.png``.

Progress is drawn on stderr when it is a terminal and ``--json`` is not given. Every
flag and the whole spec are checked before the first rollout (exit 2 naming the
problem); the files are written only when every rollout is back.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.params import FACTOR_FIELDS, GEOMETRY_FIELDS
from stack_common.cli_args import positive_int, unwritable_directory

from .cli_common import memory_problem
from .study_backend import (
    DEFAULT_CHUNK_ROLLOUTS,
    ChunkResult,
    ClusterError,
    DaskBackend,
    InProcess,
    RolloutPlan,
    RolloutResults,
    parse_scheduler,
)
from .study_spec import FACTOR_AXES, ScenarioTable, StudySpec, StudySpecError, load_spec

OUTPUT_FILES = ("rollouts.csv", "summary.json", "stability_map.png", "cost_histogram.png")
TRIAL_AXES = ("command_delay", "rate_hz", "duration_s", "gait")
PERCENTILES = (0, 5, 25, 50, 75, 95, 100)
TABLE_COLUMNS = tuple(f"RMSE{i}" for i in range(1, 7)) + tuple(f"RMSU{j}" for j in range(1, 4)) \
    + ("CostE", "CostU", "Cost")
CSV_COLUMNS = ("rollout", "gains", "draw") + FACTOR_AXES + ("scale",) + TRIAL_AXES + TABLE_COLUMNS \
    + ("diverged", "diverged_at", "max_G")


def scheduler_arg(text: str) -> str:
    try:
        parse_scheduler(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "study", help="run a Monte Carlo or grid robustness study from a spec file",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("spec", type=Path, metavar="SPEC.yaml", help="the study (docs/studies.md)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="directory for rollouts.csv, summary.json and the figures (created)")
    parser.add_argument("--scheduler", type=scheduler_arg, default=None, metavar="ADDRESS|local[:N]",
                        help="run on Dask: local[:N] starts a LocalCluster of N worker processes "
                             "(default: one per core), an address joins a running scheduler; "
                             "default: in this process")
    parser.add_argument("--chunk-size", type=positive_int, default=DEFAULT_CHUNK_ROLLOUTS, metavar="N",
                        help=f"rollouts per task (default {DEFAULT_CHUNK_ROLLOUTS}); "
                             "the results do not depend on it")
    parser.add_argument("--json", action="store_true", help="print summary.json, no progress line")
    parser.set_defaults(run=run)


# --- the study as an object -------------------------------------------------------------


def plan(spec: StudySpec, gains: np.ndarray | None = None, families=None, family=None,
         margins: bool = True) -> tuple:
    """The spec's scenario table and its RolloutPlan (gains outermost: id = g × S + s).

    By default the gains are the spec's; the PSO passes its particles instead.
    """
    table = spec.scenario_table()
    factors = np.ones((len(table), len(FACTOR_FIELDS)))
    factors[:, :len(FACTOR_AXES)] = table.factors * table.scale[:, None]
    if spec.scale_geometry:
        for name in GEOMETRY_FIELDS:
            factors[:, FACTOR_FIELDS.index(name)] = table.scale
    if gains is None:
        gains = np.stack([g.gains.as_vector() for g in spec.gains])
        families = tuple((g.impedance, g.gains.phi, g.gains.adaptation_bound) for g in spec.gains)
        family = np.arange(len(spec.gains))
    rollout_plan = RolloutPlan(
        gains=gains, family=family, families=families, scenarios=len(table),
        plant_rows=spec.plant_rows(), factors=factors, command_delay=table.command_delay,
        rate_hz=table.rate_hz, duration_s=table.duration_s, gait=table.gait, gaits=spec.gaits,
        base_settings=ClosedLoopSettings(substeps=spec.substeps, x0=spec.x0,
                                         scale_geometry=spec.scale_geometry),
        margins=margins)
    return table, rollout_plan


@dataclass(frozen=True)
class StudyResult:
    spec: StudySpec
    table: ScenarioTable
    results: RolloutResults
    backend: str
    workers: int
    threads: int
    chunk_rollouts: int
    tasks: int
    wall_s: float
    compute_s: float

    @property
    def rollouts(self) -> int:
        return len(self.results.cost)

    def scenario(self, rollout: int) -> dict:
        """The scenario of one rollout id, as in rollouts.csv."""
        s = rollout % len(self.table)
        out = {"rollout": int(rollout), "gains": self.spec.gains[rollout // len(self.table)].label,
               "draw": int(self.table.draw[s])}
        out.update({a: float(self.table.factors[s, i]) for i, a in enumerate(FACTOR_AXES)})
        out.update(scale=float(self.table.scale[s]), command_delay=int(self.table.command_delay[s]),
                   rate_hz=float(self.table.rate_hz[s]), duration_s=float(self.table.duration_s[s]),
                   gait=self.spec.axes["gait"].values[self.table.gait[s]])
        return out


class Progress:
    """One line on a terminal, redrawn as chunks come back."""

    def __init__(self, stream, total: int, width: int = 30) -> None:
        self.stream, self.total, self.width = stream, total, width
        self.done = self.diverged = 0
        self.start = time.perf_counter()

    def __call__(self, result: ChunkResult) -> None:
        self.done += result.rollouts
        self.diverged += sum(int(np.count_nonzero(b.diverged)) for b in result.batches)
        elapsed = time.perf_counter() - self.start
        filled = round(self.width * self.done / self.total)
        left = elapsed * (self.total - self.done) / self.done
        self.stream.write(f"\rstudy [{'#' * filled}{'-' * (self.width - filled)}] "
                          f"{self.done}/{self.total} rollouts, {self.diverged} diverged  "
                          f"{elapsed:6.1f} s, {left:6.1f} s left ")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_study(spec: StudySpec, backend, chunk_rollouts: int = DEFAULT_CHUNK_ROLLOUTS,
              on_result=None) -> StudyResult:
    """Every rollout of the spec on ``backend`` (InProcess or DaskBackend)."""
    table, rollout_plan = plan(spec)
    tasks_before, wall_before, compute_before = (backend.stats.tasks, backend.stats.wall_s,
                                                 backend.stats.compute_s)
    gathered = rollout_plan.run(backend, chunk_rollouts, on_result)
    return StudyResult(spec, table, gathered, backend.name, backend.workers, backend.threads,
                       chunk_rollouts, backend.stats.tasks - tasks_before,
                       backend.stats.wall_s - wall_before, backend.stats.compute_s - compute_before)


# --- outputs ------------------------------------------------------------------------------


def _number(value) -> str:
    return repr(float(value))


def write_rollouts_csv(result: StudyResult, path: Path) -> None:
    r, t, spec = result.results, result.table, result.spec
    n_scen = len(t)
    gait_names = spec.axes["gait"].values
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for i in range(result.rollouts):
            s, g = i % n_scen, i // n_scen
            diverged = not math.isnan(r.diverged_at[i])
            row = [i, spec.gains[g].label, int(t.draw[s]), *map(_number, t.factors[s]), _number(t.scale[s]),
                   int(t.command_delay[s]), _number(t.rate_hz[s]), _number(t.duration_s[s]),
                   gait_names[t.gait[s]]]
            if diverged:
                row += [""] * len(TABLE_COLUMNS)
            else:
                row += [*map(_number, r.rmse[i]), *map(_number, r.rmsu[i]), _number(r.cost_e[i]),
                        _number(r.cost_u[i]), _number(r.cost[i])]
            row += ["true" if diverged else "false", _number(r.diverged_at[i]) if diverged else "",
                    _number(r.max_g[i]) if math.isfinite(r.max_g[i]) else ""]
            writer.writerow(row)


def _cost_summary(result: StudyResult, ids: np.ndarray) -> dict:
    """Counts, fraction stable, worst Cost and its scenario, percentiles over ``ids``."""
    r = result.results
    stable = ids[~r.diverged[ids]]
    out = {"rollouts": int(ids.size), "stable": int(stable.size), "diverged": int(ids.size - stable.size),
           "fraction_stable": stable.size / ids.size if ids.size else None}
    if stable.size:
        costs = r.cost[stable]
        worst = int(stable[np.argmax(costs)])  # first maximum: deterministic ties
        out.update(no_stable_rollouts=False,
                   worst={**result.scenario(worst), "Cost": float(r.cost[worst]),
                          "max_G": float(r.max_g[worst])},
                   cost_percentiles={str(p): float(v) for p, v in
                                     zip(PERCENTILES, np.percentile(costs, PERCENTILES), strict=True)})
    else:
        out.update(no_stable_rollouts=True, worst=None, cost_percentiles=None)
    finite_g = r.max_g[ids][np.isfinite(r.max_g[ids])]
    out["max_G_range"] = [float(finite_g.min()), float(finite_g.max())] if finite_g.size else None
    if ids.size > stable.size:
        first = ids[r.diverged[ids]]
        earliest = int(first[np.argmin(r.diverged_at[first])])
        out["earliest_divergence"] = {**result.scenario(earliest),
                                      "diverged_at": float(r.diverged_at[earliest])}
    else:
        out["earliest_divergence"] = None
    return out


def summarise(result: StudyResult, files: dict | None = None, command: str | None = None) -> dict:
    spec, t = result.spec, result.table
    n_scen = len(t)
    groups = []
    trial = [a for a in TRIAL_AXES if spec.axes[a].varies]
    trial_columns = {"command_delay": t.command_delay, "rate_hz": t.rate_hz, "duration_s": t.duration_s,
                     "gait": t.gait}
    keys = np.stack([trial_columns[a] for a in trial], axis=1) if trial else np.zeros((n_scen, 0))
    cells = np.unique(keys, axis=0) if trial else np.zeros((1, 0))
    for g, entry in enumerate(spec.gains):
        for cell in cells:
            match = np.all(keys == cell, axis=1) if trial else np.ones(n_scen, dtype=bool)
            ids = g * n_scen + np.flatnonzero(match)
            values = {a: (spec.axes["gait"].values[int(v)] if a == "gait" else
                          int(v) if a == "command_delay" else float(v))
                      for a, v in zip(trial, cell, strict=True)}
            groups.append({"gains": entry.label, **values, **_cost_summary(result, ids)})
    per_gains = [{"gains": e.label, **_cost_summary(result, g * n_scen + np.arange(n_scen))}
                 for g, e in enumerate(spec.gains)]
    summary = {
        **_cost_summary(result, np.arange(result.rollouts)),
        "by_gains": per_gains,
        "groups": groups,
        "group_axes": ["gains", *trial],
        "study": spec.to_dict(),
        "run": {"backend": result.backend, "workers": result.workers, "threads": result.threads,
                "chunk_rollouts": result.chunk_rollouts, "tasks": result.tasks,
                "wall_s": result.wall_s, "compute_s": result.compute_s,
                "rollouts_per_s": result.rollouts / result.wall_s if result.wall_s > 0 else None},
    }
    if files is not None:
        summary["files"] = files
    if command is not None:
        summary["reproduce"] = command
    return summary


def _atomic_write(path: Path, write) -> None:
    """Write through a temporary file in the same directory, then rename over ``path``."""
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    tmp = Path(tmp)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_outputs(result: StudyResult, out: Path, command: str | None = None) -> dict:
    from .study_figures import plot_cost_histogram, plot_stability_map

    files = {name.split(".")[0]: str(out / name) for name in OUTPUT_FILES}
    _atomic_write(out / "rollouts.csv", lambda p: write_rollouts_csv(result, p))
    map_note = plot_stability_map(result, out / "stability_map.png")
    if map_note is not None:
        files["stability_map"] = None
    plot_cost_histogram(result, out / "cost_histogram.png")
    summary = summarise(result, files, command)
    summary["stability_map_note"] = map_note
    _atomic_write(out / "summary.json",
                  lambda p: p.write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n"))
    return summary


# --- the command ------------------------------------------------------------------------


def check_out_dir(parser: argparse.ArgumentParser, out: Path) -> None:
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out}: exists and is not a directory")
    problem = unwritable_directory(out)
    if problem is not None:
        parser.error(f"--out {out}: {problem}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        parser.error(f"--out {out}: cannot create the directory ({exc.strerror})")
    for name in OUTPUT_FILES:
        if (out / name).is_dir():
            parser.error(f"--out {out}: {out / name} is a directory")


def open_backend_or_exit(parser: argparse.ArgumentParser, scheduler: str | None):
    """The backend of --scheduler; one that cannot be reached or started (or whose workers
    run other code) exits 2 before any work."""
    if scheduler is None:
        return InProcess()
    try:
        return DaskBackend.open(scheduler)
    except (OSError, TimeoutError) as exc:
        parser.error(f"--scheduler {scheduler}: cannot connect ({exc})")
    except Exception as exc:  # a LocalCluster that fails to start, a refused worker
        parser.error(f"--scheduler {scheduler}: {type(exc).__name__}: {exc}")


def reproduce_command(args: argparse.Namespace) -> str:
    parts = ["python", "-m", "tuner", "study", str(args.spec), "--out", str(args.out)]
    if args.scheduler is not None:
        parts += ["--scheduler", args.scheduler]
    if args.chunk_size != DEFAULT_CHUNK_ROLLOUTS:
        parts += ["--chunk-size", str(args.chunk_size)]
    return shlex.join(parts)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    try:
        spec = load_spec(args.spec)
    except StudySpecError as exc:
        parser.error(str(exc))
    for rate, duration in itertools.product(spec.axes["rate_hz"].values, spec.axes["duration_s"].values):
        problem = memory_problem(spec.settings(rate, duration), recorded=False)
        if problem is not None:
            parser.error(f"{args.spec}: axes: rate_hz {rate:g}, duration_s {duration:g}: {problem}")
    check_out_dir(parser, args.out)
    show = not args.json and sys.stderr.isatty()
    backend = open_backend_or_exit(parser, args.scheduler)
    try:
        with backend:
            progress = Progress(sys.stderr, spec.rollouts) if show else None
            result = run_study(spec, backend, args.chunk_size, progress)
    except KeyboardInterrupt:
        print(("\n" if show else "") + "study: interrupted, nothing written", file=sys.stderr)
        return 130
    except ClusterError as exc:
        print(("\n" if show else "") + f"study: {exc}; nothing written", file=sys.stderr)
        return 1
    try:
        summary = write_outputs(result, args.out, reproduce_command(args))
    except OSError as exc:
        print(f"study: cannot write the results ({exc})", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(format_summary(summary))
    return 0


def _percent(value) -> str:
    return "—" if value is None else f"{100 * value:5.1f} %"


def format_summary(summary: dict) -> str:
    run_info = summary["run"]
    lines = [f"study: {summary['rollouts']} rollouts, {summary['stable']} stable "
             f"({_percent(summary['fraction_stable']).strip()}), on {run_info['backend']} "
             f"in {run_info['wall_s']:.1f} s ({run_info['tasks']} tasks)"]
    axes = summary["group_axes"]
    for group in summary["groups"]:
        label = ", ".join(f"{a} {group[a]}" for a in axes)
        pct = group["cost_percentiles"]
        cost = f"Cost median {pct['50']:.4f}, worst {pct['100']:.4f}" if pct else "no stable rollout"
        lines.append(f"  {label}: stable {_percent(group['fraction_stable'])} of {group['rollouts']}; {cost}")
    worst = summary["worst"]
    if worst is not None:
        varying = [a for a in FACTOR_AXES + ("scale",) if worst[a] != 1.0]
        plant = ", ".join(f"{a} {worst[a]:.3f}" for a in varying) or "nominal plant"
        lines.append(f"  worst Cost {worst['Cost']:.4f}: rollout {worst['rollout']} ({worst['gains']}, "
                     f"delay {worst['command_delay']}, {plant})")
    files = [v for v in summary["files"].values() if v]
    lines.append("  wrote " + ", ".join(files))
    if summary.get("stability_map_note"):
        lines.append(f"  no stability map: {summary['stability_map_note']}")
    return "\n".join(lines)
