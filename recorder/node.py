"""recorder: every topic of the stack into a rosbag2-compatible MCAP bag.

Subscriptions are raw (serialized CDR bytes straight into the bag, nothing decoded
in the hot path) and are drained in batches: they live on a helper node that no
executor spins, so a message costs the middleware's delivery into the reader's
history and nothing in Python until a timer (``drain_period_s``) takes everything
waiting. A callback per message woke this process ~10 000 times a second at the
lockstep rate, on the two cores the plant and controller need. Each channel carries
the QoS its publishers offer, as ``ros2 bag record`` stores it; each message its
reception time as log time and the sender's source timestamp as publish time, as
rosbag2 (Jazzy) records them. Every drain also closes the open chunk once it is
``flush_period_s`` old (:class:`recorder.bag.BagWriter`), so a recorder killed mid-run
loses at most that much (``python -m recorder repair BAG`` finishes what it left).
SIGINT or SIGTERM: stop taking new work, drain what the middleware already holds
(until quiet), then finalise the MCAP summary and metadata.yaml; a second signal
finalises at once.

``python -m recorder --ros-args -p bag:=bags/demo``
``python -m recorder repair BAG`` (:mod:`recorder.repair`)
"""

from __future__ import annotations

import importlib
import resource
import signal
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile

from prosthesis_core.bounds import Bound
from stack_common import contract as c
from stack_common.node_main import die_with_parent, join_ros, make_executor
from stack_common.parameters import FIFO_PRIORITY, Spec, declare
from stack_common.polled import PolledSubscription, PolledSubscriptions
from stack_common.ros_time import set_fifo_priority, steady_clock

from .bag import FLUSH_PERIOD_S, INFINITE_NSEC, INFINITE_SEC, BagDirectoryError, BagWriter, QosRecord

RECORD_DEPTH = 10000  # the recorder's reader history: it may lag, it must not drop
DEFAULT_TOPICS = [topic for topic, _, _ in c.TOPICS]
TOPIC_TYPES = {topic: msg_type for topic, msg_type, _ in c.TOPICS}
TOPIC_QOS = {topic: qos for topic, _, qos in c.TOPICS}
RECORDER_SPECS = (  # all read-only: a bag's settings are fixed for the recording
    Spec("bag", "", "the bag directory to create (required; it must not exist yet)", read_only=True),
    Spec("topics", DEFAULT_TOPICS, "the stack topics to record", read_only=True,
         constraints="each one of the stack's topics (INTERFACES.md)"),
    Spec("compression", "zstd", "MCAP chunk compression", choices=("zstd", "lz4", "none"), read_only=True),
    # custom_data: "key=value;key=value", the trial's settings written into metadata.yaml
    # (launch.sh passes scale, mode, plant, params, gait, so offline analysis knows the trial).
    Spec("custom_data", "", "the trial's settings for metadata.yaml custom_data, key=value;key=value",
         read_only=True),
    Spec("drain_quiet_s", 0.3, "at the stop: drain until no message came for this long",
         Bound(0.0, 60.0, "s", "the stack's writers flush within tenths of a second", low_open=True),
         read_only=True),
    Spec("drain_max_s", 10.0, "at the stop: drain at most this long",
         Bound(0.0, 3600.0, "s", "a bag is finalised even if messages keep coming", low_open=True),
         read_only=True),
    Spec("drain_period_s", 0.005, "the readers' histories are taken every this often",
         Bound(0.0, 1.0, "s", f"far below the {RECORD_DEPTH}-deep history's 10 s at 1 kHz",
               low_open=True), read_only=True),
    Spec("flush_period_s", FLUSH_PERIOD_S, "a chunk is written and fsync'ed once its oldest message "
         "is this old: the most a killed recorder loses, plus a drain period",
         Bound(0.0, 60.0, "s", "the 768 KiB chunk rule alone closes one every 0.4-1.8 s at 1 kHz",
               low_open=True), read_only=True),
    Spec("fifo_priority", 0, "> 0: SCHED_FIFO at this priority (below the plant's and controller's)",
         FIFO_PRIORITY, read_only=True),
)


def parse_custom_data(text: str) -> dict[str, str]:
    """'scale=1.0;mode=lockstep' -> {'scale': '1.0', 'mode': 'lockstep'}."""
    pairs = {}
    for item in filter(None, (part.strip() for part in text.split(";"))):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"custom_data entries are key=value, got {item!r}")
        pairs[key.strip()] = value.strip()
    return pairs


def message_class(msg_type: str):
    package, namespace, name = msg_type.split("/")
    return getattr(importlib.import_module(f"{package}.{namespace}"), name)


def _duration(d) -> tuple[int, int]:
    ns = d.nanoseconds
    if ns >= 2147483647 * 1_000_000_000:  # the middlewares' "infinite"
        return INFINITE_SEC, INFINITE_NSEC
    return ns // 1_000_000_000, ns % 1_000_000_000


