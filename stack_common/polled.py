"""Subscriptions that are taken from, not called back: no Python runs per message.

A subscription on a node that no executor spins still receives: the middleware puts each
sample in the reader's history (its own thread), and nothing wakes the Python thread.
The owner takes what is waiting when it wants it, with the same call an rclpy executor
makes for a ready subscription. The recorder drains its readers every few milliseconds
this way; the controller its look-ahead of references (published 500 samples ahead, so
always waiting when needed).
"""

from __future__ import annotations

from rclpy.node import Node


def _never_called(_data) -> None:
    raise AssertionError("a polled subscription is taken from, never called back")


class PolledSubscriptions:
    """A helper node, never added to an executor, for raw subscriptions.

    It is ``<owner>_intake`` in the owner's namespace, whatever the owner is called after
    remapping (``__node:=x`` makes it ``x_intake``), and reads the topics the owner's names
    resolve to, the owner's remaps included: the helper takes no command-line arguments of
    its own, so a global ``__node:=x`` cannot give it the owner's name as well.
    """

    def __init__(self, owner: Node) -> None:
        self._owner = owner
        self._node = Node(f"{owner.get_name()}_intake", namespace=owner.get_namespace(),
                          context=owner.context, use_global_arguments=False,
                          start_parameter_services=False)

    @property
    def node(self) -> Node:
        return self._node

    def create(self, msg_type, topic: str, qos) -> PolledSubscription:
        resolved = self._owner.resolve_topic_name(topic)
        return PolledSubscription(self._node.create_subscription(msg_type, resolved, _never_called, qos,
                                                                 raw=True))

    def destroy(self) -> None:
        self._node.destroy_node()


class PolledSubscription:
    def __init__(self, subscription) -> None:
        self.subscription = subscription

    def take(self):
        """(serialized bytes, message info) of the oldest waiting message, or None."""
        with self.subscription.handle:
            return self.subscription.handle.take_message(self.subscription.msg_type, True)

    def get_publisher_count(self) -> int:
        return self.subscription.get_publisher_count()
