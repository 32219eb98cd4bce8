"""ROS stack speed figures (printed, never asserted): see docs/ros_stack.md.

    .venv/bin/python benchmarks/bench_ros.py [--domain-id N] [--duration S] [--realtime-s S]
                                             [--skip-realtime] [--rt-priority N]
                                             [--cpu-latency US] [--json]

1. ``pingpong``: a bare rclpy ping-pong between two processes (EventsExecutor,
   reliable, Float64MultiArray of 3) under launch.sh's middleware settings: the
   middleware's own round-trip limit here (``pingpong_async``: rmw's default publication).
2. ``lockstep``: ros2_ws/launch.sh --topology distributed, every node its own process, with the recorder;
   steps per second, real-time factor, and the ratio to the ping-pong rate; each of
   launch.sh's speed settings undone in turn (``lockstep_async``,
   ``lockstep_clock_every_1``, ``lockstep_not_niced``); also with ``--rt-priority``
   (``lockstep_fifo``: plant and controller SCHED_FIFO). With ``--cpu-latency``
   (default 0; ``-1`` skips): the ping-pong and the lockstep run again with
   /dev/cpu_dma_latency held (``*_cpu_latency``), the ratio against that ping-pong.
3. ``composed``: the same, all nodes in one process (launch.sh --topology single-process);
   ``lockstep_loop``: the sim and the controller in one process (--topology composed, the
   default); and ``lockstep_single_executor``: separate processes on SingleThreadedExecutor.
4. ``realtime``: launch.sh --mode realtime --topology distributed for 60 s at 1 kHz with ``--rt-priority``,
   ``realtime_cpu_latency`` with ``--cpu-latency`` as well, and
   ``realtime_normal_priority`` with neither: missed periods, late commands,
   state→command latency p50/p99/max; each right after the machine's own floor at the
   same priority (``*_timer_floor``: benchmarks/timer_floor.py, a bare 1 kHz loop).
   The composed real-time loop against this floor is benchmarks/bench_rtloop.py.

Targets: lockstep ≥ 2× real time and ≥ half the ping-pong rate;
realtime ≤ 0.1 % missed periods and p99 latency ≤ 0.5 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.timer_floor import describe, measure_in_subprocess  # noqa: E402
from stack_common import cpu_latency  # noqa: E402

PY = sys.executable
LAUNCH = ROOT / "ros2_ws" / "launch.sh"
# The middleware settings launch.sh exports: the ping-pong runs under the same ones.
MIDDLEWARE_ENV = {"RMW_FASTRTPS_PUBLICATION_MODE": "SYNCHRONOUS",
                  "FASTRTPS_DEFAULT_PROFILES_FILE": str(ROOT / "ros2_ws" / "config" / "fastdds.xml")}
ASYNCHRONOUS = {"RMW_FASTRTPS_PUBLICATION_MODE": "ASYNCHRONOUS"}  # rmw_fastrtps's own default


def _pong(domain_id: int) -> None:
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future
    from std_msgs.msg import Float64MultiArray

    from stack_common.contract import COMMAND_QOS
    from stack_common.node_main import _StopSignals, make_executor, spin_until_done

    rclpy.init(domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    stop = _StopSignals()
    node = rclpy.create_node("bench_pong")
    pub = node.create_publisher(Float64MultiArray, "/bench/pong", COMMAND_QOS)
    node.create_subscription(Float64MultiArray, "/bench/ping", pub.publish, COMMAND_QOS)
    executor = make_executor()
    executor.add_node(node)
    spin_until_done(executor, Future(), stop)
    node.destroy_node()
    rclpy.try_shutdown()


def pingpong(domain_id: int, n: int = 5000, env: dict | None = None) -> dict:
    """Round trips per second between this process and a pong process (both under
    launch.sh's middleware settings, updated by ``env``)."""
    saved = dict(os.environ)
    os.environ.update({**MIDDLEWARE_ENV, **(env or {})})
    try:
        return _pingpong(domain_id, n)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _pingpong(domain_id: int, n: int) -> dict:
    import rclpy
    from rclpy.task import Future
    from std_msgs.msg import Float64MultiArray

    from stack_common.contract import COMMAND_QOS
    from stack_common.node_main import make_executor

    child = subprocess.Popen([PY, __file__, "_pong", "--domain-id", str(domain_id)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain_id)
        node = rclpy.create_node("bench_ping", context=context)
        pub = node.create_publisher(Float64MultiArray, "/bench/ping", COMMAND_QOS)
        done = Future()
        state = {"count": 0, "t0": 0.0}
        msg = Float64MultiArray(data=[1.0, 2.0, 3.0])

        def on_pong(_msg) -> None:
            state["count"] += 1
            if state["count"] == 100:
                state["t0"] = time.perf_counter()
            if state["count"] >= n + 100:
                done.set_result(time.perf_counter() - state["t0"])
            else:
                pub.publish(msg)

        node.create_subscription(Float64MultiArray, "/bench/pong", on_pong, COMMAND_QOS)
        deadline = time.monotonic() + 30
        while (pub.get_subscription_count() < 1 or node.count_publishers("/bench/pong") < 1) \
                and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # both sides matched
        executor = make_executor(context)
        executor.add_node(node)
        pub.publish(msg)
        executor.spin_until_future_complete(done, timeout_sec=120)
        elapsed = done.result() if done.done() else float("nan")
        node.destroy_node()
        context.try_shutdown()
        return {"round_trips": n, "seconds": elapsed, "rate_hz": n / elapsed}
    finally:
        child.terminate()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def launch(domain_id: int, duration: float, *extra: str, env: dict | None = None,
           topology: str = "distributed", may_end_early: bool = False) -> dict:
    """One launch.sh run and its bag's figures. A run that fails raises, unless
    ``may_end_early`` (a realtime run can lose the leg: a figure, not a crash) and its bag
    was finalised: then ``ended`` holds launch.sh's reason and the figures are the run's
    up to it."""
    bag = Path(tempfile.mkdtemp(prefix="bench_ros_")) / "bag"
    cmd = ["bash", str(LAUNCH), "--duration", str(duration), "--domain-id", str(domain_id),
           "--bag", str(bag), "--topology", topology, *extra]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600 + 5 * duration,
                         env={**os.environ, **(env or {})})
    wall = time.perf_counter() - t0
    failed = f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}"
    if out.returncode != 0 and not may_end_early:
        raise RuntimeError(failed)
    read = subprocess.run([PY, "-m", "recorder.summary", str(bag), "--json"], cwd=ROOT,
                          capture_output=True, text=True)
    if read.returncode != 0:
        raise RuntimeError(failed if out.returncode else f"recorder.summary {bag}: {read.stderr}")
    summary = json.loads(read.stdout)
    sim = summary["sim"]
    return {"command": " ".join(cmd), "steps": int(sim["steps"]),
            "step_rate_hz": int(sim["steps"]) / float(sim["wall_time_s"]),
            "real_time_factor": float(sim["real_time_factor"]),
            "missed_periods": int(sim["missed_periods"]), "late_commands": int(sim["late_commands"]),
            "latency_p50_us": float(sim["state_to_command_latency_p50_us"]),
            "latency_p99_us": float(sim["state_to_command_latency_p99_us"]),
            "latency_max_us": float(sim["state_to_command_latency_max_us"]),
            "first_answer_ms": float(sim["first_answer_ms"]),
            "max_tick_lateness_us": float(sim["max_tick_lateness_us"]),
            "bag_messages": sum(summary["counts"].values()), "cost": summary["Cost"],
            "bag_joint_states": summary["counts"].get("/joint_states", 0),
            "bag_missing_samples": summary["missing_samples"],
            "launch_wall_s": wall, "plant": sim,
            "ended": None if out.returncode == 0 else _why_it_ended(out.stdout + out.stderr, out.returncode)}


