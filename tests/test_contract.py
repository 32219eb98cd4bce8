"""One rule, one place: a message the nodes reject, the offline analysis rejects for the
same reason, and a message the nodes accept, the analysis reads as the same sample.

The same table of messages goes through the nodes' path (``stack_contract.samples
.*_from_cdr``, what the controller, the plants and the reference node call on each
message) and through the analysis' path (a bag holding them, read by ``analysis``
with the batch readers). Also: the value rules' two evaluations agree, and the
controller-state layout and the stamp <-> k rules.
"""

from __future__ import annotations

import math
import struct
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from analysis.bag import open_bag
from analysis.synthetic import trial_messages
from analysis.trial import COLUMNS, analyse
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_contract import cdr, names, samples
from stack_contract.rules import FINITE_MAX, VALUE_RULES, Field, MessageRejected, ValueRule
from tests.mcap_helpers import write_mcap

RATE = 1000.0
N = 60  # samples in the trial the bad messages are put into
J = names.JOINT_NAMES
REORDERED = ("knee", "hip_vertical", "thigh")
NAN, INF = math.nan, math.inf


def _js(k, names_=J, position=(0.1, 1.2, 0.3), velocity=(0.0, 0.5, -0.5), effort=(1.0, 2.0, 3.0), frame=""):
    return cdr.joint_state_writer(names.stamp_ns(k, RATE), names_, position, velocity, effort, frame).bytes()


def _wrench(k, force=(-10.0, 0.0, 50.0), torque=(0.0, 0.0, 0.0), frame=names.GRF_FRAME):
    return cdr.wrench_stamped_writer(names.stamp_ns(k, RATE), frame, force, torque).bytes()


def _reference(k, joint_names=J, points=(((0.0, 1.1, 0.2), (0.0, 0.1, 0.2), (0.0, 1.0, 2.0), (), 0),)):
    return cdr.joint_trajectory_writer(names.stamp_ns(k, RATE), joint_names, list(points)).bytes()


def _state_values(k, at=None, value=None):
    values = np.linspace(-1.0, 1.0, names.CONTROLLER_STATE_SIZE)
    values[0] = k / RATE
    if at is not None:
        values[at] = value
    return values


def _controller_state(k, label=names.CONTROLLER_STATE_LABEL, values=None):
    values = _state_values(k) if values is None else values
    return cdr.float64_multi_array_writer(label, values).bytes()


def _command(label=names.COMMAND_LABEL, data=(1.0, 2.0, 3.0)):
    return cdr.float64_multi_array_writer(label, data).bytes()


def _nanosec(payload: bytes, nanosec: int = 1_000_000_000) -> bytes:
    return payload[:8] + struct.pack("<I", nanosec) + payload[12:]


