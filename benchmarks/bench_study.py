"""Speed of robustness studies on Dask (docs/studies.md): in-process vs a 2-worker
LocalCluster, the per-task overhead, the projection to bigger clusters, and the result.

    .venv/bin/python benchmarks/bench_study.py [--spec data/studies/population.yaml]
        [--chunk-size 64] [--small-chunk 4]

1. The spec (default: 20 004 rollouts of 4 s at 1 kHz, a ±30 % independent
   per-parameter population x 3 gains x delays 0, 1) in this process (numba on every
   core) and on ``local:2`` (two single-threaded worker processes): wall time,
   rollouts/s, their ratio, and that the two give the same bits.
2. Per-task overhead: (a) from the study, (workers x wall - sum of chunk compute
   times) / tasks, which also holds the idle tail at the end; (b) 2 000 empty tasks
   through the same scheduler, its serial cost per task; (c) the study's first 1 280
   rollouts again in chunks of ``--small-chunk`` rollouts, to check the model on a
   chunk size where the overhead shows.
3. The projection model (printed with its inputs): a chunk of c rollouts costs
   c·t + o on a worker (t: one rollout on one core, o: per-task overhead); the scheduler
   hands out one task per s seconds, serially, so it keeps at most (c·t + o)/s workers
   busy. Efficiency on W workers, for a study of N rollouts:
       E = c·t/(c·t + o) · min(1, (c·t + o)/(W·s)) · (N/c) / (W·ceil(N/(c·W)))
   (the last factor: the final round of chunks leaves workers idle). Speed-up = W·E
   over one worker; the chunk size for E >= 0.9 is the smallest c that gives it.
4. The result: fraction stable per gains set and delay (from summary.json's groups).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numba
import numpy as np

REPO = Path(__file__).resolve().parent.parent


def efficiency(chunk: int, workers: int, rollouts: int, t_rollout: float, overhead: float,
               scheduler: float) -> float:
    task = chunk * t_rollout + overhead
    compute = chunk * t_rollout / task
    feed = min(1.0, task / (workers * scheduler))
    tasks = rollouts / chunk
    tail = tasks / (workers * math.ceil(tasks / workers))
    return compute * feed * tail


def smallest_chunk(workers: int, rollouts: int, t_rollout: float, overhead: float, scheduler: float,
                   target: float = 0.9) -> int | None:
    for chunk in range(1, rollouts + 1):
        if efficiency(chunk, workers, rollouts, t_rollout, overhead, scheduler) >= target:
            return chunk
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", type=Path, default=REPO / "data" / "studies" / "population.yaml")
    parser.add_argument("--chunk-size", type=int, default=None, help="default: the study's default")
    parser.add_argument("--small-chunk", type=int, default=4)
    args = parser.parse_args()

    from distributed import as_completed

    from tuner.study import run_study, summarise
    from tuner.study_backend import DEFAULT_CHUNK_ROLLOUTS, DaskBackend, InProcess
    from tuner.study_spec import load_spec, spec_from_mapping

    chunk = args.chunk_size or DEFAULT_CHUNK_ROLLOUTS
    spec = load_spec(args.spec)
    n = spec.rollouts
    cores = numba.config.NUMBA_NUM_THREADS
    print(f"study {args.spec.name}: {n} rollouts ({spec.draws} draws x {spec.cells} cells x "
          f"{len(spec.gains)} gains), chunks of {chunk} rollouts, {cores} cores")

    # Warm this process's kernels outside the timing (the workers' warm-up is timed below).
    run_study(spec_from_mapping({"axes": {"duration_s": 0.01}}, args.spec), InProcess())
    here = run_study(spec, InProcess(), chunk)
    rate_here = n / here.wall_s
    print(f"  in-process ({here.threads} numba threads): {here.wall_s:7.1f} s  {rate_here:6.1f} rollouts/s  "
          f"({here.tasks} chunks)")

    start = time.perf_counter()
    with DaskBackend.open("local:2") as cluster:
        opened = time.perf_counter() - start
        there = run_study(spec, cluster, chunk)
        rate_there = n / there.wall_s
        identical = all(np.array_equal(getattr(here.results, f), getattr(there.results, f), equal_nan=True)
                        for f in ("rmse", "rmsu", "cost", "diverged_at", "max_g"))
        workers = there.workers
        t_rollout = there.compute_s / n  # one rollout on one core (a worker has one thread)
        study_overhead = (workers * there.wall_s - there.compute_s) / there.tasks
        print(f"  local:{workers} ({there.threads} single-threaded workers): {there.wall_s:7.1f} s  "
              f"{rate_there:6.1f} rollouts/s  ({there.tasks} tasks; cluster start + kernel warm-up "
              f"{opened:.1f} s, not in the wall time)")
        print(f"  ratio local:{workers} / in-process: {rate_there / rate_here:.3f}   (goal >= 0.9)   "
              f"results identical: {identical}")
        print(f"  one rollout on one worker core: {1e3 * t_rollout:.2f} ms; chunk of {chunk}: "
              f"{chunk * t_rollout:.3f} s")
        share = 100 * study_overhead / (chunk * t_rollout)
        print(f"  non-compute time per task in the study (the idle tail included): "
              f"{1e3 * study_overhead:.2f} ms = {share:.1f} % of a chunk")

        client = cluster.client
        empty = 2000
        start = time.perf_counter()
        futures = client.map(abs, range(-empty, 0), pure=False)
        for _ in as_completed(futures):
            pass
        scheduler = (time.perf_counter() - start) / empty
        del futures
        print(f"  {empty} empty tasks: {1e3 * scheduler:.3f} ms a task (the scheduler's serial cost)")

        sub = {"draws": 1280 // (spec.cells * len(spec.gains)) or 1}
        small_spec = spec_from_mapping({**_document(args.spec), **sub}, args.spec)
        m = small_spec.rollouts
        few = run_study(small_spec, cluster, args.small_chunk)
        # Many small tasks: the idle tail is one small chunk, so this is the per-task cost.
        overhead = (workers * few.wall_s - few.compute_s) / few.tasks
        print(f"  per-task overhead o, from {m} rollouts in {few.tasks} chunks of {args.small_chunk}: "
              f"{1e3 * overhead:.2f} ms")
        for label, runs, size, rollouts in (("small chunks", few, args.small_chunk, m),
                                            ("the study", there, chunk, n)):
            measured = (rollouts / runs.wall_s) / (workers / t_rollout)
            model = efficiency(size, workers, rollouts, t_rollout, overhead, scheduler)
            print(f"  model check, {label} (chunk {size}, {runs.tasks} tasks on local:{workers}): "
                  f"efficiency {measured:.3f} measured, {model:.3f} by the model")

    print(f"projection (model above; t = {1e3 * t_rollout:.2f} ms, o = {1e3 * overhead:.2f} ms, "
          f"s = {1e3 * scheduler:.3f} ms, study of {n} and of 1 000 000 rollouts):")
    for w in (16, 64, 256):
        e = efficiency(chunk, w, n, t_rollout, overhead, scheduler)
        e_big = efficiency(chunk, w, 1_000_000, t_rollout, overhead, scheduler)
        need = smallest_chunk(w, 1_000_000, t_rollout, overhead, scheduler)
        need_n = smallest_chunk(w, n, t_rollout, overhead, scheduler)
        feed_limit = (chunk * t_rollout + overhead) / scheduler
        print(f"  {w:4d} workers, chunk {chunk}: {n} rollouts: speed-up {w * e:6.1f} (E {e:.3f}), "
              f"{w * e_big * 1 / t_rollout:8.0f} rollouts/s on 1e6 (E {e_big:.3f}); "
              f"E >= 0.9 from chunk {need} (1e6) / {need_n} ({n}); the scheduler feeds "
              f"{feed_limit:.0f} workers at chunk {chunk}")

    summary = summarise(here)
    print("result: fraction stable (of the population, per gains and command delay)")
    for group in summary["groups"]:
        p, k = group["fraction_stable"], group["rollouts"]
        se = math.sqrt(p * (1 - p) / k)
        pct = group["cost_percentiles"]
        cost = f"median Cost {pct['50']:.3f}, worst {pct['100']:.3f}" if pct else "no stable rollout"
        print(f"  {group['gains']:15s} delay {group['command_delay']}: {100 * p:5.1f} % +- {100 * se:.1f}  "
              f"({group['stable']}/{k}; {cost})")


def _document(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text())


if __name__ == "__main__":
    main()