def qos_record(profile: QoSProfile) -> QosRecord:
    return QosRecord(history=profile.history.name.lower(), depth=int(profile.depth),
                     reliability=profile.reliability.name.lower(),
                     durability=profile.durability.name.lower(),
                     deadline=_duration(profile.deadline), lifespan=_duration(profile.lifespan),
                     liveliness=profile.liveliness.name.lower(),
                     liveliness_lease_duration=_duration(profile.liveliness_lease_duration),
                     avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def recording_qos(topic: str) -> QoSProfile:
    """Reliable, deep, and transient-local where the publisher offers it."""
    offered = TOPIC_QOS.get(topic, c.STATE_QOS)
    return QoSProfile(history=offered.history, depth=max(RECORD_DEPTH, offered.depth),
                      reliability=offered.reliability, durability=offered.durability)


class RecorderNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(c.RECORDER_NODE, **c.with_own_clock(kwargs))
        values = declare(self, RECORDER_SPECS)
        if not values["bag"]:
            raise ValueError("parameter 'bag' (the bag directory) is required")
        # Each entry as ROS resolves it here (relative: in this node's namespace), matched to
        # the stack topic it is; the bag stores the resolved names, as ros2 bag record does.
        stack = {self._resolve(t): t for t in TOPIC_TYPES}
        chosen = [(entry, stack.get(self._resolve(entry))) for entry in values["topics"]]
        unknown = [entry for entry, topic in chosen if topic is None]
        if unknown:
            raise ValueError(f"unknown topic(s) {unknown}; the stack's topics here: {sorted(stack)}")
        self.drain_quiet_s = values["drain_quiet_s"]
        self.drain_max_s = values["drain_max_s"]
        self.bag = BagWriter(values["bag"], compression=values["compression"],
                             custom_data=parse_custom_data(values["custom_data"]),
                             flush_period_s=values["flush_period_s"])
        self.last_message_time = time.monotonic()
        self._use_sim_time = bool(self.get_parameter("use_sim_time").value)
        # The subscriptions' node is never added to an executor: nothing runs per message.
        self._intake = PolledSubscriptions(self)
        self._sources = [_Source(topic, self._resolve(topic),
                                 self._intake.create(message_class(TOPIC_TYPES[topic]), topic,
                                                     recording_qos(topic)))
                         for _, topic in chosen]
        self.create_timer(values["drain_period_s"], self.drain, clock=steady_clock())
        set_fifo_priority(values["fifo_priority"], self.get_logger().warning, whole_process=True)
        self.get_logger().info(f"recording {len(values['topics'])} topics into {self.bag.directory}")

    def _resolve(self, topic: str) -> str:
        try:
            return self.resolve_topic_name(topic)
        except Exception as exc:  # noqa: BLE001 - rclpy's invalid-name errors: a bad parameter
            raise ValueError(f"topics: {topic!r} is not a valid topic name ({exc})") from None

    def drain(self) -> int:
        """Write every message waiting in the readers' histories; returns how many."""
        written = 0
        for source in self._sources:
            while (taken := source.subscription.take()) is not None:
                data, info = taken
                if source.bag_topic is None:
                    offered = [qos_record(i.qos_profile)
                               for i in self.get_publishers_info_by_topic(source.name)]
                    source.bag_topic = self.bag.add_topic(source.name, TOPIC_TYPES[source.topic], offered)
                # As rosbag2 (Jazzy) records: log time = the middleware's reception (wall
                # clock; with use_sim_time, the ROS clock at the drain), publish time = the
                # sender's source timestamp.
                received = (self.get_clock().now().nanoseconds if self._use_sim_time
                            else info["received_timestamp"])
                self.bag.write(source.bag_topic, data, received, info["source_timestamp"])
                written += 1
                if source.topic != c.DIAGNOSTICS:  # periodic reports never go quiet
                    self.last_message_time = time.monotonic()
        self.bag.flush_if_due()
        return written

    def destroy_node(self) -> None:
        self._intake.destroy()
        super().destroy_node()

    def close(self) -> None:
        self.drain()
        self.bag.close()
        counts = {t.name: t.count for t in self.bag.topics.values()}
        usage = resource.getrusage(resource.RUSAGE_SELF)
        if self.bag.fsync_error is not None:
            self.get_logger().error(f"an fsync of the bag failed ({self.bag.fsync_error.strerror}): "
                                    "what was written survives this process, maybe not a power cut")
        self.get_logger().info(f"bag finalised: {self.bag.directory} "
                               f"({self.bag.message_count} messages: {counts}; {self.bag.flushes} "
                               f"flushes, slowest {self.bag.slowest_flush_s * 1e3:.1f} ms, slowest fsync "
                               f"{self.bag.slowest_fsync_s * 1e3:.1f} ms; "
                               f"recorder CPU {usage.ru_utime + usage.ru_stime:.2f} s)")


class _Source:
    """One recorded topic (the contract's name and the resolved one the bag stores): its
    subscription and, once the first message came, its bag channel."""

    def __init__(self, topic: str, name: str, subscription: PolledSubscription) -> None:
        self.topic = topic
        self.name = name
        self.subscription = subscription
        self.bag_topic = None


def main(args=None) -> int:
    join_ros(args)
    signals = []

    def on_signal(signum, _frame) -> None:
        signals.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    die_with_parent()  # the launch script gone: SIGTERM, i.e. finalise the bag and exit
    node = None
    code = 0
    try:
        try:
            node = RecorderNode()
        except (ValueError, BagDirectoryError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        executor = make_executor()
        executor.add_node(node)
        while not signals:
            executor.spin_once(timeout_sec=0.1)
        drain_start = time.monotonic()
        while len(signals) < 2:
            now = time.monotonic()
            if now - node.last_message_time > node.drain_quiet_s or now - drain_start > node.drain_max_s:
                break
            executor.spin_once(timeout_sec=0.02)
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
