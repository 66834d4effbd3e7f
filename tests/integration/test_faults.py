"""Behaviour under the faults of a scenario's ``[faults]`` section, through real ``skybid run`` processes in
lockstep (``--speed max``): lossy gossip, failed drones, companion-link outages, and link loss/latency.
Each run is a small mission (2-3 drones, a few waypoints): tens of seconds."""

from __future__ import annotations

import csv
import itertools
import json
import math
from pathlib import Path
from typing import Any

import pytest

from bridge.launcher import RunRequest, run
from bridge.resultcheck import inconsistencies
from skybid.testing import launch_world
from tests.integration.mavclient import UdpClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

THREE_DRONES = """
name = "{name}"
seed = 4
[[drones]]
id = 1
base = [0.0, -4.0, 0.0]
[[drones]]
id = 2
base = [0.0, 0.0, 0.0]
[[drones]]
id = 3
base = [0.0, 4.0, 0.0]
params = {{ COM_OBL_RC_ACT = 4 }}   # companion lost: land where it is, out of the others' way
[mission]
takeoff_alt_m = 5.0
time_limit_s = 200.0  # a stuck run fails within the test's timeout
waypoints = [
  {{ id = 1, position = [8.0, -8.0, 5.0] }},
  {{ id = 2, position = [14.0, -8.0, 5.0] }},
  {{ id = 3, position = [8.0, 0.0, 5.0] }},
  {{ id = 4, position = [14.0, 0.0, 5.0] }},
  {{ id = 5, position = [8.0, 8.0, 5.0] }},
  {{ id = 6, position = [14.0, 8.0, 5.0] }},
]
"""


async def fly(tmp_path: Path, toml: str, **request: Any) -> dict[str, Any]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "scenario.toml"
    path.write_text(toml)
    return await run(RunRequest(str(path), out_dir=tmp_path / "run", quiet=True, **request))


