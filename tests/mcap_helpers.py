"""Small MCAP bags written directly (no ROS graph): a test's hand-made messages on the
contract's topics, for the analysis to read."""

from __future__ import annotations

from stack_contract.topics import TOPIC_TYPES


def write_mcap(path, messages):
    """``messages``: (topic, log time ns, CDR payload) in order; every contract topic has a channel."""
    from mcap.writer import CompressionType, Writer

    with path.open("wb") as handle:
        writer = Writer(handle, chunk_size=16 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="ros2")
        channels = {}
        for topic, msgtype in TOPIC_TYPES.items():
            schema = writer.register_schema(msgtype, "ros2msg", b"")
            channels[topic] = writer.register_channel(topic, "cdr", schema)
        for topic, log_time, payload in messages:
            writer.add_message(channels[topic], log_time, payload, log_time)
        writer.finish()
    return path
