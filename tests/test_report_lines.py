"""The one-line JSON reports (SIM_SUMMARY, BRIDGE_SUMMARY): a log that a node's stdout and
stderr share must hold each report whole on its line, whatever other threads log."""

from __future__ import annotations

import json
import math
import sys

from stack_common.cli_args import print_report


class Writes:
    """A stdout that keeps every write call apart."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def write(self, text: str) -> int:
        self.calls.append(text)
        return len(text)

    def flush(self) -> None:
        self.calls.append("<flush>")


def test_a_report_is_one_write_with_its_newline_then_flushed(monkeypatch):
    out = Writes()
    monkeypatch.setattr(sys, "stdout", out)
    print_report("BRIDGE_SUMMARY", {"steps": 3, "p99": math.nan})
    # One call: another thread's log line can come before or after it, never inside it.
    assert out.calls[-1] == "<flush>" and len(out.calls) == 2
    line = out.calls[0]
    assert line.startswith("BRIDGE_SUMMARY ") and line.endswith("\n") and line.count("\n") == 1
    assert json.loads(line.split(" ", 1)[1]) == {"steps": 3, "p99": None}
