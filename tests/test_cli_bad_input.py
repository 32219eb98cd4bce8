"""Every bad command-line input of every command, one table: each exits 2 with one line on
stderr naming the flag or file and the bad value (a file's row or line where it has one),
prints nothing on stdout, and starts no work (no rollout, no analysis, no study, no node).

Commands: ``tuner evaluate``, ``tuner pso``, ``tuner study``, ``analysis report`` and
``robustness``, ``recorder.summary``, and ``ros2_ws/launch.sh``'s preflight. The gait CSV
cases are the gait tests' own (``tests/gait_files.py``); a run that is accepted but
diverges is checked below the table (no NaN in JSON, no Cost printed as a result).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

import analysis.__main__
import recorder.summary
import tuner.__main__
import tuner.objective
import tuner.study
from analysis.synthetic import write_trial_bag
from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
from tests.gait_files import BAD_FILE_CASES, bad_files

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "ros2_ws" / "launch.sh"
UNWRITABLE = "/proc/no_such_dir"  # refuses a new file even to root

GOOD_GAINS = """controller_node:
  ros__parameters:
    Kd: [100.0, 100.0, 100.0]
"""


def gains_text(**values) -> str:
    """A parameter file whose keys ``values`` are given as YAML text."""
    lines = "".join(f"    {key}: {text}\n" for key, text in values.items())
    return f"controller_node:\n  ros__parameters:\n{lines}"


# name -> bytes of a gains (ros__parameters) file, and words its refusal names besides the file
GAINS_FILES = {
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)),
               ["line 1", "byte 0x89", "not UTF-8"]),
    "latin-1": (GOOD_GAINS.replace("Kd", "# gain in N\xb7m\n    Kd").encode("latin-1"),
                ["line 3", "byte 0xb7", "Latin-1"]),
    "NUL": (GOOD_GAINS.encode() + b"\x00", ["NUL"]),
    "Kd 1e300": (gains_text(Kd="[1.0e+300, 100.0, 100.0]").encode(), ["Kd", "1e+300"]),
    "Kd 1e300 as YAML 1.1 text": (gains_text(Kd="[1e300, 100.0, 100.0]").encode(),
                                  ["Kd", "'1e300'", "1.0e+3"]),
    "Kd booleans": (gains_text(Kd="[true, true, true]").encode(), ["Kd", "True"]),
    "Kd text": (gains_text(Kd='["100", "100", "100"]').encode(), ["Kd", "'100'"]),
    "Kd .nan": (gains_text(Kd="[.nan, 100.0, 100.0]").encode(), ["Kd", "nan"]),
    "Kd .inf": (gains_text(Kd="[.inf, 100.0, 100.0]").encode(), ["Kd", "inf"]),
    "Kd negative": (gains_text(Kd="[-1.0, 100.0, 100.0]").encode(), ["Kd", "-1"]),
    "Kd two entries": (gains_text(Kd="[100.0, 100.0]").encode(), ["Kd", "3"]),
    "Kd a number": (gains_text(Kd="100.0").encode(), ["Kd"]),
    "lambda 0": (gains_text(**{"lambda": "[0.0, 5.0, 5.0]"}).encode(), ["lambda", "0"]),
    "lambda 1e12": (gains_text(**{"lambda": "[1.0e+12, 5.0, 5.0]"}).encode(), ["lambda", "1000000000000"]),
    "mu 1e300": (gains_text(mu="[1.0e+300, 1, 1, 1, 1, 1, 1, 1]").encode(), ["mu", "1e+300"]),
    "phi -1": (gains_text(phi="[-1.0, 0.5, 0.5]").encode(), ["phi", "-1"]),
    "impedance_mass 0": (gains_text(impedance_mass="[0.0, 1.0, 1.0]").encode(), ["impedance_mass", "0"]),
    "effort_limit 1e300": (gains_text(effort_limit="[1.0e+300, 1.0e+300, 1.0e+300]").encode(),
                           ["effort_limit", "1e+300"]),
    "rate_hz 1e12": (gains_text(rate_hz="1.0e+12").encode(), ["rate_hz", "1000000000000"]),
    "unknown key": (gains_text(Kp="[1.0, 1.0, 1.0]").encode(), ["Kp"]),
    "not YAML": (b"controller_node:\n  ros__parameters: [1, 2\n", ["not valid YAML", "line"]),
    "not a mapping": (b"- 1\n- 2\n", ["controller_node"]),
    "empty": (b"", ["controller_node"]),
}

# a study spec's text, and words its refusal names besides the file
STUDY_SPECS = {
    "binary": (b"\xff\xfe\x00\x01" * 64, ["line 1", "byte 0xff", "not UTF-8"]),
    "latin-1": ("# \xe9tude\naxes:\n  scale: [1.0]\n".encode("latin-1"), ["line 1", "byte 0xe9"]),
    "not YAML": (b"axes: [1, 2\n", ["not valid YAML"]),
    "rate_hz 1e12": (b"axes:\n  rate_hz: [1.0e+12]\n", ["rate_hz", "1e+12"]),
    "duration_s 1e9": (b"axes:\n  duration_s: [1.0e+9]\n", ["duration_s 1e+09", "memory"]),
    "scale 1e6": (b"axes:\n  scale: [1.0e+6]\n", ["axes.scale", "1000000"]),
    "scale uniform to 100": (b"axes:\n  scale: {uniform: [0.5, 100.0]}\n", ["axes.scale", "100"]),
    "unknown axis": (b"axes:\n  frobs: [1.0]\n", ["frobs"]),
}

METADATA = {
    "binary": (b"\x89MCAP\x00\xff" * 32, ["metadata.yaml", "byte 0x89", "not UTF-8"]),
    "latin-1": ("# enregistr\xe9\nrosbag2_bagfile_information: {}\n".encode("latin-1"),
                ["metadata.yaml", "line 1", "byte 0xe9"]),
    "not YAML": (b"rosbag2_bagfile_information: [1, 2\n", ["metadata.yaml", "not valid YAML"]),
    "no information": (b"other: 1\n", ["metadata.yaml", "rosbag2_bagfile_information"]),
}


GAIT_WORDS: dict[str, list[str]] = {}  # a bad gait file -> the words its refusal names (row, value)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Every file a case names, keyed as the cases spell them: {gains:NAME}, {gait:NAME},
    {spec:NAME}, {meta:NAME} (a bag directory with that metadata.yaml), {bag} (a good bag),
    {file} (a plain file), {dir} (a directory), {tmp} (an empty directory for outputs)."""
    root = tmp_path_factory.mktemp("cli_inputs")
    keyed = {"{tmp}": root / "out", "{dir}": root, "{missing}": root / "no_such_file"}
    keyed["{tmp}"].mkdir()
    (root / "plain.txt").write_text("hello\n")
    keyed["{file}"] = root / "plain.txt"
    for name, (data, _) in GAINS_FILES.items():
        path = root / f"gains_{name.replace(' ', '_')}.yaml"
        path.write_bytes(data)
        keyed[f"{{gains:{name}}}"] = path
    (root / "gaits").mkdir()
    for name, (path, words) in bad_files(root / "gaits").items():
        keyed[f"{{gait:{name}}}"] = path
        GAIT_WORDS[str(path)] = words
    for name, (data, _) in STUDY_SPECS.items():
        path = root / f"spec_{name.replace(' ', '_')}.yaml"
        path.write_bytes(data)
        keyed[f"{{spec:{name}}}"] = path
    for name, (data, _) in METADATA.items():
        bag = root / f"bag_{name.replace(' ', '_')}"
        bag.mkdir()
        (bag / "metadata.yaml").write_bytes(data)
        keyed[f"{{meta:{name}}}"] = bag
    short = simulate(settings=ClosedLoopSettings(duration_s=0.05))
    keyed["{bag}"] = write_trial_bag(root / "good_bag", short)
    return keyed