def _big_endian_wrench(k):
    ns = names.stamp_ns(k, RATE)
    frame = names.GRF_FRAME.encode() + b"\x00"
    body = struct.pack(">iII", ns // 10**9, ns % 10**9, len(frame)) + frame + bytes(-len(frame) % 4)
    body += bytes(-len(body) % 8) + struct.pack(">6d", -10.0, 0.0, 50.0, 0.0, 0.0, 0.0)
    return b"\x00\x00\x00\x00" + body


def _shuffled_state_label():
    fields = list(names.CONTROLLER_STATE_FIELDS)
    groups = [fields[s] for s in names.CONTROLLER_STATE_SLICES.values()]
    groups = groups[::-1]  # the groups in reverse order
    return ",".join(f for g in groups for f in g), np.concatenate(groups), groups


def _shuffled_state(k):
    label, _, groups = _shuffled_state_label()
    contract = _state_values(k)
    by_name = dict(zip(names.CONTROLLER_STATE_FIELDS, contract, strict=True))
    return cdr.float64_multi_array_writer(label, [by_name[f] for g in groups for f in g]).bytes()


# (topic, sample k it replaces, payload, the reason the nodes give or None when they accept it)
CASES = [
    ("/joint_states", 3, _js(3, position=(NAN, 1.2, 0.3)), "non_finite"),  # the template's shape
    ("/joint_states", 4, _js(4, velocity=(0.0, INF, 0.0)), "non_finite"),
    ("/joint_states", 5, _js(5, effort=(0.0, 0.0, -INF)), "non_finite"),
    ("/joint_states", 6, _js(6, REORDERED, position=(0.3, NAN, 1.2)), "non_finite"),  # general path
    ("/joint_states", 7, _js(7, REORDERED, position=(0.3, 0.1, 1.2), velocity=(-0.5, 0.0, 0.5),
                             effort=(3.0, 1.0, 2.0)), None),
    ("/joint_states", 8, _js(8, ("hip_vertical", "thigh", "ankle")), "unknown_joint"),
    ("/joint_states", 9, _js(9, ("hip_vertical", "thigh"), (0.1, 1.2), (0.0, 0.5), (1.0, 2.0)),
     "missing_joint"),
    ("/joint_states", 10, _js(10, ("thigh", "thigh", "knee")), "duplicate_joint"),
    ("/joint_states", 11, _js(11, velocity=(0.0, 0.5)), "wrong_length"),
    ("/joint_states", 12, _js(12, effort=(1.0, 2.0)), "wrong_length"),
    ("/joint_states", 13, _js(13, effort=()), None),
    ("/joint_states", 14, _js(14)[:40], "malformed"),
    ("/joint_states", 15, _nanosec(_js(15)), "malformed"),  # a stamp with nanosec ≥ 1e9
    ("/joint_states", 16, _js(16, frame="map")[:19] + b"x" + _js(16, frame="map")[20:], "malformed"),
    ("/joint_states", 17, _js(17, frame="map"), None),
    ("/joint_states", 18, _js(18) + bytes(12), None),  # padded, as rmw_fastrtps sends
    ("/joint_states", 19, _js(19, velocity=(0.0, 1e200, 0.0)), "out_of_range"),  # the probe's q̇
    ("/grf", 20, _wrench(20, force=(NAN, 0.0, 50.0)), "non_finite"),
    ("/grf", 21, _wrench(21, torque=(0.0, INF, 0.0)), "non_finite"),
    ("/grf", 22, _wrench(22, frame="world"), "bad_frame"),
    ("/grf", 23, _wrench(23)[:30], "malformed"),
    ("/grf", 24, _big_endian_wrench(24), None),
    ("/grf", 25, _nanosec(_wrench(25), 2**32 - 1), "malformed"),
    ("/grf", 26, _wrench(26, force=(-10.0, 0.0, 1e300)), "out_of_range"),
    ("/reference", 27, _reference(27, points=(((NAN, 1, 0), (0, 0, 0), (0, 0, 0), (), 0),)), "non_finite"),
    ("/reference", 28, _reference(28, points=(((0, 1, 0), (0, 0, 0), (), (), 0),)), "wrong_length"),
    ("/reference", 29, _reference(29, points=(((0, 1, 0), (0, 0, 0), (0, 0, 0), (), 0),) * 2),
     "wrong_length"),
    ("/reference", 30, _reference(30, REORDERED, points=(((0.2, 0.0, 1.1), (0.2, 0.0, 0.1), (2.0, 0.0, 1.0),
                                                          (), 5),)), None),
    ("/reference", 31, _reference(31, ("hip_vertical", "thigh", "foot")), "unknown_joint"),
    ("/reference", 32, _reference(32, REORDERED, points=(((0.2, 0.0, 1.1), (0.2, 0.0, 0.1), (2.0, 0.0, 1e6),
                                                          (), 0),)), "out_of_range"),
    ("/controller/state", 33, _controller_state(33, values=_state_values(33, 22, NAN)), "non_finite"),
    ("/controller/state", 34, _controller_state(34, label="t_s,a,b"), "bad_layout"),
    ("/controller/state", 35, _controller_state(35, values=_state_values(35)[:20]), "wrong_length"),
    ("/controller/state", 36, _shuffled_state(36), None),
    ("/controller/state", 37, _controller_state(37)[:-5], "malformed"),
    ("/controller/state", 38, _controller_state(38, values=_state_values(38, 15, INF)), "non_finite"),
    ("/controller/state", 39, _controller_state(39, values=_state_values(39, 22, 1e300)), "out_of_range"),
    ("/effort_controller/commands", 40, _command(data=(1.0, NAN, 3.0)), "non_finite"),
    ("/effort_controller/commands", 41, _command(label="", data=(1.0, 2.0)), "wrong_length"),
    ("/effort_controller/commands", 42, _command(label="knee,hip_vertical,thigh"), None),
    ("/effort_controller/commands", 43, _command(label="knee,hip,thigh"), "unknown_joint"),
    ("/effort_controller/commands", 44, _command(label="", data=(1.0, 2.0, 3.0)), None),
    ("/effort_controller/commands", 45, _command(data=(1e300, 2.0, 3.0)), "out_of_range"),  # the probe's
    ("/clock", 46, _nanosec(cdr.write_clock(names.stamp_ns(46, RATE))), "malformed"),
]

NODE_PATH = {  # what the nodes call on each message
    "/joint_states": lambda d: samples.joint_state_from_cdr(d, RATE),
    "/grf": lambda d: samples.grf_from_cdr(d, RATE),
    "/reference": lambda d: samples.reference_from_cdr(d, RATE),
    "/controller/state": samples.controller_state_values_from_cdr,
    "/effort_controller/commands": samples.command_from_cdr,
    "/clock": samples.clock_from_cdr,
}


def node_reason(topic, payload):
    try:
        NODE_PATH[topic](payload)
    except MessageRejected as exc:
        return exc.reason
    return None


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    trial = simulate(settings=ClosedLoopSettings(duration_s=N / RATE))
    replaced = {(topic, k): payload for topic, k, payload, _ in CASES}
    messages = []
    for topic, log_time, payload in trial_messages(trial):
        k = names.sample_from_ns(log_time + (1_000_000 if topic == "/reference" else 0), RATE)
        messages.append((topic, log_time, replaced.get((topic, k), payload)))
    path = write_mcap(tmp_path_factory.mktemp("contract") / "bad.mcap", messages)
    return trial, analyse(open_bag(path), plot_points=None)


def test_the_table_exercises_both_paths_of_every_topic():
    """Each topic has messages in the template's shape and in others, valid and rejected."""
    reasons = {reason for *_, reason in CASES}
    assert {"non_finite", "out_of_range", "malformed", "wrong_length", "unknown_joint", "missing_joint",
            "duplicate_joint", "bad_frame", "bad_layout", None} <= reasons
    for topic in NODE_PATH:
        shapes = {_fixed_layout(topic).read(p) is not None for t, _, p, _ in CASES if t == topic}
        assert True in shapes or topic in ("/clock",), topic


def _fixed_layout(topic):
    return {"/joint_states": samples.JOINT_STATE_LAYOUT, "/grf": samples.GRF_LAYOUT,
            "/reference": samples.REFERENCE_LAYOUT, "/controller/state": samples.CONTROLLER_STATE_LAYOUT,
            "/effort_controller/commands": samples.COMMAND_LAYOUT, "/clock": samples.CLOCK_LAYOUT}[topic]


def test_the_analysis_rejects_what_the_nodes_reject_for_the_same_reason(analysed):
    _, result = analysed
    want = Counter(f"{topic}: {reason}" for topic, _, payload, reason in CASES if reason is not None)
    assert want == Counter(result.rejections.counts)
    for topic, _, payload, reason in CASES:
        assert node_reason(topic, payload) == reason, (topic, reason)


def test_the_analysis_reads_what_the_nodes_accept_as_the_same_sample(analysed):
    trial, result = analysed
    t = np.rint(result.series["t"][:, 0] * RATE).astype(int)
    rows = {k: i for i, k in enumerate(t)}
    required = ("/joint_states", "/reference", "/controller/state")
    required_rejects = {k for topic, k, _, reason in CASES if reason is not None and topic in required}
    assert set(rows) == set(range(N)) - required_rejects
    for topic, k, payload, reason in CASES:
        if reason is not None or topic not in ("/joint_states", "/reference", "/controller/state", "/grf"):
            continue
        got = NODE_PATH[topic](payload)
        row = {name: result.series[name][rows[k]] for name in COLUMNS}
        if topic == "/joint_states":
            np.testing.assert_array_equal(row["x"], got.state)
        elif topic == "/reference":
            np.testing.assert_array_equal(row["ref"], got.reference)
        elif topic == "/grf":
            np.testing.assert_array_equal(row["grf"], [got.fx, got.fz])
        else:
            np.testing.assert_array_equal(row["u"], got[21:24])
            np.testing.assert_array_equal(row["p_hat"], got[13:21])
    # a rejected GRF leaves its sample without one, not out of the table
    for k in (20, 21, 22, 23, 25, 26):
        assert np.all(np.isnan(result.series["grf"][rows[k]]))


def test_a_rejected_message_is_counted_in_the_launch_summary_and_does_not_crash_it(analysed, tmp_path):
    from recorder import summary

    _, result = analysed
    s = summary.summary_of(result, "bad.mcap")
    assert s["rejected"] == dict(result.rejections.counts) and s["rejected_total"] == result.rejections.total
    assert "rejected" in summary.format_summary(s)


# --- the value rules ---------------------------------------------------------------------------

BOUNDED = ValueRule("/test", (Field("a", ("x", "y"), ("m", "m"), low=-1.0, high=(2.0, 3.0), why="a test"),
                              Field("b", ("z",), ("N",))))
edges = st.sampled_from([-1.0, 2.0, 3.0, FINITE_MAX, -FINITE_MAX])
values_rows = st.lists(st.lists(st.one_of(st.floats(), edges), min_size=3, max_size=3), min_size=1,
                       max_size=20)


@settings(max_examples=300, deadline=None)
@given(values_rows, st.sampled_from([BOUNDED, *VALUE_RULES.values()]))
def test_one_message_and_a_batch_are_judged_alike(rows, rule):
    array = np.array([(row * rule.size)[:rule.size] for row in rows], dtype=np.float64).reshape(len(rows), -1)
    many = rule.violations(array)
    for i, row in enumerate(array.tolist()):
        one = rule.violation(row)
        assert many[i] == (one is not None)
        if one is not None:
            first_bad = next(v for v, lo, hi in zip(row, rule._lows, rule._highs, strict=True)
                             if not lo <= v <= hi)
            assert one.reason == ("out_of_range" if math.isfinite(first_bad) else "non_finite")


def test_bounds_name_field_entry_and_unit():
    assert BOUNDED.violation([0.0, 2.5, 1e300]) is None
    rejected = BOUNDED.violation([2.5, 0.0, 0.0])
    assert rejected.reason == "out_of_range" and "a x = 2.5 m outside [-1, 2] m" in rejected.detail
    assert BOUNDED.violation([0.0, 0.0, math.inf]).reason == "non_finite"
    with pytest.raises(ValueError, match="bounds"):
        Field("c", ("x",), ("m",), low=1.0, high=0.0, why="a test")
    with pytest.raises(ValueError, match="bounds"):
        Field("c", ("x", "y"), ("m", "m"), low=(0.0,), why="a test")
    with pytest.raises(ValueError, match="says why"):
        Field("c", ("x",), ("m",), low=0.0)


def test_every_value_has_a_unit():
    for rule in VALUE_RULES.values():
        for f in rule.fields:
            assert len(f.units) == len(f.entries) and all(f.units), f.name


def test_every_measured_value_has_physical_bounds_beyond_the_paper_trial():
    """The bounds reject the probe's finite nonsense and pass the trial's every sample."""
    trial = simulate()
    bounded = {"joint_state": np.hstack([trial.x, trial.u]), "command": trial.u,
               "reference": trial.reference, "grf": np.hstack([-trial.grf[:, :1], np.zeros((len(trial.t), 1)),
                                                              trial.grf[:, 1:], np.zeros((len(trial.t), 3))])}
    for kind, values in bounded.items():
        rule = VALUE_RULES[kind]
        assert all(f.bounded and f.why for f in rule.fields), kind
        assert not rule.violations(values).any(), kind
        for column in range(rule.size):  # every entry has a bound below 1e200
            row = values[0].copy()
            row[column] = 1e200
            assert rule.violation(row.tolist()).reason == "out_of_range", (kind, column)


# --- layouts and sample indices ------------------------------------------------------------------

def test_the_contract_label_reads_as_the_contract_slices():
    assert samples.state_layout(names.CONTROLLER_STATE_LABEL) == names.CONTROLLER_STATE_SLICES


def test_a_reordered_label_reads_the_same_values():
    assert samples.controller_state_values_from_cdr(_shuffled_state(36)) == _state_values(36).tolist()


@pytest.mark.parametrize("label, match", [("qr_a,qr_b", "t_s"),
                                          (names.CONTROLLER_STATE_LABEL.replace("u_knee,", ""), "u_")])
def test_a_label_without_a_quantity_is_refused(label, match):
    with pytest.raises(ValueError, match=match):
        samples.state_layout(label)


@settings(max_examples=300, deadline=None)
@given(st.integers(-2**31 * 10**9, 2**31 * 10**9), st.sampled_from([1000.0, 10000.0, 333.0, 1e-3 + 1000]))
def test_sample_indices_of_arrays_equal_those_of_single_stamps(ns, rate):
    assert names.samples_from_ns([ns], rate)[0] == names.sample_from_ns(ns, rate)
    t = ns / 1e9
    assert names.samples_from_seconds([t], rate)[0] == names.sample_from_seconds(t, rate)
