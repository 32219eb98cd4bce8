"""A progress line on a terminal for long work (reading a long bag, a PSO): redrawn in place,
at most ten times a second, and nothing at all when the stream is not a terminal (a
log, a pipe, ``--json`` output) so that logs hold no control characters.

Plain Python, no rclpy.
"""

from __future__ import annotations

import time

WIDTH = 30  # characters of the bar
REDRAW_S = 0.1  # at most this often


class ProgressLine:
    """``label [#####-----] 45 % 12.3/27.0 MiB  2.1 s, 2.6 s left`` on one line of ``stream``,
    with an optional detail after it (``best 3.2410``). ``scale`` divides the amounts shown,
    ``digits`` their decimals (0 for counts)."""

    def __init__(self, stream, total: float, label: str, unit: str = "MiB", scale: float = 2.0**20,
                 digits: int = 1) -> None:
        self.stream, self.total, self.label = stream, total, label
        self.unit, self.scale, self.digits = unit, scale, digits
        self.start = time.perf_counter()
        self._drawn_at = -1.0
        self._drawn = False

    def __call__(self, done: float, _total=None) -> None:
        self.update(done)

    def update(self, done: float, force: bool = False, detail: str = "") -> None:
        now = time.perf_counter()
        if now - self._drawn_at < REDRAW_S and not force:
            return
        self._drawn_at = now
        share = min(done / self.total, 1.0) if self.total > 0 else 1.0
        filled = round(WIDTH * share)
        elapsed = now - self.start
        left = f", {elapsed * (1 - share) / share:.1f} s left" if 0 < share < 1 else ""
        d = self.digits
        detail = f"  {detail}" if detail else ""
        self.stream.write(f"\r{self.label} [{'#' * filled}{'-' * (WIDTH - filled)}] {100 * share:3.0f} % "
                          f"{done / self.scale:.{d}f}/{self.total / self.scale:.{d}f} {self.unit}{detail}  "
                          f"{elapsed:.1f} s{left}\033[K")
        self.stream.flush()
        self._drawn = True

    def finish(self) -> None:
        """The work is done: the full bar, and the line ended."""
        self.update(self.total, force=True)
        self.close()

    def close(self) -> None:
        """End the line (the next output starts on a fresh one)."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


def progress_line(stream, total: float, label: str, enabled: bool = True, **options) -> ProgressLine | None:
    """A ProgressLine (``options`` as its own) when ``enabled`` and ``stream`` is a terminal,
    else None."""
    isatty = getattr(stream, "isatty", None)
    if not enabled or isatty is None or not isatty():
        return None
    return ProgressLine(stream, total, label, **options)
