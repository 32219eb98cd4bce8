"""Speed of the PSO tuner: rollouts per second one at a time vs batched,
and the wall time of the paper's full run (72 particles x 20 generations).

    .venv/bin/python benchmarks/bench_pso.py [--skip-robust]

All rollouts are the paper's trial: 4 s at 1 kHz, 4 RK4 sub-steps, CSU gait, the
gain vectors of the seed-0 initial swarm. Three ways to run one particle at a time
are measured beside the batch, so the ratio is explicit about its baseline:

- python-stepped: the stateful core objects (AdaptiveImpedanceController.step and
  PlantSimulator.step, the compiled kernels the ROS nodes call) driven sample by
  sample from a Python loop, as a tuner built on the nodes' API would run;
- simulate: the compiled closed loop for one particle per call, recording the
  trajectories (what ``tuner evaluate`` runs);
- batch of one: simulate_batch with one row and no recording;
- batched: the whole swarm in one simulate_batch call (what ``tuner pso`` runs),
  on all numba threads and, for the parallel speed-up, on one.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np


def rate(fn, rollouts: int, repeats: int = 3) -> float:
    """Best-of-``repeats`` rollouts per second (least disturbed by a shared machine)."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return rollouts / best


def python_stepped_cost(gains, settings, gait) -> float:
    from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig
    from prosthesis_core.cost import TableII, accumulate_sample, new_accumulator
    from prosthesis_core.params import LegParams, TreadmillParams
    from prosthesis_core.plant import PlantConfig, PlantSimulator

    controller = AdaptiveImpedanceController(ControllerConfig(gains=gains, rate_hz=settings.rate_hz))
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(settings.rate_hz, settings.substeps),
                           settings.initial_state(gait))
    reference = gait.grid(settings.n_samples, settings.rate_hz)
    acc = new_accumulator()
    for r in reference:
        x = plant.state
        u = controller.step(x[:3], x[3:], plant.grf, r[:3], r[3:6], r[6:9])
        accumulate_sample(acc, x, r, u)
        plant.step(u)
    return TableII.from_accumulator(acc).cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-robust", action="store_true", help="skip the 3-scale robust full run")
    args = parser.parse_args()

    from prosthesis_core.closed_loop import ClosedLoopSettings, simulate, simulate_batch
    from prosthesis_core.controller import ControllerGains
    from prosthesis_core.gait import load_gait
    from tuner.objective import ROBUST_SCALES, RolloutObjective
    from tuner.pso import PSOOptions, initialise, optimise

    gait = load_gait()
    settings = ClosedLoopSettings()
    options = PSOOptions()
    swarm = initialise(options, np.random.default_rng(0)).position
    threads = numba.config.NUMBA_NUM_THREADS
    objective = RolloutObjective(settings, gait)
    objective(swarm[:2])  # load the compiled kernels
    simulate(ControllerGains.from_vector(swarm[0]), settings, gait)

    n_py = 3
    py_costs = []
    py_rate = rate(lambda: py_costs.extend(python_stepped_cost(ControllerGains.from_vector(v), settings, gait)
                                           for v in swarm[:n_py]), n_py)
    compiled = objective.per_case(swarm[:n_py])[0][:, 0]
    py_agree = float(np.max(np.abs(np.array(py_costs[:n_py]) - compiled) / compiled))

    n_single = 24
    sim_rate = rate(lambda: [simulate(ControllerGains.from_vector(v), settings, gait)
                             for v in swarm[:n_single]], n_single)
    one_rate = rate(lambda: [simulate_batch(v[None], [1.0], settings, gait) for v in swarm[:n_single]],
                    n_single)
    batch_rate = rate(lambda: objective(swarm), len(swarm))
    numba.set_num_threads(1)
    batch_rate_1 = rate(lambda: objective(swarm), len(swarm))
    numba.set_num_threads(threads)

    print(f"rollouts of 4 s at 1 kHz, {threads} numba threads, best of 3 unless noted")
    print(f"  python-stepped, one at a time ({n_py} rollouts):      {py_rate:8.2f} /s"
          f"   (cost agrees with the compiled loop to {py_agree:.1e} rel.)")
    print(f"  simulate, one at a time ({n_single} rollouts):            {sim_rate:8.2f} /s")
    print(f"  batch of one, one at a time ({n_single} rollouts):        {one_rate:8.2f} /s")
    print(f"  batched, 72 per call, 1 thread:                      {batch_rate_1:8.2f} /s")
    print(f"  batched, 72 per call, {threads} threads:                     {batch_rate:8.2f} /s")
    print(f"  batched / python-stepped: {batch_rate / py_rate:6.1f}x   (target >= 10x)")
    print(f"  batched / simulate:       {batch_rate / sim_rate:6.1f}x")
    print(f"  batched / batch of one:   {batch_rate / one_rate:6.1f}x")
    print(f"  parallel speed-up, {threads} threads vs 1: {batch_rate / batch_rate_1:.2f}x")

    runs = [("nominal", (1.0,))] + ([] if args.skip_robust else [("robust", ROBUST_SCALES)])
    for name, scales in runs:
        full = RolloutObjective(settings, gait, scales)
        start = time.perf_counter()
        result = optimise(full, options, np.random.default_rng(0))
        wall = time.perf_counter() - start
        target = "   (target <= 60 s)" if name == "nominal" else ""
        print(f"full paper run, {name}: 72 x 20 = {full.rollouts} rollouts in {wall:5.1f} s "
              f"= {full.rollouts / wall:5.1f} /s, cost {result.initial_best_cost:.4f} -> "
              f"{result.best_cost:.4f}{target}")


if __name__ == "__main__":
    main()
