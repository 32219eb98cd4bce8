"""The numerical core, the contract package and the offline analysis never need rclpy: import
all of them, run a trial, and analyse a bag of it, with rclpy blocked."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

BLOCKER = textwrap.dedent("""
    import importlib, json, pkgutil, sys

    class BlockRclpy:
        def find_spec(self, name, path=None, target=None):
            if name == "rclpy" or name.startswith("rclpy."):
                raise ImportError(f"rclpy is blocked in this test (import of {name!r})")
            return None

    sys.meta_path.insert(0, BlockRclpy())
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the blocker did not block rclpy")
""")

SCRIPT = BLOCKER + textwrap.dedent("""
    import prosthesis_core
    names = sorted(m.name for m in pkgutil.iter_modules(prosthesis_core.__path__, "prosthesis_core."))
    for name in names:
        importlib.import_module(name)

    from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
    result = simulate(settings=ClosedLoopSettings(duration_s=0.05))
    leaked = sorted(m for m in sys.modules if m == "rclpy" or m.startswith("rclpy."))
    print(json.dumps({"modules": names, "cost": result.table.cost,
                      "samples": len(result.t), "leaked": leaked}))
""")


def test_core_imports_and_runs_with_rclpy_unavailable():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    expected = {"params", "model", "plant", "impedance", "controller", "gait", "cost",
                "closed_loop", "gains_file"}
    assert expected <= {name.rsplit(".", 1)[1] for name in out["modules"]}
    assert out["samples"] == 50 and out["cost"] > 0
    assert out["leaked"] == []


def test_rclpy_is_really_importable_here():
    """Otherwise the test above would pass without blocking anything."""
    proc = subprocess.run([sys.executable, "-c", "import rclpy; print(rclpy.__name__)"], cwd=REPO,
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "rclpy", proc.stderr


ANALYSIS = BLOCKER + textwrap.dedent("""
    import tempfile
    from pathlib import Path
    import analysis, stack_contract
    names = []
    for package in (stack_contract, analysis):
        for m in pkgutil.iter_modules(package.__path__, package.__name__ + "."):
            if m.name != "analysis.__main__":
                importlib.import_module(m.name)
                names.append(m.name)
    import recorder.summary
    from analysis.bag import open_bag
    from analysis.synthetic import write_trial_mcap
    from analysis.trial import analyse
    from prosthesis_core.closed_loop import ClosedLoopSettings, simulate
    with tempfile.TemporaryDirectory() as tmp:
        trial = simulate(settings=ClosedLoopSettings(duration_s=0.05))
        path = write_trial_mcap(Path(tmp) / "trial.mcap", trial)
        result = analyse(open_bag(path))
    leaked = sorted(m for m in sys.modules if m == "rclpy" or m.startswith("rclpy."))
    print(json.dumps({"modules": names, "samples": result.samples, "leaked": leaked}))
""")


def test_contract_and_analysis_import_and_run_with_rclpy_unavailable():
    proc = subprocess.run([sys.executable, "-c", ANALYSIS], cwd=REPO, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"stack_contract.cdr", "stack_contract.samples", "stack_contract.rules", "stack_contract.topics",
            "analysis.bag", "analysis.trial", "analysis.pairing"} <= set(out["modules"])
    assert out["samples"] == 50 and out["leaked"] == []