def events(tmp_path: Path, drone: int) -> list[dict[str, Any]]:
    lines = (tmp_path / "run" / f"drone{drone}" / "events.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines]


def onboard(tmp_path: Path, drone: int) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((tmp_path / "run" / f"drone{drone}" / "onboard.json").read_text())
    return doc


def assert_each_waypoint_once(result: dict[str, Any]) -> None:
    """Every waypoint visited, by exactly one drone (none dropped, none counted twice)."""
    for w in result["waypoints"]:
        assert w["visited_by"] is not None, w
        assert len(w["visitors"]) == 1, w


async def test_mission_completes_with_agreement_at_20_percent_gossip_loss(tmp_path: Path) -> None:
    toml = THREE_DRONES.format(name="loss20") + "\n[faults]\ngossip = { loss = 0.2 }\n"
    result = await fly(tmp_path, toml)
    assert result["completed"], result
    assert result["assignment_agreed"] and result["collisions"] == 0
    assert_each_waypoint_once(result)
    routes = {}
    for d in (1, 2, 3):
        stats = onboard(tmp_path, d)["consensus"]
        assert stats["injected_drops"] > 0.1 * stats["received"], stats  # the loss really was there
        first = next(e for e in events(tmp_path, d) if e["event"] == "assignment")
        assert first["epoch"] == 0
        routes[d] = first["route"]
    # Agreement: the epoch-0 routes every drone flies partition the waypoints.
    flown = sorted(w for r in routes.values() for w in r)
    assert flown == [1, 2, 3, 4, 5, 6], routes


@pytest.mark.parametrize("kind", ["kill", pytest.param("motors_off", marks=pytest.mark.slow)])
async def test_failed_drones_waypoints_are_reauctioned_and_visited_by_the_others(tmp_path: Path,
                                                                                 kind: str) -> None:
    at_s = 15.5
    toml = THREE_DRONES.format(name=f"fail-{kind}") + (
        f'\n[[faults.failures]]\ndrone = 3\nat_s = {at_s}\nkind = "{kind}"\n')
    result = await fly(tmp_path, toml)
    assert result["completed"], result  # the failed drone is not expected to finish
    assert result["faults"]["failures"] == [{"drone": 3, "at_s": at_s, "kind": kind}]
    assert_each_waypoint_once(result)
    ev3 = events(tmp_path, 3)
    first_route = next(e for e in ev3 if e["event"] == "assignment")["route"]
    before = {e["waypoint"] for e in ev3 if e["event"] == "visited" and e["t_s"] <= at_s + 0.1}
    orphans = set(first_route) - before
    assert orphans, f"drone 3 had nothing left at {at_s} s (route {first_route}, visited {sorted(before)})"
    for w in result["waypoints"]:
        if w["id"] in orphans:
            assert w["visited_by"] in (1, 2), w  # re-auctioned and flown by the survivors
    later = [e for d in (1, 2) for e in events(tmp_path, d) if e["event"] == "assignment" and e["epoch"] >= 1]
    assert later, "a new epoch re-auctioned the failed drone's waypoints"
    if kind == "kill":
        assert result["exit_codes"]["3"] == -9
        assert any(e["event"] == "fault_kill" for e in ev3)
    else:
        assert result["exit_codes"]["3"] == 0  # its onboard module saw the vehicle fail and gave up its tasks
        assert any(e["event"] == "takeover" for e in ev3)


LINK_OUTAGE = """
name = "link-outage"
seed = 3
[[drones]]
id = 1
base = [0.0, -2.0, 0.0]
[[drones]]
id = 2
base = [0.0, 2.0, 0.0]
[mission]
takeoff_alt_m = 5.0
time_limit_s = 200.0  # a stuck run fails within the test's timeout
waypoints = [{{ id = 1, position = [100.0, -4.0, 5.0] }}, {{ id = 2, position = [100.0, 4.0, 5.0] }}]
[[faults.links]]
drones = [1]
outages = [{{ start_s = {start}, end_s = {end} }}]
"""


def _trace(tmp_path: Path, sysid: int) -> list[tuple[float, float, float]]:
    with open(tmp_path / "run" / "trace.csv", newline="") as f:
        return [(float(r["t_s"]), float(r["x_m"]), float(r["y_m"])) for r in csv.DictReader(f)
                if int(r["sysid"]) == sysid]


@pytest.mark.parametrize(("flavor", "failsafe_after_s", "start"),
                         [("px4", 1.0, 22.0), pytest.param("ardupilot", 3.0, 32.0, marks=pytest.mark.slow)])
async def test_companion_link_outage_failsafe_then_resume(tmp_path: Path, flavor: str, failsafe_after_s: float,
                                                          start: float) -> None:
    """PX4: COM_OF_LOSS_T (1 s) then Hold (COM_OBL_RC_ACT 0); ArduPilot: GUID_TIMEOUT (3 s) then brake and
    hold in GUIDED. After the outage the onboard module takes the vehicle back and finishes its route."""
    # On the 100 m outbound leg, with a few seconds of margin after the take-off: when the drone is ready
    # depends on the pre-arm checks, and the world does not wait for a companion that is not streaming yet.
    end = start + 8.0
    result = await fly(tmp_path, LINK_OUTAGE.format(start=start, end=end), flavor=flavor)
    assert result["completed"], result
    assert_each_waypoint_once(result)
    ev1 = events(tmp_path, 1)
    takeoff = next(e["t_s"] for e in ev1 if e["event"] == "takeoff_done")
    visit = next(e["t_s"] for e in ev1 if e["event"] == "visited")
    assert takeoff < start and visit > end, "the outage must fall on the outbound leg"
    # Ground truth: moving before, stopped by the failsafe during, moving again after the outage.
    trace = _trace(tmp_path, 1)

    def speed(t0: float, t1: float) -> float:
        pts = [p for p in trace if t0 <= p[0] <= t1]
        return math.dist(pts[0][1:], pts[-1][1:]) / (pts[-1][0] - pts[0][0])

    assert speed(start - 3.0, start) > 1.0
    assert speed(start + failsafe_after_s + 2.5, end) < 0.3, "the vehicle's failsafe held it (after braking)"
    assert speed(end + 3.0, end + 7.0) > 1.0, "the onboard module resumed the route"
    link = result["faults"]["link"]["1"]
    assert link["outage_out"] > 0 and link["outage_in"] > 0
    if flavor == "px4":
        resume = [e for e in ev1 if e["event"] in ("failsafe_resume", "resumed")]
        assert [e["event"] for e in resume] == ["failsafe_resume", "resumed"], ev1
        assert resume[0]["mode"] == "AUTO.LOITER" and start < resume[0]["t_s"] <= end + 1.0
    assert not any(e["event"] == "takeover" for e in ev1)


LOSSY_LINK = """
name = "lossy-link"
seed = 8
[[drones]]
id = 1
base = [0.0, 0.0, 0.0]
prearm_delay_s = 1.0
[mission]
waypoints = [{ id = 1, position = [4.0, 3.0, 6.0] }]
[[faults.links]]
loss = 0.05
latency_ms = 20
"""
ARM, SET_MODE, SET_INTERVAL, LOCAL_POSITION_NED = 400, 176, 511, 32


async def _lossy_lockstep_flight(scenario: Path, ticks: int) -> tuple[list[tuple[int, float, float, float]],
                                                                       dict[str, int]]:
    """A deterministic controller answering every position sample it gets, through a lossy, late link."""
    events = scenario.with_suffix(f".{ticks}.{len(list(scenario.parent.iterdir()))}.jsonl")
    samples: list[tuple[int, float, float, float]] = []
    args = ["--scenario", str(scenario), "--inject-faults", "--wait-for-clients", "--events-file", str(events)]
    async with launch_world(1, "px4", "max", extra_args=args) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            armed_at = None
            async for m in c.messages():
                if m.get_type() != "LOCAL_POSITION_NED":
                    continue
                t = m.time_boot_ms
                if t >= 1500 and (armed_at is None or ((t - armed_at) % 500 == 0 and len(samples) < 300)):
                    # In answer to a given tick (and again every 0.5 s while the link may lose them).
                    c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0,
                                                     0))
                    c.send(c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
                    c.send(c.mav.command_long_encode(1, 1, SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0))
                    armed_at = t if armed_at is None else armed_at
                c.send(c.mav.set_position_target_local_ned_encode(t, 1, 1, 1, 0x9F8, 4.0, 3.0, -6.0,
                                                                   0, 0, 0, 0, 0, 0, 0.5, 0))
                if armed_at is not None:
                    samples.append((t, m.x, m.y, m.z))
                if len(samples) >= ticks:
                    break
    stats = [json.loads(x) for x in events.read_text().splitlines() if '"link_faults"' in x][-1]["vehicles"]["1"]
    return samples, stats


async def test_link_loss_and_latency_are_seeded_and_lockstep_deterministic(tmp_path: Path) -> None:
    scenario = tmp_path / "lossy.toml"
    scenario.write_text(LOSSY_LINK)
    run1, stats1 = await _lossy_lockstep_flight(scenario, 600)
    run2, _ = await _lossy_lockstep_flight(scenario, 600)
    assert run1 == run2, "the same faults at the same vehicle times must give bit-identical trajectories"
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(run1)]
    assert set(gaps) - {10}, "some position samples were lost"
    assert gaps.count(10) > 0.8 * len(gaps), "about 5 % lost, not more"
    assert stats1["dropped_out"] > 0 and stats1["dropped_in"] > 0 and stats1["delayed"] > 0
    final = run1[-1]
    assert abs(final[1] - 4.0) < 0.5 and abs(final[2] - 3.0) < 0.5 and abs(final[3] + 6.0) < 0.5, final


