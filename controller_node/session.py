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
* no valid state for ``state_timeout_s`` (wall time): zero effort, and it says so;
* a state waiting longer than ``reference_timeout_s`` for its GRF or reference is dropped
  with zero effort; for sample 0 (the stack still coming up, e.g. a reader that discovered
  its writer late) the wait is ``startup_timeout_s``.
"""

from __future__ import annotations

import math

import numpy as np

from prosthesis_core.controller import AdaptiveImpedanceController, ControllerConfig
from prosthesis_core.gains_file import ControllerParameters
from prosthesis_core.model import grf_joint_torque
from prosthesis_core.params import LegParams

OUT_OF_ORDER = "out_of_order"
STALE = "stale"
MISSING_GRF = "missing_grf"
MISSING_REFERENCE = "missing_reference"
DUPLICATE = "duplicate"
CONTROLLER_FAULT = "controller_fault"

KEEP_SAMPLES = 2000  # GRFs and references kept around the current sample
STARTUP_TIMEOUT_S = 30.0  # the first sample's wait for its GRF and reference


def controller_config(params: ControllerParameters, model: LegParams) -> ControllerConfig:
    return ControllerConfig(gains=params.gains, impedance=params.impedance, model=model,
                            rate_hz=params.node["rate_hz"])


class Answer:
    """An effort to publish for sample ``k`` (None: a watchdog command), with the
    controller's internals when it stepped."""

    __slots__ = ("k", "effort", "monitor", "te_hat", "stepped", "clamped")

    def __init__(self, k, effort, monitor=None, te_hat=None, stepped=False, clamped=False):
        self.k = k
        self.effort = effort
        self.monitor = monitor
        self.te_hat = te_hat
        self.stepped = stepped
        self.clamped = clamped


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
        self.faulted = False
        self.adaptation_active_samples = 0
        self.clamped_samples = 0
        self.startup_timeout_s = STARTUP_TIMEOUT_S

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

    def _use_limit(self, params: ControllerParameters) -> None:
        # The array clips; the floats are for the per-step check (no numpy reduction).
        self._limit = np.array(params.node["effort_limit"])
        self._limit_values = tuple(self._limit.tolist())

    @property
    def rate_hz(self) -> float:
        return self.params.node["rate_hz"]

    # --- inputs: each returns (answer or None, [(reason, detail) rejections]) ---------------
    def on_state(self, sample, now: float, ready: bool = True):
        rejected = []
        if sample.k == self.last_answered:
            return Answer(sample.k, self.last_effort.copy()), [(DUPLICATE, f"sample {sample.k} again: "
                                                                "last command re-sent")]
        if sample.k < self.last_answered or (self.pending is not None and sample.k < self.pending.k):
            return None, [(OUT_OF_ORDER, f"state of sample {sample.k} after sample "
                           f"{max(self.last_answered, self.pending.k if self.pending else -1)}")]
        self._saw_stamp(sample.stamp_ns)
        age = (self.newest_ns - sample.stamp_ns) * 1e-9
        if age > self.params.node["max_state_age_s"]:
            return None, [(STALE, f"state of sample {sample.k} is {age:.4f} s older than the newest "
                           f"stamp (max_state_age_s {self.params.node['max_state_age_s']:g})")]
        if self.pending is not None and self.pending.k != sample.k:
            rejected.append(self._drop_pending(f"superseded by sample {sample.k}"))
        if self.pending is None or self.pending.k != sample.k:
            self.pending = sample
            self.pending_since = now
        return self.try_step(now, ready), rejected

    def on_grf(self, sample) -> None:
        if sample.k > self.last_answered:
            self._saw_stamp(sample.stamp_ns)
            self.grf[sample.k] = (sample.fx, sample.fz)

    def on_reference(self, sample) -> None:
        if sample.k > self.last_answered:
            self.references[sample.k] = sample.reference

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
        u = self.controller.step(sample.q, sample.dq, grf, ref[0:3], ref[3:6], ref[6:9])
        monitor = self.controller.monitor.copy()
        te_hat = np.empty(3)
        grf_joint_torque(sample.q, grf[0], grf[1], self._geometry[0], self._geometry[1], te_hat)
        # Three floats: plain Python comparisons (numpy's reductions cost ~2 us each here).
        if self.faulted or not all(map(math.isfinite, u)):
            self.faulted = True
            u = np.zeros(3)
        clamped = any(abs(x) > limit for x, limit in zip(u.tolist(), self._limit_values, strict=True))
        if clamped:
            self.clamped_samples += 1
            u = np.clip(u, -self._limit, self._limit)
        if self.adapting_now():
            self.adaptation_active_samples += 1
        self._answered(sample.k, u, now)
        return Answer(sample.k, u, monitor, te_hat, stepped=True, clamped=clamped)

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
            while store and (oldest := next(iter(store))) <= k:
                del store[oldest]
            if len(store) > KEEP_SAMPLES:
                for old in sorted(store)[:len(store) - KEEP_SAMPLES]:
                    del store[old]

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
            self._answered(k, np.zeros(3), now)
            self.last_valid_time = now - timeout  # the watchdog state: zero effort now
            self.last_watchdog_time = now
            return Answer(k, np.zeros(3)), rejected, f"sample {k} unanswerable: zero effort"
        if self.last_valid_time is None or now - self.last_valid_time < timeout:
            return None, rejected, None
        if self.last_watchdog_time is not None and now - self.last_watchdog_time < timeout:
            return None, rejected, None
        self.last_watchdog_time = now
        self.last_effort = np.zeros(3)
        return (Answer(None, np.zeros(3)), rejected,
                f"no valid state for {now - self.last_valid_time:.3f} s (state_timeout_s {timeout:g}): "
                "zero effort")
