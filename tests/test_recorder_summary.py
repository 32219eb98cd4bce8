"""recorder.summary on hand-made bags: a lockstep bag that lost a sample fails the run
(exit 3, which launch.sh turns into a failed launch); the same gap in a realtime bag is a
warning. A complete bag passes; a rejected message is counted."""

from __future__ import annotations

import numpy as np

from recorder import summary
from recorder.bag import BagWriter
from stack_common import contract as c
from stack_common.conversions import (
    controller_state_cdr,
    joint_state_cdr,
    reference_cdr,
    stamp_ns,
)
from stack_common.diagnostics import OK, diagnostic_cdr

RATE = 1000.0


def write_bag(path, mode: str, n: int, lose_controller_state_of: int | None = None,
              unanswered_last: bool = False, lose_state_of: int | None = None,
              nan_state_of: int | None = None) -> None:
    bag = BagWriter(path)
    topics = {name: bag.add_topic(c.resolve(name), msg_type, []) for name, msg_type, _ in c.TOPICS}
    for k in range(n):
        t = k * 1_000_000
        bag.write(topics[c.REFERENCE], reference_cdr(k, RATE, np.zeros(9)), t, t)
        state = np.full(6, np.nan) if k == nan_state_of else np.zeros(6)
        if k != lose_state_of:
            bag.write(topics[c.JOINT_STATES], joint_state_cdr(k, RATE, state, np.zeros(3)), t, t)
        if k != lose_controller_state_of and not (unanswered_last and k == n - 1):
            bag.write(topics[c.CONTROLLER_STATE],
                      controller_state_cdr(k / RATE, np.zeros(20), np.zeros(3), np.zeros(3)), t, t)
    report = diagnostic_cdr(stamp_ns(n, RATE), c.SIM_NODE, OK, "finished", {"mode": mode, "steps": n})
    bag.write(topics[c.DIAGNOSTICS], report, n * 1_000_000, n * 1_000_000)
    bag.close()


def test_a_complete_lockstep_bag_passes(tmp_path, capsys):
    write_bag(tmp_path / "bag", "lockstep", 20)
    assert summary.main([str(tmp_path / "bag")]) == 0
    assert "(20 samples, 0 missing)" in capsys.readouterr().out


def test_a_last_state_unanswered_at_the_stop_is_not_missing(tmp_path, capsys):
    write_bag(tmp_path / "bag", "lockstep", 20, unanswered_last=True)  # Ctrl-C between the two
    assert summary.main([str(tmp_path / "bag")]) == 0
    assert "(19 samples, 0 missing)" in capsys.readouterr().out


def test_a_lockstep_bag_that_lost_a_sample_fails_naming_it(tmp_path, capsys):
    write_bag(tmp_path / "bag", "lockstep", 20, lose_controller_state_of=7)
    assert summary.main([str(tmp_path / "bag")]) == summary.INCOMPLETE_LOCKSTEP_BAG
    err = capsys.readouterr().err
    assert "error:" in err and "1 sample(s)" in err and "sample 7" in err


def test_an_unanswered_state_in_a_realtime_bag_is_a_note(tmp_path, capsys):
    write_bag(tmp_path / "bag", "realtime", 20, lose_controller_state_of=7)
    assert summary.main([str(tmp_path / "bag")]) == 0
    assert "note:" in capsys.readouterr().err  # the controller skipped it: not the bag's loss


def test_a_lost_state_in_a_realtime_bag_is_a_warning(tmp_path, capsys):
    write_bag(tmp_path / "bag", "realtime", 20, lose_state_of=7)
    assert summary.main([str(tmp_path / "bag")]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "sample 7" in err


def test_a_rejected_message_is_counted_not_a_crash(tmp_path, capsys):
    write_bag(tmp_path / "rt", "realtime", 20, nan_state_of=7)
    assert summary.main([str(tmp_path / "rt")]) == 0
    out, err = capsys.readouterr()
    assert "rejected in the bag: 1 message(s): /joint_states: non_finite ×1" in out
    assert "warning:" in err and "sample 7" in err and "Traceback" not in err
    write_bag(tmp_path / "ls", "lockstep", 20, nan_state_of=7)  # in lockstep the run is broken
    assert summary.main([str(tmp_path / "ls")]) == summary.INCOMPLETE_LOCKSTEP_BAG
    assert "sample 7" in capsys.readouterr().err


def test_an_unreadable_bag_is_an_error_not_a_traceback(tmp_path, capsys):
    write_bag(tmp_path / "bag", "lockstep", 20)
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:200])  # cut inside the first chunk
    assert summary.main([str(tmp_path / "bag")]) == summary.UNREADABLE_BAG
    assert "error:" in capsys.readouterr().err