def _why_it_ended(output: str, returncode: int) -> str:
    """launch.sh's one line on why the run ended early (its 'the run ended' line, else its last error)."""
    lines = [x for x in output.splitlines() if x.startswith("launch.sh: the run ended: ")]
    if lines:
        return lines[-1].removeprefix("launch.sh: the run ended: ")
    errors = [x for x in output.splitlines() if x.startswith("launch.sh: error: ")]
    return errors[-1].removeprefix("launch.sh: ") if errors else f"exit {returncode}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", nargs="?", default="all", choices=("all", "_pong"))
    parser.add_argument("--domain-id", type=int, default=int(os.environ.get("BENCH_ROS_DOMAIN_ID", 57)))
    parser.add_argument("--duration", type=float, default=4.0, help="lockstep trial length (s)")
    parser.add_argument("--realtime-s", type=float, default=60.0)
    parser.add_argument("--skip-realtime", action="store_true")
    parser.add_argument("--rt-priority", type=int, default=50,
                        help="SCHED_FIFO priority of the realtime and lockstep_fifo runs")
    parser.add_argument("--cpu-latency", type=int, default=0,
                        help="the /dev/cpu_dma_latency value of the *_cpu_latency runs (-1: none)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not -1 <= args.cpu_latency <= cpu_latency.MAX_US:
        parser.error(f"--cpu-latency must be in 0..{cpu_latency.MAX_US}, or -1 for no such runs; "
                     f"got {args.cpu_latency}")
    latency = None if args.cpu_latency < 0 else args.cpu_latency
    if latency is not None:
        try:  # the tuned runs would silently run untuned (launch.sh only warns): check first
            with cpu_latency.held(latency):
                pass
        except cpu_latency.CpuLatencyRefused as exc:
            print(f"bench_ros: no *_cpu_latency runs: {exc}", file=sys.stderr)
            latency = None
    if args.mode == "_pong":
        _pong(args.domain_id)
        return 0
    results = {"load_average": os.getloadavg()}
    results["pingpong"] = pingpong(args.domain_id)
    results["pingpong_async"] = pingpong(args.domain_id, env=ASYNCHRONOUS)
    results["lockstep"] = launch(args.domain_id, args.duration)
    # What each of launch.sh's speed settings buys, one at a time undone:
    results["lockstep_async"] = launch(args.domain_id, args.duration, env=ASYNCHRONOUS)
    results["lockstep_clock_every_1"] = launch(args.domain_id, args.duration, "--clock-every", "1")
    results["lockstep_not_niced"] = launch(args.domain_id, args.duration, "--background-nice", "0")
    results["lockstep_fifo"] = launch(args.domain_id, args.duration, "--rt-priority", str(args.rt_priority))
    results["lockstep_single_executor"] = launch(args.domain_id, args.duration,
                                                 env={"PROSTHESIS_EXECUTOR": "single"})
    results["composed"] = launch(args.domain_id, args.duration, topology="single-process")
    results["lockstep_loop"] = launch(args.domain_id, args.duration, topology="composed")
    variants = ("lockstep", "lockstep_async", "lockstep_clock_every_1", "lockstep_not_niced",
                "lockstep_fifo", "lockstep_single_executor", "composed", "lockstep_loop")
    for key in variants:
        results[key]["ratio_to_pingpong"] = results[key]["step_rate_hz"] / results["pingpong"]["rate_hz"]
    if latency is not None:
        # The ping-pong under the same tuning: the ratio compares like with like.
        with cpu_latency.held(latency):
            results["pingpong_cpu_latency"] = pingpong(args.domain_id)
        for key, extra in (("lockstep_cpu_latency", ()), ("lockstep_fifo_cpu_latency",
                                                           ("--rt-priority", str(args.rt_priority)))):
            results[key] = launch(args.domain_id, args.duration, "--cpu-latency", str(latency), *extra)
            results[key]["ratio_to_pingpong"] = (results[key]["step_rate_hz"]
                                                 / results["pingpong_cpu_latency"]["rate_hz"])
            results[key]["ratio_to_pingpong_untuned"] = (results[key]["step_rate_hz"]
                                                         / results["pingpong"]["rate_hz"])
    if not args.skip_realtime:
        runs = [("realtime", args.rt_priority, None), ("realtime_normal_priority", 0, None)]
        if latency is not None:
            runs.insert(1, ("realtime_cpu_latency", args.rt_priority, latency))
        for key, priority, held in runs:
            # The machine's own floor at the same settings, just before: what a bare loop misses.
            results[key + "_timer_floor"] = measure_in_subprocess(args.realtime_s, priority, held)
            extra = ("--cpu-latency", "off") if held is None else ("--cpu-latency", str(held))
            rt = launch(args.domain_id, args.realtime_s, "--mode", "realtime", "--rt-priority", str(priority),
                        *extra)
            rt["missed_fraction"] = rt["missed_periods"] / max(rt["steps"], 1)
            results[key] = rt
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    pp, ls, co = results["pingpong"], results["lockstep"], results["composed"]
    print(f"load average {results['load_average']}")
    print(f"ping-pong, 2 processes: {pp['rate_hz']:.0f} round trips/s "
          f"(asynchronous publication: {results['pingpong_async']['rate_hz']:.0f})")
    if latency is not None:
        print(f"ping-pong, 2 processes, CPU latency {latency} us: "
              f"{results['pingpong_cpu_latency']['rate_hz']:.0f} round trips/s")
    tuned = [] if latency is None else [
        (f"lockstep, separate processes + recorder, CPU latency {latency} us (x its ping-pong)",
         results["lockstep_cpu_latency"]),
        (f"lockstep, separate processes + recorder, SCHED_FIFO, CPU latency {latency} us (x its ping-pong)",
         results["lockstep_fifo_cpu_latency"])]
    for name, r in (("lockstep, separate processes + recorder", ls),
                    ("  same, asynchronous publication", results["lockstep_async"]),
                    ("  same, /clock every sample", results["lockstep_clock_every_1"]),
                    ("  same, recorder not niced", results["lockstep_not_niced"]),
                    ("lockstep, separate processes + recorder, SCHED_FIFO", results["lockstep_fifo"]),
                    ("lockstep, all nodes in one process", co),
                    ("lockstep, sim and controller in one process (the loop)", results["lockstep_loop"]),
                    ("lockstep, separate processes, SingleThreadedExecutor",
                     results["lockstep_single_executor"]), *tuned):
        print(f"{name}: {r['step_rate_hz']:.0f} steps/s, real-time factor {r['real_time_factor']:.2f} "
              f"(target >= 2), {r['ratio_to_pingpong']:.2f} x ping-pong (target >= 0.5), "
              f"round trip p50 {r['latency_p50_us']:.0f} us; bag {r['bag_joint_states']} states, "
              f"{r['bag_missing_samples']} samples incomplete")
    fifo = f"SCHED_FIFO {args.rt_priority} priority"
    for key, label in (("realtime", fifo), ("realtime_cpu_latency", f"{fifo}, CPU latency {latency} us"),
                       ("realtime_normal_priority", "normal priority")):
        if key not in results:
            continue
        rt = results[key]
        print("  " + describe(results[key + "_timer_floor"]))
        print(f"realtime ({label}) {rt['steps']} steps: missed periods {rt['missed_periods']} "
              f"({100 * rt['missed_fraction']:.3f} %, target <= 0.1 %), late commands {rt['late_commands']}, "
              f"state->command latency p50 {rt['latency_p50_us']:.0f} us, p99 {rt['latency_p99_us']:.0f} us "
              f"(target <= 500), max {rt['latency_max_us']:.0f} us; worst tick "
              f"{rt['max_tick_lateness_us'] / 1e3:.1f} ms late; sample 0 answered after "
              f"{rt['first_answer_ms']:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
