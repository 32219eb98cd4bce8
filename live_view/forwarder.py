"""The live view's behaviour without ROS: ROS topics' serialized messages onto Foxglove
WebSocket channels, unchanged.

Each forwarded topic is one Foxglove channel with message encoding ``cdr`` and a
``ros2msg`` schema named ``pkg/msg/Type`` holding the complete definition (the text
rosbag2 stores, ``recorder.msgdefs``), so Foxglove decodes the bytes as it decodes a
ROS 2 bag or foxglove_bridge. Time is the stack's: a message is logged at the newest
/clock time (sim time; the rig's sample time behind the hardware bridge), and that time
is broadcast to clients (the WebSocket protocol's ``time`` message), as foxglove_bridge
does with ``use_sim_time``. Latched topics (the URDF, the static transforms) are logged
again whenever a client subscribes, so a viewer that connects mid-trial still gets them.
"""

from __future__ import annotations

from dataclasses import dataclass

import foxglove
from foxglove.websocket import Capability, ChannelView, Client, ServerListener

from leg_description.names import ROBOT_DESCRIPTION, TF, TF_STATIC
from leg_description.session import TrialStart
from live_view.params import DEFAULT_PORT
from recorder.msgdefs import full_definition
from stack_contract import names as n
from stack_contract.cdr import CdrError, read_clock
from stack_contract.topics import TOPICS


@dataclass(frozen=True)
class Forwarded:
    topic: str  # relative (resolved in the node's namespace) until the node resolves it
    type_name: str  # pkg/msg/Type
    latched: bool = False  # transient local: the last message is re-sent to new subscribers


FORWARDED = (
    *(Forwarded(n.relative(t.name), t.msgtype) for t in TOPICS),
    Forwarded(TF, "tf2_msgs/msg/TFMessage"),
    Forwarded(TF_STATIC, "tf2_msgs/msg/TFMessage", latched=True),
    Forwarded(ROBOT_DESCRIPTION, "std_msgs/msg/String", latched=True),
)


def schema_for(type_name: str) -> foxglove.Schema:
    return foxglove.Schema(name=type_name, encoding="ros2msg", data=full_definition(type_name).encode())


class _Resend(ServerListener):
    def __init__(self, forwarder: LiveForwarder) -> None:
        self._forwarder = forwarder

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self._forwarder.resend_latched(channel.topic)


class LiveForwarder:
    """A Foxglove WebSocket server with one channel per forwarded topic.

    ``topics``: ``Forwarded`` entries with resolved (absolute) names; ``clock`` the resolved
    name of /clock among them.
    """

    def __init__(self, topics, clock: str, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 name: str = "prosthesis_stack", on_trial_start=None) -> None:
        self.clock = clock
        self._on_trial_start = on_trial_start
        self._trial = TrialStart()
        self.context = foxglove.Context()
        self.channels = {t.topic: foxglove.Channel(t.topic, message_encoding="cdr",
                                                   schema=schema_for(t.type_name), context=self.context)
                         for t in topics}
        self.latched = {t.topic for t in topics if t.latched}
        self._last: dict[str, bytes] = {}
        self.forwarded = dict.fromkeys(self.channels, 0)
        self.time_ns = 0
        self.server = foxglove.start_server(name=name, host=host, port=port, capabilities=[Capability.Time],
                                            server_listener=_Resend(self), context=self.context)

    @property
    def port(self) -> int:
        return self.server.port

    def forward(self, topic: str, data: bytes) -> None:
        """One serialized message of ``topic``, as it came off the wire."""
        if topic == self.clock:
            try:
                self.time_ns = read_clock(data)
            except CdrError:
                pass  # forwarded as it is; only the viewer's time ignores it
            else:
                self.server.broadcast_time(self.time_ns)
            if self._trial.clock(self.time_ns) and self._on_trial_start is not None:
                self._on_trial_start()
        if topic in self.latched:
            self._last[topic] = data
        self.channels[topic].log(data, log_time=self.time_ns)
        self.forwarded[topic] += 1

    def resend_latched(self, topic: str) -> None:
        data = self._last.get(topic)
        if data is not None:
            self.channels[topic].log(data, log_time=self.time_ns)

    def stop(self) -> None:
        self.server.stop()
