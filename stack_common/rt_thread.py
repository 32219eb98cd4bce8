"""Real-time threads: whether this process may run SCHED_FIFO at a priority, and names
that show in ``top -H`` / ``ps -L`` (no rclpy here).

    python -m stack_common.rt_thread PRIORITY    (launch.sh runs it before applying its defaults)

Exit 0 when the kernel grants it (root, CAP_SYS_NICE, or an RLIMIT_RTPRIO that allows
it); otherwise exit 1 with the reason on stderr, in one line. The probe asks for the
priority itself and exits, so it leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

PR_SET_NAME = 15


def fifo_refusal(priority: int, task: int = 0) -> str | None:
    """None when SCHED_FIFO ``priority`` is granted to thread ``task`` (0: the calling
    thread), or when that thread has ended meanwhile (nothing left to grant); else why not."""
    try:
        os.sched_setscheduler(task, os.SCHED_FIFO, os.sched_param(priority))
    except ProcessLookupError:
        return None
    except (OSError, AttributeError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
        return (f"SCHED_FIFO {priority} refused ({why}): it needs root, CAP_SYS_NICE or an "
                f"RLIMIT_RTPRIO of {priority}")
    return None


def name_this_thread(name: str) -> None:
    """The kernel's name of the calling thread (15 bytes; Python's thread names stay in Python)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or not args[0].isdigit() or not 1 <= int(args[0]) <= 99:
        print("usage: python -m stack_common.rt_thread PRIORITY (1..99)", file=sys.stderr)
        return 2
    refusal = fifo_refusal(int(args[0]))
    if refusal is not None:
        print(refusal, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
