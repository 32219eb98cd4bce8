"""numba's on-disk kernel cache, keyed by the source of the whole core.

numba checks a cached kernel against its own file only, so after an edit to
``model.py`` a cached ``closed_loop._rollout`` would keep the old physics inlined
(numba does not track callees in other files). The core's kernels are therefore
cached in a directory named after a digest of every core source file: any edit
gives a fresh directory, and the old ones are removed.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
from pathlib import Path

import numba

PACKAGE_DIR = Path(__file__).resolve().parent
PREFIX = "kernels-"


def source_digest(package_dir: Path = PACKAGE_DIR) -> str:
    """Digest of the names and contents of every .py file of the package."""
    digest = hashlib.sha256()
    for path in sorted(package_dir.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def cache_root(package_dir: Path = PACKAGE_DIR) -> Path:
    """Where the digest directories live: $NUMBA_CACHE_DIR if set, else the package's
    __pycache__ if writable, else the user's cache directory."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"]) / "prosthesis_core"
    in_tree = package_dir / "__pycache__"
    with contextlib.suppress(OSError):
        in_tree.mkdir(exist_ok=True)
        if os.access(in_tree, os.W_OK):
            return in_tree
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "prosthesis_core"


def cache_dir_for(digest: str, root: Path) -> Path:
    return root / f"{PREFIX}{digest}"


def remove_stale(root: Path, keep: Path) -> None:
    """Delete the digest directories of earlier sources (best effort: another
    process may be doing the same)."""
    for old in root.glob(f"{PREFIX}*"):
        if old != keep:
            shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def kernels_cached_by_source(package_dir: Path = PACKAGE_DIR):
    """Within this block, ``@njit(cache=True)`` kernels being defined cache under the
    digest directory; numba's setting for everyone else is restored after it."""
    root = cache_root(package_dir)
    target = cache_dir_for(source_digest(package_dir), root)
    previous = numba.config.CACHE_DIR
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError:
        yield None  # numba then falls back to its own locations
        return
    remove_stale(root, target)
    numba.config.CACHE_DIR = str(target)
    try:
        yield target
    finally:
        numba.config.CACHE_DIR = previous
