"""What each ament_python package's setup.py here calls: it wraps top-level folders of the
repository (sim_node/, controller_node/, ...) as the package's Python packages, so the code
is built from where it lives, never copied.

From the repository's pyproject.toml: the version, and the console scripts whose modules
the package wraps (one list of executables for pip and colcon). From
prosthesis_core/data_files.py: the data files the package installs into
share/<package>/<kind>/, where ``prosthesis_core.data_files.data_file`` finds them.
"""

from __future__ import annotations

import importlib.util
import os
import tomllib
from pathlib import Path

from setuptools import setup

REPO = Path(__file__).resolve().parents[2]


def _data_kinds() -> dict:
    # By file: importing the prosthesis_core package would compile its kernels.
    spec = importlib.util.spec_from_file_location("_data_files", REPO / "prosthesis_core" / "data_files.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.KINDS


def _relative(path: Path, start: Path) -> str:
    return os.path.relpath(path, start)


def ament_python_setup(package: str, modules: tuple[str, ...], description: str) -> None:
    here = REPO / "ros2_ws" / "src" / package
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wrapped = set(modules)
    missing = [m for m in modules if not (REPO / m / "__init__.py").is_file()]
    if missing:
        raise SystemExit(f"{package}: no Python package at {', '.join(str(REPO / m) for m in missing)}")
    scripts = sorted(f"{name} = {target}" for name, target in project.get("scripts", {}).items()
                     if target.split(".")[0] in wrapped)
    data_files = [
        ("share/ament_index/resource_index/packages", [f"resource/{package}"]),
        (f"share/{package}", ["package.xml"]),
    ]
    for kind, (owner, source_dir, patterns) in _data_kinds().items():
        if owner != package:
            continue
        by_folder: dict[str, set] = {}
        for pattern in patterns:  # a pattern's subfolder stays a subfolder of share/<package>/<kind>
            folder = os.path.dirname(pattern)
            target = f"share/{package}/{kind}" + (f"/{folder}" if folder else "")
            by_folder.setdefault(target, set()).update(
                f for f in (REPO / source_dir).glob(pattern) if f.is_file())
        data_files += [(target, [_relative(f, here) for f in sorted(files)])
                       for target, files in by_folder.items()]
    setup(
        name=package,
        version=project["version"],
        description=description,
        license=project["license"]["text"],
        packages=list(modules),
        package_dir={m: _relative(REPO / m, here) for m in modules},
        data_files=data_files,
        install_requires=["setuptools"],
        zip_safe=False,
        entry_points={"console_scripts": scripts},
    )
