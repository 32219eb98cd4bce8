"""What crosses between the real-time loop's thread and the others (stack_common.handover):
the references' window, a latest value, the observers' outbox, the loop's command beat.
Waits are on events, never on wall-clock rates."""

from __future__ import annotations

import threading

import numpy as np

from stack_common.handover import (
    NO_BEAT,
    CommandBeat,
    LatestValue,
    ObserverOutbox,
    ReferenceWindow,
    in_pieces,
)
from tests.fake_clock import FakeClock
from tests.waiting import wait_for


def test_a_reference_is_there_once_put_and_never_before():
    window = ReferenceWindow(size=8)
    assert window.get(3) is None
    ref = np.arange(9.0)
    window.put(3, ref)
    assert window.get(3) is ref and window.get(2) is None and window.get(11) is None
    assert window.newest == 3 and window.received == 1


def test_an_overwritten_slot_no_longer_answers_for_the_old_sample():
    window = ReferenceWindow(size=8)
    window.put(3, np.zeros(9))
    window.put(11, np.ones(9))  # the same slot, 8 samples on
    assert window.get(3) is None and window.get(11)[0] == 1.0


def test_wait_for_returns_when_the_reference_arrives_from_another_thread():
    window = ReferenceWindow()
    waiting = threading.Event()
    got = []

    def reader():
        waiting.set()
        got.append(window.wait_for(5, timeout_s=30.0))

    thread = threading.Thread(target=reader)
    thread.start()
    waiting.wait(10)
    window.put(4, np.zeros(9))
    window.put(5, np.full(9, 5.0))
    thread.join(30)
    assert not thread.is_alive() and got[0][0] == 5.0


def test_wait_for_gives_up_after_its_timeout():
    assert ReferenceWindow().wait_for(0, timeout_s=0.01) is None
    assert ReferenceWindow().wait_for(0, timeout_s=0.0) is None


def test_latest_value_is_taken_once_and_the_newest_wins():
    slot = LatestValue()
    assert slot.take() is None
    slot.put(1)
    slot.put(2)
    assert slot.take() == 2 and slot.take() is None


def test_synchronous_outbox_publishes_inline_and_waits_for_acks_every_n():
    acks = []
    outbox = ObserverOutbox(synchronous=True, ack_every=3, wait_for_acks=lambda: acks.append(True))
    out = []
    for i in range(7):
        outbox.put(out.append, i)
    assert out == list(range(7)) and len(acks) == 2
    assert outbox.close()
    assert len(acks) == 3  # closing flushes: every reader acknowledged at the end


def test_threaded_outbox_publishes_in_order_and_drains_on_close():
    outbox = ObserverOutbox(synchronous=False, capacity=1000)
    out = []
    outbox.start()
    for i in range(500):
        assert outbox.put(out.append, i)
    assert outbox.close()
    assert out == list(range(500)) and outbox.dropped == 0


def stuck_outbox(**settings) -> tuple[ObserverOutbox, list, threading.Event]:
    """A started outbox whose thread is stuck publishing item 0 until the event is set; what
    it publishes goes into the list."""
    release = threading.Event()
    entered = threading.Event()
    outbox = ObserverOutbox(synchronous=False, **settings)
    out = []

    def stuck(i):
        entered.set()
        release.wait(30)
        out.append(i)

    outbox.start()
    outbox.put(stuck, 0)
    assert entered.wait(10)
    return outbox, out, release


def test_a_stalled_observer_thread_makes_the_outbox_drop_never_wait():
    """The observers' thread is stuck in a publish: the loop's puts return at once, and those
    beyond the capacity are dropped and counted."""
    outbox, out, release = stuck_outbox(capacity=4)
    accepted = [outbox.put(out.append, i) for i in range(1, 10)]
    assert accepted == [True, True, True] + [False] * 6
    assert outbox.dropped == 6 and outbox.max_backlog == 4
    release.set()
    assert outbox.close()
    assert out == [0, 1, 2, 3]


def test_an_observer_failure_is_reported_and_the_next_item_still_goes_out():
    errors = []
    outbox = ObserverOutbox(synchronous=False, on_error=errors.append)
    out = []
    outbox.start()
    outbox.put(lambda: 1 / 0)
    outbox.put(out.append, "next")
    assert outbox.close()
    assert out == ["next"] and isinstance(errors[0], ZeroDivisionError)


