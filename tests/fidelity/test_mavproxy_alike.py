"""Differential suite, MAVProxy side (issue #16): a scripted interactive MAVProxy session prints, step by step,
the same against skybid's simulated flavour as it did against the real autopilot when its fixture was recorded.

The real side is the fixture (fixtures/*_mavproxy.json, recorded by ``python -m tests.fidelity.record_mavproxy``),
so the default suite needs no binary; the skybid side is one real ``skybid sim`` per flavour (with the real boot
timeline, ``--boot-timeline real``, so the steps before readiness meet an unready vehicle as on the real one),
driven by the real MAVProxy through its stdin. Steps that differ are in ``KNOWN_DIFFERENCES`` with the reason,
as xfail(strict=True). The opt-in autopilot tier re-records and checks the fixture still describes the real
autopilot.
"""

from __future__ import annotations

import asyncio
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from skybid.testing import launch_world
from tests.fidelity.mavproxy_scenario import run_scenario, scenario
from tests.fidelity.outcomes import (
    Outcomes,
    live_recording_or_skip,
    outcomes_by_flavour,
    read_fixture,
    rerecorded_differences,
    step_cases,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

FIXTURE_FILES = {"px4": "px4_mavproxy.json", "ardupilot": "arducopter_mavproxy.json"}
SPEED = {"px4": 1.0, "ardupilot": 5.0}  # as recorded

# (flavour, step id) -> why skybid's session prints differently from the real autopilot's (recorded 2026-12-22;
# docs/fidelity.md has the table).
KNOWN_DIFFERENCES: dict[tuple[str, str], str] = {
    ("px4", "auto_disarm_after_mavproxy_takeoff"):
        "kept: MAVProxy's own takeoff sends NAV_TAKEOFF with param5/6 = 0 (a target at 0N 0E); real PX4 1.17 enters "
        "TAKEOFF but never lifts off and disarms after COM_DISARM_PRFLT, for a reason not traced in its source; "
        "skybid ignores param5/6 and climbs (`long NAV_TAKEOFF ... nan nan ALT` is alike)",
}


def _fixture(flavor: str) -> dict[str, Any]:
    return read_fixture(FIXTURE_FILES[flavor])


async def _run_on_skybid(flavor: str) -> list[dict[str, Any]]:
    async with launch_world(1, flavor, f"{SPEED[flavor]:g}", extra_args=["--boot-timeline", "real"]) as world:
        ep = world.vehicles[0]
        with tempfile.TemporaryDirectory(prefix="skybid-mavproxy-") as tmp:
            return await asyncio.to_thread(run_scenario, ep.pymavlink_url, flavor, ep.sysid, SPEED[flavor],
                                           Path(tmp))


@pytest.fixture(scope="module")
def skybid_outcomes() -> Callable[[str], Outcomes]:
    """The session's outcome per step on skybid (one ``skybid sim`` and one MAVProxy per flavour per module)."""
    return outcomes_by_flavour(_run_on_skybid)


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_fixture_is_of_this_scenario(flavor: str) -> None:
    """A changed session needs new fixtures (python -m tests.fidelity.record_mavproxy)."""
    assert [s["step"] for s in _fixture(flavor)["steps"]] == [s.as_json() for s in scenario(flavor)]


# PX4's session is flown at 1x as recorded (at 5x its wall-time floors break 7 steps): about 4 min of a 2-core
# machine, beyond the default suite's budget. `-m slow` runs it.
@pytest.mark.parametrize(("flavor", "step_id"), step_cases(FIXTURE_FILES, KNOWN_DIFFERENCES, slow=frozenset({"px4"})))
def test_step_alike(flavor: str, step_id: str, skybid_outcomes: Callable[[str], Outcomes]) -> None:
    real = next(s for s in _fixture(flavor)["steps"] if s["step"]["id"] == step_id)
    sim = skybid_outcomes(flavor).get(step_id)
    assert sim is not None, f"{flavor} {step_id}: skybid's session stopped before this step"
    assert sim["observed"] == real["observed"], (f"{flavor} {step_id}: real {real['observed']} "
                                                 f"({real['info']}), skybid {sim['observed']} ({sim['info']})")


# -- opt-in autopilot tier: the fixture still describes the real autopilot ----------------------------------------

@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env"), [("ardupilot", "SKYBID_ARDUCOPTER"), ("px4", "SKYBID_PX4")])
def test_real_autopilot_still_matches_fixture(flavor: str, env: str, var_tmp: Path) -> None:
    live_recording_or_skip(flavor, env)
    from tests.fidelity import record_mavproxy

    recorded = _fixture(flavor)["steps"]
    differ = rerecorded_differences(record_mavproxy, flavor, var_tmp, FIXTURE_FILES[flavor], recorded)
    assert not differ, f"the real {flavor} now prints differently: {differ}"
