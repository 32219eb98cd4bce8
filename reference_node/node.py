"""reference_node: the desired gait qd(t), the bundled CSU data or a user CSV.

Publishes one /reference message per control sample, stamped t_k, ``lookahead``
samples ahead of the plant (it follows /clock, or /joint_states for a plant that
publishes no clock), on a transient-local topic: the controller always has the
reference for the sample it is about to answer, so the reference stays off the
lockstep critical path. Values come from :meth:`GaitReference.sample` at t_k = k / rate,
bit-identical to the offline loop's grid. The gait is loaded by the core's rules
(``prosthesis_core.gait``): a file covering the trial (``duration_s``) is followed as
given and published up to its last row; a shorter one, or one with ``gait_period_s``,
is looped. The log and /diagnostics say which.

A followed stamp more than ``lookahead`` samples (plus the wall time since the newest one)
ahead of the newest is from the future (``stack_contract.freshness``): rejected, counted
in /diagnostics, it does not move what is published. A plant cannot honestly be that far
ahead in one message: its controller would already be short of references.
"""

from __future__ import annotations

import json
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from prosthesis_core.bounds import RATE_HZ, TRIAL_DURATION_S, Bound
from prosthesis_core.gait import GAIT_PERIOD_S, GaitFileError, load_gait
from prosthesis_core.plant import last_sample_time, sample_time
from stack_common import contract as c
from stack_common.conversions import reference_cdr, sample_from_ns
from stack_common.diagnostics import OK, WARN, RateMeter, RejectCounter, diagnostic_cdr
from stack_common.parameters import FIFO_PRIORITY, WAIT_FOR_SUBSCRIBERS, Spec, declare, integer_at_least
from stack_common.ros_time import DISCOVERY_SETTLE_S, set_fifo_priority, steady_clock
from stack_contract.cdr import CdrError, read_clock, read_joint_state
from stack_contract.freshness import PlantClock
from stack_contract.names import stamp_ns
from stack_contract.rules import MALFORMED

FOLLOW_TOPICS = (c.CLOCK, c.JOINT_STATES)
BURST_PERIOD_S = 0.002  # catching up on the look-ahead: max_burst samples this often
REFERENCE_SPECS = (  # all read-only: a run's reference is fixed (restart the node to change it)
    Spec("gait_csv", "", "desired gait CSV (\"\": the bundled CSU gait)", read_only=True),
    Spec("gait_period_s", 0.0, "loop gait_csv at this period (a recording of whole strides)", GAIT_PERIOD_S,
         read_only=True),
    Spec("duration_s", 4.0, "the trial the reference must cover: a file reaching its last sample is "
         "followed as given (and published up to its last row), a shorter one looped", TRIAL_DURATION_S,
         read_only=True),
    Spec("rate_hz", c.DEFAULT_RATE_HZ, "sample rate: reference k is for t_k = k / rate_hz", RATE_HZ,
         read_only=True),
    Spec("lookahead", 500, "samples published ahead of the plant's newest sample",
         Bound(1, c.REFERENCE_QOS.depth - 1, "samples", "below the /reference history depth "
               f"({c.REFERENCE_QOS.depth}), or a late reader loses references", integer=True),
         read_only=True),
    Spec("follow_topic", c.CLOCK, "the plant's topic that says its newest sample", choices=FOLLOW_TOPICS,
         read_only=True),
    # At most this many samples per callback: the initial look-ahead goes out in paced
    # bursts. 500 at once overran the readers' shared-memory queues (the lost samples then
    # waited seconds for the reliability protocol's repair: sample 0 of the trial unanswered).
    Spec("max_burst", 25, "at most this many references per burst (every 2 ms while catching up)",
         Bound(1, 1000, "samples", "bursts of 500 overran the readers' shared-memory queues; 25 do not",
               integer=True), read_only=True),
    # Matched readers of /reference before the first sample (controller, recorder), plus a
    # settle time: a transient-local late joiner gets the history only via the reliability
    # protocol's repair, seconds later, and may lose what the history no longer holds.
    # Above 0 it also waits for the plant's writer on follow_topic: a reader matched after the
    # plant has passed the look-ahead would hear nothing more in lockstep (the plant waits for
    # the reference it lacks), and the controller's reference timeout would cut the samples.
    Spec("wait_for_subscribers", 0, "matched readers of /reference (and, above 0, the plant's writer on "
         "follow_topic) before the first sample",
         WAIT_FOR_SUBSCRIBERS, read_only=True),
    # The controller needs every reference before its sample: beside a real-time loop on the
    # same cores, at normal priority this node fell behind the loop (the loop's window
    # reaching no further than the sample before the one it was answering), and samples went
    # unanswered by the thousand in every rig run; below the loop's priority, none did.
    Spec("fifo_priority", 0, "> 0: SCHED_FIFO at this priority from the first sample on (launch.sh: "
         "composed: two below the loop's)", FIFO_PRIORITY, read_only=True),
    Spec("settle_s", DISCOVERY_SETTLE_S, "after the readers matched, wait this long before sample 0",
         Bound(0.0, 60.0, "s", "discovery's other side settles within tenths of a second"),
         read_only=True),
)
REFERENCE_DEFAULTS = {spec.name: spec.default for spec in REFERENCE_SPECS}


