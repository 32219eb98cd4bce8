"""Offline bag analysis: CDR codec, stamp pairing, Table II equal to the offline loop, bad input.

Bags here are written with the independent ``rosbags`` rosbag2 writer (analysis.synthetic);
the end-to-end test against bags of the running stack is in test_analysis_stack.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import shutil
import subprocess
import sys
import tracemalloc
import types
from pathlib import Path

import numpy as np
import pytest

from analysis import trial as trial_module
from analysis.__main__ import main as analysis_main
from analysis.bag import open_bag
from analysis.figures import FIGURES, write_figures
from analysis.report import write_markdown
from analysis.robustness import write_study
from analysis.synthetic import trial_messages, write_trial_bag, write_trial_mcap
from analysis.trial import COLUMNS, ROW, Decimated, analyse
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from stack_contract import cdr

REPO = Path(__file__).resolve().parent.parent


def rel_close(a, b, rel=1e-12):
    return math.isclose(a, b, rel_tol=rel, abs_tol=1e-300)


def assert_same_summary(got: dict, want: dict, rel=1e-12):
    assert set(got) == set(want)
    for key, value in want.items():
        if isinstance(value, list):
            assert len(got[key]) == len(value)
            assert all(rel_close(g, w, rel) for g, w in zip(got[key], value, strict=True)), key
        elif isinstance(value, float):
            assert rel_close(got[key], value, rel), key
        else:
            assert got[key] == value, key


@pytest.fixture(scope="module")
def nominal():
    return simulate(settings=ClosedLoopSettings(duration_s=1.0))


@pytest.fixture(scope="module")
def nominal_bag(nominal, tmp_path_factory):
    return write_trial_bag(tmp_path_factory.mktemp("bags") / "nominal", nominal)


# --- Table II from a bag equals the offline closed loop --------------------------------

def test_table_equals_offline_closed_loop(nominal, nominal_bag):
    result = analyse(open_bag(nominal_bag))
    assert result.samples == 1000 and result.divergence is None
    assert result.warnings == []
    assert_same_summary(result.summary(), nominal.summary())
    assert all(v == "metadata" for v in result.settings_source.values())


def test_cli_json_equals_tuner_evaluate_json(nominal_bag):
    tuner = subprocess.run([sys.executable, "-m", "tuner", "evaluate", "--json", "--duration", "1"],
                           cwd=REPO, capture_output=True, text=True, timeout=120, check=True)
    ours = subprocess.run([sys.executable, "-m", "analysis", "report", str(nominal_bag), "--json"],
                          cwd=REPO, capture_output=True, text=True, timeout=120, check=True)
    assert_same_summary(json.loads(ours.stdout), json.loads(tuner.stdout), rel=1e-9)


def _write_messages(path: Path, messages, topics=None, msgtypes=None):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    msgtypes = {**trial_module.CONTRACT, **(msgtypes or {})}
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {}
        for topic, log_time, payload in messages:
            if topics is not None and topic not in topics:
                continue
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtypes[topic], typestore=typestore)
            writer.write(conns[topic], log_time, payload)
    return path


def test_pairing_by_stamp_not_by_arrival(nominal, tmp_path):
    """Reference far ahead, state and controller state swapped: the same table."""
    messages = list(trial_messages(nominal))
    rng = np.random.default_rng(1)
    refs = [m for m in messages if m[0] == "/reference"]
    others = [m for m in messages if m[0] != "/reference"]
    shuffled = []
    for start in range(0, len(others), 60):  # shuffle within windows of ten samples
        window = others[start:start + 60]
        shuffled += [window[i] for i in rng.permutation(len(window))]
    # references arrive in bursts up to 900 samples ahead (transient local, depth 1000)
    late_refs = refs[900:] + [None] * (len(shuffled) - len(refs[900:]))
    pairs = zip(shuffled, late_refs, strict=True)
    ordered = refs[:900] + [m for pair in pairs for m in pair if m is not None]
    bag = _write_messages(tmp_path / "shuffled", ordered)
    result = analyse(open_bag(bag))
    assert result.settings_source["rate_hz"] == "inferred"  # this bag has no custom_data
    want = nominal.table.to_dict()
    got = result.table.to_dict()
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-12)


def test_samples_missing_from_every_topic_are_counted(nominal, tmp_path):
    lost = range(400_000_000, 450_000_000)  # 50 samples the recorder never got
    def sample_ns(topic, log_time):  # the synthetic bag logs each reference 1 ms before its stamp
        t = log_time + (1_000_000 if topic == "/reference" else 0)
        return t - t % 1_000_000

    messages = [m for m in trial_messages(nominal) if sample_ns(m[0], m[1]) not in lost]
    result = analyse(open_bag(_write_messages(tmp_path / "lost", messages)))
    assert result.samples == 950 and result.incomplete == 50
    assert any("50 sample(s) lacked a partner" in w for w in result.warnings)


def test_settings_inferred_without_metadata(nominal, tmp_path):
    bag = write_trial_bag(tmp_path / "bare", nominal, custom_data={})
    result = analyse(open_bag(bag))
    s, src = result.settings, result.settings_source
    assert s["rate_hz"] == 1000.0 and src["rate_hz"] == "inferred"
    assert s["duration_s"] == 1.0 and src["duration_s"] == "inferred"
    assert s["x0"] == "desired" and src["x0"] == "inferred"
    assert s["scale"] is None and src["scale"] == "unknown"
    assert analyse(open_bag(bag), scale=1.3).settings_source["scale"] == "command line"


def test_bare_mcap_reads_its_embedded_metadata(nominal_bag, nominal):
    mcap = next(nominal_bag.glob("*.mcap"))
    result = analyse(open_bag(mcap))
    assert result.settings["scale"] == 1.0 and result.settings_source["scale"] == "metadata"
    assert_same_summary(result.summary(), nominal.summary())


def test_applied_effort_equals_command_in_lockstep_and_fills_gaps(nominal, tmp_path):
    """--effort applied: u_k from /joint_states of k+1; a missing controller answer is no gap."""
    messages = [m for m in trial_messages(nominal)
                if not (m[0] == "/controller/state" and 100_000_000 <= m[1] - 2000 < 200_000_000)]
    bag = _write_messages(tmp_path / "gaps", messages)
    commanded = analyse(open_bag(bag))
    assert commanded.samples == 900 and any("--effort applied" in w for w in commanded.warnings)
    applied = analyse(open_bag(bag), effort="applied")
    assert applied.samples == 1000 and applied.effort == "applied"
    want = nominal.table.to_dict()
    for key, value in applied.table.to_dict().items():
        np.testing.assert_allclose(value, want[key], rtol=1e-12)
    # without /controller/state at all: the table still, Figs. 9-10 empty (said so)
    bare = _write_messages(tmp_path / "bare", [m for m in messages if m[0] != "/controller/state"])
    result = analyse(open_bag(bare), effort="applied")
    # the last sample has no next state, so no applied effort: 999
    assert result.samples == 999 and any("Figs. 9-10" in w for w in result.warnings)
    proc = run_cli("report", bare)
    assert proc.returncode == 1 and "missing topic(s) /controller/state" in proc.stderr


def _with_rows(result, **changes):
    arrays = {name: getattr(result, name).copy() for name in ("x", "u")}
    for name, (row, values) in changes.items():
        arrays[name][row] = values
    return dataclasses.replace(result, **arrays)


@pytest.mark.parametrize("change, t_div, counted, reason", [
    ({"u": (500, [0.0, 0.0, 1.0e4])}, 0.5, 500, "effort u3"),  # clamped at the bound (beyond: rejected)
    ({"x": (250, [0.6, 1.2, 0.2, 0.0, 0.0, 0.0])}, 0.25, 250, "hip travel"),
])
def test_divergence_reported_like_the_closed_loop(nominal, tmp_path, change, t_div, counted, reason):
    bag = write_trial_bag(tmp_path / "div", _with_rows(nominal, **change))
    result = analyse(open_bag(bag))
    assert result.divergence is not None and result.divergence.t == pytest.approx(t_div)
    assert result.samples == counted
    text = result.divergence.describe()
    assert reason in text and "largest tracking error in x" in text
    summary = result.summary()
    assert summary["diverged"] is True and summary["diverged_at"] == pytest.approx(t_div)
    # the counted samples are exactly the first ones of the stable run
    from prosthesis_core.cost import TableII
    want = TableII.from_arrays(nominal.x[:counted], nominal.reference[:counted], nominal.u[:counted])
    np.testing.assert_allclose(result.table.rmse, want.rmse, rtol=1e-12)


def test_a_non_finite_state_is_rejected_as_the_nodes_reject_it(nominal, tmp_path):
    """Not a divergence: no valid message holds one (the controller refuses it too)."""
    bag = write_trial_bag(tmp_path / "nan", _with_rows(nominal, x=(300, [np.nan, 1.2, 0.2, 0.0, 0.0, 0.0])))
    result = analyse(open_bag(bag))
    assert result.divergence is None and result.samples == 999 and result.incomplete == 1
    assert result.rejections.counts == {"/joint_states: non_finite": 1}
    assert any("/joint_states: non_finite ×1" in w for w in result.warnings)


def test_divergence_of_the_paper_gains_at_minus_30_percent_names_a_state(tmp_path):
    """The pinned finding: the 0.7 plant with the paper's gains runs away within ~15 ms."""
    settings = ClosedLoopSettings(duration_s=0.05, scale=0.7)
    offline = simulate(settings=settings)
    assert offline.diverged
    k = len(offline.t)
    # the sample the offline loop refused: its effort beyond the bound, as the controller
    # publishes it (clamped at effort_limit, at the bound), appended to the bag
    grown = dataclasses.replace(
        offline, t=np.append(offline.t, k / 1000.0), x=np.vstack([offline.x, offline.x[-1]]),
        reference=np.vstack([offline.reference, offline.reference[-1]]),
        u=np.vstack([offline.u, [0.0, 0.0, 1.0e4]]), grf=np.vstack([offline.grf, offline.grf[-1]]),
        **{n: np.vstack([getattr(offline, n), getattr(offline, n)[-1]])
           for n in ("qr", "dqr", "s", "s_delta", "p_hat")})
    result = analyse(open_bag(write_trial_bag(tmp_path / "b07", grown)))
    assert result.summary()["diverged_at"] == pytest.approx(offline.diverged_at)
    assert_same_summary({k: v for k, v in result.summary().items() if k != "duration_s"},
                        {k: v for k, v in offline.summary().items() if k != "duration_s"})


