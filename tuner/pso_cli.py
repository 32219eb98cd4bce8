"""``tuner pso``: tune the 14 gains with the paper's PSO on the batched closed loop.

Writes FILE.yaml (``ros__parameters``, read by ``controller_node --params-file``
and ``tuner evaluate --gains``) and beside it FILE_history.csv (one row per
generation) and FILE_convergence.png (best cost per generation, like the
paper's Fig. 4). Every option is checked before the first rollout.

``--workers N`` is the number of numba threads the batched rollouts run on
(``numba.set_num_threads``); at most the NUMBA_NUM_THREADS the process started
with (by default the number of cores).

``--scheduler local[:N]|ADDRESS`` sends each generation's rollouts to a Dask cluster
(``tuner.study_backend``); the rollouts come back as the same bits, so a seed gives
the same gains. ``--scenarios SPEC.yaml`` tunes over a study spec's scenarios
(``tuner.study_objective``: the worst Cost or ``--quantile Q``, a diverged rollout
costing +inf); the spec then says the plants, delays, rates, gaits and durations, and
the flags that say them here are refused beside it.
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import sys
import time
from pathlib import Path

import numba
import numpy as np

from prosthesis_core.closed_loop import ClosedLoopSettings
from prosthesis_core.controller import ControllerGains
from prosthesis_core.gains_file import NODE_PARAMETER_DEFAULTS, ControllerParameters, dump_parameters
from stack_common.cli_args import (
    finite_or_none,
    json_text,
    non_negative_int,
    positive_float,
    unwritable_file,
    whole_number,
)
from stack_common.progress import progress_line

from .cli_common import (
    add_trial_arguments,
    given_options,
    positive_int,
    refuse_naming_the_flag,
    resolve_gait,
    trial_settings,
)
from .objective import AGGREGATES, ROBUST_SCALES, RolloutObjective
from .pso import KD_BOUNDS, LAMBDA_BOUNDS, MU_BOUNDS, Generation, PSOOptions, optimise, paper_bounds
from .study import open_backend_or_exit, scheduler_arg
from .study_backend import DEFAULT_CHUNK_ROLLOUTS, ClusterError
from .study_objective import ScenarioObjective
from .study_spec import StudySpecError, load_spec

OUTPUT_SUFFIXES = (".yaml", ".yml")


def bounds_pair(text: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not LOW,HIGH")
    low, high = (positive_float(p.strip()) for p in parts)
    if not low < high:
        raise argparse.ArgumentTypeError(f"{text!r} is empty or inverted (LOW must be < HIGH)")
    return low, high


def scale_list(text: str) -> tuple[float, ...]:
    """'0.7,1.0,1.3': distinct plant scales, each > 0 (and within the plant's range, checked
    with the trial)."""
    values = tuple(positive_float(p.strip()) for p in text.split(","))
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"{text!r} repeats a scale (each would be run, and weighed, twice)")
    return values


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "pso", help="tune the gains with particle swarm optimisation",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.yaml",
                        help="tuned gains (ros__parameters); history CSV and PNG go beside it")
    parser.add_argument("--json", action="store_true", help="print one JSON object, no progress bar")
    swarm = parser.add_argument_group("swarm (defaults: the paper's)")
    swarm.add_argument("--population", type=whole_number, default=72, metavar="N",
                       help="particles, >= 2 (default 72)")
    swarm.add_argument("--iterations", type=whole_number, default=20, metavar="N",
                       help="evaluated generations including the initial one, >= 1 (default 20)")
    swarm.add_argument("--seed", type=non_negative_int, default=0, metavar="N",
                       help="seed of the numpy Generator, >= 0 (default 0)")
    swarm.add_argument("--phi1", type=positive_float, default=2.05, help="cognitive rate (default 2.05)")
    swarm.add_argument("--phi2", type=positive_float, default=2.05, help="social rate (default 2.05)")
    swarm.add_argument("--inertia-damping", type=positive_float, default=0.9, metavar="D",
                       help="inertia w <- D w after each generation, w0 = chi (default 0.9)")
    swarm.add_argument("--velocity-fraction", type=positive_float, default=0.1, metavar="F",
                       help="velocity limit as a fraction of each bound's range (default 0.1)")
    swarm.add_argument("--mu-bounds", type=bounds_pair, default=MU_BOUNDS, metavar="LOW,HIGH",
                       help=f"bounds of mu1..8 (default {MU_BOUNDS[0]:g},{MU_BOUNDS[1]:g})")
    swarm.add_argument("--kd-bounds", type=bounds_pair, default=KD_BOUNDS, metavar="LOW,HIGH",
                       help=f"bounds of Kd1..3 (default {KD_BOUNDS[0]:g},{KD_BOUNDS[1]:g})")
    swarm.add_argument("--lambda-bounds", type=bounds_pair, default=LAMBDA_BOUNDS, metavar="LOW,HIGH",
                       help=f"bounds of lambda1..3 (default {LAMBDA_BOUNDS[0]:g},{LAMBDA_BOUNDS[1]:g})")
    swarm.add_argument("--boundary-layer", type=positive_float, default=0.5, metavar="PHI",
                       help="boundary-layer width phi1..3, not tuned (default 0.5)")
    objective = parser.add_argument_group("objective")
    objective.add_argument("--robust", action="store_true",
                           help="tune over the plant scales of --robust-scales, not only the nominal plant")
    objective.add_argument("--robust-scales", type=scale_list, default=ROBUST_SCALES, metavar="K,K,...",
                           help="plant scales of --robust (default 0.7,1.0,1.3)")
    objective.add_argument("--aggregate", choices=AGGREGATES, default="worst",
                           help="combine the scales' costs by their worst (default) or mean")
    objective.add_argument("--scale-geometry", action="store_true",
                           help="the scaled plants also scale the link lengths l2, l3")
    objective.add_argument("--scenarios", type=Path, default=None, metavar="SPEC.yaml",
                           help="tune over a study spec's scenarios (docs/studies.md) instead of "
                                "--robust-scales, --command-delay and the trial flags")
    objective.add_argument("--quantile", type=quantile_arg, default=None, metavar="Q",
                           help="with --scenarios: the objective is the Q-quantile of the scenarios' "
                                "Costs, 0 < Q <= 1 (default: the worst)")
    parser.add_argument("--workers", type=whole_number, default=None, metavar="N",
                        help=f"numba threads for the rollouts, 1..{numba.config.NUMBA_NUM_THREADS} "
                             "(default: all)")
    parser.add_argument("--scheduler", type=scheduler_arg, default=None, metavar="ADDRESS|local[:N]",
                        help="run the rollouts on Dask: local[:N] starts a LocalCluster of N worker "
                             "processes, an address joins a running scheduler (default: this process)")
    parser.add_argument("--chunk-size", type=positive_int, default=DEFAULT_CHUNK_ROLLOUTS, metavar="N",
                        help=f"with --scheduler or --scenarios: rollouts per task (default "
                             f"{DEFAULT_CHUNK_ROLLOUTS}); the result does not depend on it")
    add_trial_arguments(parser, several_delays=True)
    parser.set_defaults(run=run)


# What a study spec says for --scenarios: these flags would say it twice.
SCENARIO_EXCLUSIVE = {"robust": "--robust", "robust_scales": "--robust-scales",
                      "command_delay": "--command-delay", "rate": "--rate", "duration": "--duration",
                      "gait": "--gait", "gait_period": "--gait-period", "substeps": "--substeps",
                      "x0": "--x0", "scale_geometry": "--scale-geometry"}


def quantile_arg(text: str) -> float:
    value = positive_float(text)
    if value > 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be a quantile in (0, 1]")
    return value


def sidecar_paths(out: Path) -> tuple[Path, Path]:
    stem = out.with_suffix("")
    return stem.with_name(stem.name + "_history.csv"), stem.with_name(stem.name + "_convergence.png")


def check_output(parser: argparse.ArgumentParser, out: Path) -> None:
    if out.suffix not in OUTPUT_SUFFIXES:
        parser.error(f"--out {out}: expected a .yaml or .yml file name")
    parent = out.parent
    if not parent.is_dir():
        parser.error(f"--out {out}: directory {parent} does not exist")
    for path in (out, *sidecar_paths(out)):
        problem = unwritable_file(path)
        if problem is not None:
            parser.error(f"--out {out}: {problem}")


def build_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> PSOOptions:
    lower, upper = paper_bounds(args.mu_bounds, args.kd_bounds, args.lambda_bounds)
    try:
        return PSOOptions(population=args.population, iterations=args.iterations, phi1=args.phi1,
                          phi2=args.phi2, inertia_damping=args.inertia_damping,
                          velocity_fraction=args.velocity_fraction, lower=tuple(lower),
                          upper=tuple(upper))
    except (TypeError, ValueError) as exc:
        refuse_naming_the_flag(parser, exc, {
            "population": ("--population", args.population), "iterations": ("--iterations", args.iterations),
            "phi1": ("--phi1", args.phi1), "phi2": ("--phi2", args.phi2),
            "inertia_damping": ("--inertia-damping", args.inertia_damping),
            "velocity_fraction": ("--velocity-fraction", args.velocity_fraction)})


def set_workers(parser: argparse.ArgumentParser, workers: int | None) -> int:
    limit = numba.config.NUMBA_NUM_THREADS
    if workers is None:
        workers = limit
    if not 1 <= workers <= limit:
        parser.error(f"--workers {workers}: must be between 1 and {limit} "
                     f"(numba started with {limit} threads; set NUMBA_NUM_THREADS for more)")
    numba.set_num_threads(workers)
    return workers


def generation_progress(stream, total: int):
    """A progress line redrawn after every generation (best cost so far), or None when
    ``stream`` is not a terminal."""
    line = progress_line(stream, total, "pso", unit="generations", scale=1, digits=0)
    if line is None:
        return None

    def show(generation: Generation) -> None:
        line.update(generation.index, force=True,
                    detail=f"best {generation.best_cost:.4f}  rollouts {generation.evaluations}")
        if generation.index == total:
            line.close()
    return show


def write_history(path: Path, history: list[Generation], rollouts_per_particle: int) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["iteration", "best_cost", "mean_cost", "inertia", "rollouts"])
        for g in history:
            writer.writerow([g.index, repr(g.best_cost), repr(g.mean_cost), repr(g.inertia),
                             g.evaluations * rollouts_per_particle])


def write_plot(path: Path, history: list[Generation], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    ax.plot([g.index for g in history], [g.best_cost for g in history], marker="o", lw=1.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration")
    ax.set_ylabel("best cost (Eq. 34)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, alpha=0.4)
    fig.savefig(path, dpi=120)


def reproduce_command(args: argparse.Namespace) -> str:
    """The command line that reruns this tuning (options that differ from the defaults)."""
    parts = ["python", "-m", "tuner", "pso", "--population", str(args.population),
             "--iterations", str(args.iterations), "--seed", str(args.seed)]
    if args.scenarios is None:
        parts += ["--rate", f"{args.rate:g}", "--duration", f"{args.duration:g}"]
    if args.robust:
        parts += ["--robust", "--robust-scales", ",".join(f"{s:g}" for s in args.robust_scales),
                  "--aggregate", args.aggregate]
    for flag, value, default in (("--mu-bounds", args.mu_bounds, MU_BOUNDS),
                                 ("--kd-bounds", args.kd_bounds, KD_BOUNDS),
                                 ("--lambda-bounds", args.lambda_bounds, LAMBDA_BOUNDS)):
        if tuple(value) != tuple(default):
            parts += [flag, f"{value[0]:g},{value[1]:g}"]
    for flag, value, default in (("--phi1", args.phi1, 2.05), ("--phi2", args.phi2, 2.05),
                                 ("--inertia-damping", args.inertia_damping, 0.9),
                                 ("--velocity-fraction", args.velocity_fraction, 0.1),
                                 ("--boundary-layer", args.boundary_layer, 0.5),
                                 ("--substeps", args.substeps, 4)):
        if value != default:
            parts += [flag, f"{value:g}"]
    if args.command_delay != (0,):
        parts += ["--command-delay", ",".join(str(d) for d in args.command_delay)]
    if args.x0 != "desired":
        parts += ["--x0", args.x0]
    if args.scale_geometry:
        parts.append("--scale-geometry")
    if args.gait is not None:
        parts += ["--gait", str(args.gait)]
    if args.gait_period is not None:
        parts += ["--gait-period", f"{args.gait_period!r}"]
    if args.scenarios is not None:
        parts += ["--scenarios", str(args.scenarios)]
        if args.quantile is not None:
            parts += ["--quantile", f"{args.quantile:g}"]
    return shlex.join(parts + ["--out", str(args.out)])


def check_scenario_flags(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """--scenarios, --quantile, --scheduler and --workers against the rest; the spec or None."""
    given = given_options(parser, getattr(args, "subcommand_argv", []),
                          (*SCENARIO_EXCLUSIVE, "aggregate", "workers"))
    if args.scheduler is not None and "workers" in given:
        parser.error("--workers sets this process's numba threads; with --scheduler the rollouts run "
                     "on the cluster's workers (one numba thread per worker thread)")
    if args.scenarios is None:
        if args.quantile is not None:
            parser.error("--quantile needs --scenarios (the robust scales take --aggregate worst|mean)")
        return None
    for dest, flag in SCENARIO_EXCLUSIVE.items():
        if dest in given:
            parser.error(f"{flag} and --scenarios are exclusive: {args.scenarios} says the plants, "
                         "delays, rates, gaits and durations")
    if "aggregate" in given and args.aggregate != "worst":
        parser.error(f"--aggregate {args.aggregate} and --scenarios: the objective over scenarios is "
                     "their worst Cost (default) or --quantile Q")
    try:
        return load_spec(args.scenarios)
    except StudySpecError as exc:
        parser.error(f"--scenarios: {exc}")


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    options = build_options(parser, args)
    check_output(parser, args.out)
    spec = check_scenario_flags(parser, args)
    phi = (args.boundary_layer,) * 3
    scales = tuple(args.robust_scales) if args.robust else (1.0,)
    settings = trial_settings(parser, args, recorded=False, scale_geometry=args.scale_geometry,
                              command_delay=args.command_delay[0])
    if spec is None:
        for delay in args.command_delay:  # each delay and each scale a trial by the core's rules
            trial_settings(parser, args, recorded=False, command_delay=delay)
        for scale in scales:
            try:
                ClosedLoopSettings(scale=scale)
            except ValueError as exc:
                parser.error(f"--robust-scales {scale:g}: {exc}")
    gait = resolve_gait(parser, args, settings) if spec is None else None
    try:
        # The search box inside the gains' physical ranges (and phi valid), before any work.
        ControllerGains.from_vector(np.array(options.lower), phi=phi)
        ControllerGains.from_vector(np.array(options.upper), phi=phi)
        if spec is None:
            RolloutObjective(settings, gait, scales, args.aggregate, phi, command_delays=args.command_delay)
    except ValueError as exc:
        parser.error(str(exc))
    workers = set_workers(parser, args.workers) if args.scheduler is None else None
    backend = open_backend_or_exit(parser, args.scheduler)
    with backend:
        def objective_for() -> RolloutObjective | ScenarioObjective:
            if spec is not None:
                return ScenarioObjective(spec, "quantile" if args.quantile else "worst", args.quantile,
                                         phi, backend=backend, chunk_rollouts=args.chunk_size)
            return RolloutObjective(settings, gait, scales, args.aggregate, phi,
                                    command_delays=args.command_delay,
                                    backend=None if args.scheduler is None else backend,
                                    chunk_rollouts=args.chunk_size)

        objective = objective_for()
        rng = np.random.default_rng(args.seed)
        callback = None if args.json else generation_progress(sys.stderr, options.iterations)
        show_bar = callback is not None
        start = time.perf_counter()
        try:
            result = optimise(objective, options, rng, callback)
            wall_s = time.perf_counter() - start
            check = objective_for()
            best_costs, best_diverged = (a[0] for a in check.per_case(result.best_position))
        except KeyboardInterrupt:
            print(("\n" if show_bar else "") + "pso: interrupted, nothing written", file=sys.stderr)
            return 130
        except ClusterError as exc:
            print(("\n" if show_bar else "") + f"pso: {exc}; nothing written", file=sys.stderr)
            return 1

    gains = ControllerGains.from_vector(result.best_position, phi=phi)
    history_path, plot_path = sidecar_paths(args.out)
    command = reproduce_command(args)
    if spec is not None:
        aggregate = f"{args.quantile:g}-quantile" if args.quantile else "worst"
        mode = f"robust ({aggregate} of the {spec.scenarios} scenarios of {args.scenarios})"
        trial = f"scenarios {args.scenarios}"
        per_case = None
        best_scenarios = {"scenarios": spec.scenarios, "stable": int(np.count_nonzero(~best_diverged)),
                          "worst_cost": finite_or_none(float(np.max(best_costs))),
                          "diverged_somewhere": bool(best_diverged.any())}
    else:
        mode = f"robust ({args.aggregate} of scales {','.join(f'{s:g}' for s in scales)})" \
            if args.robust else "nominal plant"
        delays = ",".join(str(d) for d in args.command_delay)
        trial = (f"{settings.rate_hz:g} Hz, {settings.duration_s:g} s, gait: {gait.source}"
                 + (f", commands applied {delays} period(s) late" if args.command_delay != (0,) else ""))
        # A diverged case has no Cost: the search weighed it by its penalty (tuner.objective).
        per_case = [{"scale": s, "command_delay": delay, "cost": None if d else float(c), "diverged": bool(d),
                     "penalty": float(c) if d else None}
                    for (s, delay), c, d in zip(check.cases, best_costs, best_diverged, strict=True)]
        best_scenarios = None
    comment = (f"Tuned by the paper's PSO (tuner pso), {mode}, seed {args.seed}\n"
               f"{options.population} particles x {options.iterations} generations, {trial}\n"
               + (f"no result: the best particle diverged (search penalty {result.best_cost:.6f}, no Cost): "
                  "these gains are no tuning" if spec is None and best_diverged.any() else
                  f"best cost {result.best_cost:.6f} (first generation {result.initial_best_cost:.6f})")
               + f", {objective.rollouts} rollouts\nreproduce: {command}")
    rate = settings.rate_hz if spec is None else float(spec.axes["rate_hz"].values[0])
    node = {**NODE_PARAMETER_DEFAULTS, "rate_hz": rate}  # the rate it was tuned for
    try:
        dump_parameters(ControllerParameters(gains=gains, node=node), args.out, comment=comment)
        write_history(history_path, result.history, objective.rollouts // result.evaluations)
        write_plot(plot_path, result.history,
                   f"PSO, {mode}: {result.initial_best_cost:.3f} -> {result.best_cost:.3f}")
    except OSError as exc:
        print(f"pso: cannot write the results ({exc})", file=sys.stderr)
        return 1

    summary = {
        "initial_best_cost": finite_or_none(float(result.initial_best_cost)),
        "best_cost": None if spec is None and best_diverged.any()
        else finite_or_none(float(result.best_cost)),
        # null where no particle was stable on every scenario (+inf, see tuner.study_objective),
        # or where the best diverged somewhere: its objective is a penalty, not a Cost
        "best_cost_infinite": not math.isfinite(result.best_cost),
        "best_diverged": spec is None and bool(best_diverged.any()),
        "best_objective": finite_or_none(float(result.best_cost)),
        "history": [finite_or_none(float(g.best_cost)) for g in result.history],
        "gains": gains.to_dict(),
        "rollouts": objective.rollouts,
        "wall_s": wall_s,
        "diverged_rollouts": objective.diverged_rollouts,
        "best_per_scale": per_case,
        "best_scenarios": best_scenarios,
        "seed": args.seed,
        "robust": args.robust,
        "scales": list(scales) if spec is None else None,
        "aggregate": args.aggregate if spec is None else ("quantile" if args.quantile else "worst"),
        "quantile": args.quantile,
        "scenarios": str(args.scenarios) if spec is not None else None,
        "command_delays": list(args.command_delay) if spec is None else None,
        "workers": workers,
        "backend": backend.name,
        "pso": options.to_dict(),
        **({k: v for k, v in settings.to_dict().items() if k != "scale"} if spec is None else {}),
        "out": str(args.out), "history_csv": str(history_path), "plot_png": str(plot_path),
        "gait": gait.provenance.to_dict() if gait is not None else None,
    }
    if args.json:
        print(json_text(summary))
    else:
        print(format_summary(summary, gait.provenance.describe() if gait is not None else None))
    return 0


def format_summary(summary: dict, gait: str | None) -> str:
    first, best = summary["initial_best_cost"], summary["best_cost"]
    gains = summary["gains"]
    kind = "scenarios" if summary["scenarios"] else "robust" if summary["robust"] else "nominal"
    if summary["best_diverged"] and summary["best_objective"] is not None:
        progress = (f"no result: the best particle diverged (search penalty {summary['best_objective']:.4f}, "
                    "tuner.objective): these gains are no tuning")
    elif best is None:
        progress = "inf: no particle was stable on every scenario"
    elif first is None:
        progress = f"inf (first generation) -> {best:.4f}"
    else:
        progress = f"{first:.4f} (first generation) -> {best:.4f}, {100 * (first - best) / first:.1f}% lower"
    where = f"{summary['workers']} thread(s)" if summary["workers"] else summary["backend"]
    lines = [f"PSO {kind}: " + (progress if progress.startswith("no result") else f"cost {progress}"),
             f"  {summary['rollouts']} rollouts ({summary['diverged_rollouts']} diverged) "
             f"in {summary['wall_s']:.1f} s on {where}",
             "  Kd     " + " ".join(f"{v:9.3f}" for v in gains["Kd"]),
             "  lambda " + " ".join(f"{v:9.3f}" for v in gains["lambda"]),
             "  mu     " + " ".join(f"{v:9.5f}" for v in gains["mu"])]
    if gait is not None:
        lines.append(f"  gait: {gait}")
    scenarios = summary["best_scenarios"]
    if scenarios is not None:
        worst = "inf" if scenarios["worst_cost"] is None else f"{scenarios['worst_cost']:.4f}"
        lines.append(f"  best gains stable on {scenarios['stable']} of {scenarios['scenarios']} "
                     f"scenarios, worst Cost {worst}")
    for row in summary["best_per_scale"] or ():
        delay = f", commands {row['command_delay']} period(s) late" if row["command_delay"] else ""
        result = f"DIVERGED, no Cost (search penalty {row['penalty']:.4f})" if row["diverged"] \
            else f"cost {row['cost']:.4f} stable"
        lines.append(f"  scale {row['scale']:g}{delay}: {result}")
    lines.append(f"  wrote {summary['out']}, {summary['history_csv']}, {summary['plot_png']}")
    return "\n".join(lines)