PARTITION = """
name = "partition"
seed = 4
[[drones]]
id = 1
base = [0.0, -4.0, 0.0]
collision_radius_m = 0.0   # blind to each other while split: the test is about the allocation
[[drones]]
id = 2
base = [0.0, 0.0, 0.0]
collision_radius_m = 0.0
[[drones]]
id = 3
base = [0.0, 4.0, 0.0]
collision_radius_m = 0.0
[mission]
takeoff_alt_m = 5.0
time_limit_s = 200.0  # a stuck run fails within the test's timeout
waypoints = [
  { id = 1, position = [10.0, -12.0, 5.0] },
  { id = 2, position = [25.0, -12.0, 5.0] },
  { id = 3, position = [10.0, 0.0, 5.0] },
  { id = 4, position = [25.0, 0.0, 5.0] },
  { id = 5, position = [10.0, 12.0, 5.0] },
  { id = 6, position = [25.0, 12.0, 5.0] },
]
[[faults.partitions]]
groups = [[1], [2, 3]]
start_s = START
heal_s = HEAL
"""


async def test_healed_partition_merges_into_one_epoch_without_losing_or_recounting_waypoints(
        tmp_path: Path) -> None:
    start, heal = 12.0, 18.0
    result = await fly(tmp_path, PARTITION.replace("START", str(start)).replace("HEAL", str(heal)))
    assert result["completed"], result
    evs = {d: events(tmp_path, d) for d in (1, 2, 3)}
    for d in (1, 2, 3):
        assert onboard(tmp_path, d)["consensus"]["partition_drops"] > 0
    # While split, each side re-auctioned the other side's waypoints (its peers looked gone).
    split = {d: [e for e in evs[d] if e["event"] == "assignment" and start <= e["t_s"] < heal] for d in (1, 2, 3)}
    assert split[1] and (split[2] or split[3]), split
    # After the heal: one epoch for everyone, whose routes share no waypoint.
    merged = {}
    for d in (1, 2, 3):
        after = [e for e in evs[d] if e["event"] == "assignment" and e["t_s"] >= heal]
        assert after, f"drone {d} saw no epoch after the heal"
        merged[d] = after
    first_common = min(set.intersection(*({e["epoch"] for e in merged[d]} for d in (1, 2, 3))))
    routes = {d: next(e["route"] for e in merged[d] if e["epoch"] == first_common) for d in (1, 2, 3)}
    flat = [w for r in routes.values() for w in r]
    assert len(flat) == len(set(flat)), routes
    # Every waypoint counted once in result.json, none dropped; nobody flew to one already visited once the
    # sides knew of each other's visits again.
    assert all(w["visited_by"] is not None for w in result["waypoints"])
    first_visit = {w["id"]: w["visited_at_s"] for w in result["waypoints"]}
    t0 = min(e["t_s"] for d in (1, 2, 3) for e in evs[d] if e["event"] == "takeoff_done")
    for d in (1, 2, 3):
        for e in evs[d]:
            if e["event"] == "visited" and e["t_s"] > heal + 1.0:
                assert abs((e["t_s"] - t0) - first_visit[e["waypoint"]]) < 0.01, (d, e, first_visit)