def case(command: str, argv: list[str], words: list[str], *, marks=()):
    name = f"{command} {' '.join(argv)}"
    return pytest.param(command, argv, words, id=name, marks=marks)


def trial_flag_cases(command: str, extra: list[str]) -> list:
    """--rate, --duration, --substeps, --command-delay, --gait-period: the trial's flags."""
    rows = [
        (["--rate", "1e12"], ["--rate", "1e+12"]), (["--rate", "1e5"], ["--rate", "100000"]),
        (["--rate", "0.5"], ["--rate", "0.5"]), (["--rate", "0"], ["--rate", "'0'"]),
        (["--rate", "-1000"], ["--rate", "'-1000'"]), (["--rate", "nan"], ["--rate", "'nan'"]),
        (["--rate", "inf"], ["--rate", "'inf'"]), (["--rate", "fast"], ["--rate", "'fast'"]),
        (["--duration", "1e9"], ["--duration 1e+09", "memory"]), (["--duration", "0"], ["--duration", "'0'"]),
        (["--duration", "-4"], ["--duration", "'-4'"]), (["--duration", "nan"], ["--duration", "'nan'"]),
        (["--duration", "inf"], ["--duration", "'inf'"]), (["--duration", "1e-9"], ["--duration", "1e-09"]),
        (["--duration", "4s"], ["--duration", "'4s'"]),
        (["--substeps", "1e8"], ["--substeps", "'1e8'"]), (["--substeps", "1001"], ["--substeps", "1001"]),
        (["--substeps", "0"], ["--substeps", "'0'"]), (["--substeps", "-1"], ["--substeps", "'-1'"]),
        (["--substeps", "2.5"], ["--substeps", "'2.5'"]), (["--substeps", "many"], ["--substeps", "'many'"]),
        (["--command-delay", "1e8"], ["--command-delay", "'1e8'"]),
        (["--command-delay", "4000"], ["--command-delay", "4000", "4000 samples"]),
        (["--command-delay", "-1"], ["--command-delay", "'-1'"]),
        (["--command-delay", "1.5"], ["--command-delay", "'1.5'"]),
        (["--command-delay", "late"], ["--command-delay", "'late'"]),
        (["--x0", "standing"], ["--x0", "'standing'"]),
        (["--gait-period", "0"], ["--gait-period", "'0'"]),
        (["--gait-period", "nan"], ["--gait-period", "'nan'"]),
        (["--gait-period", "1.2"], ["--gait-period needs --gait"]),
        (["--gait", "{missing}"], ["--gait", "no_such_file", "no such file"]),
        (["--gait", "{dir}"], ["--gait", "not a regular file"]),
        (["--frobnicate"], ["--frobnicate"]),
    ]
    return [case(command, [*extra, *argv], words) for argv, words in rows]


