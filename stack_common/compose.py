"""The whole stack in one process: sim, controller, reference and recorder nodes on
one executor (``launch.sh --topology single-process``; also what the in-process tests run).

Same nodes, same parameters and topics as the multi-process launch; only the
process boundary is gone. ``python -m stack_common.compose --bag DIR [...]``.
``build_stack(..., loop=True)``: the sim and the controller composed as in
``control_loop`` (one thread steps both), the reference node and recorder beside them.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

import rclpy
from rclpy.parameter import Parameter

from prosthesis_core.gains_file import ControllerParameters, ParameterFileError, load_parameters

from .cli_args import positive_int, print_report
from .gc_policy import freeze_startup_heap
from .node_main import die_with_parent, join_ros, make_executor


def _overrides(values: dict) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def build_stack(context, *, mode: str = "lockstep", duration_s: float = 4.0, scale: float = 1.0,
                controller: ControllerParameters | None = None, gait_csv: str = "",
                gait_period_s: float = 0.0, bag: str | None = None, sim_extra: dict | None = None,
                controller_extra: dict | None = None, namespace: str = "", custom_data: str = "",
                loop: bool = False) -> dict:
    """Create the nodes in ``context`` (in ``namespace``, "" = the root); returns {name: node}.
    The recorder only with ``bag``; ``custom_data`` is its parameter (the trial's settings for
    metadata.yaml, ``key=value;key=value``).

    ``loop``: the sim and the controller composed (``control_loop.process.ComposedLoop``,
    which the sim node keeps; its thread starts once the readers are matched)."""
    from controller_node.node import GAIN_PARAMETERS, ControllerNode
    from recorder.node import RecorderNode
    from reference_node.node import ReferenceNode
    from sim_node.node import SimNode

    controller = controller or ControllerParameters()
    rate = controller.node["rate_hz"]
    readers = (2 if bag else 1) - (1 if loop else 0)  # composed, the plant reads no topic
    gains = {k: v for k, v in controller.to_ros_parameters().items() if k in GAIN_PARAMETERS}
    watchdog = {"state_timeout_s": 2.0, "reference_timeout_s": 2.0, "input_depth": 16} \
        if mode == "lockstep" else {}
    nodes = {}
    where = {"context": context, "namespace": namespace}
    if bag:
        nodes["recorder"] = RecorderNode(**where, parameter_overrides=_overrides({"bag": str(bag),
                                                                               "custom_data": custom_data}))
    nodes["reference_node"] = ReferenceNode(**where, parameter_overrides=_overrides(
        {"rate_hz": rate, "gait_csv": gait_csv, "gait_period_s": float(gait_period_s),
         "duration_s": float(duration_s), "use_sim_time": True, "wait_for_subscribers": readers}))
    nodes["controller_node"] = ControllerNode(composed=loop, **where, parameter_overrides=_overrides(
        {**gains, **watchdog, "use_sim_time": True, "wait_for_subscribers": readers,
         **(controller_extra or {})}))
    nodes["sim_node"] = SimNode(composed=loop, **where, parameter_overrides=_overrides(
        {"mode": mode, "duration_s": float(duration_s), "scale": float(scale), "rate_hz": rate,
         "gait_csv": gait_csv, "gait_period_s": float(gait_period_s), "wait_for_subscribers": readers,
         **(sim_extra or {})}))
    if loop:
        from control_loop.process import ComposedLoop, parse_options

        ComposedLoop(nodes["sim_node"], nodes["controller_node"], parse_options([]))
    return nodes


def spin_stack(executor, nodes: dict, *, timeout_s: float = 600.0, stop=lambda: False) -> int:
    """Spin until the sim finishes (or ``stop()``), drain the recorder, close the bag."""
    sim = nodes["sim_node"]
    deadline = time.monotonic() + timeout_s
    while not sim.done.done() and not stop() and time.monotonic() < deadline:
        executor.spin_until_future_complete(sim.done, timeout_sec=0.1)
    for name, node in nodes.items():  # as launch.sh: the others stop, then the recorder drains
        if name != "recorder":
            if hasattr(node, "report_final"):  # its last /diagnostics, into the bag
                node.report_final()
            executor.remove_node(node)
    recorder = nodes.get("recorder")
    if recorder is not None:
        drain_start = time.monotonic()
        while time.monotonic() - recorder.last_message_time < recorder.drain_quiet_s \
                and time.monotonic() - drain_start < recorder.drain_max_s:
            executor.spin_once(timeout_sec=0.02)
        recorder.close()
    return sim.exit_code if sim.done.done() else 1


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stack_common.compose", description=__doc__)
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--params", type=Path)
    parser.add_argument("--gait", default="")
    parser.add_argument("--gait-period", type=float, default=0.0, help="0: the gait file decides")
    parser.add_argument("--bag", required=True)
    parser.add_argument("--clock-every", type=positive_int, default=1, help="/clock every n-th sample")
    parser.add_argument("--namespace", default="", help="the ROS namespace of every node (e.g. /leg1)")
    parser.add_argument("--custom-data", default="", help="the bag's custom_data, key=value;key=value")
    args = parser.parse_args(argv)
    try:
        controller = load_parameters(args.params) if args.params else ControllerParameters()
    except ParameterFileError as exc:
        parser.error(str(exc))
    join_ros()
    signals: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda s, _f: signals.append(s))
    die_with_parent()
    nodes = {}
    try:
        context = rclpy.get_default_context()
        nodes = build_stack(context, mode=args.mode, duration_s=args.duration, scale=args.scale,
                            controller=controller,
                            gait_csv=str(Path(args.gait).resolve()) if args.gait else "",
                            gait_period_s=args.gait_period,
                            bag=args.bag, sim_extra={"clock_every": args.clock_every},
                            namespace=args.namespace, custom_data=args.custom_data)
        executor = make_executor(context)
        for node in nodes.values():
            executor.add_node(node)
        freeze_startup_heap()
        code = spin_stack(executor, nodes, stop=lambda: bool(signals))
        print_report("SIM_SUMMARY", nodes["sim_node"].summary())
        return code
    finally:
        for node in nodes.values():
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
