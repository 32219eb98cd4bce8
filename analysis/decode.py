"""A bag chunk's messages decoded topic by topic with the contract's batch readers.

Every message of a contract topic is judged by :mod:`stack_contract.samples`, the
rules the nodes apply: a message the nodes would reject is counted here under the
same reason and not used. Each topic's messages of a chunk are decoded in one batch.
Stamps from the future are judged as the controller judges them
(:class:`FutureStamps`, :mod:`stack_contract.freshness`), the bag's log times (the
recorder's reception times) standing for the controller's wall clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from stack_contract import cdr, samples
from stack_contract.freshness import PlantClock
from stack_contract.names import (
    CLOCK,
    COMMANDS,
    CONTROLLER_STATE,
    DIAGNOSTICS,
    GRF,
    JOINT_STATES,
    REFERENCE,
)
from stack_contract.rules import REFERENCE_WINDOW_SAMPLES
from stack_contract.topics import TOPIC_TYPES

from .bag import BagError, ChunkMessages
from .pairing import PAIRING_WINDOW

CONTRACT = TOPIC_TYPES  # topic -> message type
BATCH_READERS = {
    JOINT_STATES: samples.joint_states_from_cdr_many,
    GRF: samples.grfs_from_cdr_many,
    REFERENCE: samples.references_from_cdr_many,
    CONTROLLER_STATE: samples.controller_states_from_cdr_many,
    COMMANDS: samples.commands_from_cdr_many,
    CLOCK: samples.clocks_from_cdr_many,
}


class TrialError(BagError):
    """The bag is readable but is not a trial this analysis understands."""


@dataclass
class Rejections:
    """Messages that could not be used, counted by topic and reason (the first detail kept)."""

    counts: dict[str, int] = field(default_factory=dict)
    first_detail: dict[str, str] = field(default_factory=dict)

    def add(self, topic: str, reason: str, detail: str = "", n: int = 1) -> None:
        key = f"{topic}: {reason}"
        self.counts[key] = self.counts.get(key, 0) + n
        if detail:
            self.first_detail.setdefault(key, detail)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def describe(self) -> str:
        return "; ".join(f"{key} ×{n}" + (f" (first: {self.first_detail[key]})" if key in self.first_detail
                                           else "")
                         for key, n in sorted(self.counts.items()))


class TopicBatch(NamedTuple):
    topic: str
    batch: samples.Batch
    times_s: np.ndarray  # (m,) log time of each valid row, s


class TopicDecoder:
    """Turns chunks into (topic, batch) pairs of valid samples; counts every message.

    A contract topic recorded with another message type or encoding is a
    :class:`TrialError` (the bag is not this stack's); other topics are counted only.
    """

    def __init__(self, path) -> None:
        self.path = path
        self.topic_counts: dict[str, int] = {}
        self.rejections = Rejections()
        self.diagnostics: dict[str, dict] = {}  # node -> {level, message, key: value} of its last status
        self._checked: set[str] = set()

    def decode(self, chunk: ChunkMessages) -> list[TopicBatch]:
        out = []
        for channel in chunk.channels:
            name = channel.topic.name
            self.topic_counts[name] = self.topic_counts.get(name, 0) + len(channel.offsets)
            if name not in CONTRACT:
                continue
            self._check_type(channel.topic)
            if name == DIAGNOSTICS:
                self._diagnostics(chunk, channel)
                continue
            batch = BATCH_READERS[name](chunk.buffer, channel.offsets, channel.lengths)
            for _, exc in batch.rejected:
                self.rejections.add(name, exc.reason, exc.detail)
            if name not in (CLOCK, COMMANDS):  # validated and counted; nothing more of them is used
                out.append(TopicBatch(name, batch, channel.log_times[batch.index] * 1e-9))
        return out

    def _check_type(self, topic) -> None:
        if topic.name in self._checked:
            return
        expected = CONTRACT[topic.name]
        if topic.msgtype != expected:
            raise TrialError(f"{self.path}: topic {topic.name} has message type '{topic.msgtype}', "
                             f"the contract (INTERFACES.md) says {expected}")
        if topic.encoding != "cdr":
            raise TrialError(f"{self.path}: topic {topic.name} is encoded as '{topic.encoding}', "
                             "only ROS 2 'cdr' is supported")
        self._checked.add(topic.name)

    def _diagnostics(self, chunk: ChunkMessages, channel) -> None:
        for i in range(len(channel.offsets)):
            try:
                msg = cdr.read_diagnostic_array(chunk.payload(channel, i))
            except cdr.CdrError as exc:
                self.rejections.add(DIAGNOSTICS, samples.MALFORMED, str(exc))
                continue
            for status in msg.status:
                self.diagnostics[status.name] = {"level": status.level, "message": status.message,
                                                 **dict(status.values)}


class FutureStamps:
    """The future-stamp rule (``stack_contract.freshness``) on a bag's batches: /joint_states
    is the plant's clock (offered in log-time order); a message stamped more than
    :data:`PAIRING_WINDOW` samples ahead of it (plus the log time since) is rejected
    (``future_stamp``, counted in ``rejections``) and dropped before pairing: it moves
    nothing. A chunk's states are offered before its other topics.

    The bound is the pairer's window, not the nodes' FUTURE_BOUND_S: the recorder reads each
    topic on its own, so in a bag one topic's messages can run far ahead of another's (a
    lockstep run faster than real time, a niced recorder: 540 real GRFs and controller
    states of one run were beyond 50 ms by log time). Within the window the pairer puts
    every message with its sample whatever the order; beyond it a stamp would close every
    pending sample (a GRF stamped 100 s ahead made the rest of the bag late)."""

    def __init__(self, rejections: Rejections, rate_hz: float) -> None:
        self.rejections = rejections
        self.clock = PlantClock(PAIRING_WINDOW / rate_hz)
        self.reference_window_s = max(REFERENCE_WINDOW_SAMPLES, PAIRING_WINDOW) / rate_hz

    def filter(self, batches: list[TopicBatch]) -> list[TopicBatch]:
        ordered = sorted(batches, key=lambda b: b.topic != JOINT_STATES)  # stable: states first
        out = []
        for topic, batch, times in ordered:
            if topic == JOINT_STATES:
                ok, rejected = self.clock.offer_many(batch.stamp_ns, times, topic)
            elif topic == CONTROLLER_STATE:  # t_s, the sample it answers
                stamps = np.rint(batch.values[:, 0] * 1e9).astype(np.int64)
                ok, rejected = self.clock.check_many(stamps, times, topic)
            else:
                bound = self.reference_window_s if topic == REFERENCE else None
                ok, rejected = self.clock.check_many(batch.stamp_ns, times, topic, bound)
            for _, exc in rejected:
                self.rejections.add(topic, exc.reason, exc.detail)
            if rejected:
                batch = samples.Batch(batch.index[ok], batch.stamp_ns[ok], batch.values[ok],
                                      batch.present[ok], batch.rejected)
                times = times[ok]
            out.append(TopicBatch(topic, batch, times))
        return out
