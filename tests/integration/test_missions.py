"""The monitoring missions end to end: a lockstep world, one onboard process per drone, zenoh peer gossip on
loopback, no central controller. Results must be complete, safe and agreed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.launcher import RunRequest, run
from bridge.resultcheck import inconsistencies
from skybid.scenario import ControllerKind
from skybid.scenario_files import SCENARIO_DIR, load_scenario

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]


def _check_safe_and_complete(result: dict, scenario_name: str) -> None:  # type: ignore[type-arg]
    scenario = load_scenario(scenario_name)
    assert result["completed"], result
    assert inconsistencies(result) == []
    assert result["collisions"] == 0 and result["depleted"] == 0
    assert result["assignment_agreed"]
    assert all(w["visited_by"] is not None for w in result["waypoints"])
    assert {w["id"] for w in result["waypoints"]} == {w.waypoint_id for w in scenario.mission.waypoints}
    # Each waypoint visited once, by one drone, and the drones' lists partition the mission.
    visited = [w for d in result["drones"] for w in d["visited"]]
    assert sorted(visited) == sorted(w.waypoint_id for w in scenario.mission.waypoints)
    assert result["min_separation_m"] >= scenario.mission.separation_m - 0.05
    assert result["min_obstacle_clearance_m"] >= 0.0
    assert all(not d["depleted"] for d in result["drones"])


async def test_paper_multi_two_drones_eight_waypoints(tmp_path: Path) -> None:
    result = await run(RunRequest("paper-multi", ControllerKind.CLBF, out_dir=tmp_path, quiet=True))
    _check_safe_and_complete(result, "paper-multi")
    assert result["completion_time_s"] is not None and result["completion_time_s"] < 60
    for name in ("result.json", "trajectory_3d.png", "trajectory_top.png", "charge.png", "obstacle_distance.png",
                 "vehicle1.tlog", "vehicle2.tlog", "trace.csv"):
        assert (tmp_path / name).exists(), name
    # Opening zenoh, forming the mesh and agreeing epoch 0 took no vehicle time: both drones are ready when
    # their vehicles' 2 s pre-arm check passes, and take off together, in every run (they were ready
    # anywhere between 7.8 and 10 s when the clock ran on, and one took off 1 s before the other in half of the runs).
    for drone in (1, 2):
        events = {e["event"]: e["t_s"] for e in reversed(_events(tmp_path, drone))}
        assert events["fleet"] < 0.1 and events["ready"] < 2.1, events
    takeoffs = [next(e["t_s"] for e in _events(tmp_path, d) if e["event"] == "takeoff_done") for d in (1, 2)]
    assert abs(takeoffs[0] - takeoffs[1]) < 0.05, takeoffs


def _events(run_dir: Path, drone: int) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(line) for line in (run_dir / f"drone{drone}" / "events.jsonl").read_text().splitlines()]


def _check_recharge_takes_no_extra_time(run_dir: Path, scenario_ref: str | Path) -> None:
    """Deciding epochs takes no vehicle time: drone 1's recharge lasts what the pad and the recharge time need
    (it once skipped 13 s while the leaving drone waited for an epoch it was not part of)."""
    events = _events(run_dir, 1)
    charging = next(e["t_s"] for e in events if e["event"] == "charging")
    rejoin = next(e["t_s"] for e in events if e["event"] == "rejoin")
    assert rejoin - charging <= load_scenario(scenario_ref).mission.recharge_time_s + 1.5, (charging, rejoin)


async def test_paper_battery_returns_rebids_and_recharges(tmp_path: Path) -> None:
    result = await run(RunRequest("paper-battery", ControllerKind.CLBF, out_dir=tmp_path, quiet=True))
    _check_safe_and_complete(result, "paper-battery")
    drones = {d["id"]: d for d in result["drones"]}
    # The battery flag fired mid-route for drone 1; drone 2, heading home with its route done, took the
    # released waypoint at once: it turned back and visited it before it first landed (no recharge first).
    assert drones[1]["returns_to_base"] >= 1
    assert 5 not in drones[1]["visited"] and 5 in drones[2]["visited"]
    events2 = _events(tmp_path, 2)
    visited_5 = next(e["t_s"] for e in events2 if e["event"] == "visited" and e["waypoint"] == 5)
    assert visited_5 < next(e["t_s"] for e in events2 if e["event"] == "landed")
    reserve = load_scenario("paper-battery").drone(1).battery_reserve_frac
    assert drones[1]["min_soc"] >= reserve * 0.9  # returned with (about) the reserve left, never empty
    assert result["consensus"]["epochs"] >= 2  # the start, drone 1's release


@pytest.mark.slow  # (default suite time; `-m slow` runs it)
async def test_identical_packs_the_released_waypoint_waits_for_a_recharged_drone(tmp_path: Path) -> None:
    """Both drones on drone 1's 0.15 Ah pack run low together: drone 2 cannot take the released waypoint on
    the way home, so whoever recharges first flies it; the drone that left the bidding recharges and rejoins."""
    text = SCENARIO_DIR.joinpath("paper-battery.toml").read_text()
    identical = tmp_path / "paper-battery-identical.toml"
    identical.write_text(text.replace("battery_capacity_ah = 0.20", "battery_capacity_ah = 0.15"))
    assert [d.battery_capacity_ah for d in load_scenario(identical).drones] == [0.15, 0.15]
    out = tmp_path / "run"
    result = await run(RunRequest(str(identical), ControllerKind.CLBF, out_dir=out, quiet=True))
    _check_safe_and_complete(result, "paper-battery")
    drones = {d["id"]: d for d in result["drones"]}
    assert drones[1]["returns_to_base"] >= 1 and 5 not in drones[1]["visited"]
    assert result["consensus"]["epochs"] >= 3  # start, release, rejoin
    _check_recharge_takes_no_extra_time(out, identical)


async def test_paper_battery_without_rebid_keeps_tasks(tmp_path: Path) -> None:
    result = await run(RunRequest("paper-battery", ControllerKind.CLBF, out_dir=tmp_path, quiet=True, rebid=False))
    _check_safe_and_complete(result, "paper-battery")
    drones = {d["id"]: d for d in result["drones"]}
    assert drones[1]["returns_to_base"] >= 1 and 5 in drones[1]["visited"]
    _check_recharge_takes_no_extra_time(tmp_path, "paper-battery")
