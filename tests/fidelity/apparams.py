"""ArduCopter's parameter documentation (range, units, enum values, read-only) from the ``// @Param:``
comments of an ArduPilot source tree, resolved the way ArduPilot's own param_parse.py does: start at
ArduCopter/Parameters.cpp, and for every ``@Group: PREFIX`` + ``@Path: file[, file]`` read those files
with the prefix prepended (recursively). Facts only; the real values come from the running SITL."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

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


def _parse_file(path: Path, prefix: str, out: dict[str, dict[str, Any]], seen: set[tuple[Path, str]]) -> None:
    key = (path.resolve(), prefix)
    if key in seen or not path.exists():
        return
    seen.add(key)
    current: dict[str, Any] | None = None
    group: str | None = None
    for line in path.read_text(errors="replace").splitlines():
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
                _parse_file((path.parent / rel.strip()), group, out, seen)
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


def ardupilot_param_docs(src: Path) -> dict[str, dict[str, Any]]:
    """Full parameter name → documented facts, for ArduCopter, from the source tree at ``src``."""
    out: dict[str, dict[str, Any]] = {}
    seen: set[tuple[Path, str]] = set()
    _parse_file(src / "ArduCopter" / "Parameters.cpp", "", out, seen)
    return {k: v for k, v in out.items() if v}
