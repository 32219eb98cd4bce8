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

    ``whole_process`` leaves Fast DDS's housekeeping threads (every ``dds.*`` thread but its
    shared-memory receivers, :func:`fastdds_role`) at normal priority: with every thread at
    SCHED_FIFO, a flow-controller thread once spun for minutes re-opening a starved reader's
    shared-memory port, and with both cores taken no other process ran and the nodes could
    not even handle SIGTERM (docs/ros_stack.md)."""
    if priority <= 0:
        return False
    return _set_fifo(_threads_whose_role_is(None, RECEIVER) if whole_process else [0], priority, log)


def set_fastdds_priority(priority: int, log) -> bool:
    """SCHED_FIFO at ``priority`` for this process's Fast DDS threads but its flow
    controller's (``dds.asyn.*``, the one seen spinning): the receivers, the timed events
    (heartbeats, acknowledgement timers), the shared-memory watchdog. Each of them takes a
    writer's or a reader's lock that a publishing or taking Python thread waits for while
    it holds the GIL (rclpy's ``publish`` keeps it through ``rcl_publish``); at normal
    priority, behind the SCHED_FIFO threads and the other processes on its CPU, the holder
    of such a lock made the composed loop wait for the GIL for milliseconds
    (docs/hardware.md, *Fast DDS's threads one below the loop*)."""
    if priority <= 0:
        return False
    return _set_fifo(_threads_whose_role_is(RECEIVER, HOUSEKEEPING), priority, log)


def _threads_whose_role_is(*roles: str | None) -> list[int]:
    """This process's threads whose :func:`fastdds_role` is one of ``roles``."""
    return [int(t) for t in os.listdir("/proc/self/task") if fastdds_role(_thread_name(t)) in roles]


def _set_fifo(tasks: list[int], priority: int, log) -> bool:
    for task in tasks:
        if (refusal := fifo_refusal(priority, task)) is not None:
            log(f"{refusal}; running at normal priority")
            return False
    return True


RECEIVER, FLOW_CONTROLLER, HOUSEKEEPING = "receiver", "flow controller", "housekeeping"


def fastdds_role(name: str) -> str | None:
    """What a thread named ``name`` is to Fast DDS: a shared-memory receiver
    (``dds.shm.<port>``, delivering every sample), the flow controller (``dds.asyn.*``), or
    housekeeping (the timed events ``dds.ev.*``, the shared-memory watchdog, the UDP
    receivers); None for a thread that is not Fast DDS's."""
    if not name.startswith("dds."):
        return None
    if name.startswith("dds.shm.") and name[len("dds.shm."):].isdigit():
        return RECEIVER
    return FLOW_CONTROLLER if name.startswith("dds.asyn.") else HOUSEKEEPING


def _thread_name(task: str) -> str:
    """A thread's kernel name; "" for one that ended meanwhile (setting it is a no-op)."""
    try:
        with open(f"/proc/self/task/{task}/comm") as f:
            return f.read().strip()
    except OSError:
        return ""
