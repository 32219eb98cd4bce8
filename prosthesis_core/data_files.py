"""Where the stack's data files are, however it was installed: the one lookup for them.

Data files (the bundled gait, the parameter files, the URDF, the Foxglove layout) live
in the source tree and are installed as ROS packages install data, into
``share/<package>/<kind>/``:

* run from the source tree (``make``, ``pip install -e``): the tree's own files;
* a colcon install space: found through ament_index_python (``AMENT_PREFIX_PATH``);
* ``pip install .`` (non-editable): the wheel's data files under ``<prefix>/share``.

``python -m prosthesis_core.data_files config/paper_gains.yaml`` prints a file's path.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# The first component of a data path -> (the ROS package whose share/ holds it, its
# folder in the source tree, the files installed: patterns of that folder, a pattern's
# subfolder kept below share/<package>/<kind>/). The colcon packages install these
# (ros2_ws/src/ament_setup.py), and so does pyproject.toml (a test keeps the two equal).
KINDS = {
    "gait": ("prosthesis_core", "data/gait", ("*.txt", "*.md", "examples/*")),
    "config": ("prosthesis_nodes", "ros2_ws/config", ("*.yaml", "*.xml")),
    "urdf": ("prosthesis_description", "ros2_ws/src/prosthesis_description/urdf", ("*.urdf",)),
    "foxglove": ("prosthesis_description", "ros2_ws/src/prosthesis_description/foxglove", ("*.json",)),
}
SOURCE_ROOT = Path(__file__).resolve().parent.parent


def _ament_share(package: str) -> Path | None:
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(package))
    except (PackageNotFoundError, LookupError, OSError, ValueError):  # not installed, or no AMENT_PREFIX_PATH
        return None


def candidates(relative: str) -> list[Path]:
    """Every place ``relative`` (``<kind>/<path>``) is looked for, in order."""
    kind, _, rest = relative.strip("/").partition("/")
    if kind not in KINDS:
        raise ValueError(f"data file {relative!r}: the first component must be one of {', '.join(KINDS)}")
    package, source_dir, _ = KINDS[kind]
    places = [SOURCE_ROOT / source_dir]
    share = _ament_share(package)
    if share is not None:
        places.append(share / kind)
    places.append(Path(sys.prefix) / "share" / package / kind)
    return [place / rest if rest else place for place in places]


def data_file(relative: str) -> Path:
    """The path of data file (or folder) ``relative``, e.g. ``gait/gtk_leg2d_rawdata.txt``."""
    places = candidates(relative)
    for place in places:
        if place.exists():
            return place
    raise FileNotFoundError(f"data file {relative!r} not found; looked in: {', '.join(map(str, places))}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prosthesis_core.data_files",
                                     description="Print the path of one of the stack's data files.")
    parser.add_argument("path", metavar="KIND/PATH", help=f"KIND: {', '.join(KINDS)}")
    args = parser.parse_args(argv)
    try:
        print(data_file(args.path))
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
