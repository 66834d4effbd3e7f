"""Scale: the built-in fleets run to completion in lockstep (``skybid run``: one world, one onboard process per
drone, zenoh peers on loopback, signing on). Slow: minutes on two cores (docs/benchmarks.md, "Scale")."""

from __future__ import annotations

from pathlib import Path

import pytest

from bridge.resultcheck import inconsistencies
from skybid.scenario_files import load_scenario
from skybid.testing import assert_mission_completed, assert_no_collision, assert_separation_kept, launch_fleet

pytestmark = [pytest.mark.integration, pytest.mark.slow]


@pytest.mark.parametrize("scenario", [
    pytest.param("fleet-10x100", marks=pytest.mark.timeout(1800)),
    pytest.param("fleet-20x200", marks=pytest.mark.timeout(3600)),
])
async def test_builtin_fleet_completes(scenario: str, tmp_path: Path) -> None:
    spec = load_scenario(scenario)
    async with launch_fleet(scenario, tmp_path / scenario) as run:
        result = await run.result(timeout_s=3500.0)
    assert_mission_completed(result)
    assert inconsistencies(result) == []
    assert_no_collision(result)
    assert result["depleted"] == 0
    # Every waypoint exactly once, by one drone; every drone agreed on the assignment.
    visitors = {w["id"]: w["visitors"] for w in result["waypoints"]}
    assert len(visitors) == len(spec.mission.waypoints)
    assert all(len(v) == 1 for v in visitors.values()), {k: v for k, v in visitors.items() if len(v) != 1}
    assert result["assignment_agreed"]
    assert {int(k) for k, code in result["exit_codes"].items() if code == 0} == {d.drone_id for d in spec.drones}
    assert_separation_kept(result, spec.mission.separation_m * 0.9)
