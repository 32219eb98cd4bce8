"""Fast DDS's shared-memory files that a killed process left behind, found and removed.

Fast DDS's shared-memory transport keeps, in /dev/shm, a segment per participant
(``fastrtps_<id>``) and a port per locator (``fastrtps_port<N>``, N the participant's UDP
port, so a domain's ports are the same numbers from run to run), each with a lock file
(``…_el``, ``…_sl``) and a semaphore (``sem.…_mutex``). A process killed while it created a
port leaves that port's file empty: the next participant given the same port waits for the
file to be initialised, forever (seen here: a recorder killed in one trial, and every later
node that drew port 47665, domain 161, hung in ``rclpy.Node()``). A dead owner's initialised
port can also take the samples meant for a live one.

A group of files (a segment or port and its lock and semaphore files) is stale when no
process has any of them open or mapped, its lock file (if it has one) is not held, and its
files are not younger than ``MIN_AGE_S`` (a participant holds its port file open from the
moment it creates it; the age guards one this module cannot see, in another PID namespace).
Only the caller's own files are considered. ``python -m stack_common.fastdds_shm`` removes
them (``--dry-run``: lists them); every node of the stack does so before it joins ROS.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import re
import sys
import time
from pathlib import Path

SHM_DIR = Path("/dev/shm")
MIN_AGE_S = 1.0
_NAME = re.compile(r"^(?:sem\.)?(fastrtps_(?:port)?[0-9a-f]+)(?:_el|_sl|_mutex)?$")


def _in_use(directory: Path) -> set[str]:
    """Names in ``directory`` that a visible process has open or mapped."""
    prefix = str(directory).rstrip("/") + "/"
    names: set[str] = set()
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith(prefix):
                    names.add(target[len(prefix):].removesuffix(" (deleted)"))
            with open(f"/proc/{pid}/maps") as maps:
                for line in maps:
                    path = line.rstrip("\n").partition(prefix)[2]
                    if path:
                        names.add(path.removesuffix(" (deleted)"))
        except OSError:  # gone, or not ours to read
            continue
    return names


def _lock_held(path: Path) -> bool:
    """Whether a process holds ``path``'s flock (Fast DDS's lock files)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def stale_files(directory: Path = SHM_DIR, now: float | None = None) -> list[Path]:
    """The caller's stale Fast DDS files in ``directory`` (see the module's docstring)."""
    now = time.time() if now is None else now
    groups: dict[str, list[Path]] = {}
    try:
        entries = list(directory.iterdir())
    except OSError:
        return []
    uid = os.geteuid()
    for path in entries:
        match = _NAME.match(path.name)
        if match:
            groups.setdefault(match.group(1), []).append(path)
    in_use = _in_use(directory)  # after the listing: a file made since is not in it
    stale: list[Path] = []
    for files in groups.values():
        try:
            stats = [f.lstat() for f in files]
        except OSError:
            continue  # removed meanwhile
        if any(s.st_uid != uid for s in stats) or any(f.name in in_use for f in files):
            continue
        if any(now - s.st_mtime < MIN_AGE_S for s in stats):
            continue
        if any(f.name.endswith(("_el", "_sl")) and _lock_held(f) for f in files):
            continue
        stale.extend(sorted(files))
    return stale


def remove_stale(directory: Path = SHM_DIR) -> list[Path]:
    """Remove the stale files; returns those removed."""
    removed = []
    for path in stale_files(directory):
        try:
            path.unlink()
        except OSError:
            continue  # removed meanwhile, or not ours to remove after all: left as it is
        removed.append(path)
    return removed


def removal_note(removed: list[Path]) -> str:
    names = ", ".join(p.name for p in removed[:6]) + (", …" if len(removed) > 6 else "")
    return (f"removed {len(removed)} stale Fast DDS shared-memory file(s) that no process holds, "
            f"left by a killed process: {names}")


def clean_before_joining() -> None:
    """For a node's start: remove the stale files, one line on stderr if there were any."""
    removed = remove_stale()
    if removed:
        print(removal_note(removed), file=sys.stderr)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stack_common.fastdds_shm",
                                     description="Remove the Fast DDS shared-memory files that "
                                                 "killed processes left.")
    parser.add_argument("--dry-run", action="store_true", help="list them, remove nothing")
    parser.add_argument("--dir", type=Path, default=SHM_DIR,
                        help="where Fast DDS keeps them (default /dev/shm)")
    args = parser.parse_args(argv)
    files = stale_files(args.dir) if args.dry_run else remove_stale(args.dir)
    for path in files:
        print(path)
    verb = "stale" if args.dry_run else "removed"
    print(f"{len(files)} {verb}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
