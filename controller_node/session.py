"""What the controller node decides, kept apart from ROS (no rclpy here).

The session pairs each validated state with the GRF and the reference of the same
sample index, steps the core's AdaptiveImpedanceController once per sample, and
guarantees the effort it returns is finite and within ``effort_limit``:

* a state for a sample already answered is a duplicate (the plant re-sent it):
  the last command is returned again, the controller is not stepped twice;
* an older state is out of order, one older than the newest stamp by more than
  ``max_state_age_s`` is stale: both rejected;
* a state superseded before its GRF (or reference) arrived is rejected as
  ``missing_grf`` (``missing_reference``);
* a state or GRF stamped from the future (more than ``FUTURE_BOUND_S``, plus the wall
  time since the plant's newest state, ahead of it; a reference more than
  ``REFERENCE_WINDOW_SAMPLES`` ahead) is rejected and moves nothing: not the freshness
  clock that judges states stale, not what is kept (``stack_contract.freshness``);
* no valid state for ``state_timeout_s`` (wall time): zero effort, and it says so;
* a state waiting longer than ``reference_timeout_s`` for its GRF or reference is dropped
  with zero effort; for sample 0 (the stack still coming up, e.g. a reader that discovered
  its writer late) the wait is ``startup_timeout_s``;
* a non-finite effort (the core's state went non-finite): zero effort, and the reference
  model and p̂ restart from their initial values (qr = qd, p̂ = p̂(0)).

Zero effort, whatever its cause, is never latched: the session resumes by itself once valid
input returns. After a plant that went silent (the watchdog, a sample left unanswerable) the
next valid sample is answered by the controller again; after input the session rejected
during the episode, or a non-finite effort, only once ``hold_off_samples`` valid samples in
a row have come (``RECOVERY_HOLD_OFF_S`` of samples: 10 at 1 kHz), each answered with zero
effort. The hold-off is short on purpose: zero effort is itself a disturbance this
controller does not ride out for long (measured with the paper's gains on the nominal
plant, the effort clamped to effort_limit: two samples of zero effort at t = 0.313 s or
1.5 s made the hip run beyond ±0.5 m ~0.25 s later, one did not; a test in
``test_no_input_poisons_the_future.py``). A zero-effort episode is counted (``zero_effort_events``, by cause)
once the plant is seen still sending during it: the watchdog that fires after the plant's
last sample, at the end of every run, is not one.
"""

from __future__ import annotations

import math

import numpy as np

from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig
from prosthesis_core.gains_file import ControllerParameters
from prosthesis_core.model import grf_joint_torque
from prosthesis_core.params import LegParams
from stack_contract.freshness import PlantClock
from stack_contract.names import stamp_ns
from stack_contract.rules import FUTURE_BOUND_S, FUTURE_STAMP, REFERENCE_WINDOW_SAMPLES

OUT_OF_ORDER = "out_of_order"
STALE = "stale"
MISSING_GRF = "missing_grf"
MISSING_REFERENCE = "missing_reference"
DUPLICATE = "duplicate"
CONTROLLER_FAULT = "controller_fault"

# Why the effort went to zero (the keys of zero_effort_events).
WATCHDOG = "watchdog"  # no valid state for state_timeout_s
UNANSWERABLE = "unanswerable"  # a state whose GRF or reference never came
NON_FINITE_EFFORT = "non_finite_effort"

KEEP_SAMPLES = REFERENCE_WINDOW_SAMPLES  # GRFs and references kept ahead of the current sample
STARTUP_TIMEOUT_S = 30.0  # the first sample's wait for its GRF and reference
# After rejected input or a fault, zero effort ends after this long of valid samples in a row
# (sample time; see the module docstring for why it is short).
RECOVERY_HOLD_OFF_S = 0.01


def controller_config(params: ControllerParameters, model: LegParams) -> ControllerConfig:
    return ControllerConfig(gains=params.gains, impedance=params.impedance, model=model,
                            rate_hz=params.node["rate_hz"])


