"""The ground bridge with real ground-station software: MAVSDK (the C++ library) sees every drone of a
``skybid run`` through ``skybid bridge`` as its own system with live telemetry; MAVProxy lists the vehicles."""

from __future__ import annotations

import asyncio
import json
import math
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from skybid.scenario import load_scenario
from skybid.testing import FleetHandle, launch_fleet

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


async def bridge_port(fleet: FleetHandle, timeout_s: float = 90.0) -> int:
    """The bridge's udpin ground-station port of a ``skybid run --bridge``."""
    path = fleet.out_dir / "bridge_ports.json"
    async with asyncio.timeout(timeout_s):
        while not path.exists():
            assert fleet.process.returncode is None, (fleet.out_dir / "run.log").read_text()
            await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
    doc = json.loads(path.read_text())
    return int(next(g["bound"][1] for g in doc["gcs"] if g["url"].startswith("udpin")))


async def until(agen: AsyncIterator[Any], pred: Any, timeout_s: float) -> Any:
    async with asyncio.timeout(timeout_s):
        async for value in agen:
            if pred(value):
                return value
    raise AssertionError("stream ended")


async def test_mavsdk_sees_every_drone_with_live_telemetry(tmp_path: Path) -> None:
    scenario = load_scenario("paper-multi")
    async with launch_fleet("paper-multi", tmp_path, speed="1", extra_args=["--bridge"]) as fleet:
        port = await bridge_port(fleet)
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await m.add_any_connection(f"udpout://127.0.0.1:{port}")
            systems: dict[int, Any] = {}
            async with asyncio.timeout(30):
                while not {1, 2} <= set(systems):
                    for s in await m.get_systems():
                        sysid = await s.get_system_id()
                        if await s.is_connected() and await s.has_autopilot():
                            systems[sysid] = s
                    await asyncio.sleep(0.1)  # polling MAVSDK's discovery, bounded above
            origin = scenario.origin
            for sysid in (1, 2):
                tel = TelemetryAsync(systems[sysid])
                base = scenario.drone(sysid).base_enu_m
                lat, lon, _ = origin.to_geodetic(base)
                # Live telemetry of that very drone: its position is its own base (or where it flew from there).
                pos = await until(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg), 15)
                north_m = (pos.latitude_deg - lat) * 111_320
                east_m = (pos.longitude_deg - lon) * 111_320 * math.cos(math.radians(lat))
                assert math.hypot(north_m, east_m) < 60, (sysid, north_m, east_m)
                mode = await until(tel.subscribe_flight_mode(), lambda f: f.name != "UNKNOWN", 10)
                assert mode.name in {"READY", "HOLD", "TAKEOFF", "OFFBOARD", "LAND", "RETURN_TO_LAUNCH"}, mode
                battery = await until(tel.subscribe_battery(), lambda b: b.remaining_percent > 0, 10)
                assert battery.remaining_percent <= 100.0
            # The fleet itself is a system too (sysid 251), and the drones keep flying while we watch.
            assert 251 in {await s.get_system_id() for s in await m.get_systems()}
            await fleet.wait_for_event("takeoff_done", timeout_s=60)
        finally:
            m.destroy()


async def test_mavproxy_lists_the_vehicles(tmp_path: Path) -> None:
    async with launch_fleet("paper-multi", tmp_path, speed="1", extra_args=["--bridge"]) as fleet:
        port = await bridge_port(fleet)
        # MAVProxy without GUI or console, as a user runs it against one UDP port: it reports every system
        # whose autopilot it hears ("Detected vehicle N:1"), each drone and the fleet system.
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{port}", "--non-interactive",
            "--no-state", "--source-system=250", f"--state-basedir={tmp_path}",
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
            cwd=tmp_path)
        seen = ""
        try:
            async with asyncio.timeout(30):
                assert proc.stdout is not None
                while not all(f"Detected vehicle {k}:1" in seen for k in (1, 2, 251)):
                    line = await proc.stdout.readline()
                    assert line, f"mavproxy exited:\n{seen}"
                    seen += line.decode(errors="replace")
        finally:
            proc.kill()
            await proc.wait()
