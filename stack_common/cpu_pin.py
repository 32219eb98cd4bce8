"""The loop's own CPU: the composed process's loop thread on one CPU, every other thread of
the stack on the rest (no rclpy here).

    python -m stack_common.cpu_pin plan auto|N       (launch.sh: "LOOP REST", or "off: why")
    python -m stack_common.cpu_pin run CPUS -- COMMAND [ARG ...]   (COMMAND on CPUS: "0,2-3")

``plan`` picks the loop's CPU among the ones this process may run on (``auto``: the last
of them, when there are two or more; with one there is nothing to set apart, and the line
says ``off``) and prints it with the list of the others; a CPU outside the set exits 2
naming the set. ``run`` sets the affinity and replaces itself with COMMAND (as ``taskset``
does, which a system need not have).

Linux only: ``os.sched_setaffinity(0, ...)`` sets the calling thread's affinity, and a thread
starts with its creator's, so a process pins its main thread to the rest first (the Fast
DDS threads it starts inherit that; :func:`pin_every_thread` also moves those an import
started) and the loop thread moves itself to its CPU as it starts.
"""

from __future__ import annotations

import contextlib
import os
import sys

AUTO = "auto"


def allowed_cpus() -> set[int]:
    """The CPUs the calling thread may run on."""
    return set(os.sched_getaffinity(0))


def cpu_list(cpus) -> str:
    """``{0, 2, 3}`` as ``0,2-3`` (taskset's and /proc's list format)."""
    ordered = sorted(cpus)
    runs: list[str] = []
    start = prev = None
    for cpu in [*ordered, None]:
        if start is not None and cpu == prev + 1:
            prev = cpu
            continue
        if start is not None:
            runs.append(str(start) if start == prev else f"{start}-{prev}")
        start = prev = cpu
    return ",".join(runs)


def parse_cpu_list(text: str) -> set[int]:
    """``0,2-3`` as ``{0, 2, 3}``; ValueError naming the text when it is not such a list."""
    cpus: set[int] = set()
    for part in text.split(","):
        low, dash, high = part.partition("-")
        if not low.isdigit() or (dash and not high.isdigit()):
            raise ValueError(f"expected a CPU list such as 0,2-3, got {text!r}")
        first, last = int(low), int(high) if dash else int(low)
        if last < first:
            raise ValueError(f"expected a CPU list such as 0,2-3, got {text!r}")
        cpus.update(range(first, last + 1))
    return cpus


def split(loop_cpu: int, allowed: set[int]) -> tuple[int, set[int]]:
    """The loop's CPU and the rest; ValueError naming what was wrong when ``loop_cpu`` is
    not one of ``allowed`` or nothing would be left for the rest."""
    if loop_cpu not in allowed:
        raise ValueError(f"CPU {loop_cpu} is not one this process may run on ({cpu_list(allowed)})")
    rest = allowed - {loop_cpu}
    if not rest:
        raise ValueError(f"CPU {loop_cpu} is the only one this process may run on: "
                         "nothing would be left for the stack's other threads")
    return loop_cpu, rest


def plan(choice: str, allowed: set[int]) -> tuple[int, set[int]] | str:
    """``auto`` or a CPU number → (the loop's CPU, the rest); ``auto`` with a single CPU →
    why not (a string). ValueError for a bad number or a CPU outside ``allowed``."""
    if choice == AUTO:
        if len(allowed) < 2:
            return f"one CPU ({cpu_list(allowed)}), nothing to set apart"
        return split(max(allowed), allowed)
    if not choice.isdigit():
        raise ValueError(f"expected 'auto' or a CPU number, got {choice!r}")
    return split(int(choice), allowed)


def pin_this_thread(cpus) -> None:
    """The calling thread (and the threads it starts from now on) on ``cpus``."""
    os.sched_setaffinity(0, set(cpus))


def pin_every_thread(cpus) -> None:
    """Every thread this process has now (its main thread, and any an import started, such as
    a BLAS library's workers) on ``cpus``; threads started later inherit their creator's."""
    for task in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # ended meanwhile
            os.sched_setaffinity(int(task), set(cpus))


USAGE = ("usage: python -m stack_common.cpu_pin plan auto|N\n"
         "       python -m stack_common.cpu_pin run CPUS -- COMMAND [ARG ...]")


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    prog = "stack_common.cpu_pin"
    if len(args) == 2 and args[0] == "plan":
        try:
            chosen = plan(args[1], allowed_cpus())
        except ValueError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        print(f"off: {chosen}" if isinstance(chosen, str) else f"{chosen[0]} {cpu_list(chosen[1])}")
        return 0
    if len(args) >= 4 and args[0] == "run" and args[2] == "--":
        try:
            pin_this_thread(parse_cpu_list(args[1]))
        except (ValueError, OSError) as exc:
            why = getattr(exc, "strerror", None) or exc
            print(f"{prog}: error: CPUS {args[1]!r}: {why}", file=sys.stderr)
            return 2
        try:
            os.execvp(args[3], args[3:])
        except OSError as exc:
            print(f"{prog}: error: cannot run {args[3]!r}: {exc.strerror or exc}", file=sys.stderr)
            return 127
    print(USAGE, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