class Answer:
    """An effort to publish for sample ``k`` (None: a watchdog command), with the
    controller's internals when it stepped."""

    __slots__ = ("k", "effort", "monitor", "te_hat", "stepped", "clamped", "zeroed")

    def __init__(self, k, effort, monitor=None, te_hat=None, stepped=False, clamped=False, zeroed=False):
        self.k = k
        self.effort = effort
        self.monitor = monitor
        self.te_hat = te_hat
        self.stepped = stepped  # the sample was computed (monitor and te_hat hold it)
        self.clamped = clamped
        self.zeroed = zeroed  # zero effort instead of the controller's (a fault or its hold-off)


class ControllerSession:
    def __init__(self, params: ControllerParameters, model: LegParams = LegParams()) -> None:
        self.model = model
        self.params = params
        self.controller = AdaptiveImpedanceController(controller_config(params, model))
        self._use_limit(params)
        self._geometry = self.controller.config.geometry()
        self.last_answered = -1
        self.last_effort = np.zeros(3)
        self.newest_ns = None
        self.pending = None  # a JointSample waiting for its GRF / reference
        self.pending_since = 0.0
        self.grf: dict[int, tuple[float, float]] = {}
        self.references: dict[int, np.ndarray] = {}
        self.last_valid_time = None  # wall time of the last answered state (arms the watchdog)
        self.last_watchdog_time = None
        self.clock = PlantClock(FUTURE_BOUND_S)  # the plant's clock, as its states say it
        self.adaptation_active_samples = 0
        self.clamped_samples = 0
        self.startup_timeout_s = STARTUP_TIMEOUT_S
        # Zero effort: why now (None: the controller's effort goes out), and the run's record.
        self.zeroed: str | None = None
        self._zero_cause = ""
        self._episode_counted = False
        self._distrust = False  # the episode saw rejected input or a fault: hold off before resuming
        self._valid_run = 0  # valid samples answered in a row since the effort went to zero
        self.hold_off_samples = max(1, round(RECOVERY_HOLD_OFF_S * self.rate_hz))
        self.zero_effort_events: dict[str, int] = {}
        self.zero_effort_last = ""  # the last counted episode, in words
        self.zero_effort_samples = 0  # samples answered with zero effort
        self.recoveries = 0

    # --- parameters ---------------------------------------------------------------------
    def update_parameters(self, params: ControllerParameters) -> None:
        """New gains/limits; the controller keeps its state (ε, ε̇, p̂)."""
        old = self.controller
        self.controller = AdaptiveImpedanceController(controller_config(params, self.model))
        self.controller.deviation = old.deviation
        self.controller.p_hat = old.p_hat
        self.controller.steps = old.steps
        self.params = params
        self._use_limit(params)
        self.hold_off_samples = max(1, round(RECOVERY_HOLD_OFF_S * self.rate_hz))

    def _use_limit(self, params: ControllerParameters) -> None:
        # The array clips; the floats are for the per-step check (no numpy reduction).
        self._limit = np.array(params.node["effort_limit"])
        self._limit_values = tuple(self._limit.tolist())

    @property
    def rate_hz(self) -> float:
        return self.params.node["rate_hz"]

    # --- inputs: each returns (answer or None, [(reason, detail) rejections]) ---------------
    def on_state(self, sample, now: float, ready: bool = True):
        future = self.clock.offer(sample.stamp_ns, now, f"state of sample {sample.k}")
        if future is not None:
            self.state_rejected()
            return None, [(FUTURE_STAMP, future.detail)]
        self._plant_sending()
        rejected = []
        if sample.k == self.last_answered:
            return Answer(sample.k, self.last_effort.copy()), [(DUPLICATE, f"sample {sample.k} again: "
                                                                "last command re-sent")]
        if sample.k < self.last_answered or (self.pending is not None and sample.k < self.pending.k):
            self._input_rejected()
            return None, [(OUT_OF_ORDER, f"state of sample {sample.k} after sample "
                           f"{max(self.last_answered, self.pending.k if self.pending else -1)}")]
        self._saw_stamp(sample.stamp_ns)
        age = (self.newest_ns - sample.stamp_ns) * 1e-9
        if age > self.params.node["max_state_age_s"]:
            self._input_rejected()
            return None, [(STALE, f"state of sample {sample.k} is {age:.4f} s older than the newest "
                           f"stamp (max_state_age_s {self.params.node['max_state_age_s']:g})")]
        if self.pending is not None and self.pending.k != sample.k:
            rejected.append(self._drop_pending(f"superseded by sample {sample.k}"))
        if self.pending is None or self.pending.k != sample.k:
            self.pending = sample
            self.pending_since = now
        return self.try_step(now, ready), rejected

    def state_rejected(self) -> None:
        """A state the contract (or this session) rejected: the plant is still sending, and
        the valid samples in a row start over."""
        self._plant_sending()
        self._input_rejected()

    def _input_rejected(self) -> None:
        self._valid_run = 0
        if self.zeroed is not None:
            self._distrust = True

    def on_grf(self, sample, now: float) -> list:
        """Keep a GRF for its state; the rejections (a stamp from the future)."""
        future = self.clock.check(sample.stamp_ns, now, f"GRF of sample {sample.k}")
        if future is not None:
            return [(FUTURE_STAMP, future.detail)]
        if sample.k > self.last_answered:
            self._saw_stamp(sample.stamp_ns)
            self.grf[sample.k] = (sample.fx, sample.fz)
        return []

    def on_reference(self, sample, now: float) -> list:
        """Keep a reference for its state; the rejections (beyond the look-ahead window)."""
        rejected = self.reference_rejected(sample, now)
        if rejected:
            return rejected
        if sample.k > self.last_answered:
            self.references[sample.k] = sample.reference
        return []

    def reference_rejected(self, sample, now: float) -> list:
        """The rejections of a reference (beyond the look-ahead window), keeping nothing. The
        composed loop's executor thread asks this before a reference enters the loop's
        window; it only reads the plant's clock the loop thread moves (a stale read allows
        at most one sample more)."""
        future = self.clock.check(stamp_ns(sample.k, self.rate_hz), now,
                                  f"reference of sample {sample.k}", KEEP_SAMPLES / self.rate_hz)
        return [] if future is None else [(FUTURE_STAMP, future.detail)]

    def _saw_stamp(self, ns: int) -> None:
        if self.newest_ns is None or ns > self.newest_ns:
            self.newest_ns = ns

    def _drop_pending(self, why: str):
        k = self.pending.k
        reason = MISSING_GRF if k not in self.grf else MISSING_REFERENCE
        what = "GRF" if reason == MISSING_GRF else "reference"
        self.pending = None
        return reason, f"state of sample {k} had no {what} ({why})"

    # --- the step ----------------------------------------------------------------------
    def try_step(self, now: float, ready: bool = True):
        """Step when the pending state has its GRF and reference (and outputs are ready)."""
        sample = self.pending
        if sample is None or not ready:
            return None
        grf = self.grf.get(sample.k)
        ref = self.references.get(sample.k)
        if grf is None or ref is None:
            return None
        self.pending = None
        te_hat = np.empty(3)
        grf_joint_torque(sample.q, grf[0], grf[1], self._geometry[0], self._geometry[1], te_hat)
        if self.zeroed is not None:
            self._valid_run += 1
            if self._valid_run <= self.hold_off_now:  # still holding off: zero effort
                self.controller.preview(sample.q, sample.dq, grf, ref[0:3], ref[3:6], ref[6:9])
                return self._zero_answer(sample.k, now, self.controller.monitor.copy(), te_hat)
            self.zeroed = None
            self.recoveries += 1
        u = self.controller.step(sample.q, sample.dq, grf, ref[0:3], ref[3:6], ref[6:9])
        monitor = self.controller.monitor.copy()
        # Three floats: plain Python comparisons (numpy's reductions cost ~2 us each here).
        if not all(map(math.isfinite, u)):
            self._restart_controller()
            self._zero(NON_FINITE_EFFORT, f"non-finite effort at sample {sample.k}: zero effort, the "
                                          "reference model and p̂ restart from their initial values")
            self._distrust = True
            self._plant_sending()
            # What /controller/state shows for the sample: the restarted controller's view.
            self.controller.preview(sample.q, sample.dq, grf, ref[0:3], ref[3:6], ref[6:9])
            return self._zero_answer(sample.k, now, self.controller.monitor.copy(), te_hat)
        clamped = any(abs(x) > limit for x, limit in zip(u.tolist(), self._limit_values, strict=True))
        if clamped:
            self.clamped_samples += 1
            u = np.clip(u, -self._limit, self._limit)
        if self.adapting_now():
            self.adaptation_active_samples += 1
        self._answered(sample.k, u, now)
        return Answer(sample.k, u, monitor, te_hat, stepped=True, clamped=clamped)

    def _zero_answer(self, k: int, now: float, monitor, te_hat) -> Answer:
        self.zero_effort_samples += 1
        u = np.zeros(3)
        self._answered(k, u, now)
        # Never a non-finite number out: without a finite view, no /controller/state for it.
        shown = all(map(math.isfinite, monitor.tolist())) and all(map(math.isfinite, te_hat.tolist()))
        return Answer(k, u, monitor, te_hat, stepped=shown, zeroed=True)

    def _restart_controller(self) -> None:
        """ε = 0 and p̂ = p̂(0): a state gone non-finite is never used again."""
        steps = self.controller.steps
        self.controller.reset()
        self.controller.steps = steps

    # --- zero-effort episodes ------------------------------------------------------------
    def _zero(self, cause: str, why: str) -> None:
        """The effort is zero from now until the hold-off after valid input has passed."""
        self._valid_run = 0
        if self.zeroed is None:
            self.zeroed, self._zero_cause, self._episode_counted, self._distrust = why, cause, False, False

    def _plant_sending(self) -> None:
        """A state came: an episode of zero effort while the plant is sending is counted."""
        if self.zeroed is not None and not self._episode_counted:
            self._episode_counted = True
            self.zero_effort_events[self._zero_cause] = self.zero_effort_events.get(self._zero_cause, 0) + 1
            self.zero_effort_last = self.zeroed

    @property
    def valid_in_a_row(self) -> int:
        return self._valid_run

    @property
    def hold_off_now(self) -> int:
        """Valid samples in a row the current episode waits for: 0 after silence, else the
        hold-off."""
        return self.hold_off_samples if self._distrust else 0

    def adapting_now(self) -> bool:
        """s∆ ≠ 0 at the last sample: outside the dead zone, p̂ adapting (Eq. 27)."""
        m = self.controller.monitor
        return m[9] != 0.0 or m[10] != 0.0 or m[11] != 0.0

    def _answered(self, k: int, effort: np.ndarray, now: float) -> None:
        self.last_answered = k
        self.last_effort = effort
        self.last_valid_time = now
        self.last_watchdog_time = None
        for store in (self.grf, self.references):
            # Samples arrive in order, so the answered ones are at the front: drop them
            # there (a scan of the whole look-ahead each step cost ~15 us). One that came
            # out of order may stay behind; it is never looked up and the cap removes it.
            # The cap keeps the nearest samples: the ones about to be answered.
            while store and (oldest := next(iter(store))) <= k:
                del store[oldest]
            if len(store) > KEEP_SAMPLES:  # the answered ones out, then the farthest ahead
                for key in [key for key in store if key <= k]:
                    del store[key]
                for key in sorted(store)[KEEP_SAMPLES:]:
                    del store[key]

    # --- watchdog ----------------------------------------------------------------------
    def watchdog(self, now: float):
        """Zero effort when no valid state has been answered for ``state_timeout_s``.

        Returns (answer or None, rejections, message or None). Armed by the first answer.
        """
        rejected = []
        timeout = self.params.node["state_timeout_s"]
        wait = self.params.node["reference_timeout_s"] if self.last_answered >= 0 else self.startup_timeout_s
        if self.pending is not None and now - self.pending_since > wait:
            k = self.pending.k
            rejected.append(self._drop_pending(f"waited {now - self.pending_since:.3f} s"))
            message = f"sample {k} unanswerable: zero effort"
            self._zero(UNANSWERABLE, message)
            self._plant_sending()
            self.zero_effort_samples += 1
            self._answered(k, np.zeros(3), now)
            self.last_valid_time = now - timeout  # the watchdog state: zero effort now
            self.last_watchdog_time = now
            return Answer(k, np.zeros(3)), rejected, message
        if self.last_valid_time is None or now - self.last_valid_time < timeout:
            return None, rejected, None
        if self.last_watchdog_time is not None and now - self.last_watchdog_time < timeout:
            return None, rejected, None
        self.last_watchdog_time = now
        self.last_effort = np.zeros(3)
        message = (f"no valid state for {now - self.last_valid_time:.3f} s (state_timeout_s {timeout:g}): "
                   "zero effort")
        self._zero(WATCHDOG, message)
        return Answer(None, np.zeros(3)), rejected, message
