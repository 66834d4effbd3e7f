"""ArduCopter's parameter documentation (range, units, enum values, read-only) from the ``// @Param:``
comments of an ArduPilot source tree, resolved the way ArduPilot's own param_parse.py does: start at
ArduCopter/Parameters.cpp, and for every ``@Group: PREFIX`` + ``@Path: file[, file]`` read those files
with the prefix prepended (recursively). Facts only; the real values come from the running SITL."""

from __future__ import annotations

import posixpath
import re
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

Reader = Callable[[str], str | None]  # repository-relative posix path -> file text, None if absent

VEHICLE = "Copter"
_TAG = re.compile(r"^\s*//\s*@(\w+)(\{([^}]*)\})?:\s?(.*)$")


def _applies(vehicles: str | None) -> bool:
    return vehicles is None or VEHICLE in [v.strip() for v in vehicles.split(",")]


def _parse_range(text: str) -> tuple[float, float] | None:
    parts = text.split()
    if len(parts) != 2:
        return None
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        return None


def _parse_values(text: str) -> list[int] | None:
    out = []
    for item in text.split(","):
        key = item.split(":", 1)[0].strip()
        try:
            number = float(key)
        except ValueError:
            return None
        if number != int(number):
            return None
        out.append(int(number))
    return sorted(set(out)) or None


def _parse_file(read: Reader, path: str, prefix: str, out: dict[str, dict[str, Any]],
                stack: tuple[str, ...]) -> None:
    text = None if path in stack else read(path)  # a file that includes itself is read once per chain
    if text is None:
        return
    current: dict[str, Any] | None = None
    group: str | None = None
    for line in text.splitlines():
        m = _TAG.match(line)
        if m is None:
            if not line.strip().startswith("//"):
                current = None  # a documentation block ends at the first code line
            continue
        tag, vehicles, value = m.group(1), m.group(3), m.group(4).strip()
        if tag == "Param":
            current = None
            if _applies(vehicles):
                current = out.setdefault(prefix + value, {})
            group = None
        elif tag == "Group":
            current = None
            group = prefix + value if _applies(vehicles) else None
        elif tag == "Path" and group is not None:
            for rel in value.split(","):
                child = posixpath.normpath(posixpath.join(posixpath.dirname(path), rel.strip()))
                _parse_file(read, child, group, out, (*stack, path))
            group = None
        elif current is not None and _applies(vehicles):
            if tag == "Range" and (r := _parse_range(value)) is not None:
                current["min"], current["max"] = r
            elif tag == "Units":
                current["units"] = value
            elif tag == "Values" and (v := _parse_values(value)) is not None:
                current["values"] = v
            elif tag == "ReadOnly" and value.lower() == "true":
                current["read_only"] = True
            elif tag == "RebootRequired" and value.lower() == "true":
                current["reboot_required"] = True
            elif tag == "DisplayName":
                current["desc"] = value


def param_docs(read: Reader) -> dict[str, dict[str, Any]]:
    """Full parameter name -> documented facts, for ArduCopter, reading the tree through ``read``."""
    out: dict[str, dict[str, Any]] = {}
    _parse_file(read, "ArduCopter/Parameters.cpp", "", out, ())
    return {k: v for k, v in out.items() if v}


def dir_reader(root: Path) -> Reader:
    def read(path: str) -> str | None:
        f = root / path
        return f.read_text(errors="replace") if f.is_file() else None

    return read


def git_reader(git_dir: Path, commit: str) -> Reader:
    """Files of ``commit`` in a (bare) repository, without a checkout."""
    def read(path: str) -> str | None:
        r = subprocess.run(["git", "--git-dir", str(git_dir), "show", f"{commit}:{path}"], capture_output=True)
        return r.stdout.decode(errors="replace") if r.returncode == 0 else None

    return read
