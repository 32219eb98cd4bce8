"""live_view: the stack's topics, the URDF and TF on a Foxglove WebSocket server.

Open Foxglove, connect to ``ws://localhost:8765`` (Open connection → Foxglove WebSocket)
and import the layout ``share/prosthesis_description/foxglove/prosthesis_leg.json``
(``python -m prosthesis_core.data_files foxglove/prosthesis_leg.json``): the leg in 3D,
q against qd per joint, efforts, GRF and diagnostics, live.

Off the control loop's critical path: every 1 kHz topic is read best effort, keep last
``queue_depth``, so no writer of the loop waits for this node, repairs a sample for it or
keeps one back; when this node (at SCHED_IDLE under launch.sh) falls behind, messages are dropped
here, not delayed there. With ``start_on_clock`` (launch.sh sets it) the streams are read
only once /clock shows the trial running (past sample 0, ``leg_description.session.TrialStart``),
so this node is never one of the readers a node waits for at start-up (INTERFACES.md).
Latched topics (robot_description, /tf_static) are read reliable, transient local, as
they are offered. Bytes go to Foxglove as they arrived
(``live_view.forwarder``), at most ``max_rate_hz`` (100) messages per topic per second
of /clock time; nothing is decoded but /clock's time.
"""

from __future__ import annotations

import sys

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from leg_description.params import declare
from recorder.node import message_class
from stack_contract import names as n

from .forwarder import DEFAULT_PORT, FORWARDED, Forwarded, LiveForwarder

NODE_NAME = "live_view"
DEFAULT_MAX_RATE_HZ = 100.0  # per topic: plots and the 3D view draw at screen rate
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


class LiveViewNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        address = declare(self, "address", "127.0.0.1",
                          "address the WebSocket server binds (0.0.0.0: every interface)")
        port = declare(self, "port", DEFAULT_PORT, "WebSocket port (0: any free port, printed at start)",
                       0, 65535)
        depth = declare(self, "queue_depth", 10,
                        "messages kept per topic while this node is busy (older ones are dropped)", 1, 10000)
        start_on_clock = declare(self, "start_on_clock", False,
                                 "read the streams only once /clock shows the trial running")
        max_rate = declare(self, "max_rate_hz", DEFAULT_MAX_RATE_HZ,
                           "most messages per second of /clock time sent per topic (0: every one)", 0.0, 1e6)
        stream_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
        topics = [Forwarded(self.resolve_topic_name(t.topic), t.type_name, t.latched) for t in FORWARDED]
        try:
            self.forwarder = LiveForwarder(topics, self.resolve_topic_name(n.CLOCK), host=address, port=port,
                                           on_trial_start=self._read_streams, max_rate_hz=max_rate)
        except RuntimeError as exc:  # the port is taken, the address is not this machine's
            raise ValueError(f"live view cannot serve on {address}:{port}: {exc}") from None
        clock = self.resolve_topic_name(n.CLOCK)
        self._streams = [(t, stream_qos) for t in topics if not t.latched and t.topic != clock]
        for t in topics:
            if t.latched or t.topic == clock:
                qos = LATCHED_QOS if t.latched else stream_qos
                self.create_subscription(message_class(t.type_name), t.topic, self._forward_to(t.topic), qos,
                                         raw=True)
        if not start_on_clock:
            self._read_streams()
        self.url = f"ws://{address}:{self.forwarder.port}"
        print(f"live view: {self.url}", flush=True)
        self.get_logger().info(f"Foxglove WebSocket server at {self.url}, {len(topics)} topics")

    def _read_streams(self) -> None:
        streams, self._streams = self._streams, []
        for t, qos in streams:
            self.create_subscription(message_class(t.type_name), t.topic, self._forward_to(t.topic), qos,
                                     raw=True)

    def _forward_to(self, topic: str):
        forward = self.forwarder.forward
        return lambda data: forward(topic, data)

    def destroy_node(self) -> None:
        self.forwarder.stop()
        super().destroy_node()


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(LiveViewNode, args)


if __name__ == "__main__":
    sys.exit(main())
