"""The colcon packages of ros2_ws/src, read statically: each package.xml is format 3 and
declares what its modules import; together the packages wrap every Python package of the
pip install and install the data files prosthesis_core.data_files looks for."""

from __future__ import annotations

import ast
import re
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from prosthesis_core.data_files import KINDS

REPO = Path(__file__).resolve().parent.parent
SRC = REPO / "ros2_ws" / "src"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGES = sorted(p.parent.name for p in SRC.glob("*/package.xml"))

# Python modules -> rosdep keys, for the third-party imports the nodes make.
ROSDEP = {"numpy": "python3-numpy", "yaml": "python3-yaml", "matplotlib": "python3-matplotlib"}
PYPI_ONLY = re.compile(r"<!-- PyPI only, no rosdep key: ([\w\-, ]+?) -->")
PYPI_MODULES = {"numba": "numba", "mcap": "mcap", "lz4": "lz4", "zstandard": "zstandard", "dask": "dask",
                "distributed": "distributed", "foxglove": "foxglove-sdk"}
# Imported only by tests' fixtures or an optional code path.
OPTIONAL = {"rosbags", "pinocchio"}


def wrapped_modules(package: str) -> tuple[str, ...]:
    """The top-level folders a package's setup.py wraps (its ament_python_setup call)."""
    tree = ast.parse((SRC / package / "setup.py").read_text())
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") ==
                "ament_python_setup")
    return tuple(ast.literal_eval(call.args[1]))


def imports_of(module: str) -> set[str]:
    found = set()
    for path in (REPO / module).glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return found


def manifest(package: str) -> ET.Element:
    return ET.parse(SRC / package / "package.xml").getroot()


def test_there_are_three_packages():
    assert PACKAGES == ["prosthesis_core", "prosthesis_description", "prosthesis_nodes"]


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_is_format_3_ament_python_at_the_projects_version(package):
    root = manifest(package)
    assert root.get("format") == "3"
    assert root.findtext("name") == package
    assert root.findtext("version") == PYPROJECT["project"]["version"]
    assert root.findtext("export/build_type") == "ament_python"
    assert root.findtext("license") == PYPROJECT["project"]["license"]["text"]
    assert (SRC / package / "resource" / package).is_file()
    assert f"$base/lib/{package}" in (SRC / package / "setup.cfg").read_text()


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_declares_every_import_of_its_modules(package):
    root = manifest(package)
    declared = {e.text for e in root.findall("exec_depend")}
    pypi = {name.strip() for m in PYPI_ONLY.finditer((SRC / package / "package.xml").read_text())
            for name in m.group(1).split(",")}
    modules = wrapped_modules(package)
    owner = {m: p for p in PACKAGES for m in wrapped_modules(p)}
    imported = set().union(*(imports_of(m) for m in modules)) - set(sys.stdlib_module_names) - OPTIONAL
    for name in sorted(imported):
        if name in modules:
            continue
        if name in owner:
            assert owner[name] in declared, f"{package} imports {name} of {owner[name]}, not a dependency"
        elif name in ROSDEP:
            assert ROSDEP[name] in declared, f"{package} imports {name}: needs <exec_depend>{ROSDEP[name]}"
        elif name in PYPI_MODULES:
            assert PYPI_MODULES[name] in pypi, f"{package} imports {name}: name it as PyPI only"
        else:
            assert name in declared, f"{package} imports ROS package {name} without depending on it"
    unused = {d for d in declared if d.startswith("python3-")} - {ROSDEP[m] for m in imported if m in ROSDEP}
    assert not unused, f"{package} depends on {unused} but imports nothing of them"


def test_the_packages_wrap_every_python_package_once():
    wrapped = [m for p in PACKAGES for m in wrapped_modules(p)]
    assert sorted(wrapped) == sorted(PYPROJECT["tool"]["setuptools"]["packages"])
    assert len(set(wrapped)) == len(wrapped)


def test_every_node_has_a_console_script():
    wrapped = {m for p in PACKAGES for m in wrapped_modules(p)}
    nodes = {f"{m}.node:main" for m in wrapped if (REPO / m / "node.py").is_file()}
    nodes.add("hardware_bridge.hold:main")  # hold_posture, the rig's bring-up node
    assert nodes <= set(PYPROJECT["project"]["scripts"].values())


def test_every_console_script_belongs_to_a_wrapped_module():
    wrapped = {m for p in PACKAGES for m in wrapped_modules(p)}
    for name, target in PYPROJECT["project"]["scripts"].items():
        assert target.split(".")[0] in wrapped, name


def test_pip_installs_the_data_files_where_data_files_looks():
    """pyproject's data-files are the table of prosthesis_core.data_files, in the colcon layout."""
    expected: dict[str, list] = {}
    for kind, (package, source, patterns) in KINDS.items():
        for pattern in patterns:
            folder = pattern.rpartition("/")[0]
            target = f"share/{package}/{kind}" + (f"/{folder}" if folder else "")
            expected.setdefault(target, []).append(f"{source}/{pattern}")
    expected = {k: sorted(v) for k, v in expected.items()}
    got = {k: sorted(v) for k, v in PYPROJECT["tool"]["setuptools"]["data-files"].items()}
    assert got == expected
    for kind, (package, _, _) in KINDS.items():
        assert package in PACKAGES, kind


def test_the_live_view_depends_on_every_type_it_forwards():
    from live_view.forwarder import FORWARDED

    declared = {e.text for e in manifest("prosthesis_description").findall("exec_depend")}
    assert {t.type_name.split("/")[0] for t in FORWARDED} <= declared
