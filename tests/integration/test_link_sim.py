"""The onboard vehicle link flies a real `skybid sim` process (both flavours) over UDP and TCP, in real time
and in lockstep; it also runs over a serial line (a pty bridged to an in-process vehicle) and rejects bad URLs.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import re
import time
import tty
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from onboard.vehicle.link import VehicleLink, open_link, signing_from_key_file
from onboard.vehicle.link_config import LinkConfig
from onboard.vehicle.link_errors import ActionError, ConnectError
from onboard.vehicle.link_events import ActionKind, OperatorTakeover
from onboard.vehicle.telemetry import LandedState, Sample, Vec3
from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import VehicleSpec, World, WorldConfig
from skybid.endpoints import EndpointError
from skybid.flavors import Flavor, FlightMode
from skybid.frames import GeoOrigin
from skybid.mavcodec import Drop, SigningConfig
from skybid.signing import write_key
from skybid.testing import launch_world

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

GRACE_LOG = "no setpoint answer"


def pd_acc(goal: Vec3, s: Sample) -> Vec3:
    acc = [max(-3.0, min(3.0, 1.0 * (g - p) - 1.8 * v)) for g, p, v in zip(goal, s.pos_enu_m, s.vel_enu_m_s,
                                                                           strict=True)]
    return (acc[0], acc[1], acc[2])


async def fly_to(link: VehicleLink, goal: Vec3, timeout_s: float = 60.0) -> list[Sample]:
    """Acceleration setpoints (PD) until the vehicle rests at ``goal``; returns every sample answered."""
    seen: list[Sample] = []
    async with asyncio.timeout(timeout_s), contextlib.aclosing(link.samples()) as samples:
        async for s in samples:
            seen.append(s)
            link.send_acceleration(s, pd_acc(goal, s), yaw_rad=0.0)
            if math.dist(s.pos_enu_m, goal) < 0.3 and math.hypot(*s.vel_enu_m_s) < 0.2:
                break
    return seen


async def take_off(link: VehicleLink, alt_m: float) -> Vec3:
    await link.wait_ready()
    await link.arm()
    await link.takeoff(alt_m)
    await link.start_offboard()
    sample = link.state.sample
    assert sample is not None and link.state.mode is FlightMode.OFFBOARD
    return sample.pos_enu_m


async def collect_takeovers(link: VehicleLink, into: list[OperatorTakeover]) -> None:
    async for ev in link.events():
        if isinstance(ev, OperatorTakeover):
            into.append(ev)


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
async def test_udpout_takeoff_fly_to_a_point_10_m_away_and_land(flavor: str) -> None:
    async with launch_world(1, flavor, "5") as world, open_link(f"udpout://{world.vehicles[0].udp}") as link:
        assert link.flavor is Flavor(flavor) and link.sysid == 1
        takeovers: list[OperatorTakeover] = []
        async with asyncio.TaskGroup() as tg:
            watcher = tg.create_task(collect_takeovers(link, takeovers))
            start = await take_off(link, 8.0)
            assert start[2] == pytest.approx(8.0, abs=0.6)
            goal = (start[0] + 6.0, start[1] + 8.0, 8.0)  # 10 m away
            samples = await fly_to(link, goal)
            assert len(samples) > 200
            await link.land(wait_disarmed=True)
            watcher.cancel()
        state = link.state
        assert state.sample is not None and not state.armed
        assert state.landed_state is LandedState.ON_GROUND
        assert math.dist(state.sample.pos_enu_m[:2], goal[:2]) < 0.5 and state.sample.pos_enu_m[2] < 0.1
        assert takeovers == []
        assert link.stats.bad_values == 0


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
async def test_lockstep_world_is_paced_by_our_setpoints(flavor: str) -> None:
    config = LinkConfig()
    async with launch_world(1, flavor, "max") as world, open_link(f"udpout://{world.vehicles[0].udp}",
                                                                  config) as link:
        start = await take_off(link, 5.0)

        # A slow controller (20 ms per answer): the world waits for every answer, one tick per sample.
        slow: list[Sample] = []
        wall0 = time.monotonic()
        async with contextlib.aclosing(link.samples()) as samples:
            async for s in samples:
                await asyncio.sleep(0.02)
                link.send_acceleration(s, (0.0, 0.0, 0.0), yaw_rad=0.0)
                slow.append(s)
                if len(slow) == 30:
                    break
        slow_wall = time.monotonic() - wall0
        # The world paces itself by us again from our first answer on (ArduPilot's takeoff is flown quietly,
        # so until then it did not wait for us): skip the first samples.
        slow = slow[5:]
        steps = {b.time_boot_ms - a.time_boot_ms for a, b in itertools.pairwise(slow)}
        assert steps == {10}, steps  # exactly one 10 ms world tick per answered sample
        assert slow_wall >= 24 * 0.02  # ... so vehicle time ran at half real time, paced by us

        # A fast controller: vehicle time runs far ahead of wall time, and no sample is ever skipped.
        goal = (start[0] + 10.0, start[1], 5.0)
        wall0 = time.monotonic()
        fast = await fly_to(link, goal)
        fast_wall = time.monotonic() - wall0
        vehicle_s = (fast[-1].time_boot_ms - fast[0].time_boot_ms) / 1000.0
        assert {b.time_boot_ms - a.time_boot_ms for a, b in itertools.pairwise(fast)} == {10}
        assert vehicle_s > 4.0 and vehicle_s / fast_wall > 3.0, (vehicle_s, fast_wall)

        await link.land()
        if flavor == "px4":  # ArduPilot's GUIDED takeoff is flown without setpoints: one grace wait there
            assert GRACE_LOG not in world.log(), "the world had to wait for a setpoint"


async def test_tcp_like_ardupilot_sitl_boot_text_skipped() -> None:
    async with launch_world(1, "ardupilot", "5", tcp=True) as world:
        tcp = world.vehicles[0].tcp
        assert tcp is not None
        async with open_link(f"tcp://{tcp}") as link:
            start = await take_off(link, 5.0)
            await fly_to(link, (start[0] + 10.0, start[1], 5.0))
            await link.land()
            # ArduPilot prints boot text on a new connection before its EKF is ready; it is skipped.
            assert link.stats.codec.dropped[Drop.GARBAGE] >= len(b"Init Gyro***\n")
            assert link.stats.codec.frames_dropped == 0


async def test_signed_link_to_a_vehicle_that_requires_signing(tmp_path: Path) -> None:
    key_file = tmp_path / "key"
    write_key(key_file)
    args = ["--signing-key", str(key_file), "--require-signing", "--prearm-delay", "1"]
    async with launch_world(1, "px4", "5", extra_args=args) as world:
        url = f"udpout://{world.vehicles[0].udp}"
        async with open_link(url, LinkConfig(signing=signing_from_key_file(key_file))) as link:
            await link.wait_ready()
            await link.arm()
            assert link.state.armed
        # With another key, each side drops the other's frames: no autopilot is ever heard.
        with pytest.raises(ConnectError):
            async with open_link(url, LinkConfig(signing=SigningConfig(os.urandom(32))), connect_timeout_s=1.0):
                pass


async def test_action_errors_reach_the_caller_unwrapped() -> None:
    async with launch_world(1, "px4", "5") as world:
        with pytest.raises(ActionError, match="takeoff: not armed") as info:
            async with open_link(f"udpout://{world.vehicles[0].udp}") as link:
                await link.takeoff(5.0)
        assert info.value.result.kind is ActionKind.TAKEOFF


# -- serial -----------------------------------------------------------------------------------------------------

@contextlib.asynccontextmanager
async def vehicle_on_pty(flavor: Flavor, speed: float) -> AsyncIterator[str]:
    """An in-process simulated vehicle behind the master side of a pty; yields the slave device path."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    world = World(WorldConfig((VehicleSpec(1, flavor, prearm_delay_s=1.0),)))
    server = VehicleServer(world.vehicles[0], GeoOrigin())
    cid = server.open_channel()
    loop = asyncio.get_running_loop()
    pending = bytearray()

    def readable() -> None:
        with contextlib.suppress(BlockingIOError):
            server.receive(cid, os.read(master, 65536), world.t_s, datagram=False)

    async def run() -> None:
        tick_wall_s = world.config.tick_s / speed
        while True:
            world.step()
            server.tick(world.t_s)
            pending.extend(server.take_output(cid))
            with contextlib.suppress(BlockingIOError):
                del pending[:os.write(master, pending)]
            await asyncio.sleep(tick_wall_s)

    loop.add_reader(master, readable)
    task = asyncio.create_task(run())
    try:
        yield os.ttyname(slave)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


