"""Where scenarios come from: the built-in ones (the ``*.toml`` files in the repository's ``scenarios/``
folder) by name, or any TOML file by path.

This is the module that reads files; :func:`load_scenario` hands the parsed document to
:func:`skybid.scenario_reader.scenario_from_dict`. A missing, unreadable or invalid file is a `ScenarioError`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from skybid.scenario import Scenario, ScenarioError
from skybid.scenario_reader import scenario_from_dict

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def builtin_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in scenario."""
    out = []
    for path in sorted(SCENARIO_DIR.glob("*.toml")):
        try:
            desc = tomllib.loads(path.read_text()).get("description", "")
        except (OSError, tomllib.TOMLDecodeError):
            desc = "(unreadable)"
        out.append((path.stem, str(desc).splitlines()[0] if desc else ""))
    return out


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a TOML file by path."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        candidate = SCENARIO_DIR / f"{name_or_path}.toml"
        if not candidate.exists():
            names = ", ".join(n for n, _ in builtin_scenarios())
            raise ScenarioError(f"unknown scenario {str(name_or_path)!r} (built-ins: {names}; or give a .toml path)")
        path = candidate
    try:
        text = path.read_text()
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    return scenario_from_dict(doc, str(path), name=None)
