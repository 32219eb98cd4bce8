"""live_view's ROS parameters (``stack_common.parameters`` specs), apart from the node so the
parameter table of INTERFACES.md is built without foxglove-sdk."""

from __future__ import annotations

from prosthesis_core.bounds import Bound
from stack_common.parameters import Spec

NODE_NAME = "live_view"
DEFAULT_PORT = 8765  # foxglove_bridge's
DEFAULT_MAX_RATE_HZ = 100.0  # per topic: plots and the 3D view draw at screen rate

LIVE_VIEW_SPECS = (  # all read-only: the server and its subscriptions are made at start
    Spec("address", "127.0.0.1", "address the WebSocket server binds (0.0.0.0: every interface)",
         read_only=True),
    Spec("port", DEFAULT_PORT, "WebSocket port (0: any free port, printed at start)",
         Bound(0, 65535, "", "a TCP port; 0 lets the system choose", integer=True), read_only=True),
    Spec("max_rate_hz", DEFAULT_MAX_RATE_HZ, "each stream taken this often, its newest message each time "
         "(0: every message, called back)",
         Bound(0.0, 10000.0, "Hz", "a viewer draws at screen rate; every message of six 1 kHz topics cost "
               "lockstep a third of its speed (docs/ros2.md)"), read_only=True),
    Spec("queue_depth", 10, "with max_rate_hz 0: messages kept per topic while the node is busy",
         Bound(1, 10000, "messages", "the older ones are dropped, never waited for; 10 s of a 1 kHz topic "
               "at most", integer=True), read_only=True),
    Spec("start_on_clock", False, "read the streams only once the namespace's clock shows the trial past "
         "sample 0 (no start-up wait counts this node then)", read_only=True),
)
