"""Hold the CPUs out of deep idle for a run: the kernel's PM QoS request on /dev/cpu_dma_latency.

    python -m stack_common.cpu_latency US      (launch.sh --cpu-latency US starts this)

While a process keeps the device open with a value written to it, no CPU enters an idle
state whose exit latency exceeds that many microseconds; 0 keeps them polling instead
of halting. It is the usual real-time tuning for a control loop (cyclictest does it by
default): on this VM a halted vCPU takes tens of microseconds to wake, and a 1 kHz stack
wakes a process on every message (docs/ros_stack.md has the measurements). The request
ends when the file is closed, so nothing outlives the holder. The cost: idle CPUs spin.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import struct
import sys

DEVICE = "/dev/cpu_dma_latency"
MAX_US = 2_000_000_000  # the kernel's default, "no limit"; the value is a signed 32-bit int


class CpuLatencyRefused(OSError):
    """The request could not be made (no such device, or no permission to write it)."""


def hold(microseconds: int, device: str = DEVICE) -> int:
    """Open ``device`` and request ``microseconds`` as the longest idle-exit latency;
    returns the file descriptor, which holds the request until it is closed."""
    if isinstance(microseconds, bool) or not isinstance(microseconds, int) or not 0 <= microseconds <= MAX_US:
        raise ValueError(f"CPU latency must be an integer number of microseconds in 0..{MAX_US}, "
                         f"got {microseconds!r}")
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        raise CpuLatencyRefused(f"cannot open {device} for writing ({exc.strerror}): "
                                "real-time tuning needs root or write access to it") from exc
    try:
        os.write(fd, struct.pack("i", microseconds))
    except OSError as exc:
        os.close(fd)
        raise CpuLatencyRefused(f"{device} refused {microseconds} us ({exc.strerror})") from exc
    return fd


def current(device: str = DEVICE) -> int:
    """The latency limit in force now (the kernel's minimum over every open request)."""
    with open(device, "rb") as f:
        return struct.unpack("i", f.read(4))[0]


@contextlib.contextmanager
def held(microseconds: int | None, device: str = DEVICE):
    """``with held(0):`` for a block; ``None`` holds nothing."""
    fd = None if microseconds is None else hold(microseconds, device)
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)


def held_or_exit(microseconds: int | None, work, prog: str, device: str = DEVICE):
    """``work()`` with the limit held at ``microseconds`` (None: not held), for a command's
    main: where the machine refuses it, exit 1 saying why (``prog: reason``), before the work."""
    try:
        with held(microseconds, device):
            return work()
    except CpuLatencyRefused as exc:
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stack_common.cpu_latency", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("microseconds", type=int, help="longest idle-exit latency allowed (0: poll)")
    parser.add_argument("--device", default=DEVICE)
    args = parser.parse_args(argv)
    if not 0 <= args.microseconds <= MAX_US:
        parser.error(f"microseconds must be in 0..{MAX_US}, got {args.microseconds}")
    from stack_common.node_main import die_with_parent

    die_with_parent()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})  # for sigwait
    try:
        fd = hold(args.microseconds, args.device)
    except CpuLatencyRefused as exc:
        print(f"cpu_latency: {exc}", file=sys.stderr, flush=True)
        return 1
    print(f"cpu_latency: holding {args.device} at {args.microseconds} us", flush=True)
    signal.sigwait({signal.SIGINT, signal.SIGTERM})
    os.close(fd)
    return 0

if __name__ == "__main__":
    sys.exit(main())
