"""A non-editable ``pip install .`` carries the data files the code reads (the bundled gait,
the parameter files, the URDF and the Foxglove layout) and the code finds them there.

The wheel is installed, without its dependencies, into a throwaway venv that borrows the
project venv's site-packages for numpy and numba; it runs from outside the source tree.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.processes  # pip and a throwaway venv: slow (make test-fast skips it)
DATA = ("gait/gtk_leg2d_rawdata.txt", "gait/LICENSE-Apache-2.0.txt", "config/paper_gains.yaml",
        "config/fastdds.xml", "urdf/prosthesis_leg.urdf", "foxglove/prosthesis_leg.json")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """Built from a copy of the tree: setuptools writes build/ and *.egg-info beside the source."""
    out = tmp_path_factory.mktemp("wheel")
    source = out / "source"
    skip = shutil.ignore_patterns(".venv", ".git", "bags", "build", "install", "log", "*.egg-info",
                                  "__pycache__", ".*_cache", ".hypothesis")
    shutil.copytree(REPO, source, ignore=skip)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(out), str(source)], check=True, timeout=300, capture_output=True)
    (path,) = out.glob("prosthesis_stack-*.whl")
    return path


def test_the_wheel_holds_the_data_files_in_the_colcon_layout(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    data = {n.split(".data/data/", 1)[1] for n in names if ".data/data/" in n}
    assert "share/prosthesis_core/gait/gtk_leg2d_rawdata.txt" in data
    assert "share/prosthesis_nodes/config/paper_gains.yaml" in data
    assert "share/prosthesis_description/urdf/prosthesis_leg.urdf" in data
    assert "share/prosthesis_core/gait/examples/csu_walk_200hz.csv" in data  # the gait file to start from
    # PSO records stay in the tree
    assert not any(n.endswith((".png", ".csv")) for n in data if "/gait/examples/" not in n)


def test_a_non_editable_install_finds_its_data(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys._base_executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    (site / "project_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-index", str(wheel)], check=True, timeout=300, capture_output=True)
    probe = ("import prosthesis_core, prosthesis_core.data_files as d\n"
             "from prosthesis_core.gait import load_csu_strides\n"
             "print(prosthesis_core.__file__)\n"
             f"for name in {DATA!r}: print(d.data_file(name))\n"
             "print(len(load_csu_strides().t))\n")
    out = subprocess.run([str(venv / "bin" / "python"), "-c", probe], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split()
    assert lines[0].startswith(str(site))  # the installed copy, not the source tree
    for line in lines[1:-1]:
        assert line.startswith(str(venv / "share")), line
    assert int(lines[-1]) > 100
