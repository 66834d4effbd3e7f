"""Differential suite, MAVSDK side (issue #16): skybid's simulated flavour answers the MAVSDK scenario
(tests/fidelity/mavsdk_scenario.py) step by step like the real autopilot did when its fixture was recorded.

The real side is the fixture (fixtures/*_mavsdk.json, recorded by ``python -m tests.fidelity.record_mavsdk``),
so the default suite needs no binary; the skybid side is one real ``skybid sim`` per flavour, driven by the real
MAVSDK. Steps that differ are in ``KNOWN_DIFFERENCES`` with the reason, as xfail(strict=True). The opt-in
autopilot tier re-records and checks the fixture still describes the real autopilot.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from skybid.testing import launch_world
from tests.fidelity.mavsdk_scenario import STEPS, connect, run_scenario
from tests.fidelity.outcomes import (
    Outcomes,
    live_recording_or_skip,
    outcomes_by_flavour,
    read_fixture,
    rerecorded_differences,
    step_cases,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

FIXTURE_FILES = {"px4": "px4_mavsdk.json", "ardupilot": "arducopter_mavsdk.json"}
SPEED = "4"  # skybid's speed-up (MAVSDK's timers run on the wall clock; the answers do not depend on it)

# (flavour, step id) -> why skybid's answer differs from the real autopilot's.
KNOWN_DIFFERENCES: dict[tuple[str, str], str] = {}


def _fixture(flavor: str) -> dict[str, Any]:
    return read_fixture(FIXTURE_FILES[flavor])


async def _run_on_skybid(flavor: str) -> list[dict[str, Any]]:
    async with launch_world(1, flavor, SPEED) as world:
        m, drone = await connect(world.vehicles[0].mavsdk_url, flavor)
        try:
            return await run_scenario(drone, flavor, float(SPEED))
        finally:
            m.destroy()


@pytest.fixture(scope="module")
def skybid_outcomes() -> Callable[[str], Outcomes]:
    """The scenario's outcome per step on skybid (one ``skybid sim`` and one MAVSDK per flavour per module)."""
    return outcomes_by_flavour(_run_on_skybid)


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_fixture_is_of_this_scenario(flavor: str) -> None:
    """A changed scenario needs new fixtures (python -m tests.fidelity.record_mavsdk)."""
    assert [s["step"]["id"] for s in _fixture(flavor)["steps"]] == [s.id for s in STEPS]


@pytest.mark.parametrize(("flavor", "step_id"), step_cases(FIXTURE_FILES, KNOWN_DIFFERENCES))
def test_step_alike(flavor: str, step_id: str, skybid_outcomes: Callable[[str], dict[str, dict[str, Any]]]) -> None:
    real = next(s for s in _fixture(flavor)["steps"] if s["step"]["id"] == step_id)
    sim = skybid_outcomes(flavor).get(step_id)
    assert sim is not None, f"{flavor} {step_id}: skybid's run stopped before this step"
    assert sim["observed"] == real["observed"], f"{flavor} {step_id}: real {real}, skybid {sim}"


@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env"), [("ardupilot", "SKYBID_ARDUCOPTER"), ("px4", "SKYBID_PX4")])
def test_real_autopilot_still_matches_fixture(flavor: str, env: str, var_tmp: Path) -> None:
    live_recording_or_skip(flavor, env)
    from tests.fidelity import record_mavsdk

    differ = rerecorded_differences(record_mavsdk, flavor, var_tmp, FIXTURE_FILES[flavor], _fixture(flavor)["steps"])
    assert not differ, f"the real {flavor} now answers differently: {differ}"
