"""A /diagnostics report's cost on the thread that builds it (in the composed loop process:
the executor's, beside the loop, holding the GIL all the while).

    .venv/bin/python benchmarks/bench_diagnostics.py [--values 80] [--json]

Per report, ``timeit``, the median of 7 repeats, µs:

* the percentiles of one latency histogram holding a minute of 1 kHz samples
  (``LatencyStats.percentiles_us``; the bridge's report reads two, the controller's one);
* the message as the nodes publish it: CDR bytes (``diagnostic_cdr``) and a raw publish;
* for comparison, the same values as an rclpy ``DiagnosticArray`` of ``KeyValue``\\ s,
  built and published (rclpy converts it to C and the middleware serializes it).

``--values``: the report's KeyValue pairs (the composed bridge's has about 80). The publisher
has no subscriber (its own ROS domain). Timings depend on the machine's load: run it under
``quiet`` with ``benchmarks/timer_floor.py`` in the same minute.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import timeit
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from stack_common.diagnostics import OK, LatencyStats, diagnostic_cdr  # noqa: E402


def median_us(fn, number: int) -> float:
    return float(np.median(timeit.repeat(fn, number=number, repeat=7)) / number * 1e6)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--values", type=int, default=80, help="KeyValue pairs in the report (default 80)")
    parser.add_argument("--domain-id", type=int, default=97,
                        help="ROS_DOMAIN_ID of the publisher (default 97)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    if not 1 <= args.values <= 10_000:
        parser.error(f"--values must be in 1..10000, got {args.values}")
    if not 0 <= args.domain_id <= 232:
        parser.error(f"--domain-id must be in 0..232, got {args.domain_id}")
    os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    rng = np.random.default_rng(0)
    stats = LatencyStats()
    for seconds in rng.gamma(4.0, 40e-6, 60_000):  # a minute at 1 kHz, ~160 µs typical
        stats.add(float(seconds))
    values = {f"report_key_{i:03d}": f"{x:.6f}" for i, x in enumerate(rng.random(args.values))}

    def rclpy_message() -> DiagnosticArray:
        status = DiagnosticStatus(level=bytes([OK]), name="hardware_bridge", message="running",
                                  hardware_id="")
        status.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
        return DiagnosticArray(status=[status])

    def cdr_bytes() -> bytes:
        return diagnostic_cdr(0, "hardware_bridge", OK, "running", values)

    rclpy.init(args=[])
    try:
        node = rclpy.create_node("bench_diagnostics")
        pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        figures = {
            "values": args.values,
            "percentiles_us": median_us(stats.percentiles_us, 500),
            "cdr_write_us": median_us(cdr_bytes, 200),
            "cdr_write_and_publish_us": median_us(lambda: pub.publish(cdr_bytes()), 200),
            "rclpy_message_build_us": median_us(rclpy_message, 200),
            "rclpy_message_build_and_publish_us": median_us(lambda: pub.publish(rclpy_message()), 200),
        }
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    if args.json:
        print(json.dumps(figures))
        return 0
    print(f"a /diagnostics report of {args.values} values, µs (median of 7 repeats):")
    print(f"  one latency histogram's percentiles      {figures['percentiles_us']:8.1f}")
    print(f"  CDR bytes written                        {figures['cdr_write_us']:8.1f}")
    print(f"  CDR bytes written and published raw      {figures['cdr_write_and_publish_us']:8.1f}")
    print(f"  rclpy message built                      {figures['rclpy_message_build_us']:8.1f}")
    print(f"  rclpy message built and published        {figures['rclpy_message_build_and_publish_us']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