async def test_a_crashed_bridge_neither_stops_nor_changes_the_mission_and_its_successor_resyncs(
        tmp_path: Path) -> None:
    toml = THREE_DRONES.format(name="bridge-crash") + "\n[faults.bridge]\nkill_at_s = 10.0\n"
    result = await fly(tmp_path, toml)
    assert result["completed"], result
    assert result["assignment_agreed"] and result["collisions"] == 0
    assert_each_waypoint_once(result)
    crash = result["faults"]["bridge"]
    assert crash["kill_at_s"] == 10.0 and 10.0 <= crash["killed_at_s"] < 11.0, crash
    assert crash["restarted"] and crash["resynced"], crash  # the new bridge learnt the fleet from snapshots
    # The mission did not change: every drone flew its epoch-0 route, and no epoch started while
    # the drones were flying (the one after landing is every run's own bookkeeping).
    for d in (1, 2, 3):
        ev = events(tmp_path, d)
        route0 = next(e["route"] for e in ev if e["event"] == "assignment" and e["epoch"] == 0)
        assert sorted(e["waypoint"] for e in ev if e["event"] == "visited") == sorted(route0), d  # (fly-through)
        landed = next(e["t_s"] for e in ev if e["event"] == "landed")
        assert all(e["t_s"] >= landed for e in ev if e["event"] == "assignment" and e["epoch"] > 0), d
    # Both recordings are kept: the crashed bridge's and its successor's.
    for name in ("fleet.tlog", "fleet-2.tlog"):
        assert (tmp_path / "run" / name).stat().st_size > 0, name


async def test_the_shipped_faults_demo_completes_and_its_result_is_consistent(tmp_path: Path) -> None:
    result = await run(RunRequest("faults-demo", out_dir=tmp_path / "run", quiet=True))
    assert result["completed"], result
    assert inconsistencies(result) == []
    assert result["collisions"] == 0 and result["assignment_agreed"]
    assert_each_waypoint_once(result)
