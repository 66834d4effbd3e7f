"""`skybid onboard` as a field daemon, with real processes: a lockstep `skybid sim` world, onboard processes
with zenoh peers on loopback, and a GCS-like MAVLink client.

A stopped onboard process (SIGTERM) leaves its vehicle holding and the fleet re-bidding its tasks; a killed one
(SIGKILL) is held by the autopilot's own offboard-loss failsafe; a GCS taking a vehicle makes its drone yield
and the others take its tasks; the geofence holds a drone inside; nobody arms without the fleet.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

import pytest
import zenoh

from onboard.allocation.instance import Waypoint
from onboard.gossip import bus
from onboard.gossip.zenoh_config import loopback_config, to_zenoh
from skybid.flavors import Flavor, FlightMode, decode_mode
from skybid.frames import GeoOrigin
from skybid.testing import WorldHandle, launch_world, stop_process
from tests.integration.mavclient import UdpClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

CMD_DO_SET_MODE = 176
PX4_RTL = (4.0, 5.0)  # main, sub mode
EVENT_TIMEOUT_S = 120.0


def parse_event(line: str) -> dict[str, str] | None:
    """``t=1.0 drone=1 event=visited waypoint=3`` -> {"t": "1.0", "drone": "1", ...}; None if not an event."""
    try:
        words = shlex.split(line)
    except ValueError:
        return None
    out = dict(w.split("=", 1) for w in words if "=" in w)
    return out if "event" in out else None


@dataclass
class Onboard:
    """One onboard process and the event lines it printed."""

    drone_id: int
    proc: asyncio.subprocess.Process
    events: list[dict[str, str]] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    async def pump(self) -> None:
        assert self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            text = line.decode(errors="replace").rstrip()
            self.lines.append(text)
            ev = parse_event(text)
            if ev is not None:
                self.events.append(ev)
            self.changed.set()
        await self.proc.wait()
        self.changed.set()

    def find(self, event: str, pred: Callable[[dict[str, str]], bool] = lambda e: True) -> dict[str, str] | None:
        return next((e for e in self.events if e["event"] == event and pred(e)), None)

    async def wait(self, event: str, pred: Callable[[dict[str, str]], bool] = lambda e: True,
                   timeout_s: float = EVENT_TIMEOUT_S) -> dict[str, str]:
        try:
            async with asyncio.timeout(timeout_s):
                while (found := self.find(event, pred)) is None:
                    if self.proc.stdout is not None and self.proc.stdout.at_eof() and self.proc.returncode is not None:
                        raise AssertionError(f"drone {self.drone_id} exited without {event!r}:\n" + self.log())
                    self.changed.clear()
                    await self.changed.wait()
        except TimeoutError:
            raise AssertionError(f"drone {self.drone_id}: no {event!r} in {timeout_s:g} s:\n" + self.log()) from None
        return found

    async def exit_code(self, timeout_s: float = 60.0) -> int:
        async with asyncio.timeout(timeout_s):
            return await self.proc.wait()

    def log(self) -> str:
        return "\n".join(self.lines[-60:])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ids(text: str) -> list[int]:
    return [int(x) for x in text.strip("[]").replace(",", " ").split()]


@contextlib.asynccontextmanager
async def onboards(world: WorldHandle, scenario: str | None, drone_ids: list[int], *extra: str,
                   port: int | None = None, mission: str | None = None) -> AsyncIterator[dict[int, Onboard]]:
    """Start ``skybid onboard`` for each drone (zenoh: the first listens, the others dial it); stop them all."""
    port = port or free_port()
    mission = mission or f"daemon-{os.getpid()}-{port}"
    urls = {v.sysid: v.mavsdk_url for v in world.vehicles}
    out: dict[int, Onboard] = {}
    pumps = []
    try:
        for k, d in enumerate(drone_ids):
            zenoh = ["--zenoh-listen", str(port)] if k == 0 else ["--zenoh-connect", str(port)]
            args = [sys.executable, "-m", "bridge.cli", "onboard", *(["--scenario", scenario] if scenario else []),
                    "--id", str(d), "--vehicle", urls[d], "--mission", mission, *zenoh, *extra]
            proc = await asyncio.create_subprocess_exec(*args, stdin=asyncio.subprocess.DEVNULL,
                                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
            out[d] = Onboard(d, proc)
            pumps.append(asyncio.create_task(out[d].pump()))
        yield out
    finally:
        for ob in out.values():
            await stop_process(ob.proc, timeout_s=20.0)
        for p in pumps:
            with contextlib.suppress(Exception):
                await p


async def vehicle_heartbeat(client: UdpClient, pred: Callable[[Any], bool], timeout_s: float = 30.0) -> Any:
    """The first HEARTBEAT of the autopilot (component 1) matching ``pred``."""
    return await client.recv(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                             and m.autopilot != 8 and pred(m), timeout_s)


def mode_of(hb: Any, flavor: Flavor = Flavor.PX4) -> FlightMode | None:
    return decode_mode(flavor, int(hb.custom_mode))


def armed(hb: Any) -> bool:
    return bool(int(hb.base_mode) & 128)


def world(scenario: str = "paper-multi", *, every_vehicle_flown: bool = True, flavor: str = "px4"
          ) -> contextlib.AbstractAsyncContextManager[WorldHandle]:
    """A lockstep world of ``scenario``; its clock waits for a client on every vehicle when all are flown."""
    return launch_world(flavor=flavor, extra_args=["--scenario", scenario, "--prearm-delay", "2",
                                                   *(["--wait-for-clients"] if every_vehicle_flown else [])],
                        speed="max")


def released(ev: dict[str, str]) -> list[int]:
    return ids(ev.get("released", "[]"))


@pytest.mark.parametrize(("flavor", "hold_name"), [
    ("px4", "AUTO.LOITER"), pytest.param("ardupilot", "LOITER", marks=pytest.mark.slow)])
async def test_sigterm_hands_back_to_hold_and_the_fleet_rebids(flavor: str, hold_name: str) -> None:
    async with world(flavor=flavor) as w, onboards(w, "paper-multi", [1, 2]) as drones, \
            UdpClient(w.vehicles[0].host_port) as gcs:
        d1, d2 = drones[1], drones[2]
        await d1.wait("visited")
        d1.proc.send_signal(signal.SIGTERM)
        assert await d1.exit_code() == 0, d1.log()
        back = d1.find("hand_back")
        assert back is not None and back["action"] == "hold" and back["mode"] == hold_name, d1.log()
        left = d1.find("left_fleet")
        assert left is not None and left["reason"] == "stop" and released(left), d1.log()
        assert d1.find("stopped", lambda e: e.get("reason") == "stopped") is not None
        # The vehicle holds in the air (PX4 Hold), nobody flying it.
        gcs.drain()
        hb = await vehicle_heartbeat(gcs, lambda m: True)
        assert mode_of(hb, Flavor(flavor)) is FlightMode.HOLD and armed(hb)
        # The other drone re-bids the released waypoints and visits them.
        for wp in released(left):
            await d2.wait("visited", lambda e, wp=wp: e.get("waypoint") == str(wp))
        assert await d2.exit_code(120.0) == 0, d2.log()


async def test_gcs_mode_change_makes_the_drone_yield_and_the_others_take_its_tasks() -> None:
    async with world() as w, onboards(w, "paper-multi", [1, 2]) as drones, UdpClient(w.vehicles[0].host_port) as gcs:
        d1, d2 = drones[1], drones[2]
        await d1.wait("visited")
        # A GCS switches vehicle 1 to RTL (PX4 AUTO.RTL) mid-mission.
        result = await gcs.command(1, CMD_DO_SET_MODE, float(1 | 128), *PX4_RTL)
        assert result == 0
        took = await d1.wait("takeover")
        assert "rtl" in took["reason"], d1.log()
        left = await d1.wait("left_fleet")
        assert left["reason"] == "takeover"
        # It commands nothing: the vehicle stays in RTL (no OFFBOARD, no hold of our own) and lands.
        gcs.drain()
        hb = await vehicle_heartbeat(gcs, lambda m: True)
        assert mode_of(hb) in (FlightMode.RTL, FlightMode.LAND)
        for wp in released(left):
            await d2.wait("visited", lambda e, wp=wp: e.get("waypoint") == str(wp))
        await d1.wait("yielded", lambda e: e.get("until") == "disarmed", timeout_s=180.0)
        assert await d1.exit_code() == 0, d1.log()
        assert await d2.exit_code(120.0) == 0, d2.log()


@pytest.mark.slow  # ~60-90 s: the fleet waits for the killed drone's zenoh lease and re-bids
async def test_sigkill_leaves_the_vehicle_to_its_offboard_loss_failsafe() -> None:
    async with world() as w, onboards(w, "paper-multi", [1, 2]) as drones, UdpClient(w.vehicles[0].host_port) as gcs:
        d1, d2 = drones[1], drones[2]
        await d1.wait("visited")
        d1.proc.kill()
        await d1.exit_code()
        gcs.drain()
        # PX4: setpoints stop -> after COM_OF_LOSS_T the vehicle leaves OFFBOARD for Hold (COM_OBL_RC_ACT 0).
        hb = await vehicle_heartbeat(gcs, lambda m: mode_of(m) is not FlightMode.OFFBOARD, timeout_s=60.0)
        assert mode_of(hb) is FlightMode.HOLD and armed(hb)
        # The fleet sees drone 1 gone (liveliness) and finishes the mission without it.
        assert await d2.exit_code(180.0) == 0, d2.log()
        visited_by_2 = {int(e["waypoint"]) for e in d2.events if e["event"] == "visited"}
        visited_by_1 = {int(e["waypoint"]) for e in d1.events if e["event"] == "visited"}
        assert visited_by_1 | visited_by_2 == set(range(1, 9))


async def test_never_arms_without_the_fleet() -> None:
    async with world(every_vehicle_flown=False) as w, UdpClient(w.vehicles[0].host_port) as gcs, \
            onboards(w, "paper-multi", [1], "--fleet-timeout-s", "3") as drones:
        d1 = drones[1]
        assert await d1.exit_code() == 1, d1.log()
        ev = d1.find("not_armed")
        assert ev is not None and ev["reason"] == "fleet unreachable" and ev["needed"] == "1", d1.log()
        assert d1.find("takeoff_done") is None
        gcs.drain()
        hb = await vehicle_heartbeat(gcs, lambda m: True)
        assert not armed(hb)


async def test_geofence_holds_the_route_inside_and_sigterm_lands_on_request() -> None:
    radius_m = 12.0
    base_ne = (-2.0, 0.0)  # drone 1's base (0, -2, 0) ENU as north, east
    async with world(every_vehicle_flown=False) as w, UdpClient(w.vehicles[0].host_port) as gcs, \
            onboards(w, "paper-multi", [1], "--no-fleet", "--fence-radius-m", str(radius_m), "--max-alt-m", "12",
                     "--on-exit", "land") as drones:
        d1 = drones[1]
        outside = await d1.wait("outside_fence")
        assert ids(outside["waypoints"])
        await d1.wait("takeoff_done")
        gcs.drain()
        # Watch vehicle 1's own position for 25 s of vehicle time of route flying.
        far_m, top_m, t0 = 0.0, 0.0, None
        async with asyncio.timeout(120.0):
            while True:
                m = await gcs.recv_type("LOCAL_POSITION_NED", timeout_s=30.0)
                t0 = m.time_boot_ms if t0 is None else t0
                far_m = max(far_m, math.hypot(m.x - base_ne[0], m.y - base_ne[1]))
                top_m = max(top_m, -m.z)
                if m.time_boot_ms - t0 > 25_000:
                    break
        assert far_m <= radius_m + 0.3, far_m
        assert top_m <= 12.0 + 0.3, top_m
        assert far_m > radius_m - 2.0, far_m  # it did fly out towards the waypoints beyond the fence
        d1.proc.send_signal(signal.SIGTERM)
        assert await d1.exit_code() == 0, d1.log()
        back = d1.find("hand_back")
        assert back is not None and back["action"] == "land", d1.log()
        # (Never in LAND before: it took off and flew the route; the world may have landed it since.)
        await vehicle_heartbeat(gcs, lambda m: mode_of(m) is FlightMode.LAND)


@pytest.mark.parametrize("shift_north_m", [0.0, pytest.param(100.0, marks=pytest.mark.slow)])
async def test_without_a_scenario_bases_from_home_and_tasks_from_the_fleet(shift_north_m: float) -> None:
    """No scenario file: each drone's base is its vehicle's HOME_POSITION, the fleet is the roster exchanged over
    zenoh, and the waypoints arrive as a TaskAnnounce on the bus (here published the way the ground bridge does).
    With ``--origin`` 100 m north of the vehicles' EKF origin the fleet frame is shifted: bases and waypoints are
    given in it, and the vehicle itself must still fly to the right places (checked on its own telemetry)."""
    port = free_port()
    mission = f"roster-{os.getpid()}-{port}"
    shift = (0.0, shift_north_m, 0.0)
    sim_points = {11: (8.0, -6.0, 10.0), 12: (8.0, 6.0, 10.0), 13: (-6.0, 0.0, 10.0)}  # the vehicles' frame
    tasks = bus.TaskAnnounce(1, tuple(Waypoint(w, (p[0] - shift[0], p[1] - shift[1], p[2])) for w, p in
                                      sim_points.items()))
    extra = []
    if shift_north_m:
        lat, lon, alt = GeoOrigin().to_geodetic(shift)  # the simulator's world origin, shifted north
        extra = ["--origin", f"{lat:.9f},{lon:.9f},{alt}"]
    closest = dict.fromkeys(sim_points, math.inf)

    async def watch(gcs: UdpClient) -> None:
        async for m in gcs.messages():
            if m.get_type() == "LOCAL_POSITION_NED":
                for w, p in sim_points.items():
                    closest[w] = min(closest[w], math.dist((m.y, m.x, -m.z), p))

    async with world() as w, onboards(w, None, [1, 2], *extra, port=port, mission=mission) as drones, \
            UdpClient(w.vehicles[0].host_port) as gcs1:
        watcher = asyncio.create_task(watch(gcs1))
        for d, base in ((1, (0.0, -2.0, 0.0)), (2, (0.0, 2.0, 0.0))):
            ev = await drones[d].wait("base")
            assert ev["source"] == "home"
            fleet_base = [b - s for b, s in zip(base, shift, strict=True)]
            assert all(abs(a - b) < 0.05 for a, b in zip(json.loads(ev["base_enu_m"]), fleet_base, strict=True)), ev
            roster = await drones[d].wait("roster")
            assert json.loads(roster["drones"]) == [1, 2]
        session = zenoh.open(to_zenoh(loopback_config(connect=[port])))
        try:
            key = bus.key(mission, bus.GROUND, bus.Topic.TASKS)
            async with asyncio.timeout(30.0):
                # Re-published until taken, as the ground bridge does (a put before a subscriber exists is lost).
                while not all(d.find("assignment", lambda e: e["route"] != "[]") for d in drones.values()):
                    session.put(key, bus.encode(tasks))
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.5):
                            await drones[1].changed.wait()
                    drones[1].changed.clear()
        except TimeoutError:
            raise AssertionError("no route from the announced tasks:\n" + drones[1].log() + "\n" + drones[2].log()
                                 ) from None
        finally:
            session.close()  # type: ignore[no-untyped-call]
        for d in drones.values():
            assert await d.exit_code(120.0) == 0, d.log()
        watcher.cancel()
        visited = {int(e["waypoint"]): d.drone_id for d in drones.values() for e in d.events if e["event"] == "visited"}
        assert sorted(visited) == [11, 12, 13]
        for wp, by in visited.items():
            if by == 1:  # vehicle 1 really was there, in its own frame
                assert closest[wp] <= 0.5 + 0.3, (wp, closest)


@pytest.mark.slow  # ~40 s; the PX4 takeover test covers the same path in the default suite
async def test_ardupilot_gcs_loiter_makes_the_drone_yield_until_stopped() -> None:
    """ArduPilot: a GCS switches vehicle 1 to LOITER mid-mission. Drone 1 yields, its tasks go to drone 2, and it
    stays yielded while the vehicle loiters; a SIGTERM then ends it without touching the vehicle."""
    async with world(flavor="ardupilot") as w, onboards(w, "paper-multi", [1, 2]) as drones, \
            UdpClient(w.vehicles[0].host_port) as gcs:
        d1, d2 = drones[1], drones[2]
        await d1.wait("visited")
        assert await gcs.command(1, CMD_DO_SET_MODE, 1.0, 5.0) == 0  # custom mode 5: LOITER
        took = await d1.wait("takeover")
        assert took["mode"] == "LOITER", took
        left = await d1.wait("left_fleet")
        for wp in released(left):
            await d2.wait("visited", lambda e, wp=wp: e.get("waypoint") == str(wp))
        assert await d2.exit_code(120.0) == 0, d2.log()
        gcs.drain()
        hb = await vehicle_heartbeat(gcs, lambda m: True)
        assert mode_of(hb, Flavor.ARDUPILOT) is FlightMode.HOLD and armed(hb)  # still loitering, as the GCS asked
        d1.proc.send_signal(signal.SIGTERM)
        assert await d1.exit_code() == 0, d1.log()
        assert d1.find("yielded", lambda e: e.get("until") == "stop requested") is not None, d1.log()
        assert d1.find("hand_back") is None  # the operator has it: nothing is commanded on the way out


@pytest.mark.slow  # (default suite time; `-m slow` runs it)
async def test_a_second_signal_during_shutdown_exits_at_once() -> None:
    """The world is paused (SIGSTOP) so that the hand-back hangs waiting for the vehicle; a second SIGTERM then
    ends the process at once (128 + SIGTERM) instead of waiting for the hand-back's timeouts."""
    async with world(every_vehicle_flown=False) as w, onboards(w, "paper-multi", [1], "--no-fleet") as drones:
        d1 = drones[1]
        await d1.wait("visited")  # flying its route in OFFBOARD: the hand-back has a mode to set
        w.process.send_signal(signal.SIGSTOP)
        try:
            d1.proc.send_signal(signal.SIGTERM)
            await d1.wait("stopping", timeout_s=20.0)
            d1.proc.send_signal(signal.SIGTERM)
            assert await d1.exit_code(timeout_s=5.0) == 128 + signal.SIGTERM, d1.log()
            assert d1.find("stopped", lambda e: e.get("reason") == "second_signal") is not None, d1.log()
            assert d1.find("hand_back") is None  # it did not wait for it
        finally:
            w.process.send_signal(signal.SIGCONT)
