"""What the differential suites share: their fixtures and one test case per recorded step; what they keep
of a scenario run against skybid (each step's outcome, by step id, run once per flavour and reused by every
step's test); the live re-recording checks of the autopilot tier."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

Outcomes = dict[str, dict[str, Any]]


def outcomes_by_flavour(run: Callable[[str], Coroutine[Any, Any, list[dict[str, Any]]]]) -> Callable[[str], Outcomes]:
    """``get(flavour)``: the outcomes of ``run(flavour)`` by step id, run the first time it is asked for."""
    cache: dict[str, Outcomes] = {}

    def get(flavor: str) -> Outcomes:
        if flavor not in cache:
            cache[flavor] = {r["step"]["id"]: r for r in asyncio.run(run(flavor))}
        return cache[flavor]

    return get


def live_recording_or_skip(flavor: str, env: str) -> None:
    """Skip a live re-recording unless ``env`` names the real autopilot's binary and we may give it namespaces."""
    import os

    import pytest

    if not os.environ.get(env):
        pytest.skip(f"{env} is not set (path of the real {flavor} SITL binary)")
    if os.geteuid() != 0:
        pytest.skip("the recorder needs root (private namespaces for the autopilot's fixed ports)")


def rerecorded_differences(recorder: Any, flavor: str, workdir: Path, fixture_file: str,
                           recorded: list[dict[str, Any]]) -> list[tuple[str, Any, Any]]:
    """Re-record a step suite on the real autopilot (``recorder.main``, into ``workdir``) and return the steps
    whose outcome differs from ``recorded`` (the fixture's): (step id, recorded, live)."""
    import json

    which = "arducopter" if flavor == "ardupilot" else "px4"
    assert recorder.main(["--autopilot", which, "--workdir", str(workdir), "--out", str(workdir)]) == 0
    live = json.loads((workdir / fixture_file).read_text())["steps"]
    return [(a["step"]["id"], a["observed"], b["observed"]) for a, b in zip(recorded, live, strict=True)
            if a["observed"] != b["observed"]]


FIXTURES = Path(__file__).resolve().parent / "fixtures"


def read_fixture(file_name: str) -> dict[str, Any]:
    """A recorded fixture of tests/fidelity/fixtures/."""
    import json

    doc: dict[str, Any] = json.loads((FIXTURES / file_name).read_text())
    return doc


def step_cases(fixture_files: dict[str, str], known: dict[tuple[str, str], str],
               slow: frozenset[str] = frozenset()) -> list[Any]:
    """One ``(flavor, step_id)`` case per recorded step, a known difference as ``xfail(strict=True)`` with its
    reason, the flavours in ``slow`` marked slow."""
    import pytest

    cases = []
    for flavor, file_name in fixture_files.items():
        for s in read_fixture(file_name)["steps"]:
            sid = s["step"]["id"]
            reason = known.get((flavor, sid))
            marks = [pytest.mark.xfail(reason=reason, strict=True)] if reason else []
            if flavor in slow:
                marks.append(pytest.mark.slow)
            cases.append(pytest.param(flavor, sid, marks=marks, id=f"{flavor}-{sid}"))
    return cases
