"""The controller's part of a tick of the composed real-time loop (no rclpy here).

In its own process the controller node answers /joint_states and /grf messages; composed
with the plant (``control_loop``), the loop thread hands it sample k directly and applies
the effort it returns. The rules are the session's, so both hostings answer the same
samples the same way:

* the reference for sample k comes from the window the executor thread fills
  (:class:`stack_common.handover.ReferenceWindow`); realtime never waits for it: a sample
  without its reference is not answered (the plant holds the newest command, a late
  command), is counted ``missing_reference`` when the next sample supersedes it, and after
  ``state_timeout_s`` with no answered sample the watchdog's zero effort applies, as in
  the standalone node;
* lockstep (no deadline) and sample 0 in either mode (the start-up hand-shake) wait for
  the reference up to ``reference_timeout_s`` (``startup_timeout_s`` for sample 0), then
  the sample is answered with zero effort, as the standalone node's watchdog does;
* a parameter set made on the executor thread is applied at the start of the next tick;
* realtime, the first period waits until the references reach ``start_lookahead``
  samples past sample 0 (at most ``startup_timeout_s``): a reference node slow to start
  would leave the first samples unanswered; from then on it keeps its own look-ahead.
"""

from __future__ import annotations

import time

from stack_common.conversions import GrfSample, JointSample, ReferenceSample
from stack_common.handover import LatestValue, ReferenceWindow
from stack_common.plant_run import PlantSample
from stack_contract.names import stamp_ns

from .report import ControllerCounters
from .session import Answer, ControllerSession

# A wait that ends exactly at the session's timeout would find it not yet exceeded.
_PAST_TIMEOUT_S = 0.001
_WAIT_SLICE_S = 0.1  # how often a long wait checks whether the process is stopping


class LoopController:
    def __init__(self, session: ControllerSession, counters: ControllerCounters, references: ReferenceWindow,
                 parameter_sets: LatestValue, *, clock=time.monotonic, should_stop=lambda: False) -> None:
        self.session = session
        self.counters = counters
        self.references = references
        self.parameter_sets = parameter_sets
        self._clock = clock
        self._should_stop = should_stop  # a wait for a reference ends early when the process stops

    start_lookahead = 0  # samples past sample 0 the first realtime period waits for (0: none)
    lookahead_waited_s = 0.0  # how long it waited, from the first ask
    lookahead_in_time = True  # whether the references came within startup_timeout_s
    _lookahead_asked: float | None = None

    def lookahead_ready(self, last_k: int | None) -> bool:
        """Polled before the first realtime period (a rig-paced loop asks at each rig state):
        True once the references reach ``start_lookahead`` samples past sample 0 (the trial's
        last at most; they arrive in order, so with the target's in, every one before it is),
        or once ``startup_timeout_s`` has passed since the first ask (``lookahead_in_time``
        then False: the loop runs without them, a missing one counted as ever)."""
        now = self._clock()
        if self._lookahead_asked is None:
            self._lookahead_asked = now
        self.lookahead_waited_s = now - self._lookahead_asked
        target = self.start_lookahead if last_k is None else min(self.start_lookahead, last_k)
        if target <= 0 or self.references.get(target) is not None:
            return True
        self.lookahead_in_time = self.lookahead_waited_s < self.session.startup_timeout_s
        return not self.lookahead_in_time

    def wait_for_lookahead(self, last_k: int | None) -> None:
        """:meth:`lookahead_ready`, blocking (the sim's loop); ends early when the process stops."""
        while not self.lookahead_ready(last_k) and not self._should_stop():
            self.references.wait_for(self.references.newest + 1, _WAIT_SLICE_S)

    def answer(self, sample: PlantSample, wait: bool) -> Answer | None:
        """The answer to sample k (an effort to apply), or None: nothing new to apply.

        ``wait``: lockstep or the hand-shake, may wait for the reference (see the module)."""
        session = self.session
        params = self.parameter_sets.take()
        if params is not None:
            session.update_parameters(params)
        now = self._clock()
        k = sample.k
        rate = session.rate_hz
        ns = stamp_ns(k, rate)
        # The plant's own sample, in this process: its stamp is the clock. A rig's states lost
        # in a burst make k jump past the bound a topic's stamp is held to, and the next five
        # samples were rejected as from the future (and left unanswered).
        session.clock.follow(ns, now)
        reference = self.references.get(k)
        if reference is not None:  # sample k's own: within the window the executor checked
            session.on_reference(ReferenceSample(k, reference), now)
        state = sample.state
        rejected = session.on_grf(GrfSample(k, ns, sample.grf[0], sample.grf[1]), now)
        answer, more = session.on_state(JointSample(k, ns, state[0:3], state[3:6], sample.effort), now)
        rejected += more
        if rejected:
            self.counters.report(rejected)
        while answer is None and wait and session.pending is not None and not self._should_stop():
            answer = self._wait_for_reference(k)
        if answer is None:
            answer = self._watchdog(self._clock())
        return answer

    def _wait_for_reference(self, k: int) -> Answer | None:
        session = self.session
        timeout = session.params.node["reference_timeout_s"] if session.last_answered >= 0 \
            else session.startup_timeout_s
        remaining = session.pending_since + timeout + _PAST_TIMEOUT_S - self._clock()
        reference = self.references.wait_for(k, min(remaining, _WAIT_SLICE_S))
        if reference is None:
            return self._watchdog(self._clock())  # zero effort, counted, once the wait is over
        session.on_reference(ReferenceSample(k, reference), self._clock())
        return session.try_step(self._clock())

    def _watchdog(self, now: float) -> Answer | None:
        answer, rejected, message = self.session.watchdog(now)
        if rejected:
            self.counters.report(rejected)
        if message is not None:
            self.counters.watchdog_said(message)
        return answer
