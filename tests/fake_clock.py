"""A monotonic clock for tests of periodic loops: sleeping advances it exactly, and a
test makes it jump as a stalled machine would."""

from __future__ import annotations


class FakeClock:
    def __init__(self, start_ns: int = 0) -> None:
        self.now_ns = start_ns
        self.sleeps: list[float] = []
        self.stall_next_sleep_s = 0.0  # the next sleep oversleeps by this much

    def __call__(self) -> int:
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now_ns += max(int(round(seconds * 1e9)), 1)
        if self.stall_next_sleep_s:
            self.advance(self.stall_next_sleep_s)
            self.stall_next_sleep_s = 0.0

    def advance(self, seconds: float) -> None:
        self.now_ns += int(round(seconds * 1e9))
