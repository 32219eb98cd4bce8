"""A Foxglove WebSocket protocol client for the tests, on the
``websockets`` library: what the Foxglove app does when it connects to a live server.

The server advertises channels (JSON ``advertise``), the client subscribes to some
(``subscribe``), the server then sends binary frames: opcode 1 message data
(u32 subscription id, u64 log time ns, payload), opcode 2 time (u64 ns).
"""

from __future__ import annotations

import contextlib
import json
import struct
import time
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

# The subprotocol foxglove-sdk's server accepts (foxglove_bridge's is foxglove.websocket.v1;
# the frames used here are the same in both).
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 1
TIME = 2


@dataclass
class Received:
    channels: dict[str, dict] = field(default_factory=dict)  # topic -> advertised channel
    # topic -> [(log time ns, payload)]
    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    times: list[int] = field(default_factory=list)


class FoxgloveClient:
    def __init__(self, url: str, open_timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + open_timeout_s
        self._stack = contextlib.ExitStack()
        while True:
            try:
                self.ws = self._stack.enter_context(
                    connect(url, subprotocols=[SUBPROTOCOL], open_timeout=2.0, max_size=None))
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        assert self.ws.subprotocol == SUBPROTOCOL
        self.received = Received()
        self._by_subscription: dict[int, str] = {}

    def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                for channel in msg["channels"]:
                    self.received.channels[channel["topic"]] = channel
            return
        if frame[0] == MESSAGE_DATA:
            subscription, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = self._by_subscription[subscription]
            self.received.messages.setdefault(topic, []).append((log_time, bytes(frame[13:])))
        elif frame[0] == TIME:
            self.received.times.append(struct.unpack_from("<Q", frame, 1)[0])

    def pump_until(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            try:
                self._handle(self.ws.recv(timeout=min(remaining, 0.2)))
            except TimeoutError:
                continue
            except ConnectionClosed:
                return predicate()
        return True

    def subscribe(self, *topics: str, timeout_s: float = 10.0) -> None:
        assert self.pump_until(lambda: all(t in self.received.channels for t in topics), timeout_s), \
            f"not advertised: {[t for t in topics if t not in self.received.channels]}"
        subscriptions = []
        for topic in topics:
            sub_id = len(self._by_subscription) + 1
            self._by_subscription[sub_id] = topic
            subscriptions.append({"id": sub_id, "channelId": self.received.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def count(self, topic: str) -> int:
        return len(self.received.messages.get(topic, []))

    def close(self) -> None:
        self._stack.close()