def gait_file_cases(command: str, extra: list[str]) -> list:
    return [case(command, [*extra, "--gait", f"{{gait:{name}}}"], ["--gait", f"{{gait:{name}}}"])
            for name in BAD_FILE_CASES]


EVALUATE = ["evaluate", "--json"]
PSO = ["pso", "--out", "{tmp}/gains.yaml", "--population", "4", "--iterations", "2"]

CASES = [
    *trial_flag_cases("tuner", EVALUATE),
    *gait_file_cases("tuner", EVALUATE),
    case("tuner", [*EVALUATE, "--scale", "1e6"], ["--scale", "1e+06"]),
    case("tuner", [*EVALUATE, "--scale", "11"], ["--scale", "11"]),
    case("tuner", [*EVALUATE, "--scale", "0.01"], ["--scale", "0.01"]),
    case("tuner", [*EVALUATE, "--scale", "0"], ["--scale", "'0'"]),
    case("tuner", [*EVALUATE, "--scale", "nan"], ["--scale", "'nan'"]),
    case("tuner", [*EVALUATE, "--gains", "{missing}"], ["--gains", "no_such_file"]),
    case("tuner", [*EVALUATE, "--gains", "{dir}"], ["--gains"]),
    *[case("tuner", [*EVALUATE, "--gains", f"{{gains:{name}}}"], ["--gains", f"{{gains:{name}}}", *words])
      for name, (_, words) in GAINS_FILES.items()],

    *trial_flag_cases("tuner", PSO),
    case("tuner", [*PSO, "--gait", "{gait:binary}"], ["--gait", "{gait:binary}", "not UTF-8"]),
    case("tuner", [*PSO, "--gait", "{gait:10 s gap}"], ["--gait", "{gait:10 s gap}", "gap"]),
    case("tuner", [*PSO, "--seed", "-1"], ["--seed", "'-1'"]),
    case("tuner", [*PSO, "--seed", "1.5"], ["--seed", "'1.5'"]),
    case("tuner", [*PSO, "--seed", "random"], ["--seed", "'random'"]),
    case("tuner", [*PSO, "--population", "1"], ["--population 1", ">= 2"]),
    case("tuner", [*PSO, "--population", "1e9"], ["--population", "'1e9'"]),
    case("tuner", [*PSO, "--population", "100000"], ["--population 100000", "<= 10000"]),
    case("tuner", [*PSO, "--population", "-5"], ["--population"]),
    case("tuner", [*PSO, "--population", "many"], ["--population", "'many'"]),
    case("tuner", [*PSO, "--iterations", "0"], ["--iterations 0"]),
    case("tuner", [*PSO, "--iterations", "1e9"], ["--iterations", "'1e9'"]),
    case("tuner", [*PSO, "--iterations", "100000"], ["--iterations 100000", "<= 10000"]),
    case("tuner", [*PSO, "--phi1", "1e9"], ["--phi1 1e+09"]),
    case("tuner", [*PSO, "--phi2", "1e9"], ["--phi2 1e+09"]),
    case("tuner", [*PSO, "--phi1", "0"], ["--phi1", "'0'"]),
    case("tuner", [*PSO, "--phi1", "nan"], ["--phi1", "'nan'"]),
    case("tuner", [*PSO, "--phi1", "1", "--phi2", "1"], ["--phi1 1", "phi1 + phi2 > 4"]),
    case("tuner", [*PSO, "--inertia-damping", "2"], ["--inertia-damping 2"]),
    case("tuner", [*PSO, "--inertia-damping", "0"], ["--inertia-damping", "'0'"]),
    case("tuner", [*PSO, "--velocity-fraction", "1e9"], ["--velocity-fraction 1e+09"]),
    case("tuner", [*PSO, "--velocity-fraction", "2"], ["--velocity-fraction 2"]),
    case("tuner", [*PSO, "--velocity-fraction", "0"], ["--velocity-fraction", "'0'"]),
    case("tuner", [*PSO, "--velocity-fraction", "-1"], ["--velocity-fraction", "'-1'"]),
    case("tuner", [*PSO, "--velocity-fraction", "nan"], ["--velocity-fraction", "'nan'"]),
    case("tuner", [*PSO, "--robust", "--robust-scales", "0.7,0.7,1.3"], ["--robust-scales", "'0.7,0.7,1.3'",
                                                                          "repeats"]),
    case("tuner", [*PSO, "--robust", "--robust-scales", "1,1"], ["--robust-scales", "'1,1'", "repeats"]),
    case("tuner", [*PSO, "--robust", "--robust-scales", "0.7,1e6"], ["--robust-scales 1e+06"]),
    case("tuner", [*PSO, "--robust", "--robust-scales", "0.7,0"], ["--robust-scales", "'0'"]),
    case("tuner", [*PSO, "--robust", "--robust-scales", "0.7,,1.3"], ["--robust-scales", "''"]),
    case("tuner", [*PSO, "--command-delay", "0,0"], ["--command-delay", "'0,0'", "repeats"]),
    case("tuner", [*PSO, "--command-delay", "0,1e8"], ["--command-delay", "'1e8'"]),
    case("tuner", [*PSO, "--kd-bounds", "10,1"], ["--kd-bounds", "'10,1'"]),
    case("tuner", [*PSO, "--kd-bounds", "1,1e300"], ["Kd", "1e+300"]),
    case("tuner", [*PSO, "--kd-bounds", "nan,1"], ["--kd-bounds", "'nan'"]),
    case("tuner", [*PSO, "--kd-bounds", "1"], ["--kd-bounds", "'1'"]),
    case("tuner", [*PSO, "--mu-bounds=-1,1"], ["--mu-bounds", "'-1'"]),
    case("tuner", [*PSO, "--lambda-bounds", "2,2"], ["--lambda-bounds", "'2,2'"]),
    case("tuner", [*PSO, "--boundary-layer", "0"], ["--boundary-layer", "'0'"]),
    case("tuner", [*PSO, "--boundary-layer", "-1"], ["--boundary-layer", "'-1'"]),
    case("tuner", [*PSO, "--aggregate", "best"], ["--aggregate", "'best'"]),
    case("tuner", [*PSO, "--workers", "0"], ["--workers", "0"]),
    case("tuner", [*PSO, "--chunk-size", "0"], ["--chunk-size", "'0'"]),
    case("tuner", [*PSO, "--quantile", "0.9"], ["--quantile", "--scenarios"]),
    case("tuner", [*PSO, "--scenarios", "{missing}"], ["--scenarios", "no_such_file"]),
    case("tuner", [*PSO, "--scenarios", "{spec:binary}"], ["--scenarios", "{spec:binary}", "not UTF-8"]),
    case("tuner", [*PSO, "--scenarios", "{spec:latin-1}"], ["--scenarios", "{spec:latin-1}", "byte 0xe9"]),
    case("tuner", ["pso", "--out", f"{UNWRITABLE}/gains.yaml"], ["--out", UNWRITABLE]),
    case("tuner", ["pso", "--out", "{dir}"], ["--out", "{dir}"]),
    case("tuner", ["pso", "--out", "{missing}/gains.yaml"], ["--out", "does not exist"]),
    case("tuner", ["pso"], ["--out"]),

    *[case("tuner", ["study", f"{{spec:{name}}}", "--out", "{tmp}/study"], [f"{{spec:{name}}}", *words])
      for name, (_, words) in STUDY_SPECS.items()],
    case("tuner", ["study", "{missing}", "--out", "{tmp}/study"], ["no_such_file"]),
    case("tuner", ["study", "{spec:scale 1e6}", "--chunk-size", "0", "--out", "{tmp}/s"],
         ["--chunk-size", "'0'"]),
    case("tuner", ["study", "{gains:Kd 1e300}", "--out", f"{UNWRITABLE}/study"], ["{gains:Kd 1e300}"]),
    case("tuner", ["frobnicate"], ["frobnicate"]),

    case("analysis", ["report", "{missing}"], ["no_such_file"]),
    case("analysis", ["report", "{dir}/gaits"], ["gaits", "not a bag"]),
    case("analysis", ["report", "{file}"], ["plain.txt", "not an MCAP file"]),
    *[case("analysis", ["report", f"{{meta:{name}}}"], [f"{{meta:{name}}}", *words])
      for name, (_, words) in METADATA.items()],
    case("analysis", ["report", "{bag}", "--plots", f"{UNWRITABLE}/plots"], ["--plots", UNWRITABLE]),
    case("analysis", ["report", "{bag}", "--plots", "{file}"], ["--plots", "plain.txt", "not a directory"]),
    case("analysis", ["report", "{bag}", "--scale", "-1"], ["--scale", "'-1'"]),
    case("analysis", ["report", "{bag}", "--scale", "nan"], ["--scale", "'nan'"]),
    case("analysis", ["report", "{bag}", "--effort", "wanted"], ["--effort", "'wanted'"]),
    case("analysis", ["report", "{bag}", "--label", "a", "--label", "b"], ["--label", "2"]),
    case("analysis", ["report", "{bag}", "--compare", "{missing}"], ["no_such_file"]),
    case("analysis", ["report"], ["BAG"]),
    case("analysis", ["robustness", "{bag}", "{bag}", "--out", "{tmp}/r"], ["BAG"]),
    case("analysis", ["robustness", "{bag}", "{bag}", "{bag}", "--out", f"{UNWRITABLE}/r"],
         ["--out", UNWRITABLE]),
    case("analysis", ["robustness", "{bag}", "{bag}", "{bag}", "--out", "{file}"],
         ["--out", "not a directory"]),
    case("analysis", ["robustness", "{bag}", "{missing}", "{bag}", "--out", "{tmp}/r"], ["no_such_file"]),
    case("analysis", ["frobnicate"], ["frobnicate"]),

    case("summary", ["{missing}"], ["no_such_file"]),
    case("summary", ["{bag}", "--frobnicate"], ["--frobnicate"]),

    *[case("launch", ["--params", f"{{gains:{name}}}"],
           ["--params", f"{{gains:{name}}}", *GAINS_FILES[name][1]],
           marks=pytest.mark.processes)
      for name in ("binary", "latin-1", "Kd 1e300", "Kd booleans", "effort_limit 1e300", "not YAML")],
    case("launch", ["--duration", "1e9"], ["--duration", "86400"], marks=pytest.mark.processes),
    case("launch", ["--scale", "1e6"], ["--scale", "10"], marks=pytest.mark.processes),
]


