"""`onboard.mission.supervisor.supervise` around a mission that crashes, in-process against a real `skybid sim` vehicle:
the vehicle is handed back (Hold), the tasks are given to the fleet, and the mission's exception comes out."""

from __future__ import annotations

import asyncio
import contextlib
import io

import pytest

from onboard.mission.events import EventLog
from onboard.mission.options import ExitAction
from onboard.mission.supervisor import Outcome, supervise
from onboard.vehicle.link import VehicleLink, open_link
from onboard.vehicle.link_config import LinkConfig
from skybid.flavors import FlightMode
from skybid.testing import launch_world

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


class Fleet:
    """The fleet side of a runner, recording what the supervisor asked of it."""

    def __init__(self) -> None:
        self.left: list[str] = []
        self.reports = 0

    async def leave_fleet(self, reason: str) -> None:
        self.left.append(reason)

    def report_yielded(self) -> None:
        self.reports += 1


class MissionBugError(RuntimeError):
    pass


async def crashing_mission(link: VehicleLink, after_samples: int) -> None:
    """Fly in OFFBOARD for a while, then fail the way a bug in the mission logic would."""
    await link.wait_ready()
    await link.arm()
    await link.takeoff(5.0)
    await link.start_offboard()
    n = 0
    async with contextlib.aclosing(link.samples()) as samples:
        async for s in samples:
            link.send_position(s, s.pos_enu_m)
            n += 1
            if n == after_samples:
                raise MissionBugError("index out of range in the route logic")


async def test_a_crash_of_the_mission_hands_back_and_releases_then_raises() -> None:
    async with launch_world(1, "px4", "max") as world, \
            open_link(world.vehicles[0].mavsdk_url, LinkConfig(vehicle_sysid=1)) as link:
        out = io.StringIO()
        log = EventLog(1, stream=out)
        fleet = Fleet()
        with pytest.raises(MissionBugError):
            await supervise(crashing_mission(link, 200), link, fleet, asyncio.Event(), ExitAction.HOLD, log)
        text = out.getvalue()
        assert "event=crashed" in text and "MissionBugError" in text, text
        assert "event=hand_back action=hold mode=AUTO.LOITER" in text, text
        assert fleet.left == ["crash"]
        assert link.state.mode is FlightMode.HOLD and link.state.armed


async def test_a_stop_request_hands_back_with_the_configured_action() -> None:
    async with launch_world(1, "px4", "max") as world, \
            open_link(world.vehicles[0].mavsdk_url, LinkConfig(vehicle_sysid=1)) as link:
        out = io.StringIO()
        stop = asyncio.Event()
        fleet = Fleet()

        async def mission() -> None:
            await crashing_mission(link, 10**9)  # never crashes: flies until stopped

        async def stop_when_flying() -> None:
            async with contextlib.aclosing(link.events()) as events:
                while link.state.mode is not FlightMode.OFFBOARD:
                    await anext(events)  # a mode change, a status text ...: look again
            stop.set()

        setter = asyncio.create_task(stop_when_flying())
        done = await supervise(mission(), link, fleet, stop, ExitAction.RTL, EventLog(1, stream=out))
        await setter
        assert done.outcome is Outcome.STOPPED
        assert "event=hand_back action=rtl mode=AUTO.RTL" in out.getvalue(), out.getvalue()
        assert fleet.left == ["stop"]
        assert link.state.mode in (FlightMode.RTL, FlightMode.LAND)
