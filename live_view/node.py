"""live_view: the stack's topics, the URDF and TF on a Foxglove WebSocket server.

Open Foxglove, connect to ``ws://localhost:8765`` (Open connection → Foxglove WebSocket)
and import the layout ``share/prosthesis_description/foxglove/prosthesis_leg.json``
(``python -m prosthesis_core.data_files foxglove/prosthesis_leg.json``): the leg in 3D,
q against qd per joint, efforts, GRF and diagnostics, live.

Off the control loop's critical path. The 1 kHz topics are read best effort, so no writer of
the loop waits for this node, repairs a sample for it or keeps one back. By default they are
not called back at all: the middleware keeps each reader's newest message (its own thread;
``stack_common.polled``) and a timer takes it ``max_rate_hz`` (100) times a second, so Python
runs at 100 Hz per topic, not 1 kHz (``max_rate_hz:=0``: every message, called back, keep
last ``queue_depth``). With ``start_on_clock`` (launch.sh sets it, and runs this node at
SCHED_IDLE) the streams are read only once /clock shows the trial past sample 0
(``leg_description.session.TrialStart``), so this node is never one of the readers a node
waits for at start-up (INTERFACES.md). The latched topics (robot_description, /tf_static) are
read reliable, transient local, as offered. Bytes go to Foxglove as they arrived
(``live_view.forwarder``); nothing is decoded but /clock's time.
"""

from __future__ import annotations

import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from recorder.node import message_class
from stack_common import contract as c
from stack_common.parameters import declare
from stack_common.polled import PolledSubscriptions
from stack_common.ros_time import steady_clock

from .forwarder import FORWARDED, Forwarded, LiveForwarder
from .params import LIVE_VIEW_SPECS, NODE_NAME

LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


class LiveViewNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = declare(self, LIVE_VIEW_SPECS)
        address, port, depth = values["address"], values["port"], values["queue_depth"]
        self.max_rate_hz = values["max_rate_hz"]
        start_on_clock = values["start_on_clock"]
        # Polled: keep only the newest; called back: keep a few while busy, drop the older.
        self._stream_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if self.max_rate_hz else depth,
                                      reliability=ReliabilityPolicy.BEST_EFFORT,
                                      durability=DurabilityPolicy.VOLATILE)
        topics = [Forwarded(self.resolve_topic_name(t.topic), t.type_name, t.latched) for t in FORWARDED]
        clock = self.resolve_topic_name(c.CLOCK)
        self._pending = [t for t in topics if not t.latched and t.topic != clock]
        self._polled: list[tuple[str, object]] = []
        self._intake = PolledSubscriptions(self) if self.max_rate_hz else None
        try:
            self.forwarder = LiveForwarder(topics, clock, host=address, port=port,
                                           on_trial_start=self._read_streams)
        except RuntimeError as exc:  # the port is taken, the address is not this machine's
            raise ValueError(f"live view cannot serve on {address}:{port}: {exc}") from None
        for t in topics:
            if t.latched:
                self._subscribe(t, LATCHED_QOS, polled=False)
            elif t.topic == clock:
                self._subscribe(t, self._stream_qos, polled=bool(self.max_rate_hz))
        if not start_on_clock:
            self._read_streams()
        if self.max_rate_hz:
            self.create_timer(1.0 / self.max_rate_hz, self._take_newest, clock=steady_clock())
        self.url = f"ws://{address}:{self.forwarder.port}"
        print(f"live view: {self.url}", flush=True)
        self.get_logger().info(f"Foxglove WebSocket server at {self.url}, {len(topics)} topics")

    def _subscribe(self, t: Forwarded, qos, polled: bool) -> None:
        if polled:
            self._polled.append((t.topic, self._intake.create(message_class(t.type_name), t.topic, qos)))
        else:
            self.create_subscription(message_class(t.type_name), t.topic, self._forward_to(t.topic), qos,
                                     raw=True)

    def _read_streams(self) -> None:
        pending, self._pending = self._pending, []
        for t in pending:
            self._subscribe(t, self._stream_qos, polled=bool(self.max_rate_hz))

    def _take_newest(self) -> None:
        """Each polled stream's newest message, /clock first (it is the others' log time)."""
        for topic, subscription in list(self._polled):
            taken = subscription.take()
            if taken is not None:
                self.forwarder.forward(topic, taken[0])

    def _forward_to(self, topic: str):
        forward = self.forwarder.forward
        return lambda data: forward(topic, data)

    def destroy_node(self) -> None:
        self.forwarder.stop()
        if self._intake is not None:
            self._intake.destroy()
        super().destroy_node()


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(LiveViewNode, args)


if __name__ == "__main__":
    sys.exit(main())