def test_the_table_has_150_cases_or_more():
    assert len(CASES) >= 150


@pytest.fixture
def no_work(monkeypatch):
    """A case must end before any of these runs."""
    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the command line was checked")
    monkeypatch.setattr(tuner.objective, "simulate_batch", forbidden)
    monkeypatch.setattr("tuner.evaluate.simulate", forbidden)
    monkeypatch.setattr(tuner.study, "run_study", forbidden)
    monkeypatch.setattr(analysis.__main__, "_analyse", forbidden)
    monkeypatch.setattr(recorder.summary, "summary", forbidden)


def resolved(text: str, files: dict) -> str:
    for key, path in files.items():
        text = text.replace(key, str(path))
    return text


def run(command: str, argv: list[str], capsys, bag: Path) -> tuple[int, str, str]:
    if command == "launch":
        proc = subprocess.run(["bash", str(LAUNCH), *argv, "--bag", str(bag)], capture_output=True,
                              text=True, timeout=120, cwd=REPO, env={**os.environ, "PYTHON": sys.executable})
        return proc.returncode, proc.stdout, proc.stderr
    main = {"tuner": tuner.__main__.main, "analysis": analysis.__main__.main,
            "summary": recorder.summary.main}[command]
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(("command", "argv", "words"), CASES)
def test_a_bad_command_line_exits_2_with_one_line_naming_it(command, argv, words, files, capsys, no_work):
    argv = [resolved(a, files) for a in argv]
    words = [resolved(w, files) for w in words] + [w for a in argv for w in GAIT_WORDS.get(a, ())]
    bag = files["{tmp}"] / "never_bag"
    code, out, err = run(command, argv, capsys, bag)
    assert "Traceback" not in err, err
    assert code == 2 and out == "", (code, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert not (files["{tmp}"] / "gains.yaml").exists() and not bag.exists()


# --- accepted, but diverged: no NaN in JSON, no Cost printed as a result ----------------------

DIVERGING = ["--rate", "2000", "--duration", "0.05", "--x0", "paper", "--substeps", "2"]


def strict_json(text: str):
    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")
    return json.loads(text, parse_constant=refuse)


def test_a_diverged_evaluate_prints_null_not_nan_and_no_cost(capsys):
    assert tuner.__main__.main(["evaluate", "--json", *DIVERGING]) == 0
    summary = strict_json(capsys.readouterr().out)
    assert summary["diverged"] is True and math.isfinite(summary["diverged_at"])
    assert all(summary[key] is None for key in ("RMSE", "RMSU", "CostE", "CostU", "Cost"))
    assert tuner.__main__.main(["evaluate", *DIVERGING]) == 0
    text = capsys.readouterr().out
    assert "DIVERGED at t =" in text and "no Cost" in text and "Cost " not in text.replace("no Cost", "")


@pytest.mark.parametrize("name", ["binary", "latin-1"])
def test_the_summary_of_a_bag_with_unreadable_metadata_exits_1_naming_it(name, files, capsys):
    """Its own exit status (a bag the analysis cannot read, recorder.summary): one line, no traceback."""
    code = recorder.summary.main([str(files[f"{{meta:{name}}}"])])
    err = capsys.readouterr().err
    assert code == recorder.summary.UNREADABLE_BAG and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "metadata.yaml" in err and METADATA[name][1][-1] in err
