"""A user's text file (a gait CSV, a gains or parameter file, a study spec, a bag's
metadata), read or refused with the reason.

The stack's input files are UTF-8 text (a byte-order mark is allowed). A file that is not —
a binary file, or text saved in another encoding such as Latin-1 — is refused naming the
file, the line (a CSV's row) and the byte, never decoded into something else.
"""

from __future__ import annotations

from pathlib import Path

import yaml


def decode_text(path, data: bytes, error: type[Exception] = ValueError, line: str = "line") -> str:
    """``data`` (the bytes of ``path``) as text; ``error(message)`` naming the file, the
    ``line`` (or row) and the byte where it is not UTF-8 text, or holds a NUL."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        where = data[:exc.start].count(b"\n") + 1
        raise error(f"{path}: {line} {where}: byte 0x{data[exc.start]:02x} at offset {exc.start} is "
                    "not UTF-8 text (a binary file, or another encoding such as Latin-1: save it as "
                    "UTF-8)") from None
    nul = text.find("\0")
    if nul >= 0:
        raise error(f"{path}: {line} {text[:nul].count(chr(10)) + 1}: a NUL character: a binary file, "
                    "not text") from None
    return text


def read_text(path, error: type[Exception] = ValueError) -> str:
    """The file's text; ``error(message)`` naming the file when it cannot be read or is not
    UTF-8 text (:func:`decode_text`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or exc})") from None
    return decode_text(path, data, error)


def yaml_problem(exc: yaml.YAMLError) -> str:
    """A YAML error on one line: where (line, column of the file) and what."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    context = getattr(exc, "context", None)
    return f"{where}{problem}" + (f" ({context})" if context else "")
