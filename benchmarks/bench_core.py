"""Speed of the numerical core: controller step, plant step, 4 s closed loop.

    .venv/bin/python benchmarks/bench_core.py

Prints medians over many repetitions; compile (or cache-load) time of the numba
kernels is reported separately as the first-call cost.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np


def median_call_us(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - start)
    return statistics.median(samples) / 1e3


def cold_compile_s() -> float:
    """Wall time of a first trial in a fresh process with an empty numba cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        code = ("from prosthesis_core.closed_loop import simulate, ClosedLoopSettings;"
                "simulate(settings=ClosedLoopSettings(duration_s=0.01))")
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, env=env)
        return time.perf_counter() - start


def main() -> None:
    start = time.perf_counter()
    from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
    from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig
    from prosthesis_core.gait import csu_gait
    from prosthesis_core.params import LegParams, TreadmillParams
    from prosthesis_core.plant import PlantConfig, PlantSimulator

    gait = csu_gait()
    settings = ClosedLoopSettings()
    simulate(settings=ClosedLoopSettings(duration_s=0.01), gait=gait)
    first_call_s = time.perf_counter() - start

    controller = AdaptiveImpedanceController(ControllerConfig())
    plant = PlantSimulator(LegParams(), TreadmillParams(), PlantConfig(), gait.sample(0.0)[:6])
    reference = gait.sample(0.0)
    q, dq, grf = plant.state[:3].copy(), plant.state[3:].copy(), plant.grf.copy()
    controller.step(q, dq, grf, reference[:3], reference[3:6], reference[6:])
    controller_us = median_call_us(
        lambda: controller.step(q, dq, grf, reference[:3], reference[3:6], reference[6:]), 20000)
    controller.reset()
    effort = np.zeros(3)
    plant_us = median_call_us(lambda: plant.step(effort), 20000)

    walls = []
    for _ in range(7):
        t0 = time.perf_counter()
        simulate(settings=settings, gait=gait)
        walls.append(time.perf_counter() - t0)
    wall = statistics.median(walls)
    print(f"first trial in a fresh process, empty numba cache: {cold_compile_s():.1f} s (compiles once)")
    print(f"import + first call with the cache warm:           {first_call_s:.2f} s")
    print(f"controller step, median over 20000 calls:           {controller_us:.1f} us  (target <= 30 us)")
    print(f"plant step (1 ms, 4 RK4 sub-steps), median:        {plant_us:.1f} us")
    print(f"4 s closed loop at 1 kHz, median of 7 runs:        {wall * 1e3:.1f} ms "
          f"= {settings.duration_s / wall:.0f}x faster than real time  (target >= 20x)")


if __name__ == "__main__":
    main()
