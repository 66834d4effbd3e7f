"""Real autopilot processes (`bridge.autopilots.fleet`): started in run directories of their own, isolated,
ready with their home at the drone's base in the scenario's frame, reachable through the onboard URL, and
stopped on every exit path."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from bridge.autopilots.fleet import AutopilotFleet, autopilot_fleet
from bridge.autopilots.sitl import AutopilotKind
from skybid.scenario import Scenario
from skybid.scenario_reader import scenario_from_dict

pytestmark = [pytest.mark.autopilot, pytest.mark.timeout(240)]

SPEEDUP = 3.0


def off_origin(drone_id: int = 3, base: tuple[float, float, float] = (6.0, -4.0, 0.0)) -> Scenario:
    return scenario_from_dict({
        "name": "off-origin", "drones": [{"id": drone_id, "base": list(base)}],
        "mission": {"kind": "waypoints", "waypoints": [{"id": 1, "position": [10.0, 5.0, 5.0]}]}})


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError):  # a zombie is gone for our purpose
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    return False


def _autopilot_pids(fleet: AutopilotFleet) -> list[int]:
    """The launcher's child (unshare or the autopilot) and everything below it."""
    pids = []
    for v in fleet.vehicles.values():
        todo = [v.process.proc.pid]
        while todo:
            pid = todo.pop()
            pids.append(pid)
            with contextlib.suppress(OSError):
                children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
                todo += [int(c) for c in children]
    return pids


def _heartbeat_via(url: str, sysid: int) -> Any:
    conn = mavutil.mavlink_connection(url.replace("://", ":"), source_system=sysid, source_component=191)
    try:
        conn.mav.heartbeat_send(18, 8, 0, 0, 0)
        return conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10, condition="HEARTBEAT.autopilot != 8")
    finally:
        conn.close()


async def test_ready_at_its_base_reachable_and_stopped(tmp_path: Path, autopilot: tuple[AutopilotKind, Path]) -> None:
    kind, binary = autopilot
    binary_dir = sorted(p.name for p in binary.parent.iterdir())
    async with autopilot_fleet(kind, off_origin(), tmp_path, binary, SPEEDUP) as fleet:
        (v,) = fleet.vehicles.values()
        pids = _autopilot_pids(fleet)
        assert len(pids) >= 2 and all(_alive(p) for p in pids)
        assert v.process.netns_pid is not None  # isolated (CI runs as root)
        s = v.ground.state
        assert s.ready and s.home is not None and s.pos_enu_m is not None
        # Home (and the vehicle) at the drone's base, in the scenario's frame; PX4's EKF2 fuses a noisy GPS.
        tolerance = 1.0 if kind is AutopilotKind.PX4 else 0.3
        assert math.dist(s.pos_enu_m[:2], (6.0, -4.0)) < tolerance, s.pos_enu_m
        assert abs(s.pos_enu_m[2]) < (1.5 if kind is AutopilotKind.PX4 else 0.5)
        hb = await asyncio.to_thread(_heartbeat_via, v.url, 3)
        assert hb is not None and hb.get_srcSystem() == 3  # system id = drone id, through the onboard URL
    assert not any(_alive(p) for p in pids)
    assert v.process.proc.returncode is not None
    # Everything the autopilot wrote is in the run directory, nothing beside the (read-only) binary.
    assert sorted(p.name for p in binary.parent.iterdir()) == binary_dir
    assert (tmp_path / "drone3" / "autopilot" / "autopilot.log").stat().st_size > 0
    assert (tmp_path / "trace.csv").read_text().count("\n") > 2
    assert (tmp_path / "autopilots.json").exists()


async def test_two_runs_at_once_do_not_collide(tmp_path: Path, autopilot: tuple[AutopilotKind, Path]) -> None:
    """Both run drone 1 as instance 0 with the same fixed ports and (PX4) /tmp lock files: each in its own
    namespaces."""
    kind, binary = autopilot
    async with contextlib.AsyncExitStack() as stack:
        fleets = await asyncio.gather(*(stack.enter_async_context(
            autopilot_fleet(kind, off_origin(1), tmp_path / f"run{k}", binary, SPEEDUP)) for k in (1, 2)))
        urls = [f.vehicles[1].url for f in fleets]
        assert urls[0] != urls[1]
        for url in urls:
            hb = await asyncio.to_thread(_heartbeat_via, url, 1)
            assert hb is not None and hb.get_srcSystem() == 1


async def test_stopped_when_the_run_fails_or_is_cancelled(tmp_path: Path,
                                                         autopilot: tuple[AutopilotKind, Path]) -> None:
    kind, binary = autopilot
    pids: list[int] = []
    with pytest.raises(RuntimeError, match="boom"):
        async with autopilot_fleet(kind, off_origin(), tmp_path / "error", binary, SPEEDUP) as fleet:
            pids = _autopilot_pids(fleet)
            raise RuntimeError("boom")
    assert pids and not any(_alive(p) for p in pids)

    started = asyncio.Event()
    box: list[int] = []

    async def run() -> None:
        async with autopilot_fleet(kind, off_origin(), tmp_path / "cancel", binary, SPEEDUP) as fleet:
            box.extend(_autopilot_pids(fleet))
            started.set()
            await asyncio.Event().wait()

    task = asyncio.create_task(run())
    await asyncio.wait_for(started.wait(), 120)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert box and not any(_alive(p) for p in box)
