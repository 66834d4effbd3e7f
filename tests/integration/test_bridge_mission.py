"""A pymavlink ground station plans for the fleet through the bridge: it uploads a mission of NAV_WAYPOINT
items to the fleet system (sysid 251) and starts it; the drones bid for the new waypoints and fly them along
with the scenario's, and the bridge reports it all as STATUSTEXT and in the fleet recording."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from skybid.frames import GeoOrigin
from skybid.testing import launch_fleet
from tests.integration.mavclient import bridge_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

FLEET_SYSID = 251
SCENARIO = """
name = "bridge-mission"
description = "2 drones, 1 scenario waypoint; the rest comes from a ground station through the bridge"
bridge = true

[[drones]]
id = 1
base = [0.0, -2.0, 0.0]

[[drones]]
id = 2
base = [0.0, 2.0, 0.0]

[mission]
kind = "waypoints"
cruise_speed_m_s = 4.0
takeoff_alt_m = 8.0
visit_radius_m = 0.5
separation_m = 1.0
return_to_base = true
waypoints = [{ id = 1, position = [10.0, 0.0, 8.0] }]
"""
GROUND_WAYPOINTS = [(12.0, 10.0, 8.0), (-8.0, 10.0, 8.0), (0.0, -14.0, 8.0)]


#: `skybid run` argument: the bridge's udpin link forwards unsigned commands (pymavlink without a key, MAVSDK).
UNSIGNED_GCS = "--bridge-arg=--gcs-allow-unsigned=udpin://127.0.0.1:0"


TEXTS: list[str] = []  # every STATUSTEXT of the fleet system seen by recv()


def recv(gcs: Any, kind: str | list[str], timeout_s: float = 5.0, **fields: Any) -> Any:
    kinds = [kind] if isinstance(kind, str) else kind
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type=[*kinds, "STATUSTEXT"], blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != FLEET_SYSID:
            continue
        if msg.get_type() == "STATUSTEXT":
            TEXTS.append(msg.text)
        if msg.get_type() in kinds and all(getattr(msg, k) == v for k, v in fields.items()):
            return msg
    raise AssertionError(f"no {kind} {fields} from the fleet system within {timeout_s} s")


def upload(gcs: Any, items: list[tuple[int, int, float, float, float]]) -> None:
    """The mission protocol as QGroundControl runs it (MISSION_COUNT, then each requested MISSION_ITEM_INT)."""
    gcs.mav.mission_count_send(FLEET_SYSID, 1, len(items), 0)
    while True:
        msg = recv(gcs, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if msg.get_type() == "MISSION_ACK":
            assert msg.type == 0, msg
            return
        command, frame, lat, lon, alt = items[msg.seq]
        gcs.mav.mission_item_int_send(FLEET_SYSID, 1, msg.seq, frame, command, int(msg.seq == 0), 1, 0, 0, 0,
                                      math.nan, round(lat * 1e7), round(lon * 1e7), alt, 0)


def fleet_mission(origin: GeoOrigin) -> list[tuple[int, int, float, float, float]]:
    items = [(22, 6, *origin.to_geodetic((0.0, 0.0, 0.0))[:2], 8.0)]  # a takeoff item: kept, not flown
    for p in GROUND_WAYPOINTS:
        lat, lon, _ = origin.to_geodetic(p)
        items.append((16, 6, lat, lon, p[2]))  # NAV_WAYPOINT, GLOBAL_RELATIVE_ALT_INT
    items.append((20, 6, 0.0, 0.0, 0.0))  # RTL: kept, not flown
    return items


async def test_gcs_uploads_a_mission_to_the_bridge_and_the_fleet_flies_it(tmp_path: Path) -> None:
    scenario = tmp_path / "bridge-mission.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    # An unsigned pymavlink ground station: its link is opened with --gcs-allow-unsigned.
    async with launch_fleet(str(scenario), out, speed="max", extra_args=[UNSIGNED_GCS]) as fleet:
        port = await bridge_port(fleet)
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        try:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            recv(gcs, "HEARTBEAT")
            TEXTS.clear()
            await asyncio.to_thread(upload, gcs, fleet_mission(GeoOrigin()))
            # The mission reads back as uploaded (download through the same protocol).
            gcs.mav.mission_request_list_send(FLEET_SYSID, 1, 0)
            assert recv(gcs, "MISSION_COUNT").count == 5
            gcs.mav.command_long_send(FLEET_SYSID, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)  # MAV_CMD_MISSION_START
            ack = recv(gcs, "COMMAND_ACK", command=300)
            assert ack.result == 0
            await asyncio.to_thread(recv, gcs, "STATUSTEXT", 90, text="mission complete: 4 waypoints visited")
            joined = "\n".join(TEXTS)
            assert "3 waypoints staged, 2 items ignored" in joined, joined
            assert "mission start: 3 ground waypoints" in joined, joined
            for wid in (1001, 1002, 1003):
                assert f"visited waypoint {wid}" in joined, joined
            assert "mission complete: 4 waypoints visited" in joined, joined
        finally:
            gcs.close()
        result = await fleet.result(timeout_s=90)
    assert result["completed"], result
    assert result["collisions"] == 0
    visited = sorted(w for d in result["drones"] for w in d["visited"])
    assert visited == [1, 1001, 1002, 1003]
    # The fleet recording: every vehicle's traffic and the ground's on one time base, readable by pymavlink.
    log = mavutil.mavlink_connection(str(out / "fleet.tlog"))
    sources: set[int] = set()
    stamps: list[float] = []
    while (m := log.recv_match()) is not None:
        sources.add(m.get_srcSystem())
        stamps.append(m._timestamp)
    log.close()
    assert {1, 2, 255, FLEET_SYSID} <= sources
    assert stamps == sorted(stamps) and len(stamps) > 1000
    events = [json.loads(line) for line in (out / "fleet.tlog.events.jsonl").read_text().splitlines()]
    assert {"staged", "tasks", "visited", "complete"} <= {e["kind"] for e in events}
