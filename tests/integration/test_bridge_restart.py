"""No single point of failure: the bridge is killed mid-mission and another one started in its place. The
fleet never notices (the mission completes, every waypoint visited once); the new bridge resynchronises from
the drones' snapshots (epoch, visited waypoints, the ground tasks, so new ground waypoint ids continue where
the old bridge stopped) and ``skybid status --once`` shows the mesh."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil

from skybid.frames import GeoOrigin
from skybid.testing import launch_fleet, stop_process
from tests.integration.mavclient import bridge_port
from tests.integration.test_bridge_mission import FLEET_SYSID, TEXTS, UNSIGNED_GCS, recv, upload

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

SCENARIO = """
name = "bridge-restart"
description = "2 drones, one far scenario waypoint (time to replace the bridge), quick pads for late tasks"
bridge = true

[[drones]]
id = 1
base = [0.0, -2.0, 0.0]
charge_time_s = 10.0

[[drones]]
id = 2
base = [0.0, 2.0, 0.0]
charge_time_s = 10.0

[mission]
kind = "waypoints"
cruise_speed_m_s = 4.0
takeoff_alt_m = 8.0
visit_radius_m = 0.5
separation_m = 1.0
return_to_base = true
recharge_time_s = 2.0
waypoints = [{ id = 1, position = [60.0, 0.0, 8.0] }]
"""


def items(points: list[tuple[float, float, float]]) -> list[tuple[int, int, float, float, float]]:
    origin = GeoOrigin()
    out = []
    for p in points:
        lat, lon, _ = origin.to_geodetic(p)
        out.append((16, 6, lat, lon, p[2]))
    return out


def start(gcs: mavutil.mavfile) -> None:
    gcs.mav.command_long_send(FLEET_SYSID, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)
    assert recv(gcs, "COMMAND_ACK", command=300).result == 0


async def test_bridge_killed_and_restarted_mid_mission(tmp_path: Path) -> None:
    scenario = tmp_path / "bridge-restart.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    # Real time (the replacement bridge starts on the wall clock); a machine so loaded that a drone misses its
    # setpoint deadline for 1 s makes the vehicle hold, which the drone takes as an operator takeover.
    async with launch_fleet(str(scenario), out, speed="1", extra_args=[UNSIGNED_GCS]) as fleet:
        port = await bridge_port(fleet)
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        recv(gcs, "HEARTBEAT", timeout_s=10)
        await asyncio.to_thread(upload, gcs, items([(8.0, 8.0, 8.0), (-8.0, 8.0, 8.0)]))
        start(gcs)
        await fleet.wait_for_event("takeoff_done", timeout_s=90)
        gcs.close()

        # Crash the bridge (SIGKILL: no goodbye) while the drones fly.
        old = json.loads((out / "bridge_ports.json").read_text())["pid"]
        os.kill(old, signal.SIGKILL)
        mesh = json.loads((out / "mesh.json").read_text())
        new_dir = tmp_path / "bridge2"
        new_dir.mkdir()
        log = open(new_dir / "bridge.log", "wb")  # noqa: SIM115 - closed below
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "bridge.cli", "bridge", "--mission", mesh["mission"], "--scenario", str(scenario),
            "--zenoh-connect", str(mesh["zenoh_connect"][0]), "--gcs-allow-unsigned", "udpin://127.0.0.1:0",
            "--ports-file", str(new_dir / "ports.json"), "--tlog", str(new_dir / "fleet.tlog"),
            stdin=asyncio.subprocess.DEVNULL, stdout=log, stderr=log)
        try:
            async with asyncio.timeout(60):
                while not (new_dir / "ports.json").exists():
                    await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
            doc = json.loads((new_dir / "ports.json").read_text())
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{doc['gcs'][0]['bound'][1]}", source_system=255,
                                             source_component=190)
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            recv(gcs, "HEARTBEAT", timeout_s=10)
            # The new bridge knows the ground tasks from the snapshots: a new upload gets the next ids.
            await asyncio.to_thread(upload, gcs, items([(0.0, -12.0, 8.0)]))
            TEXTS.clear()
            start(gcs)
            status = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "bridge.cli", "status", "--mission", mesh["mission"], "--zenoh-connect",
                str(mesh["zenoh_connect"][0]), "--once", "--json", "--wait", "1.5",
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
            stdout, stderr = await status.communicate()
            assert status.returncode == 0, stderr.decode()
            view = json.loads(stdout)
            assert view["epoch"] >= 1 and {1, 1001, 1002} <= set(view["waypoints"]), view
            assert {d["drone"] for d in view["drones"] if d["alive"]} == {1, 2}
            assert all(d["link"] == "ok" and d["mode"] != "-" for d in view["drones"] if d["alive"])
            await asyncio.to_thread(recv, gcs, "STATUSTEXT", 120, text="mission complete: 4 waypoints visited")
            assert any("mission start: 3 ground waypoints" in t for t in TEXTS), TEXTS
            gcs.close()
        finally:
            await stop_process(proc)
            log.close()
        result = await fleet.result(timeout_s=120)
    assert result["completed"], result
    visited = sorted(w for d in result["drones"] for w in d["visited"])
    assert visited == [1, 1001, 1002, 1003]
    history = (new_dir / "fleet.tlog.events.jsonl").read_text()
    assert '"kind": "visited"' in history