def test_a_full_outbox_still_takes_reports_up_to_its_reserve_and_counts_the_rest():
    """Samples fill the outbox while its thread is stuck; a log line or a safety event (a
    report) still goes in, up to ``report_reserve`` beyond the capacity, and goes out in
    order; reports beyond the reserve are dropped and counted apart from the samples."""
    outbox, out, release = stuck_outbox(capacity=4, report_reserve=2)
    assert [outbox.put(out.append, i) for i in (1, 2, 3, 4)] == [True, True, True, False]
    assert [outbox.put_report(out.append, f"report {i}") for i in (1, 2, 3)] == [True, True, False]
    assert outbox.put(out.append, 5) is False  # the reserve is the reports' only
    assert outbox.dropped == 2 and outbox.dropped_reports == 1
    release.set()
    assert outbox.close()
    assert out == [0, 1, 2, 3, "report 1", "report 2"]


def test_a_synchronous_outbox_publishes_reports_inline():
    out = []
    outbox = ObserverOutbox(synchronous=True, capacity=1)
    assert outbox.put_report(out.append, "latched") and out == ["latched"]


def _seconds(clock: FakeClock):
    """The beat's clock (seconds) read from the test's (ns)."""
    return lambda: clock() * 1e-9


def _in_a_thread(call) -> tuple[threading.Thread, list]:
    ran = []
    thread = threading.Thread(target=lambda: ran.append(call()))
    thread.start()
    return thread, ran


def test_work_on_the_beat_waits_for_the_loops_next_command_then_runs():
    beat = CommandBeat(10.0)  # a 10 s period: the wait's own bound (20 s) is never what ends it
    beat.beat()
    thread, ran = _in_a_thread(lambda: beat.after_next(lambda x: x * 2, 21))
    assert wait_for(lambda: beat._waiting == 1)  # waiting, not run
    assert ran == []
    beat.beat()  # the loop's next command
    thread.join(timeout=5.0)
    assert ran == [42] and beat.waited == 1 and beat.timed_out == 0


def test_work_on_the_beat_runs_at_once_while_the_loop_does_not_beat():
    clock = FakeClock()
    beat = CommandBeat(0.001, clock=_seconds(clock))
    assert beat.after_next(lambda: "before the loop runs") == "before the loop runs"
    beat.beat()
    clock.advance(0.0035)  # three and a half periods without a command: the loop stalls
    assert beat.after_next(lambda: "stalled") == "stalled"
    assert beat.waited == 0


def test_work_on_the_beat_runs_after_its_bound_when_the_next_command_is_late():
    beat = CommandBeat(0.005)  # bound: two periods, 10 ms
    beat.beat()
    assert beat.after_next(lambda: "late") == "late"
    assert beat.waited == 1 and beat.timed_out == 1


def _two_pieces(done: list):
    done.append("values")
    yield
    done.append("message")


def test_a_job_in_pieces_runs_each_piece_after_a_beat_of_its_own():
    beat = CommandBeat(10.0)
    beat.beat()
    done = []
    thread, _ = _in_a_thread(lambda: in_pieces(beat, _two_pieces(done)))
    assert wait_for(lambda: beat._waiting == 1) and done == []
    beat.beat()
    assert wait_for(lambda: done == ["values"] and beat._waiting == 1)  # the second piece waits
    beat.beat()
    thread.join(timeout=5.0)
    assert not thread.is_alive() and done == ["values", "message"]
    assert beat.waited == 2 and beat.timed_out == 0


def test_a_job_in_pieces_without_a_loop_runs_whole_at_once():
    done = []
    in_pieces(NO_BEAT, _two_pieces(done))
    assert done == ["values", "message"]


def test_short_work_waits_for_the_next_beat_only_when_the_next_state_is_near():
    clock = FakeClock()
    beat = CommandBeat(1.0, clock=_seconds(clock))  # guard: the last 0.3 of a period
    beat.beat()
    clock.advance(0.5)
    beat.clear_for_work()  # early in the period: at once
    assert beat.waited == 0
    clock.advance(0.3)  # 0.8 s after the beat
    thread, ran = _in_a_thread(beat.clear_for_work)
    assert wait_for(lambda: beat._waiting == 1) and ran == []
    beat.beat()
    thread.join(timeout=5.0)
    assert ran == [None] and beat.waited == 1 and beat.timed_out == 0


def test_the_observers_thread_holds_an_item_until_it_is_clear_of_the_next_state():
    clock = FakeClock()
    beat = CommandBeat(1.0, clock=_seconds(clock))
    published = []
    outbox = ObserverOutbox(synchronous=False)
    outbox.start(beat=beat)
    beat.beat()
    clock.advance(0.9)  # the next state is due
    outbox.put(published.append, "sample")
    assert wait_for(lambda: beat._waiting == 1) and published == []
    clock.advance(0.1)
    beat.beat()
    assert outbox.close() and published == ["sample"]
