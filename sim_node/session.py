"""What the sim node decides, kept apart from ROS (no rclpy here): the simulated leg's
samples, its periods, and how commands meet them.

Sample k is the plant's state x_k with its GRF and the effort applied over the period
that ended at k; :meth:`SimSession.advance` integrates one period with an effort held
(Eq. 1, RK4, zero-order hold) and gives sample k + 1. How the effort is chosen is the
mode's:

* lockstep: the command answering sample k, whenever it comes (:meth:`on_command` says
  when to advance), so a run equals ``tuner evaluate`` sample for sample;
* realtime, the controller in another process: each tick of the 1 kHz loop applies the
  newest command that arrived (:meth:`realtime_effort`), as a rig does; a tick that
  found no new command counts a late command;
* realtime or lockstep, the controller in the same thread (``control_loop``): the loop
  hands the effort for sample k to :meth:`advance` itself.

A state that leaves the contract's bounds (``stack_contract.rules``, a leg that ran away)
is never a sample: :meth:`advance` says why and the trial ends there (exit status 1).
Commands beyond the effort bound never reach it: the contract refuses them first.

The counters, clocks and pairing are the plant's common ones (:class:`PlantRun`).
"""

from __future__ import annotations

import threading

import numpy as np

from prosthesis_core.plant import PlantSimulator
from stack_common.plant_run import PlantRun, PlantSample
from stack_contract.rules import VALUE_RULES

STATE_RULE = VALUE_RULES["joint_state"]  # a state and the effort applied over its period


class SimSession:
    def __init__(self, plant: PlantSimulator, run: PlantRun, n_samples: int | None) -> None:
        self.plant = plant
        self.run = run
        self.n_samples = n_samples  # None: until stopped
        self.effort = np.zeros(3)  # applied over the period that ended at the current sample
        self._lock = threading.Lock()  # realtime: the executor's commands against the loop's ticks
        self._newest_command = np.zeros(3)
        self._commands_at_last_tick = 0
        self.last_command_time = 0.0
        self.left_bounds: str | None = None  # why the trial ended early (advance)

    @property
    def k(self) -> int:
        """The current sample: the periods integrated so far."""
        return self.run.steps

    @property
    def complete(self) -> bool:
        """The trial's samples are all taken, or the leg left the contract's bounds."""
        return self.left_bounds is not None or (self.n_samples is not None and self.k >= self.n_samples)

    def sample(self) -> PlantSample:
        grf = self.plant.grf
        # A copy: the plant integrates into the array it swaps out (PlantSimulator.step).
        return PlantSample(self.k, self.plant.state.copy(), self.effort, (float(grf[0]), float(grf[1])))

    def advance(self, effort: np.ndarray) -> str | None:
        """Integrate one period with ``effort`` held: sample k → k + 1. None, or why the new
        state is no sample (it left the contract's bounds: the trial has ended, and
        ``left_bounds`` keeps why)."""
        self.plant.step(effort)
        self.effort = effort
        self.run.stepped()
        left = STATE_RULE.violation([*self.plant.state.tolist(), *effort.tolist()])
        if left is None:
            return None
        k = self.k
        t = k / self.run.rate_hz
        self.left_bounds = (f"the leg left the contract's bounds at sample {k} (t = {t:.3f} s): "
                            f"{left.detail}; the trial ends here, the state unpublished")
        return self.left_bounds

    # --- commands from the topic -----------------------------------------------------------
    def on_command(self, effort: np.ndarray, now: float) -> bool:
        """A command arrived (``now``: perf_counter s). True when the plant should advance
        with it now (lockstep); in realtime the loop takes the newest at its next tick."""
        with self._lock:
            self.run.command_arrived(now)
            self._newest_command = effort
            self.last_command_time = now
        return self.run.mode == "lockstep" and self.run.started and not self.run.finished

    def realtime_effort(self) -> np.ndarray:
        """The effort for this tick: the newest command; a late command counted when none
        arrived since the last tick."""
        with self._lock:
            answered = self.run.commands_received > self._commands_at_last_tick
            self._commands_at_last_tick = self.run.commands_received
            effort = self._newest_command.copy()
        if not answered:
            self.run.late_commands += 1
        return effort

    def answered(self, k: int) -> None:
        """/controller/state says the newest command answered sample k (realtime latency)."""
        with self._lock:
            self.run.answered(k, self.last_command_time)

    def published(self, k: int, now: float) -> None:
        with self._lock:
            self.run.published(k, now)
