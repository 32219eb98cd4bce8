"""Clocks and matching helpers shared by the nodes."""

from __future__ import annotations

import os

from rclpy.clock import Clock, ClockType

from stack_common.rt_thread import fifo_refusal

STEADY = ClockType.STEADY_TIME

# After a writer sees its reader matched, the reader may not yet know the writer; a sample
# sent in that window is repaired only by a later heartbeat. Nodes wait this long more.
DISCOVERY_SETTLE_S = 0.2


def steady_clock() -> Clock:
    """Wall-clock (monotonic) time for watchdogs and report timers: they must run
    even when sim time stops, e.g. when the plant has died."""
    return Clock(clock_type=STEADY)


def matched(publishers_or_subscriptions: dict, minimum: dict) -> bool:
    """True when every endpoint has at least ``minimum[name]`` matched peers."""
    for name, endpoint in publishers_or_subscriptions.items():
        need = minimum.get(name, 0)
        count = (endpoint.get_subscription_count() if hasattr(endpoint, "get_subscription_count")
                 else endpoint.get_publisher_count())
        if count < need:
            return False
    return True


def set_fifo_priority(priority: int, log, whole_process: bool = False) -> bool:
    """SCHED_FIFO at ``priority`` (1–99) for the calling thread, or for every thread of the
    process on the message path, as a rig's control loop would run. Best effort: says why
    when the system refuses. 0 leaves the scheduling alone.

    ``whole_process`` leaves Fast DDS's housekeeping threads (see ``_stays_normal``) at normal
    priority: with every thread at SCHED_FIFO, a flow-controller thread once spun for
    minutes re-opening a starved reader's shared-memory port, and with both cores taken
    no other process ran and the nodes could not even handle SIGTERM (docs/ros_stack.md)."""
    if priority <= 0:
        return False
    tasks = [int(t) for t in os.listdir("/proc/self/task") if not _stays_normal(t)] if whole_process else [0]
    for task in tasks:
        if (refusal := fifo_refusal(priority, task)) is not None:
            log(f"{refusal}; running at normal priority")
            return False
    return True


def _stays_normal(task: str) -> bool:
    """Fast DDS threads off the message path: flow controller (``dds.asyn.*``), timed events
    (``dds.ev.*``), the shared-memory watchdog and the UDP receivers (discovery). Its
    shared-memory receivers (``dds.shm.<port>``) deliver every sample and are elevated."""
    try:
        with open(f"/proc/self/task/{task}/comm") as f:
            name = f.read().strip()
    except OSError:
        return True
    if not name.startswith("dds."):
        return False
    return not (name.startswith("dds.shm.") and name[len("dds.shm."):].isdigit())
