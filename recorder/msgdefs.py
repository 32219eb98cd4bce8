"""Complete message definitions and type hashes, as rosbag2 stores them.

``ros2msg`` encoding (rosbag2 docs/message_definition_encoding.md): the top-level
.msg text first, then every dependency (depth first, each dependency once, in
sorted order per message) preceded by a line of 80 ``=`` and a line
``MSG: pkg/Type``. The .msg files and the RIHS01 type hashes come from the
installed interface packages (``share/<pkg>/msg/<Type>.msg`` and ``.json``).
"""

from __future__ import annotations

import json
import os
import re
import sys
from functools import cache
from pathlib import Path

DELIMITER = "=" * 80 + "\n"
PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                        "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"})
# A field's type at the start of a line: "pkg/Type name", "Type[] name", "string<=5 name".
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:<=\d+)?(?:\[[^\]]*\])?\s+")


def _split(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f"not a ROS type name: {type_name!r} (expected pkg/msg/Type)")


def _share(package: str) -> Path:
    """share/<package> under AMENT_PREFIX_PATH, else under this Python's prefix (the venv)."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes + [sys.prefix]:
        candidate = Path(prefix) / "share" / package
        if candidate.is_dir():
            return candidate
    raise LookupError(f"interface package {package!r} not found under {prefixes + [sys.prefix]}")


@cache
def msg_text(type_name: str) -> str:
    package, namespace, name = _split(type_name)
    path = _share(package) / namespace / f"{name}.msg"
    try:
        return path.read_text()
    except OSError:
        raise LookupError(f"no .msg definition for {type_name} at {path}") from None


def dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, package-qualified, sorted."""
    found = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in PRIMITIVES:
            continue
        found.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(found)


def full_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``pkg/msg/Type`` with its dependencies."""
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth > 50:
            raise RecursionError(f"definition of {type_name} nests too deeply")
        text = msg_text(name)
        out = text
        for dep in dependencies(text, _split(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + DELIMITER + f"MSG: {dep}\n" + expand(dep, depth + 1)
        return out

    return expand(type_name, 0)


@cache
def type_hash(type_name: str) -> str:
    """The RIHS01 type description hash of ``pkg/msg/Type`` ('' if unknown)."""
    package, namespace, name = _split(type_name)
    path = _share(package) / namespace / f"{name}.json"
    try:
        hashes = json.loads(path.read_text())["type_hashes"]
    except (OSError, KeyError, ValueError):
        return ""
    full = f"{package}/{namespace}/{name}"
    return next((h["hash_string"] for h in hashes if h["type_name"] == full), "")
