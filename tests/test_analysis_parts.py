"""The analysis' parts on their own: the columnar bag reader against the mcap package's
reader, the sample pairer, the settings reader, the topic decoder and the accumulator."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from analysis.bag import Bag, open_bag
from analysis.decode import TopicDecoder, TrialError
from analysis.pairing import COLUMNS, ROW, SamplePairer
from analysis.settings import SettingsReader, coerce, rate_from_stamps
from analysis.synthetic import trial_messages
from analysis.trial import TrialAccumulator
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from prosthesis_core.cost import TableII
from stack_contract import cdr, names, samples
from stack_contract.topics import TOPIC_TYPES

RATE = 1000.0


@pytest.fixture(scope="module")
def messages():
    return list(trial_messages(simulate(settings=ClosedLoopSettings(duration_s=0.3))))


def write(path, messages, chunk_size=8 * 1024, compression=CompressionType.ZSTD, chunked=True):
    with path.open("wb") as handle:
        writer = Writer(handle, chunk_size=chunk_size, compression=compression, use_chunking=chunked)
        writer.start(profile="ros2")
        channels = {t: writer.register_channel(t, "cdr", writer.register_schema(m, "ros2msg", b""))
                    for t, m in TOPIC_TYPES.items()}
        for topic, log_time, payload in messages:
            writer.add_message(channels[topic], log_time, payload, log_time)
        writer.finish()
    return path


# --- the columnar reader ------------------------------------------------------------------------

@pytest.mark.parametrize("compression, chunked", [
    (CompressionType.ZSTD, True), (CompressionType.LZ4, True), (CompressionType.NONE, True),
    (CompressionType.NONE, False)])
def test_the_reader_gives_what_the_mcap_package_reads(messages, tmp_path, compression, chunked):
    path = write(tmp_path / "bag.mcap", messages, compression=compression, chunked=chunked)
    with path.open("rb") as handle:
        theirs = [(c.topic, m.log_time, bytes(m.data))
                  for _, c, m in make_reader(handle).iter_messages(log_time_order=False)]
    bag = open_bag(path)
    ours = [(t.name, log_time, data) for t, log_time, data in bag.messages()]
    assert ours == theirs == list(messages)
    assert bag.warnings == [] and not bag.truncated
    assert (bag.complete_chunks > 1) == chunked


def test_a_chunk_gives_each_channel_its_payloads_in_file_order(messages, tmp_path):
    bag = open_bag(write(tmp_path / "bag.mcap", messages, chunk_size=1 << 20))
    chunk = next(bag.chunks())
    by_topic = {ch.topic.name: ch for ch in chunk.channels}
    states = by_topic[names.JOINT_STATES]
    want = [(log_time, payload) for topic, log_time, payload in messages if topic == names.JOINT_STATES]
    assert [(int(t), chunk.payload(states, i)) for i, t in enumerate(states.log_times)] == want
    assert by_topic[names.CLOCK].topic.msgtype == TOPIC_TYPES[names.CLOCK]


@pytest.mark.parametrize("keep", [0.1, 0.37, 0.5, 0.7, 0.93])
def test_a_cut_file_gives_a_prefix_of_its_messages_and_says_so(messages, tmp_path, keep):
    data = write(tmp_path / "full.mcap", messages).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * keep)])
    bag = open_bag(cut)
    got = [(t.name, log_time, payload) for t, log_time, payload in bag.messages()]
    assert got == list(messages)[:len(got)] and len(got) < len(messages)
    assert bag.truncated and "truncated or corrupt after" in bag.warnings[-1]


def test_a_file_cut_in_its_summary_loses_nothing(messages, tmp_path):
    """The summary after the data section repeats what the data holds: it is not read."""
    data = write(tmp_path / "full.mcap", messages).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-40])
    bag = open_bag(cut)
    assert len(list(bag.messages())) == len(messages) and not bag.truncated


def test_a_garbled_chunk_stops_the_reading_there(messages, tmp_path):
    data = bytearray(write(tmp_path / "full.mcap", messages, compression=CompressionType.NONE).read_bytes())
    data[data.find(messages[len(messages) // 2][2]) + 20] ^= 0xFF  # in a chunk: its CRC no longer matches
    path = tmp_path / "garbled.mcap"
    path.write_bytes(bytes(data))
    bag = open_bag(path)
    got = list(bag.messages())
    assert 0 < len(got) < len(messages) and bag.truncated and "CRC" in bag.warnings[-1]


def test_the_floor_reads_as_many_bytes_as_the_chunks_hold(messages, tmp_path):
    path = write(tmp_path / "bag.mcap", messages)
    floor = sum(len(records) for records in open_bag(path).raw_chunks())
    assert floor == sum(chunk.buffer.size for chunk in open_bag(path).chunks())


# --- the sample pairer ---------------------------------------------------------------------------

class Sink:
    def __init__(self) -> None:
        self.ks, self.rows = [], []

    def __call__(self, ks, rows) -> None:
        self.ks += ks.tolist()
        self.rows += list(rows)


def pairer(applied=False, expects=("/controller/state", "/grf"), window=50):
    sink = Sink()
    return SamplePairer(RATE, sink, lambda topic: topic in expects, applied=applied, window=window), sink


def k(*values):
    return np.array(values, dtype=np.int64)


def test_parts_in_any_order_make_one_row():
    p, sink = pairer()
    p.add_grfs(k(3), np.array([[1.0, 2.0]]))
    p.add_controller_states(k(3), np.arange(27.0)[None, :])
    p.advance()
    assert sink.ks == []  # still waiting for the state and the reference
    p.add_references(k(3), np.arange(9.0)[None, :] + 100)
    p.add_states(k(3), np.arange(9.0)[None, :] + 200, np.array([True]))
    p.advance()
    assert sink.ks == [3]
    row = sink.rows[0]
    assert row[0] == 3 / RATE and row.shape == (ROW,)
    np.testing.assert_array_equal(row[COLUMNS["x"]], 200 + np.arange(6.0))
    np.testing.assert_array_equal(row[COLUMNS["ref"]], 100 + np.arange(9.0))
    np.testing.assert_array_equal(row[COLUMNS["grf"]], [1.0, 2.0])
    np.testing.assert_array_equal(row[COLUMNS["u"]], np.arange(21.0, 24.0))  # the controller's u
    np.testing.assert_array_equal(row[COLUMNS["p_hat"]], np.arange(13.0, 21.0))
    np.testing.assert_array_equal(row[COLUMNS["te_hat"]], np.arange(24.0, 27.0))
    assert p.finish().paired == 1


def full(p, ks, state=True, reference=True, controller=True, grf=True):
    ks = np.asarray(ks, dtype=np.int64)
    if reference:
        p.add_references(ks, np.zeros((len(ks), 9)))
    if state:
        p.add_states(ks, np.zeros((len(ks), 9)), np.ones(len(ks), dtype=bool))
    if controller:
        values = np.zeros((len(ks), 27))
        values[:, 0] = ks / RATE
        p.add_controller_states(ks, values)
    if grf:
        p.add_grfs(ks, np.zeros((len(ks), 2)))


def test_a_sample_waits_for_its_part_until_the_window_passes():
    p, sink = pairer(window=50)
    full(p, [0, 1], controller=False)
    full(p, range(2, 40))
    p.advance()
    assert sink.ks == []  # sample 0 may still get its controller state
    full(p, range(40, 60))
    p.advance()
    assert sink.ks == list(range(2, 60))  # 0 and 1 given up on (59 − 1 > 50), the rest complete
    counts = p.finish()
    assert (counts.paired, counts.incomplete) == (58, 2)


def test_samples_with_no_message_count_up_to_the_last_state_only():
    p, _ = pairer()
    full(p, [0, 1, 5])
    full(p, [9], state=False, controller=False, grf=False)  # a reference published ahead
    counts = p.finish()
    assert (counts.paired, counts.incomplete, counts.reference_only) == (3, 3, 1)  # 2, 3, 4 lost; 9 ahead


def test_a_late_part_and_a_resent_state_are_counted_not_used():
    p, sink = pairer()
    full(p, [0, 1, 2])
    p.advance()
    p.add_states(k(1, 3, 3), np.ones((3, 9)), np.ones(3, dtype=bool))
    full(p, [3], state=False)
    counts = p.finish()
    assert (counts.late, counts.resent) == (1, 1)
    np.testing.assert_array_equal(sink.rows[-1][COLUMNS["x"]], np.ones(6))


def test_applied_effort_is_the_next_states_effort():
    p, sink = pairer(applied=True)
    for j in range(4):
        p.add_references(k(j), np.zeros((1, 9)))
        p.add_states(k(j), np.r_[np.zeros(6), [j, 10 * j, 100 * j]][None, :], np.array([True]))
    counts = p.finish()
    assert sink.ks == [0, 1, 2] and counts.paired == 3  # no controller state needed; 3 has no next
    np.testing.assert_array_equal(sink.rows[1][COLUMNS["u"]], [2, 20, 200])


def test_missing_samples_for_the_launch_summary():
    """Lost (no state or reference) and unanswered (no controller state) samples up to the last
    answered one; the ones after it were never answered (the run stopped), not missing."""
    p, _ = pairer()
    full(p, range(0, 20))
    full(p, [20, 21], controller=False)  # unanswered when the run stopped
    counts = p.finish()
    assert (counts.missing, counts.lost, counts.unanswered) == (0, 0, 0)
    q, _ = pairer()
    full(q, [0, 1, 2, 3, 5, 6])
    full(q, [7], controller=False)
    full(q, [8, 9])
    counts = q.finish()
    assert (counts.missing, counts.lost, counts.unanswered) == (2, 1, 1)
    assert (counts.first_missing, counts.first_lost) == (4, 4)


# --- settings --------------------------------------------------------------------------------------

def test_settings_in_order_of_precedence(tmp_path):
    bag = Bag(tmp_path, [], custom_data={"scale": "0.7", "rate_hz": "1000", "trial": '{"substeps": 8}',
                                         "unrelated": "x"})
    settings = SettingsReader(bag, {"scale": 1.3, "scale_geometry": None})
    settings.from_diagnostics({"sim_node": {"substeps": "2", "x0": "paper"},
                               "controller_node": {"rate_hz": "999.1"}})
    settings.assume({"duration_s": 4.0, "scale": 1.0})
    settings.infer("command_delay", None)
    assert settings.settings() == {"rate_hz": 1000.0, "scale": 1.3, "duration_s": 4.0, "substeps": 8,
                                   "scale_geometry": None, "x0": "paper", "command_delay": None}
    assert settings.sources() == {"rate_hz": "metadata", "scale": "command line",
                                  "duration_s": "assumed by the caller", "substeps": "metadata",
                                  "scale_geometry": "unknown", "x0": "/diagnostics of sim_node",
                                  "command_delay": "unknown"}


def test_values_are_typed_as_tuner_evaluate_prints_them():
    assert coerce("scale_geometry", "True") is True and coerce("substeps", "4") == 4
    assert coerce("rate_hz", "oops") == "oops" and coerce("x0", "desired") == "desired"


def test_the_rate_from_stamps():
    assert rate_from_stamps([0, 1_000_000, 2_000_000, 2_000_000, 4_000_000]) == 1000.0
    assert rate_from_stamps([5]) is None
    assert rate_from_stamps(np.arange(10) * 3_000_000) == pytest.approx(333.333, rel=1e-5)


# --- the decoder ------------------------------------------------------------------------------------

def test_the_decoder_counts_every_topic_and_keeps_each_nodes_last_report(messages, tmp_path):
    extra = [("/joint_states", 10**9, samples.joint_state_cdr(10**3, RATE, np.full(6, np.nan), np.zeros(3)))]
    statuses = ((5, (0, "sim_node", "a", "", [("k", "1")])), (6, (1, "sim_node", "b", "", [])))
    reports = [("/diagnostics", t, cdr.diagnostic_array_writer(t, [st]).bytes()) for t, st in statuses]
    bag = open_bag(write(tmp_path / "bag.mcap", messages + extra + reports))
    decoder = TopicDecoder(bag.path)
    batches = [b for chunk in bag.chunks() for b in decoder.decode(chunk)]
    assert decoder.topic_counts["/joint_states"] == 301 and decoder.topic_counts["/clock"] == 300
    assert decoder.rejections.counts == {"/joint_states: non_finite": 1}
    assert decoder.diagnostics["sim_node"] == {"level": 1, "message": "b"}
    assert {b.topic for b in batches} == {"/joint_states", "/grf", "/reference", "/controller/state"}


def test_the_decoder_refuses_a_contract_topic_of_another_type(tmp_path):
    path = tmp_path / "odd.mcap"
    with path.open("wb") as handle:
        writer = Writer(handle)
        writer.start(profile="ros2")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"")
        channel = writer.register_channel("/grf", "cdr", schema)
        writer.add_message(channel, 0, b"\x00\x01\x00\x00\x01\x00\x00\x00\x00", 0)
        writer.finish()
    bag = open_bag(path)
    with pytest.raises(TrialError, match="/grf has message type 'std_msgs/msg/String'"):
        TopicDecoder(path).decode(next(bag.chunks()))


# --- the accumulator --------------------------------------------------------------------------------

def test_the_accumulator_counts_up_to_the_first_divergence_and_finds_heel_strikes():
    rng = np.random.default_rng(3)
    rows = np.zeros((300, ROW))
    rows[:, 0] = np.arange(300) / RATE
    rows[:, COLUMNS["x"]] = rng.normal(scale=0.01, size=(300, 6))
    rows[:, COLUMNS["u"]] = rng.normal(scale=100, size=(300, 3))
    rows[:, COLUMNS["grf"].start + 1] = np.where((np.arange(300) // 50) % 2, 300.0, 0.0)  # Fz steps
    rows[200, COLUMNS["u"].start + 1] = 1.0e4  # at the bound: a clamped effort
    acc = TrialAccumulator(ClosedLoopSettings(), plot_points=None)
    for start in range(0, 300, 64):  # blocks of any size
        acc.add(np.arange(start, min(start + 64, 300)), rows[start:start + 64])
    assert acc.counted == 200 and acc.divergence.t == 0.2 and "effort u2" in acc.divergence.reason
    want = TableII.from_arrays(rows[:200, COLUMNS["x"]], rows[:200, COLUMNS["ref"]], rows[:200, COLUMNS["u"]])
    assert TableII.from_accumulator(acc.acc) == want
    assert acc.heel_strikes == [0.05, 0.15, 0.25] and acc.plots.n == 300
