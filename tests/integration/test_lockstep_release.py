"""Lockstep partners that stop answering on purpose do not stall the clock.

The world waits up to ``--grace`` (here 60 s, so a stall would fail these tests by their 20 s bound) for a
partner's answer. A companion that says goodbye (HEARTBEAT with MAV_STATE_POWEROFF) or whose vehicle leaves
companion control (a LAND command out of OFFBOARD) is not waited for: the vehicle's clock runs on at once. A
companion that is not waited for still paces the world through its HEARTBEATs: the world never runs more than
a second of vehicle time ahead of what it last heard.
"""

from __future__ import annotations

import asyncio

import pytest

from skybid.testing import launch_world
from tests.integration.mavclient import UdpClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

ARM, SET_MODE, LAND, SET_INTERVAL = 400, 176, 21, 511
LOCAL_POSITION_NED = 32
MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE, MAV_STATE_POWEROFF = 18, 8, 4, 7
HOVER = (0x9F8, 0.0, 0.0, -5.0)  # position setpoint 5 m above home


async def _answer_until(c: UdpClient, t_stop_ms: int, *, arm_at_ms: int | None = None) -> int:
    """Answer every LOCAL_POSITION_NED up to vehicle time ``t_stop_ms``; return the last answered time."""
    async for m in c.messages():
        if m.get_type() != "LOCAL_POSITION_NED":
            continue
        t = m.time_boot_ms
        if arm_at_ms is not None and t >= arm_at_ms:
            c.send(c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
            c.send(c.mav.command_long_encode(1, 1, SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0))  # PX4 OFFBOARD
            arm_at_ms = None
        mask, x, y, z = HOVER
        c.send(c.mav.set_position_target_local_ned_encode(t, 1, 1, 1, mask, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0))
        if t >= t_stop_ms:
            return t
    raise AssertionError("the vehicle stopped streaming")


async def _clock_runs_past(c: UdpClient, t_ms: int) -> int:
    """Without answering, wait (bounded by the caller) for a sample later than ``t_ms``; like a companion,
    send a HEARTBEAT per second of vehicle time read (the world paces itself on what it hears)."""
    next_hb_ms = 0
    async for m in c.messages():
        if m.get_type() != "LOCAL_POSITION_NED":
            continue
        if m.time_boot_ms >= next_hb_ms:
            c.send(c.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                          MAV_STATE_ACTIVE, 3))
            next_hb_ms = m.time_boot_ms + 1000
        if m.time_boot_ms > t_ms:
            return int(m.time_boot_ms)
    raise AssertionError("the vehicle stopped streaming")


async def test_a_companion_saying_goodbye_is_not_waited_for() -> None:
    args = ["--prearm-delay", "1", "--wait-for-clients", "--grace", "60"]
    async with launch_world(1, "px4", "max", extra_args=args) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            last = await asyncio.wait_for(_answer_until(c, 2000), 20)
            c.send(c.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                          MAV_STATE_POWEROFF, 3))
            assert await asyncio.wait_for(_clock_runs_past(c, last + 2000), 20) > last + 2000


async def test_a_vehicle_leaving_offboard_control_is_not_waited_for() -> None:
    args = ["--prearm-delay", "1", "--wait-for-clients", "--grace", "60"]
    async with launch_world(1, "px4", "max", extra_args=args) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            last = await asyncio.wait_for(_answer_until(c, 6000, arm_at_ms=1500), 30)
            c.send(c.mav.command_long_encode(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0))
            assert await asyncio.wait_for(_clock_runs_past(c, last + 2000), 20) > last + 2000


async def test_a_partner_that_just_goes_quiet_still_holds_the_clock() -> None:
    """The control case: without goodbye or a mode change the world keeps waiting (here up to 60 s)."""
    args = ["--prearm-delay", "1", "--wait-for-clients", "--grace", "60"]
    async with launch_world(1, "px4", "max", extra_args=args) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            last = await asyncio.wait_for(_answer_until(c, 2000), 20)
            heartbeats, newest = 0, last

            async def listen() -> None:
                nonlocal heartbeats, newest
                async for m in c.messages():
                    if m.get_type() == "HEARTBEAT":
                        heartbeats += 1
                    elif m.get_type() == "LOCAL_POSITION_NED":
                        newest = max(newest, int(m.time_boot_ms))

            with pytest.raises(TimeoutError):
                await asyncio.wait_for(listen(), 2)
            assert newest <= last + 10, (last, newest)  # the clock is held ...
            assert heartbeats >= 2, heartbeats  # ... but the vehicle still says it is alive (every 0.5 s wall)


async def test_a_released_companion_still_paces_the_world() -> None:
    """After LAND the world does not wait for setpoints, but a companion that stops sending anything (not even
    a HEARTBEAT) holds the clock about a second of vehicle time after it was last heard (here for the whole
    60 s grace)."""
    args = ["--prearm-delay", "1", "--wait-for-clients", "--grace", "60"]
    async with launch_world(1, "px4", "max", extra_args=args) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            last = await asyncio.wait_for(_answer_until(c, 6000, arm_at_ms=1500), 30)
            c.send(c.mav.command_long_encode(1, 1, LAND, 0, 0, 0, 0, 0, 0, 0, 0))
            newest = last

            async def read_silently() -> None:
                nonlocal newest
                async for m in c.messages():
                    if m.get_type() == "LOCAL_POSITION_NED":
                        newest = max(newest, int(m.time_boot_ms))

            with pytest.raises(TimeoutError):
                await asyncio.wait_for(read_silently(), 3)
            assert last < newest <= last + 1100, (last, newest)
