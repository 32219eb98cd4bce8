"""The progress line: drawn in place on a terminal, absent from logs, pipes and --json output."""

from __future__ import annotations

import contextlib
import io

from analysis.__main__ import main as analysis_main
from analysis.synthetic import write_trial_bag
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_common.progress import ProgressLine, progress_line


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_line_redrawn_in_place_and_ended_once():
    out = Terminal()
    line = ProgressLine(out, total=4 * 2**20, label="work")
    line.update(2**20, force=True)
    line.update(2 * 2**20)  # within the redraw interval: not drawn
    line.finish()
    text = out.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1
    assert "work [#######" in text and " 25 % 1.0/4.0 MiB" in text and "100 % 4.0/4.0 MiB" in text


def test_no_line_where_the_stream_is_not_a_terminal():
    assert progress_line(io.StringIO(), 10, "work") is None
    assert progress_line(Terminal(), 10, "work", enabled=False) is None
    assert isinstance(progress_line(Terminal(), 10, "work"), ProgressLine)


def test_analysis_report_shows_progress_on_a_terminal_only(tmp_path):
    bag = write_trial_bag(tmp_path / "bag", simulate(settings=ClosedLoopSettings(duration_s=0.2)))
    cases = ((["report", bag], Terminal(), True), (["report", bag, "--json"], Terminal(), False),
             (["report", bag], io.StringIO(), False))
    for args, stderr, drawn in cases:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stderr):
            assert analysis_main([str(a) for a in args]) == 0
        assert (f"analysis {bag.name} [" in stderr.getvalue()) == drawn, args
        assert ("\r" in stderr.getvalue()) == drawn
