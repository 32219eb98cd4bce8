"""What every command-line entry point (tuner, analysis, recorder, rig emulator) shares:
its parser, its argument types, its checks of output paths and its JSON.

Pure Python (no rclpy). Every bad argument exits 2 before any work, with one line on
stderr naming the flag or file and the value (:class:`CommandLine`); the types raise
``argparse.ArgumentTypeError`` naming the bad text.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path


class CommandLine(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line, ``prog: error: what``, exit 2 (argparse
    prints the whole usage first; ``--help`` still does). Its subcommands' parsers are of
    this class too."""

    def error(self, message: str):
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line}\n")


def unwritable_directory(directory) -> str | None:
    """None if ``directory`` exists and takes a new file, or can be created where it is
    missing; else why not. Tried by creating (and removing) a file in the nearest existing
    directory: permission bits alone say nothing to root, and a read-only file system or
    /proc refuses even root."""
    path = Path(directory)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a directory"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        return f"cannot write in {existing} ({exc.strerror or exc})"
    return None


def unwritable_file(path) -> str | None:
    """None if a file can be written at ``path`` (its directory as above); else why not."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a directory"
    if path.exists():
        try:
            with path.open("ab"):
                pass
        except OSError as exc:
            return f"cannot write {path} ({exc.strerror or exc})"
        return None
    return unwritable_directory(path.parent)


def available_memory_bytes() -> int | None:
    """The memory the kernel says a new allocation can get (MemAvailable), or None."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def size_text(n_bytes: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n_bytes < 1000 or unit == "TB":
            return f"{n_bytes:.3g} {unit}"
        n_bytes /= 1000
    raise AssertionError


def finite_or_none(value):
    """A JSON-safe copy: every non-finite float (NaN, ±inf) as None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    return value


def json_text(value) -> str:
    """JSON with no NaN (which JSON does not have): a missing number is null, and the
    object carries a flag saying why (``diverged``, ``..._infinite``...)."""
    return json.dumps(finite_or_none(value), allow_nan=False)


def print_report(tag: str, value) -> None:
    """``TAG {json}`` on a line of its own, written in one call: stdout and stderr often share a
    log file, and print's text and newline are two writes, between which another thread's log
    line lands (the JSON then ends in someone else's words)."""
    sys.stdout.write(f"{tag} {json_text(value)}\n")
    sys.stdout.flush()


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def non_negative_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def probability(text: str) -> float:
    value = non_negative_float(text)
    if value >= 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be a probability in [0, 1)")
    return value


def whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def positive_int(text: str) -> int:
    value = whole_number(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return value


def non_negative_int(text: str) -> int:
    value = whole_number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def int_in(lo: int, hi: int):
    """A whole number in lo..hi."""
    def parse(text: str) -> int:
        value = whole_number(text)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} must be in {lo}..{hi}")
        return value
    return parse


def off_or(parse):
    """``off`` (None: not set), or a value ``parse`` takes."""
    return lambda text: None if text == "off" else parse(text)


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value < 65536:
        raise argparse.ArgumentTypeError(f"{text!r} must be 0..65535 (0: any free port)")
    return value