class ReferenceConfig:
    def __init__(self, values: dict) -> None:
        rate = values["rate_hz"]
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
            raise ValueError(f"rate_hz must be a number > 0, got {rate!r}")
        lookahead = values["lookahead"]
        depth = c.REFERENCE_QOS.depth
        if isinstance(lookahead, bool) or not isinstance(lookahead, int) or not 1 <= lookahead < depth:
            raise ValueError(f"lookahead must be an integer in [1, {depth - 1}], got {lookahead!r}")
        self.max_burst = integer_at_least("max_burst", values["max_burst"], 1)
        if values["follow_topic"] not in FOLLOW_TOPICS:
            raise ValueError(f"follow_topic must be one of {FOLLOW_TOPICS}, got {values['follow_topic']!r}")
        period = values["gait_period_s"]  # ranges checked by the parameters' specs
        try:
            self.gait = load_gait(values["gait_csv"] or None, period_s=float(period) if period else None,
                                  last_sample_s=last_sample_time(float(values["duration_s"]), float(rate)))
        except GaitFileError as exc:
            raise ValueError(str(exc)) from None
        self.rate_hz = float(rate)
        self.last_k = self.gait.last_sample(self.rate_hz)  # None: a loop, published without end
        self.lookahead = lookahead
        self.follow_topic = values["follow_topic"]


class ReferenceNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(c.REFERENCE_NODE, **c.with_own_clock(kwargs))
        values = declare(self, REFERENCE_SPECS)
        self.config = ReferenceConfig(values)
        self.next_k = 0
        self.target_k = -1  # publish up to this sample, max_burst at a time
        self.newest_plant_k = -1
        self.plant_clock = PlantClock(self.config.lookahead / self.config.rate_hz)
        self.rejects = RejectCounter(self.get_logger().warning)
        self.published = RateMeter()
        self.pub = self.create_publisher(JointTrajectory, c.REFERENCE, c.REFERENCE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, c.DIAGNOSTICS, c.DIAGNOSTICS_QOS)
        # Serialized in and out (stack_contract.cdr), off rclpy's message conversion.
        if self.config.follow_topic == c.CLOCK:
            follow = (Clock, c.CLOCK, lambda data: self._follow(data, read_clock), c.CLOCK_QOS)
        else:
            follow = (JointState, c.JOINT_STATES,
                      lambda data: self._follow(data, lambda d: read_joint_state(d).stamp_ns), c.STATE_QOS)
        self._sub_follow = self.create_subscription(*follow, raw=True)
        self.create_timer(0.5, self._publish_diagnostics, clock=steady_clock())
        self._need = values["wait_for_subscribers"]
        self._fifo_priority = int(values["fifo_priority"])
        self._settle_s = values["settle_s"]
        self._matched_at = None
        self.started = False
        self._start_timer = self.create_timer(0.005, self._try_start, clock=steady_clock())
        self.get_logger().info(f"gait: {self.config.gait.provenance.describe()}")
        self.get_logger().info(f"{self.config.lookahead} samples ahead of {self.config.follow_topic}")

    def _try_start(self) -> None:
        now = time.monotonic()
        if self._matched_at is None:
            if self.pub.get_subscription_count() < self._need or (
                    self._need and self._sub_follow.get_publisher_count() < 1):
                return
            self._matched_at = now
        if now - self._matched_at < (self._settle_s if self._need else 0.0):
            return
        self._start_timer.cancel()
        self.started = True
        set_fifo_priority(self._fifo_priority, self.get_logger().warning, whole_process=True)
        self._aim(max(self.newest_plant_k, 0) + self.config.lookahead - 1)
        self._catch_up = self.create_timer(BURST_PERIOD_S, self._publish_burst, clock=steady_clock())
        self._publish_burst()

    def _follow(self, data: bytes, read_stamp_ns) -> None:
        try:
            ns = read_stamp_ns(data)
        except CdrError as exc:
            self.rejects.reject(MALFORMED, f"{self.config.follow_topic}: {exc}")
            return
        k = sample_from_ns(ns, self.config.rate_hz)
        future = self.plant_clock.offer(stamp_ns(k, self.config.rate_hz), time.monotonic(),
                                        f"{self.config.follow_topic} of sample {k}")
        if future is not None:
            self.rejects.reject(future.reason, future.detail)
            return
        if k > self.newest_plant_k:
            self.newest_plant_k = k
            self._aim(k + self.config.lookahead)
            if self.started:
                self._publish_burst()

    def _aim(self, k: int) -> None:
        """Publish up to sample k; a file followed as given ends with its last row."""
        if self.config.last_k is not None:
            k = min(k, self.config.last_k)
        self.target_k = max(self.target_k, k)

    def _publish_burst(self) -> None:
        """The next samples up to ``target_k``, at most ``max_burst`` of them; the catch-up
        timer runs only while samples are left."""
        rate = self.config.rate_hz
        gait = self.config.gait
        last_k = min(self.target_k, self.next_k + self.config.max_burst - 1)
        while self.next_k <= last_k:
            k = self.next_k
            self.pub.publish(reference_cdr(k, rate, gait.sample(sample_time(k, rate))))
            self.published.tick()
            self.next_k += 1
        if self.next_k > self.target_k:
            self._catch_up.cancel()
        elif self._catch_up.is_canceled():
            self._catch_up.reset()

    def _publish_diagnostics(self) -> None:
        values = {"rate_hz": f"{self.published.rate():.1f}", "published": self.published.count,
                  "next_sample": self.next_k, "plant_sample": self.newest_plant_k,
                  "lookahead": self.config.lookahead,
                  "gait": json.dumps(self.config.gait.provenance.to_dict()),
                  **self.rejects.values()}
        level, message = OK, "publishing ahead"
        if self.rejects.total:
            level, message = WARN, f"{self.rejects.total} followed message(s) rejected"
        self.pub_diag.publish(diagnostic_cdr(self.get_clock().now().nanoseconds, c.REFERENCE_NODE, level,
                                             message, values))


def main(args=None) -> int:
    from stack_common.node_main import run_node

    return run_node(ReferenceNode, args)


if __name__ == "__main__":
    sys.exit(main())
