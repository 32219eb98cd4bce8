"""``python -m rig_emulator --port N [...]``: the emulated rig as its own process.

Every flag is checked before the rig starts; a bad one exits 2 with a message.
SIGINT and SIGTERM stop it cleanly (the ``--stats`` and ``--record`` files are written).
The rig's key comes from ``--key-file`` or the environment ($PROSTHESIS_RIG_KEY_FILE,
$PROSTHESIS_RIG_KEY), never from the command line; binding an address other than
loopback without one is refused.
"""

from __future__ import annotations

import argparse
import signal
import sys

from hardware_bridge.realtime import tune_process
from prosthesis_core.gait import GaitFileError
from stack_common.cli_args import (
    non_negative_float,
    non_negative_int,
    port,
    positive_float,
    positive_int,
    probability,
)
from stack_common.gc_policy import freeze_startup_heap

from .emulator import ON_OWN_STALL, EmulatorConfig, RigEmulator


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host, port(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rig_emulator", description=__doc__.splitlines()[0])
    p.add_argument("--port", type=port, required=True, help="UDP port to listen on (0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--peer", type=_address, default=None, metavar="HOST:PORT",
                   help="take sessions from this address only (default: from any bridge with the key)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="the rig's key (hex, mode 0600); default $PROSTHESIS_RIG_KEY_FILE, "
                        "then $PROSTHESIS_RIG_KEY; none: the public key, loopback only")
    p.add_argument("--rate", type=positive_float, default=1000.0, metavar="HZ",
                   help="rig rate (default 1000)")
    p.add_argument("--substeps", type=positive_int, default=4, metavar="N",
                   help="RK4 sub-steps per period (default 4)")
    p.add_argument("--watchdog-ms", type=positive_float, default=10.0, metavar="MS",
                   help="zero effort after this long without a valid command (default 10)")
    p.add_argument("--scale", type=positive_float, default=1.0, metavar="K",
                   help="scale the uncertain leg parameters, as in `tuner evaluate` (default 1)")
    p.add_argument("--x0", choices=("desired", "paper"), default="desired",
                   help="initial state: [qd(0), q̇d(0)] of the gait (default) or the paper's x0")
    p.add_argument("--gait", default=None, metavar="FILE.csv", help="gait for x0=desired (default: bundled)")
    p.add_argument("--gait-period", type=positive_float, default=None, metavar="S",
                   help="loop --gait at this period, as the reference node does (default: the file decides)")
    p.add_argument("--trial-duration", type=non_negative_float, default=None, metavar="S",
                   help="the trial the gait must cover, as the reference node's duration_s "
                        "(default: --duration; 0: until stopped)")
    p.add_argument("--loss", type=probability, default=0.0, metavar="P",
                   help="drop each datagram, either direction, with probability P (default 0)")
    p.add_argument("--delay-ms", type=non_negative_float, default=0.0, metavar="D",
                   help="hold each datagram, either direction, D ms (default 0)")
    p.add_argument("--jitter-ms", type=non_negative_float, default=0.0, metavar="J",
                   help="plus a uniform random 0..J ms (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the loss/delay generator (default 0)")
    p.add_argument("--lose-start-commands", type=non_negative_int, default=0, metavar="N",
                   help="drop the first N commands that would take the leg off its stand (default 0)")
    p.add_argument("--on-own-stall", choices=ON_OWN_STALL, default="freeze",
                   help="when the emulator itself wakes a period or more late: freeze the leg "
                        "through the stalled time (default) or catch-up (integrate it)")
    p.add_argument("--duration", type=non_negative_float, default=0.0, metavar="S",
                   help="stop after S s (0: run until stopped)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run SCHED_FIFO at priority N (1..99) if allowed (default 0: normal)")
    p.add_argument("--stats", default=None, metavar="FILE.json", help="write counters here at exit")
    p.add_argument("--record", default=None, metavar="FILE.npz", help="record every sample here at exit")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.rt_priority <= 99:
        parser.error(f"--rt-priority must be 0..99, got {args.rt_priority}")
    try:
        config = EmulatorConfig(
            port=args.port, host=args.host, peer=args.peer, rate_hz=args.rate, substeps=args.substeps,
            watchdog_s=args.watchdog_ms / 1e3, scale=args.scale, x0=args.x0, gait=args.gait,
            gait_period_s=args.gait_period, trial_duration_s=args.trial_duration,
            loss=args.loss, delay_s=args.delay_ms / 1e3, jitter_s=args.jitter_ms / 1e3, seed=args.seed,
            duration_s=args.duration, record=args.record, stats=args.stats, key_file=args.key_file,
            on_own_stall=args.on_own_stall, lose_start_commands=args.lose_start_commands)
    except (ValueError, TypeError) as exc:
        parser.error(str(exc))
    try:
        rig = RigEmulator(config)
    except OSError as exc:
        parser.error(f"cannot bind {args.host}:{args.port}: {exc}")
    except GaitFileError as exc:  # one line: the message names file, row and value
        parser.exit(2, f"{parser.prog}: error: --gait: {exc}\n")
    except ValueError as exc:
        parser.error(str(exc))
    for problem in tune_process(args.rt_priority):
        print(f"rig_emulator: warning: {problem}", file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, lambda *_: rig.stop())
    signal.signal(signal.SIGINT, lambda *_: rig.stop())
    print(f"rig_emulator: listening on {args.host}:{rig.port}, run {rig.run_id:#010x}, "
          f"{rig.stats.auth}", flush=True)
    if args.x0 == "desired":  # after the line EmulatorProcess and launch.sh wait for
        print(f"rig_emulator: x0 on the gait: {rig.gait.provenance.describe()}", flush=True)
    freeze_startup_heap()
    stats = rig.run()
    rejected = sum(stats.commands_rejected.values())
    print(f"rig_emulator: stopped after {stats.steps} steps, {stats.rig_stalls} own stalls "
          f"({stats.rig_stall_periods} periods, {stats.on_own_stall}), "
          f"{stats.watchdog_trips} watchdog trips, {stats.sessions} sessions, {rejected} packets rejected, "
          f"{sum(stats.handshakes_refused.values())} hellos refused", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
