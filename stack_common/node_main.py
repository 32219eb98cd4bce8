"""The Jazzy ``main(args=None)`` pattern shared by every node of the stack.

``rclpy.init`` → spin (until the node says it is done, or SIGINT/SIGTERM) →
``except (KeyboardInterrupt, ExternalShutdownException)`` →
``finally: destroy_node(); rclpy.try_shutdown()``.

The executor is ``rclpy.experimental.EventsExecutor`` (measured several times faster
than SingleThreadedExecutor for this stack's 1 kHz ping-pong; see docs/ros_stack.md);
``PROSTHESIS_EXECUTOR=single`` selects SingleThreadedExecutor.
"""

from __future__ import annotations

import os
import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from .fastdds_shm import clean_before_joining
from .gc_policy import freeze_startup_heap


def make_executor(context=None):
    if os.environ.get("PROSTHESIS_EXECUTOR", "events") == "single":
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


class _StopSignals:
    """SIGINT and SIGTERM as a flag checked between spin slices.

    The EventsExecutor does not return from ``spin`` on rclpy's own signal handling
    (measured here: the node stays up after SIGINT and SIGTERM), so the nodes spin in
    short slices and stop when a signal has arrived.
    """

    def __init__(self) -> None:
        self.received: list[int] = []
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, _frame) -> None:
        self.received.append(signum)


def spin_until_done(executor, done: Future, stop: _StopSignals, slice_s: float = 0.1) -> None:
    while not done.done() and not stop.received:
        executor.spin_until_future_complete(done, timeout_sec=slice_s)


def flush_publishers(node, timeout_s: float = 1.0) -> None:
    """Before a node goes: let every reader (the recorder) acknowledge what it was sent.
    A destroyed writer's unacknowledged samples are lost to a reader that lags."""
    from rclpy.duration import Duration

    for pub in list(node.publishers):
        try:
            pub.wait_for_all_acked(Duration(seconds=timeout_s))
        except Exception:  # noqa: BLE001 - a context already shut down: nothing to flush
            return


def die_with_parent() -> None:
    """When launched by ros2_ws/launch.sh (PROSTHESIS_DIE_WITH_PARENT=1): SIGTERM this node
    if the script dies, even by SIGKILL, so no node outlives its launch (Linux prctl)."""
    if os.environ.get("PROSTHESIS_DIE_WITH_PARENT") != "1" or not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    except OSError:
        return
    if os.getppid() == 1:  # the parent is already gone
        os.kill(os.getpid(), signal.SIGTERM)


def join_ros(args=None) -> None:
    """``rclpy.init`` for a process of the stack: signals are the process's own (rclpy
    installs no handler), and first the shared-memory files a killed process left go
    (one of them would hang this process in its first ``Node()``: stack_common.fastdds_shm)."""
    clean_before_joining()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)


def run_node(factory, args=None) -> int:
    """Build the node with ``factory()``, spin it, return its exit code.

    A node may expose ``done`` (an rclpy Future) to end the spin, and ``exit_code``.
    A configuration error raised while building the node (ValueError) exits 2.
    """
    stop = _StopSignals()
    die_with_parent()
    join_ros(args)
    node = None
    code = 0
    try:
        try:
            node = factory()
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(node)
        freeze_startup_heap()
        spin_until_done(executor, getattr(node, "done", None) or Future(), stop)
        code = int(getattr(node, "exit_code", 0))
    except (KeyboardInterrupt, ExternalShutdownException):
        code = int(getattr(node, "exit_code", 0)) if node is not None else 0
    finally:
        if node is not None:
            flush_publishers(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
