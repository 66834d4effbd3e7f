"""An operator with MAVProxy through the ground bridge, as a new user works: MAVProxy talks to the fleet
system (251) without one FTP time-out and shows its mode by name; the drones that finished the scenario's
mission stay on their pads, and a mission uploaded afterwards (``wp load``, ``long MISSION_START``) is shared by
every drone; the operator's stop ends the run and keeps its result."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest

from bridge.resultcheck import inconsistencies
from skybid.scenario_files import load_scenario
from skybid.testing import launch_fleet
from tests.integration.mavclient import bridge_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

UNSIGNED_GCS = "--bridge-arg=--gcs-allow-unsigned=udpin://127.0.0.1:0"
SCENARIO = """
name = "operator-square"
description = "2 drones, 2 short legs; the operator adds 4 more through the bridge"

[[drones]]
id = 1
base = [0.0, -2.0, 0.0]

[[drones]]
id = 2
base = [0.0, 2.0, 0.0]

[mission]
kind = "waypoints"
cruise_speed_m_s = 4.0
takeoff_alt_m = 5.0
visit_radius_m = 0.5
separation_m = 1.0
return_to_base = true
waypoints = [{ id = 1, position = [6.0, -4.0, 5.0] }, { id = 2, position = [6.0, 4.0, 5.0] }]
"""
NEW_WAYPOINTS_ENU = [(6.0, -6.0, 5.0), (6.0, 6.0, 5.0), (-6.0, -6.0, 5.0), (-6.0, 6.0, 5.0)]


def waypoint_file(path: Path, scenario: Path) -> Path:
    """A QGC WPL 110 file as MAVProxy saves one: home at seq 0, then NAV_WAYPOINTs 5 m above home."""
    origin = load_scenario(str(scenario)).origin
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{origin.lat_deg:.7f}\t{origin.lon_deg:.7f}\t0\t1"]
    for seq, enu in enumerate(NEW_WAYPOINTS_ENU, start=1):
        lat, lon, _ = origin.to_geodetic(enu)
        lines.append(f"{seq}\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{enu[2]:g}\t1")
    path.write_text("\n".join(lines) + "\n")
    return path


async def mavproxy(port: int, cwd: Path, script: list[tuple[str, str]], until: str, timeout_s: float) -> str:
    """A scripted MAVProxy session on the fleet system, as an operator types: each command once MAVProxy has
    printed the text it waits for; the session ends once ``until`` is printed (then MAVProxy is stopped) or the
    time-out passes. Returns what MAVProxy printed."""
    proc = await asyncio.create_subprocess_exec(
        # Interactive (commands on stdin, as typed): --non-interactive would not read them.
        sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{port}", "--no-state",
        "--source-system=250", "--target-system=251", f"--state-basedir={cwd}",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=cwd)
    assert proc.stdin is not None and proc.stdout is not None
    seen = ""
    pending = list(script)
    try:
        async with asyncio.timeout(timeout_s):
            while until not in seen:
                while pending and pending[0][0] in seen:
                    proc.stdin.write(pending.pop(0)[1].encode() + b"\n")
                    await proc.stdin.drain()
                line = await proc.stdout.readline()
                if not line:
                    break
                seen += line.decode(errors="replace")
    except TimeoutError:
        pass
    finally:
        proc.kill()
        await proc.wait()
    return seen


async def test_mavproxy_session_shared_new_mission_and_the_operators_stop(tmp_path: Path) -> None:
    out = tmp_path / "run"
    scenario = tmp_path / "operator-square.toml"
    scenario.write_text(SCENARIO)
    async with launch_fleet(str(scenario), out, speed="max", extra_args=["--bridge", UNSIGNED_GCS]) as fleet:
        port = await bridge_port(fleet)
        # The scenario's mission first: every drone lands and stays (the run does not end with it).
        for drone in (1, 2):
            await fleet.wait_for_event("idle", drone=drone, timeout_s=120)
        assert fleet.process.returncode is None
        wp = waypoint_file(tmp_path / "square.txt", scenario)
        session = await mavproxy(port, tmp_path, [("Detected vehicle 251:1", f"wp load {wp}"),
                                                  ("MISSION_ACK", "long MISSION_START")],
                                 until="mission complete: 4 waypoints visited", timeout_s=120)
        for drone in (1, 2):
            await fleet.wait_for_event("new_tasks", drone=drone, timeout_s=30)
        new_ids = {e["waypoint"] for e in fleet.events() if e.get("event") == "visited" and e["waypoint"] > 1000}
        by_drone = {e["drone"] for e in fleet.events() if e.get("event") == "visited" and e["waypoint"] > 1000}
    # MAVProxy never waited for an FTP answer, and named the fleet's modes.
    assert "FTP: request timed out" not in session, session
    assert "Mode(" not in session, session
    assert "AUTO" in session or "LOITER" in session, session
    assert "mission start: 4 ground waypoints to bid" in session, session
    assert "mission complete: 4 waypoints visited" in session, session
    # The new mission was shared: both drones flew some of it, and every new waypoint was visited once.
    assert len(new_ids) == 4 and by_drone == {1, 2}, (new_ids, by_drone)
    # The operator's stop (SIGTERM to skybid run) kept the run's result.
    result = json.loads((out / "result.json").read_text())
    assert result["stopped_by_operator"] is True
    assert inconsistencies(result) == []
    flown = sorted(w for d in result["drones"] for w in d["visited"])
    assert flown == sorted([1, 2, *new_ids]), flown