async def test_serial_link_over_a_pty() -> None:
    async with vehicle_on_pty(Flavor.PX4, speed=10.0) as device, open_link(f"serial://{device}:57600") as link:
        await link.wait_ready()
        await link.arm()
        await link.takeoff(3.0)
        await link.land()
        assert link.state.landed_state is LandedState.ON_GROUND
        assert link.stats.codec.frames_dropped == 0


# -- endpoints ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize(("url", "message"), [
    ("bogus://127.0.0.1:14540", "unknown scheme"),
    ("127.0.0.1:14540", "expected udpin"),
    ("udpout://127.0.0.1", "missing ':port'"),
    ("udpout://127.0.0.1:0", "needs the vehicle's port"),
    ("udpout://127.0.0.1:99999", "out of range"),
    ("tcpin://0.0.0.0:5760", "not tcpin"),
    ("serial:///dev/ttyUSB0:12345", "baud rate 12345"),
])
async def test_bad_url_is_a_clear_endpoint_error(url: str, message: str) -> None:
    with pytest.raises(EndpointError, match=re.escape(message)):
        async with open_link(url):
            pass


async def test_unreachable_vehicle_is_a_connect_error() -> None:
    with pytest.raises(ConnectError, match="no autopilot heard"):
        async with open_link("udpout://127.0.0.1:9", connect_timeout_s=0.5):
            pass
    with pytest.raises(ConnectError, match="cannot open"):
        async with open_link("tcp://127.0.0.1:1"):
            pass
    with pytest.raises(ConnectError, match="cannot open serial device"):
        async with open_link("serial:///dev/does-not-exist:57600"):
            pass
