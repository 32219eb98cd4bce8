"""Shared helpers of the tests/test_ros_*.py files: private contexts, bounded spinning."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import rclpy
from rclpy.context import Context
from rclpy.signals import SignalHandlerOptions

from stack_common.node_main import make_executor


@contextlib.contextmanager
def ros_context(domain_id: int, args: list[str] | None = None):
    """A private rclpy context on its own domain (ids 10–59 belong to the ROS stack tests);
    ``args``: its command line (``--ros-args`` remaps apply to every node in it)."""
    context = Context()
    rclpy.init(args=args, context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        context.try_shutdown()


@contextlib.contextmanager
def executor_for(context, *nodes):
    executor = make_executor(context)
    for node in nodes:
        executor.add_node(node)
    try:
        yield executor
    finally:
        for node in nodes:
            node.destroy_node()


def spin_until(executor, predicate, timeout_s: float = 10.0, step_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
    return predicate()


def spin_for(executor, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)


def processes_on_domain(domain_id: int, module: str) -> list[int]:
    """PIDs of ``python -m module`` processes running with ROS_DOMAIN_ID=domain_id."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            environ = (entry / "environ").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if module.encode() in cmdline and f"ROS_DOMAIN_ID={domain_id}".encode() in environ:
            found.append(int(entry.name))
    return found
