"""The compiled-kernel cache follows the whole core's source (prosthesis_core.kernel_cache).

numba alone checks a cached kernel against its own file: an edit to model.py would
leave plant.plant_derivative running the old model from the cache.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numba

import prosthesis_core
from prosthesis_core import kernel_cache, plant

CORE = Path(prosthesis_core.__file__).resolve().parent

PROBE = ("import numpy as np; from prosthesis_core.params import LegParams, TreadmillParams; "
         "from prosthesis_core.plant import leg_dynamics; "
         "print(float(leg_dynamics(0.0, np.array([0.0, -0.3, 0.5, 0.1, 0.2, 0.3]), np.zeros(3), "
         "LegParams(), TreadmillParams())[3]))")


def copy_core(tmp_path: Path) -> Path:
    shutil.copytree(CORE, tmp_path / "prosthesis_core", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path / "prosthesis_core"


def test_digest_changes_with_any_source_file(tmp_path):
    core = copy_core(tmp_path)
    before = kernel_cache.source_digest(core)
    assert kernel_cache.source_digest(core) == before
    model = core / "model.py"
    model.write_text(model.read_text() + "\n# an edit\n")
    assert kernel_cache.source_digest(core) != before


def test_core_kernels_cache_under_the_current_digest_and_numba_setting_is_restored():
    expected = kernel_cache.cache_dir_for(kernel_cache.source_digest(), kernel_cache.cache_root())
    assert Path(plant.plant_step._cache._cache_path).is_relative_to(expected)
    assert str(expected) != numba.config.CACHE_DIR


def test_an_edit_to_the_model_reaches_a_cached_kernel_in_another_file(tmp_path):
    """Run, edit gravity in model.py (plant.py untouched), run again: the result moves."""
    core = copy_core(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(tmp_path)

    def hip_acceleration() -> float:
        out = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=tmp_path,
                             capture_output=True, text=True, timeout=300, check=True)
        return float(out.stdout)

    original = hip_acceleration()
    assert hip_acceleration() == original  # from the cache
    model = core / "model.py"
    text = model.read_text()
    edited = text.replace("return -p[0] * gravity,", "return -2.0 * p[0] * gravity,")
    assert edited != text
    model.write_text(edited)
    assert hip_acceleration() != original
    assert len(list((core / "__pycache__").glob(f"{kernel_cache.PREFIX}*"))) == 1  # old one removed
