"""Whole `skybid run --autopilot` runs on real autopilots: frames aligned (a drone sent to a scenario point
arrives there, with its base off the origin), the paper's fleets complete, batteries run low and are swapped,
and every process of a run is gone after Ctrl-C."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any

import pytest

from bridge.autopilots.sitl import AutopilotKind
from bridge.launcher import RunRequest, run
from skybid.scenario_reader import scenario_from_dict

from .conftest import binary_or_skip

pytestmark = [pytest.mark.autopilot, pytest.mark.timeout(900)]

#: The speed-ups of these tests: what the launcher would choose for two drones on 2 cores (docs/autopilots.md).
SPEEDUP = {AutopilotKind.ARDUCOPTER: 3.0, AutopilotKind.PX4: 2.0}


def _trace(out: Path) -> list[dict[str, str]]:
    import csv

    with open(out / "trace.csv", newline="") as f:
        return list(csv.DictReader(f))


async def test_drone_sent_to_a_point_arrives_there(tmp_path: Path, autopilot: tuple[AutopilotKind, Path]) -> None:
    kind, _ = autopilot
    doc = {"name": "frame-check", "world": {"origin": {"lat_deg": 47.3977, "lon_deg": 8.5456, "alt_amsl_m": 488.0}},
           "drones": [{"id": 2, "base": [6.0, -4.0, 0.0]}],
           "mission": {"kind": "waypoints", "takeoff_alt_m": 5.0, "visit_radius_m": 0.5,
                       "waypoints": [{"id": 1, "position": [12.0, 4.0, 5.0]}]}}
    path = tmp_path / "frame-check.toml"
    path.write_text(_toml(doc))
    result = await run(RunRequest(str(path), out_dir=tmp_path / "out", quiet=True, autopilot=kind.value,
                                  speedup=SPEEDUP[kind]))
    assert result["mission_completed"], result
    # Ground truth of the frame: the autopilot's geodetic position mapped through the scenario's origin (not
    # the onboard module's own frame offset, which is what is checked).
    rows = _trace(tmp_path / "out")
    start = [float(rows[0][c]) for c in ("x_m", "y_m")]
    tolerance = 1.0 if kind is AutopilotKind.PX4 else 0.3
    assert math.dist(start, (6.0, -4.0)) < tolerance
    (visit,) = json.loads((tmp_path / "out" / "drone2" / "onboard.json").read_text())["visits"]
    at = min(rows, key=lambda r: abs(float(r["t_s"]) - visit["t_s"]))
    where = [float(at[c]) for c in ("x_m", "y_m", "z_m")]
    assert math.dist(where, (12.0, 4.0, 5.0)) < 0.5 + tolerance, where


def _toml(doc: dict[str, Any]) -> str:
    o = doc["world"]["origin"]
    d = doc["drones"][0]
    m = doc["mission"]
    w = m["waypoints"][0]
    return (f'name = "{doc["name"]}"\n\n[world]\norigin = {{ lat_deg = {o["lat_deg"]}, lon_deg = {o["lon_deg"]}, '
            f'alt_amsl_m = {o["alt_amsl_m"]} }}\n\n[[drones]]\nid = {d["id"]}\nbase = {d["base"]}\n\n[mission]\n'
            f'kind = "waypoints"\ntakeoff_alt_m = {m["takeoff_alt_m"]}\nvisit_radius_m = {m["visit_radius_m"]}\n'
            f'waypoints = [{{ id = {w["id"]}, position = {w["position"]} }}]\n')


def test_the_toml_helper_reads_back() -> None:
    doc = {"name": "x", "world": {"origin": {"lat_deg": 1.0, "lon_deg": 2.0, "alt_amsl_m": 3.0}},
           "drones": [{"id": 2, "base": [6.0, -4.0, 0.0]}],
           "mission": {"takeoff_alt_m": 5.0, "visit_radius_m": 0.5, "waypoints": [{"id": 1, "position": [1, 2, 3]}]}}
    import tomllib

    sc = scenario_from_dict(tomllib.loads(_toml(doc)))
    assert sc.drones[0].base_enu_m == (6.0, -4.0, 0.0) and sc.origin.alt_amsl_m == 3.0


def _assert_fleet_done(result: dict[str, Any], depletion_known: bool = False) -> None:
    """The issue's targets. ``depletion_known``: a drone running its battery empty is reported as the known
    defect it is (an expected failure, shown in the test summary) once every other target has held."""
    assert result["mission_completed"], result
    assert all(len(w["visitors"]) == 1 for w in result["waypoints"]), result["waypoints"]  # each visited once
    assert result["collisions"] == 0, result["collision_events"]
    assert result["min_separation_m"] is not None and result["min_separation_m"] >= 1.0
    assert all(code == 0 for code in result["exit_codes"].values()), result["exit_codes"]
    control = result["autopilot"]["control"]["total"]
    assert control["answers"] > 0 and control["missed_frac"] is not None
    if depletion_known and result["depleted"]:
        pytest.xfail("PX4 SIH drains its battery by time, and a return plus PX4's slow landing can outlast what "
                     "the onboard energy model sets aside (issue #17): " + str(
                         [(d["id"], d["min_soc"]) for d in result["drones"] if d["depleted"]]))
    assert result["completed"]
    assert control["answers"] > 0 and control["missed_frac"] is not None


async def test_paper_multi_completes(tmp_path: Path, autopilot: tuple[AutopilotKind, Path]) -> None:
    kind, _ = autopilot
    result = await run(RunRequest("paper-multi", out_dir=tmp_path, quiet=True, autopilot=kind.value,
                                  speedup=SPEEDUP[kind]))
    _assert_fleet_done(result)
    assert result["autopilot"]["speedup"] == SPEEDUP[kind]


async def test_paper_battery_returns_and_rebids(tmp_path: Path, autopilot: tuple[AutopilotKind, Path]) -> None:
    kind, _ = autopilot
    result = await run(RunRequest("paper-battery", out_dir=tmp_path, quiet=True, autopilot=kind.value,
                                  speedup=SPEEDUP[kind]))
    returns = {d["id"]: d["returns_to_base"] for d in result["drones"]}
    assert sum(returns.values()) >= 1, result["drones"]
    assert result["consensus"]["epochs"] >= 2  # the return re-bid the released waypoints
    swapped = {v["drone"]: v["battery_swaps"] for v in result["autopilot"]["vehicles"]}
    assert all(swapped[k] >= 1 for k, n in returns.items() if n)
    _assert_fleet_done(result, depletion_known=kind is AutopilotKind.PX4)


async def test_ctrl_c_stops_every_process(tmp_path: Path) -> None:
    binary_or_skip(AutopilotKind.ARDUCOPTER)
    out = tmp_path / "run"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "bridge.cli", "run", "paper-multi", "--autopilot", "arducopter", "--speedup", "3",
        "--out", str(out), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stdout is not None
    async with asyncio.timeout(300):
        while b"takeoff_done" not in await proc.stdout.readline():
            assert proc.returncode is None
    ours = _processes_mentioning(str(out))
    assert len(ours) >= 4  # two onboard processes, two autopilots (and their unshare)
    proc.send_signal(signal.SIGINT)
    async with asyncio.timeout(60):
        await proc.communicate()
    assert _processes_mentioning(str(out)) == []
    started = json.loads((out / "autopilots.json").read_text())
    assert all(v["exit_code"] is not None for v in started["vehicles"])


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            zombie = "State:\tZ" in (entry / "status").read_text()
        except OSError:
            continue
        if text in cmdline and not zombie:
            pids.append(int(entry.name))
    return pids