# --- bad input: clear message, non-zero exit, never a traceback ------------------------

def run_cli(*args):
    """``python -m analysis ARGS`` in this process (an exception would fail the test as a
    traceback would); test_cli_json_equals_tuner_evaluate_json runs the real command."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = analysis_main([str(a) for a in args])
        except SystemExit as exc:
            code = exc.code
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def test_missing_path(tmp_path):
    proc = run_cli("report", tmp_path / "nothing")
    assert proc.returncode == 2 and "no such file or directory" in proc.stderr


def test_not_a_bag(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    proc = run_cli("report", tmp_path)
    assert proc.returncode == 2 and "not a bag" in proc.stderr
    proc = run_cli("report", tmp_path / "notes.txt")
    assert proc.returncode == 2 and "not an MCAP file" in proc.stderr
    (tmp_path / "fake.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 100)
    proc = run_cli("report", tmp_path / "fake.mcap")
    assert proc.returncode == 1 and "error:" in proc.stderr


def test_bad_metadata(tmp_path, nominal_bag):
    bag = tmp_path / "bag"
    shutil.copytree(nominal_bag, bag)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2")
    proc = run_cli("report", bag)
    assert proc.returncode == 2 and "not valid YAML" in proc.stderr
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  relative_file_paths: [gone.mcap]\n")
    proc = run_cli("report", bag)
    assert proc.returncode == 2 and "gone.mcap" in proc.stderr


@pytest.fixture(scope="module")
def long_bag(nominal, tmp_path_factory):
    """8 s (the 1 s trial eight times): several 1 MiB chunks."""
    return write_trial_bag(tmp_path_factory.mktemp("bags") / "long", nominal, repeat=8, custom_data={})


@pytest.mark.parametrize("keep", [0.45, 0.8])
def test_truncated_mcap_is_analysed_up_to_the_last_complete_chunk(nominal, long_bag, tmp_path, keep):
    """The recorder killed mid-run: no summary, no footer, a cut chunk, no metadata.yaml."""
    data = next(long_bag.glob("*.mcap")).read_bytes()
    bag = tmp_path / "killed"
    bag.mkdir()
    (bag / "killed_0.mcap").write_bytes(data[: int(len(data) * keep)])
    proc = run_cli("report", bag, "--json")
    assert proc.returncode == 0, proc.stderr
    assert "truncated" in proc.stderr and "no metadata.yaml" in proc.stderr
    summary = json.loads(proc.stdout)
    result = analyse(open_bag(bag))
    assert result.samples == int(round(summary["duration_s"] * 1000))
    assert 1000 < result.samples < 8000 * keep
    from prosthesis_core.cost import TableII
    n = result.samples
    reps = int(np.ceil(n / 1000))
    x, r, u = (np.concatenate([a] * reps)[:n] for a in (nominal.x, nominal.reference, nominal.u))
    want = TableII.from_arrays(x, r, u)
    np.testing.assert_allclose(summary["RMSE"], want.rmse, rtol=1e-12)
    np.testing.assert_allclose(summary["Cost"], want.cost, rtol=1e-12)


def test_truncated_before_the_first_chunk(nominal_bag, tmp_path):
    data = next(nominal_bag.glob("*.mcap")).read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:5000])
    proc = run_cli("report", tmp_path / "cut.mcap")
    assert proc.returncode == 1 and "truncated or corrupt after 0 complete chunk(s)" in proc.stderr


def test_missing_topics(nominal, tmp_path):
    topics = [t for t in trial_module.CONTRACT if t != "/controller/state"]
    bag = write_trial_bag(tmp_path / "partial", nominal, topics=topics)
    proc = run_cli("report", bag)
    assert proc.returncode == 1 and "missing topic(s) /controller/state" in proc.stderr
    # the same bag without metadata.yaml: found while streaming
    (bag / "metadata.yaml").unlink()
    proc = run_cli("report", bag)
    assert proc.returncode == 1 and "missing topic(s) /controller/state" in proc.stderr


def test_unknown_message_type(nominal, tmp_path):
    messages = [m for m in trial_messages(nominal)]
    bag = _write_messages(tmp_path / "odd", messages, msgtypes={"/joint_states": "std_msgs/msg/String"})
    proc = run_cli("report", bag)
    assert proc.returncode == 1
    assert "/joint_states has type std_msgs/msg/String" in proc.stderr
    (bag / "metadata.yaml").unlink()
    proc = run_cli("report", bag)
    assert proc.returncode == 1 and "message type 'std_msgs/msg/String'" in proc.stderr


def test_malformed_messages_are_counted_not_used(nominal, tmp_path):
    messages = list(trial_messages(nominal))
    broken = []
    for topic, t, payload in messages:
        if topic == "/joint_states" and t == 10_000_000:
            payload = payload[:30]  # cut
        if topic == "/joint_states" and t == 20_000_000:
            payload = cdr.joint_state_writer(t, ("hip", "thigh", "knee"), [0, 0, 0], [0, 0, 0], []).bytes()
        broken.append((topic, t, payload))
    result = analyse(open_bag(_write_messages(tmp_path / "broken", broken)))
    assert result.rejections.total == 2 and result.incomplete == 2
    assert result.samples == 998
    assert any("rejected" in w for w in result.warnings)


def test_bad_flags_exit_2(nominal_bag):
    for args in (["report", nominal_bag, "--scale", "-1"], ["report"], ["frobnicate"],
                 ["report", nominal_bag, "--label", "a", "--label", "b"]):
        proc = run_cli(*args)
        assert proc.returncode == 2 and "error:" in proc.stderr and proc.stderr.count("\n") == 1


# --- streaming: memory does not grow with the bag --------------------------------------

def test_decimated_copy_is_bounded_and_evenly_spaced():
    keep = Decimated(100)
    rows = np.zeros((1037, ROW))
    rows[:, 0] = np.arange(1037)
    for start in range(0, 1037, 64):
        keep.extend(rows[start:start + 64])
    t = keep.column("t")[:, 0]
    assert keep.n <= 100 and keep.stride == 16
    np.testing.assert_array_equal(t, np.arange(0, 1037, 16))


def test_memory_does_not_grow_with_bag_length(tmp_path):
    """A 7.2 s bag needs no more memory than a 1.2 s one (streaming, decimated figure data)."""
    piece = simulate(settings=ClosedLoopSettings(duration_s=0.3))
    # small chunks, so that one decompressed chunk is not what the peak measures
    short = write_trial_mcap(tmp_path / "short.mcap", piece, repeat=4)
    long = write_trial_mcap(tmp_path / "long.mcap", piece, repeat=24)
    peaks = []
    for bag in (short, long):
        tracemalloc.start()
        result = analyse(open_bag(bag), plot_points=400)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert result.series["t"].shape[0] <= 400
    assert result.samples == 7200 and result.plot_stride == 32
    assert peaks[1] < 1.3 * peaks[0], peaks


# --- figures and reports ----------------------------------------------------------------

def test_figures_and_markdown_report(nominal_bag, nominal, tmp_path):
    scaled = simulate(settings=ClosedLoopSettings(duration_s=1.0, scale=1.3))
    other = write_trial_bag(tmp_path / "scaled", scaled)
    proc = run_cli("report", nominal_bag, "--compare", other, "--plots", tmp_path / "plots")
    assert proc.returncode == 0, proc.stderr
    for name in FIGURES:
        assert (tmp_path / "plots" / name).stat().st_size > 20_000, name
    report = (tmp_path / "plots" / "report.md").read_text()
    assert "| Cost |" in report.replace("**Cost**", "Cost") and "fig9_parameters.png" in report
    assert "Δ" in report and "scaled (scale 1.3)" in report
    assert "[1]" in proc.stdout and "[2]" in proc.stdout


def test_robustness_table_reports_divergence(nominal, tmp_path):
    bags = [write_trial_bag(tmp_path / "n", nominal)]
    bags.append(write_trial_bag(tmp_path / "m", dataclasses.replace(
        _with_rows(nominal, u=(15, [0, 0, 1e4])), settings=ClosedLoopSettings(duration_s=1.0, scale=0.7))))
    plus = simulate(settings=ClosedLoopSettings(duration_s=1.0, scale=1.3))
    bags.append(write_trial_bag(tmp_path / "p", plus))
    trials = [analyse(open_bag(b)) for b in bags]
    path = write_study(trials, tmp_path / "study", command="ros2_ws/robustness.sh --out X")
    text = path.read_text()
    assert "| Cost" in text and "diverged at 0.015 s" in text and "+7.7 %" in text and "+10.0 %" in text
    assert "ros2_ws/robustness.sh --out X" in text
    cost = [t.table.cost for t in trials]
    assert f"{100 * (cost[2] - cost[0]) / cost[0]:+.1f} %".replace("-", "−") in text
    assert all((tmp_path / "study" / name).exists() for name in FIGURES)


def test_markdown_report_of_one_trial(nominal_bag, tmp_path):
    trial = analyse(open_bag(nominal_bag))
    write_figures([trial], tmp_path)
    text = write_markdown([trial], tmp_path).read_text()
    assert "stable" in text and "Δ" not in text and "![Fig. 5" in text
    assert trial.series["x"].shape == (1000, 6) and COLUMNS["x"].stop == 7
