"""launch.sh's line of progress while a trial runs, from the stack's /diagnostics.

``python -m stack_common.launch_progress [--period S] [--ros-args ...]`` rewrites one terminal line
every ``--period`` (1 s): the plant's sim time, its missed periods, the state→command
latency p99 and the safety state, e.g. ::

    launch.sh: t 12.0 s, missed 3, latency p99 412 us, safety ok

``launch.sh`` starts it when its standard output is a terminal; on anything else it prints
nothing (a log file gets the summary at the end, not a line a second). It only subscribes
to ``diagnostics`` (in its namespace), off the control path. (``stack_common.progress``
is the other line drawn in place: a bar for work of known size, such as reading a bag.)
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

from stack_contract.names import CONTROLLER_NODE, PLANT_NODES


def _number(values: dict, key: str) -> float | None:
    """A finite number from a diagnostics value, or None (missing, or "nan" before the first sample)."""
    try:
        number = float(values[key])
    except (KeyError, TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def safety_state(plant: dict, controller: dict) -> str:
    """The safety state in a few words: the bridge's safety layer where there is one, else
    the controller's zero-effort state ("ok" when neither holds the leg)."""
    latched = plant.get("latched_fault", "")
    if latched and latched != "none":
        return f"FAULT latched: {latched}"
    if plant.get("rig_stale") == "true":
        return "rig silent"
    output = plant.get("output")
    if output == "watchdog":
        return "watchdog: safe effort"
    if output == "no_command":
        return "holding, no command yet"
    if controller.get("zero_effort") == "true":
        return f"controller zero effort ({controller.get('message', '')})"
    if not plant:
        return "?"
    return "ok"


class TrialProgress:
    """The newest status of each node (from /diagnostics), as one line of text."""

    def __init__(self) -> None:
        self.statuses: dict[str, dict] = {}

    def update(self, name: str, message: str, values: dict) -> None:
        self.statuses[name] = {"message": message, **values}

    def line(self) -> str:
        plant = next((self.statuses[n] for n in PLANT_NODES if n in self.statuses), {})
        controller = self.statuses.get(CONTROLLER_NODE, {})
        if not plant:
            return "launch.sh: waiting for the plant's first report"
        t = _number(plant, "sim_time_s")
        missed = plant.get("missed_periods", "?")
        p99 = _number(plant, "state_to_command_latency_p99_us")
        parts = [f"t {t:.1f} s" if t is not None else "t -",
                 f"missed {missed}",
                 f"latency p99 {p99:.0f} us" if p99 is not None else "latency p99 -",
                 f"safety {safety_state(plant, controller)}"]
        state = plant.get("message", "")
        if state and state != "running" and not state.startswith(("FAULT", "WATCHDOG", "rig silent")):
            parts.append(state)
        return "launch.sh: " + ", ".join(parts)


def main(argv=None) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from .contract import DIAGNOSTICS, DIAGNOSTICS_QOS, with_own_clock
    from .node_main import die_with_parent, join_ros, make_executor

    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m stack_common.launch_progress", description=__doc__)
    parser.add_argument("--period", type=float, default=1.0, help="seconds between lines (default 1)")
    args = parser.parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    if not (args.period > 0):
        parser.error(f"--period must be > 0, got {args.period}")
    out = sys.stdout
    if not out.isatty():
        return 0  # nothing to rewrite: quiet
    stop: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda s, _f: stop.append(s))
    die_with_parent()
    join_ros(argv)
    progress = TrialProgress()
    node = Node("launch_progress", **with_own_clock({}))

    def on_diagnostics(msg) -> None:
        for status in msg.status:
            progress.update(status.name, status.message, {kv.key: kv.value for kv in status.values})

    def show() -> None:
        out.write("\r" + progress.line() + "\033[K")
        out.flush()

    node.create_subscription(DiagnosticArray, DIAGNOSTICS, on_diagnostics, DIAGNOSTICS_QOS)
    node.create_timer(args.period, show)
    executor = make_executor()
    executor.add_node(node)
    try:
        while not stop:
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        if progress.statuses:
            show()
        out.write("\n")
        out.flush()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
