"""Cost of reading and writing the contract's messages: per message on the nodes' path, and
per message in a batch on the analysis' path.

    .venv/bin/python benchmarks/bench_contract.py

The nodes take every message as serialized bytes (stack_contract.samples); the
contract's own shape is read by template. Figures are the best of five repeats.
"""

from __future__ import annotations

import os
import timeit

import numpy as np

from stack_contract import samples

RATE = 1000.0
STATE, EFFORT, REFERENCE = np.arange(6) / 7.0, np.array([1.0, -2.0, 3.0]), np.arange(9.0) / 9.0


def best_us(call, number: int = 20000) -> float:
    return min(timeit.repeat(call, number=number, repeat=5)) / number * 1e6


def main() -> None:
    joint_state = samples.joint_state_cdr(5, RATE, STATE, EFFORT)
    grf = samples.grf_cdr(5, RATE, 10.0, 50.0)
    command = samples.command_cdr(EFFORT)
    reference = samples.reference_cdr(5, RATE, REFERENCE)
    state = samples.controller_state_cdr(0.005, np.arange(20.0), EFFORT, -EFFORT)
    print("the nodes' path, one message (µs):")
    for name, call in (
            ("/joint_states read and validated", lambda: samples.joint_state_from_cdr(joint_state, RATE)),
            ("/joint_states written", lambda: samples.joint_state_cdr(5, RATE, STATE, EFFORT)),
            ("/grf read and validated", lambda: samples.grf_from_cdr(grf, RATE)),
            ("command read and validated", lambda: samples.command_from_cdr(command)),
            ("command written", lambda: samples.command_cdr(EFFORT)),
            ("/reference read and validated", lambda: samples.reference_from_cdr(reference, RATE)),
            ("/controller/state t_s read, validated", lambda: samples.controller_state_time_from_cdr(state)),
    ):
        print(f"  {name:42s} {best_us(call):6.2f}")
    print("the analysis' path, a batch of 1000 in one buffer (µs per message):")
    for name, payload, read in (("/joint_states", joint_state, samples.joint_states_from_cdr_many),
                                ("/controller/state", state, samples.controller_states_from_cdr_many)):
        buffer = np.frombuffer(payload * 1000, dtype=np.uint8)
        offsets = np.arange(1000, dtype=np.int64) * len(payload)
        lengths = np.full(1000, len(payload), dtype=np.int64)
        read(buffer, offsets, lengths)  # compile or load the kernel
        print(f"  {name:42s} {best_us(lambda: read(buffer, offsets, lengths), 200) / 1000:6.3f}")  # noqa: B023
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
