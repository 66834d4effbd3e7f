"""The ground bridge with real ground-station software, at once on one fleet: MAVSDK (the C++ library) sees
every drone of a ``skybid run`` through ``skybid bridge`` as its own system with live telemetry, MAVProxy
detects every vehicle and the fleet system, and ``--port-per-drone`` serves one system per port."""

from __future__ import annotations

import asyncio
import math
import socket
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from pymavlink import mavutil

from skybid.scenario_files import load_scenario
from skybid.testing import launch_fleet
from tests.integration.mavclient import bridge_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


async def until(agen: AsyncIterator[Any], pred: Any, timeout_s: float) -> Any:
    async with asyncio.timeout(timeout_s):
        async for value in agen:
            if pred(value):
                return value
    raise AssertionError("stream ended")


def free_udp_pair() -> int:
    """A port P with P and P+1 free on loopback (for --port-per-drone with drones 1 and 2)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a:
            a.bind(("127.0.0.1", 0))
            base = int(a.getsockname()[1])
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b:
                try:
                    b.bind(("127.0.0.1", base + 1))
                except OSError:
                    continue
        return base
    raise RuntimeError("no free pair of UDP ports")


async def mavproxy_detects(port: int, sysids: set[int], cwd: Path) -> str:
    """MAVProxy without GUI or console, as a user runs it against one UDP port: it reports every system whose
    autopilot it hears ("Detected vehicle N:1")."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{port}", "--non-interactive",
        "--no-state", "--source-system=250", f"--state-basedir={cwd}",
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=cwd)
    seen = ""
    try:
        async with asyncio.timeout(60):
            assert proc.stdout is not None
            while not all(f"Detected vehicle {k}:1" in seen for k in sysids):
                line = await proc.stdout.readline()
                assert line, f"mavproxy exited:\n{seen}"
                seen += line.decode(errors="replace")
    finally:
        proc.kill()
        await proc.wait()
    return seen


def heard_on(port: int, seconds: float) -> set[int]:
    """The systems whose HEARTBEAT a pymavlink client hears on a bridge port."""
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254, source_component=190)
    try:
        deadline, seen = time.monotonic() + seconds, set()
        c.mav.heartbeat_send(6, 8, 0, 0, 0)
        while time.monotonic() < deadline:
            m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None:
                seen.add(m.get_srcSystem())
        return seen
    finally:
        c.close()


async def test_mavsdk_and_mavproxy_see_every_drone_with_live_telemetry(tmp_path: Path) -> None:
    scenario = load_scenario("paper-multi")
    base = free_udp_pair()
    async with launch_fleet("paper-multi", tmp_path / "run", speed="1",
                            extra_args=["--bridge", f"--bridge-arg=--port-per-drone={base}"]) as fleet:
        port = await bridge_port(fleet)
        mavproxy = asyncio.create_task(mavproxy_detects(port, {1, 2, 251}, tmp_path))
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await m.add_any_connection(f"udpout://127.0.0.1:{port}")
            systems: dict[int, Any] = {}
            async with asyncio.timeout(60):
                while not {1, 2} <= set(systems):
                    for s in await m.get_systems():
                        sysid = await s.get_system_id()
                        if await s.is_connected() and await s.has_autopilot():
                            systems[sysid] = s
                    await asyncio.sleep(0.1)  # polling MAVSDK's discovery, bounded above
            origin = scenario.origin
            for sysid in (1, 2):
                tel = TelemetryAsync(systems[sysid])
                lat, lon, _ = origin.to_geodetic(scenario.drone(sysid).base_enu_m)
                # Live telemetry of that very drone: its position is its own base (or where it flew from there).
                pos = await until(tel.subscribe_position(), lambda p: math.isfinite(p.latitude_deg), 15)
                north_m = (pos.latitude_deg - lat) * 111_320
                east_m = (pos.longitude_deg - lon) * 111_320 * math.cos(math.radians(lat))
                assert math.hypot(north_m, east_m) < 60, (sysid, north_m, east_m)
                mode = await until(tel.subscribe_flight_mode(), lambda f: f.name != "UNKNOWN", 10)
                assert mode.name in {"READY", "HOLD", "TAKEOFF", "OFFBOARD", "LAND", "RETURN_TO_LAUNCH"}, mode
                battery = await until(tel.subscribe_battery(), lambda b: b.remaining_percent > 0, 10)
                assert battery.remaining_percent <= 100.0
            # The fleet itself is a system too (sysid 251).
            assert 251 in {await s.get_system_id() for s in await m.get_systems()}
        finally:
            m.destroy()
        assert "Detected vehicle 1:1" in await mavproxy
        # --port-per-drone: drone N alone on BASE + N - 1 (one system per connection).
        assert await asyncio.to_thread(heard_on, base + 1, 3.0) == {2}
