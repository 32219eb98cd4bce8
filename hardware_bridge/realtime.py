"""Process settings that make a 1 kHz loop keep time on Linux (best effort, never fatal)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

from stack_common.rt_thread import fifo_refusal

PR_SET_TIMERSLACK = 29


def tune_process(rt_priority: int = 0, timer_slack_ns: int = 1000) -> list[str]:
    """Shrink the timer slack (default 50 µs), optionally SCHED_FIFO for the calling thread;
    returns what failed."""
    problems = []
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns), 0, 0, 0) != 0:
            problems.append(f"timer slack: {os.strerror(ctypes.get_errno())}")
    except (OSError, AttributeError) as exc:
        problems.append(f"timer slack: {exc}")
    if rt_priority > 0 and (refusal := fifo_refusal(rt_priority)) is not None:
        problems.append(refusal)
    # A thread waiting on a socket must get the GIL back quickly (default 5 ms).
    sys.setswitchinterval(0.0002)
    return problems
