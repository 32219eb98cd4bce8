"""The numerical core never needs rclpy: import all of it, and run a trial, with rclpy blocked."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent("""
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
