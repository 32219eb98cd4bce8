"""The rig round trip's floor: the emulator answered at once by a process that does nothing else.

    .venv/bin/python benchmarks/rig_floor.py [--duration 20] [--rt-priority 50]
                                             [--cpu-latency 0|off] [--json]

The rig emulator as launch.sh starts it (1 kHz, the bundled gait, SCHED_FIFO at
``--rt-priority``), and in this process, at the same priority, the bridge's end of the link
alone (``rig_emulator.peer.LinkPeer``: ``RigLink``'s checks and tags, in ``select()`` as the
bridge's UDP thread waits) answering each state at once with a posture hold: no ROS, no
controller, no safety layer, no other thread. The round trip is the emulator's own figure,
the one bench_bridge checks against its 0.3 ms target (the state handed to the socket → the
kernel's arrival stamp of the command answering it): what two Python processes passing a
datagram each way every millisecond cost on this machine, before the stack adds any work.
The peer's own part (a state read and checked to its command handed to the socket) and the
emulator's (its tick to the state out, a command's arrival to its read) are printed beside it.

Like ``timer_floor.py`` it is a floor to read the stack's figures against, measured in the
same minute; bench_bridge runs it right after the timer floor (``--rig-floor``).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.timer_floor import floor_in_subprocess  # noqa: E402
from hardware_bridge.link import resolve_key  # noqa: E402
from rig_emulator.peer import LinkPeer, hold_posture  # noqa: E402
from rig_emulator.process import EmulatorProcess  # noqa: E402
from stack_common import cpu_latency  # noqa: E402
from stack_common.cli_args import CommandLine, int_in, off_or, positive_float  # noqa: E402
from stack_common.rt_thread import fifo_refusal  # noqa: E402


def _us(figure: dict | None) -> dict | None:
    """An emulator stats figure (ns) in µs."""
    if not figure:
        return None
    return {"p50": figure["p50"] / 1e3, "p99": figure["p99"] / 1e3, "max": figure["max"] / 1e3,
            "count": figure["count"]}


def measure(duration_s: float, rt_priority: int = 50) -> dict:
    """One run of ``duration_s`` (SCHED_FIFO ``rt_priority`` for both ends where this process
    may; where not, both at normal priority, and ``rt_priority`` in the result says 0)."""
    if rt_priority > 0 and (refusal := fifo_refusal(rt_priority)) is not None:
        print(f"rig_floor: {refusal}; normal priority", file=sys.stderr)
        rt_priority = 0
    with tempfile.TemporaryDirectory(prefix="rig_floor_") as tmp:
        stats_file = Path(tmp) / "stats.json"
        with EmulatorProcess("--rt-priority", str(rt_priority), "--stats", str(stats_file)) as rig:
            peer = LinkPeer(rig, resolve_key(None, os.environ, rig.host))
            try:
                peer.connect()
                states = peer.states(duration_s, answer=hold_posture)
                peer.end_session()
            finally:
                peer.close()
        stats = json.loads(stats_file.read_text())
    answer_us = np.array(peer.answer_ns) * 1e-3
    return {"duration_s": duration_s, "rt_priority": rt_priority, "states": len(states),
            "answered": len(answer_us), "round_trip_us": _us(stats.get("latency_ns")),
            "peer_answer_us": {"p50": float(np.percentile(answer_us, 50)),
                               "p99": float(np.percentile(answer_us, 99)),
                               "max": float(answer_us.max())} if len(answer_us) else None,
            "rig_own_send_us": _us(stats.get("own_send_ns")),
            "rig_own_read_us": _us(stats.get("own_read_ns")),
            "rig_stalls": stats["rig_stalls"], "rig_stall_periods": stats["rig_stall_periods"],
            "watchdog_trips": stats["watchdog_trips"], "end_stops": stats["end_stops"],
            "closes": stats["closes"]}


def describe(floor: dict) -> str:
    settings = (f"SCHED_FIFO {floor['rt_priority']}" if floor["rt_priority"] else "normal") + " priority"
    if floor.get("cpu_latency_us") is not None:
        settings += f", CPU latency {floor['cpu_latency_us']} us"
    rt, peer = floor["round_trip_us"], floor["peer_answer_us"]
    if rt is None or peer is None:
        return f"rig floor ({settings}): no command answered in {floor['duration_s']:g} s"
    send, read = floor["rig_own_send_us"], floor["rig_own_read_us"]
    return (f"rig floor (emulator + a bare link peer, {settings}), {floor['answered']} states answered: "
            f"round trip p50 {rt['p50']:.0f} us, p99 {rt['p99']:.0f} us, max {rt['max']:.0f} us; "
            f"the peer's own state->command p50 {peer['p50']:.0f} us, p99 {peer['p99']:.0f} us; "
            f"the rig's tick->state out p50 {send['p50']:.0f} us, "
            f"command arrival->read p50 {read['p50']:.0f} us; "
            f"rig stalls {floor['rig_stalls']} ({floor['rig_stall_periods']} periods), "
            f"watchdog trips {floor['watchdog_trips']}, end stops {floor['end_stops']}")


def measure_held(duration_s: float, rt_priority: int, cpu_latency_us: int | None) -> dict:
    """:func:`measure` with /dev/cpu_dma_latency held at ``cpu_latency_us`` (None: not held;
    refused: exit 1 saying why)."""
    floor = cpu_latency.held_or_exit(cpu_latency_us, lambda: measure(duration_s, rt_priority), "rig_floor")
    floor["cpu_latency_us"] = cpu_latency_us
    return floor


def measure_in_subprocess(duration_s: float, rt_priority: int = 50, cpu_latency_us: int | None = 0) -> dict:
    """The same in a fresh process, so the priority applies to the run alone."""
    return floor_in_subprocess(__file__, duration_s, rt_priority, cpu_latency_us, slack_s=90)


def main(argv=None) -> int:
    parser = CommandLine(prog="rig_floor.py", description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=positive_float, default=20.0, help="seconds (default 20)")
    parser.add_argument("--rt-priority", type=int_in(0, 99), default=50,
                        help="SCHED_FIFO priority of both ends, 0: normal (default 50, launch.sh's)")
    parser.add_argument("--cpu-latency", type=off_or(int_in(0, cpu_latency.MAX_US)), default=0,
                        help="hold /dev/cpu_dma_latency at this many us during the run "
                             "(default 0, launch.sh's; off: not held)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    floor = measure_held(args.duration, args.rt_priority, args.cpu_latency)
    print(json.dumps(floor) if args.json else describe(floor))
    return 0


if __name__ == "__main__":
    sys.exit(main())
