"""What the controller node counts and reports on /diagnostics, in one place for its two
hostings: its own process (callbacks on the executor thread) and the composed real-time
loop (the loop thread steps, the executor thread takes references)."""

from __future__ import annotations

import time

from stack_common.diagnostics import LatencyStats, RateMeter, RejectCounter

from .session import DUPLICATE, ControllerSession


class ControllerCounters:
    def __init__(self, log_warning) -> None:
        self.rejects = RejectCounter(log_warning)  # inputs (states, GRFs), by the stepping thread
        self.reference_rejects = self.rejects  # /reference; its own counter where another thread takes them
        self.latency = LatencyStats()  # state in → command out
        self.commands = RateMeter()
        self.duplicates = 0
        self.watchdog_events = 0
        self._log_warning = log_warning
        self._watchdog_logged = -1e9

    def log_with(self, log_warning) -> None:
        """Log through ``log_warning`` from now on (the composed loop: off its thread)."""
        self._log_warning = log_warning
        separate = self.reference_rejects is not self.rejects
        self.rejects = RejectCounter(log_warning)
        self.reference_rejects = RejectCounter(log_warning) if separate else self.rejects

    def separate_reference_rejects(self) -> None:
        """The references are taken by another thread than the one that steps."""
        self.reference_rejects = RejectCounter(self._log_warning)

    def report(self, rejected) -> None:
        for reason, detail in rejected:
            if reason == DUPLICATE:
                self.duplicates += 1
            else:
                self.rejects.reject(reason, detail)

    def watchdog_said(self, message: str) -> None:
        """The watchdog acted (zero effort); logged at most once a second."""
        self.watchdog_events += 1
        now = time.monotonic()
        if now - self._watchdog_logged >= 1.0:
            self._watchdog_logged = now
            self._log_warning(message)

    def rejected_total(self) -> int:
        extra = self.reference_rejects.total if self.reference_rejects is not self.rejects else 0
        return self.rejects.total + extra

    def rejected_values(self) -> dict[str, str]:
        if self.reference_rejects is self.rejects:
            return self.rejects.values()
        counts = self.rejects.counts + self.reference_rejects.counts
        out = {"rejected_total": str(sum(counts.values()))}
        out.update({f"rejected.{reason}": str(n) for reason, n in sorted(counts.items())})
        return out

    def status(self, session: ControllerSession, ok, warn, error) -> tuple[int, str]:
        level, message = ok, "running" if session.last_answered >= 0 else "waiting for states"
        total = self.rejected_total()
        if total:
            level, message = warn, f"{total} message(s) rejected"
        if session.zero_effort_events:
            level, message = warn, (f"zero effort {sum(session.zero_effort_events.values())} time(s), "
                                    f"recovered {session.recoveries}; last: {session.zero_effort_last}")
        if session.zeroed is not None:
            level, message = error, session.zeroed + (
                f" (valid samples in a row {session.valid_in_a_row} of the {session.hold_off_now} "
                "before the effort resumes)")
        return level, message

    def values(self, session: ControllerSession, final: bool = False) -> dict:
        s = session
        steps = s.controller.steps
        return {"rate_hz": f"{s.rate_hz:g}", "command_rate_hz": f"{self.commands.rate():.1f}",
                "samples_answered": steps, "last_sample": s.last_answered,
                "duplicates_resent": self.duplicates, "watchdog_events": self.watchdog_events,
                "zero_effort": str(s.zeroed is not None).lower(),
                "zero_effort_events": sum(s.zero_effort_events.values()),
                **{f"zero_effort_events.{cause}": n for cause, n in sorted(s.zero_effort_events.items())},
                "zero_effort_samples": s.zero_effort_samples, "zero_effort_recoveries": s.recoveries,
                "zero_effort_last": s.zero_effort_last or "none",
                "zero_effort_hold_off_samples": s.hold_off_samples,
                "adaptation_active": str(steps > 0 and s.adaptation_active_samples > 0
                                         and s.adapting_now()).lower(),
                "adaptation_active_fraction":
                    f"{s.adaptation_active_samples / steps:.4f}" if steps else "0",
                "effort_clamped_samples": s.clamped_samples,
                **self.latency.values("state_to_command_latency"), **self.rejected_values(),
                "final": str(final).lower()}
