"""The real-time loop: the plant and the controller stepped in one thread (no rclpy here).

As ros2_control's controller manager runs read() → update() → write() for the hardware
and its controllers in one real-time thread, each tick here is

1. read: sample k from the plant (:meth:`sim_node.session.SimSession.sample`);
2. update: the controller's answer to it (:meth:`controller_node.composed.LoopController.answer`);
3. write: the effort applied to the plant, which integrates the period (sample k + 1);
4. ``pace(k)``: sample k's /clock published here (the reference node follows it, and the
   loop needs its references: they must not wait behind the observers);
5. the sample and the answer handed to the observers' outbox
   (:class:`stack_common.handover.ObserverOutbox`): the /joint_states, /grf,
   /effort_controller/commands and /controller/state messages are published off this
   thread, after the effort is applied, and never delay it.

State → command latency is 1–3 (the plant's measurement in hand → the command applied),
on the same terms as the standalone sim's (its state published → the command arrived).
Sample 0 is the start-up hand-shake: it waits for its reference (up to the controller's
``startup_timeout_s``), and its latency is ``first_answer_ms``. Then, in realtime, the
loop waits until the references reach the controller's ``start_lookahead`` samples ahead
(:meth:`LoopController.wait_for_lookahead`) and the fixed-rate loop
(:class:`stack_common.fixed_rate.FixedRateLoop`, the sim's overrun policy) runs a tick per
period; in lockstep the ticks follow one another at once, each sample waiting for its
reference as the standalone controller does.

A tick whose sample the controller could not answer (its reference missing) applies the
newest effort again and counts a late command, as the standalone plant does when no
command arrived in a period.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from controller_node.composed import LoopController
from sim_node.session import SimSession
from stack_common.fixed_rate import FixedRateLoop, Overrun
from stack_common.handover import ObserverOutbox

# A tick's timestamps (record_profile): its deadline, then after each stage of step().
PROFILE_POINTS = ("deadline", "woke", "read", "answered", "integrated", "handed_over")


class ControlLoop:
    def __init__(self, plant: SimSession, controller: LoopController, outbox: ObserverOutbox,
                 observe_sample: Callable, observe_answer: Callable, *, realtime: bool, rate_hz: float,
                 overrun: Overrun, pace: Callable[[int], None] | None = None, clock_ns=time.monotonic_ns,
                 sleep=time.sleep, perf=time.perf_counter) -> None:
        self.plant = plant
        self.controller = controller
        self.outbox = outbox
        self._observe_sample = observe_sample
        self._observe_answer = observe_answer
        self._pace = pace
        self.realtime = realtime
        self.rate_hz = rate_hz
        self.overrun = overrun
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._perf = perf
        self.held = np.zeros(3)  # the effort in force: the newest answer's
        self.fixed_rate: FixedRateLoop | None = None
        self.on_tick: Callable[[int], None] | None = None  # a test's probe, after each tick
        self.on_realtime_start: Callable[[], None] | None = None
        self.profile: np.ndarray | None = None  # (n, len(PROFILE_POINTS)): perf_counter s per tick

    def record_profile(self, max_ticks: int) -> None:
        """Keep each tick's timestamps (PROFILE_POINTS) for the first ``max_ticks`` ticks."""
        self.profile = np.full((max_ticks, len(PROFILE_POINTS)), np.nan)
        self._profiled = 0

    def profiled_ticks(self) -> np.ndarray:
        if self.profile is None:
            return np.empty((0, len(PROFILE_POINTS)))
        return self.profile[:self._profiled]

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """The loop thread's body: sample 0 (the hand-shake), then a tick per period until the
        plant's run is complete or ``should_stop()``."""
        run = self.plant.run
        run.begin(self._perf())
        self.step(wait=True)
        if self.realtime:
            n = self.plant.n_samples
            self.controller.wait_for_lookahead(None if n is None else n - 1)
            self.fixed_rate = FixedRateLoop(self.rate_hz, self.overrun, clock_ns=self._clock_ns,
                                            sleep=self._sleep)
            self.fixed_rate.start()  # sample 0 is answered: sample 1 now
            if self.on_realtime_start is not None:
                self.on_realtime_start()
        while not self.plant.complete and not should_stop():
            deadline = None
            if self.fixed_rate is not None:
                tick = self.fixed_rate.next()
                run.missed_periods = self.fixed_rate.missed_periods
                run.tick_was_late(tick.wake_lateness_ns * 1e-9)
                deadline = tick.deadline_ns * 1e-9  # perf_counter and monotonic_ns: CLOCK_MONOTONIC
            self.step(wait=not self.realtime, deadline=deadline)

    def step(self, wait: bool, deadline: float | None = None) -> None:
        """One tick: read sample k, answer it, apply the answer (sample k + 1), hand both to
        the observers."""
        run = self.plant.run
        t_read = self._perf()
        sample = self.plant.sample()
        t_sampled = self._perf() if self.profile is not None else 0.0
        answer = self.controller.answer(sample, wait)
        if answer is None:
            run.late_commands += 1
        else:
            self.held = answer.effort
        t_applied = self._perf()
        self.plant.advance(self.held)  # write: the command applied, the plant's period integrated
        if answer is not None:
            run.commands_received += 1
            if answer.k is not None:
                since = run.started_at if sample.k == 0 else t_read  # sample 0: the hand-shake
                run.answered_after(sample.k, t_applied - since)
                self.controller.counters.latency.add(t_applied - t_read)
            self.controller.counters.commands.tick()
            run.trial_clock_starts(t_applied)
        t_advanced = self._perf() if self.profile is not None else 0.0
        if self._pace is not None:
            self._pace(sample.k)
        self.outbox.put(self._observe_sample, sample)
        if answer is not None:
            self.outbox.put(self._observe_answer, answer)
        if self.profile is not None and self._profiled < len(self.profile):
            self.profile[self._profiled] = (np.nan if deadline is None else deadline, t_read, t_sampled,
                                            t_applied, t_advanced, self._perf())
            self._profiled += 1
        if self.on_tick is not None:
            self.on_tick(sample.k)
