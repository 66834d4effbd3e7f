"""MAVSDK (the real C++ library) flies `skybid sim` in both flavours: discovery, health, arm, takeoff,
offboard/guided velocity and acceleration, RTL, land and auto-disarm; missions; parameters."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.offboard import AccelerationNed, VelocityNedYaw

from skybid.testing import launch_world

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SPEED = "4"  # 4x real time: MAVSDK's own timers run on the wall clock


async def until(agen: AsyncIterator, pred, timeout_s: float):  # type: ignore[no-untyped-def]
    async with asyncio.timeout(timeout_s):
        async for value in agen:
            if pred(value):
                return value
    raise AssertionError("stream ended")


async def connect(url: str, flavor: str = "px4"):  # type: ignore[no-untyped-def]
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await m.add_any_connection(url)
    drone = await m.first_autopilot(10.0)
    assert drone is not None, "no autopilot discovered"
    if flavor == "ardupilot":
        # ArduPilot streams nothing unasked; a MAVSDK user asks for what they subscribe to.
        tel = TelemetryAsync(drone)
        for set_rate in (tel.set_rate_health, tel.set_rate_home, tel.set_rate_landed_state, tel.set_rate_battery):
            await set_rate(2.0)
        for set_rate in (tel.set_rate_position, tel.set_rate_velocity_ned, tel.set_rate_attitude_euler):
            await set_rate(10.0)
    return m, drone


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
async def test_fly_takeoff_offboard_rtl_land(flavor: str) -> None:
    async with launch_world(2, flavor, SPEED, extra_args=["--prearm-delay", "3"]) as world:
        m, drone = await connect(world.vehicles[1].mavsdk_url, flavor)
        try:
            assert await drone.get_system_id() == 2
            tel, act, off = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)
            await until(tel.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok, 30)
            home = await tel.home()
            await act.set_takeoff_altitude(10.0)
            await act.arm()
            await act.takeoff()
            pos = await until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 9.5, 30)
            assert abs(pos.relative_altitude_m - 10.0) < 1.0

            # Offboard (PX4) / guided (ArduPilot) with velocity setpoints: fly north at 2 m/s.
            await off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
            await off.start()
            vel = await until(tel.subscribe_velocity_ned(), lambda v: v.north_m_s > 1.8, 20)
            assert abs(vel.east_m_s) < 0.3
            mode = await tel.flight_mode()
            assert mode.name in ("OFFBOARD",), mode

            # Acceleration setpoints: brake southwards until the vehicle moves south.
            await off.set_acceleration_ned(AccelerationNed(-1.5, 0.0, 0.0))
            await until(tel.subscribe_velocity_ned(), lambda v: v.north_m_s < -0.5, 20)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.stop()

            await act.return_to_launch()
            await until(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", 120)
            await until(tel.subscribe_armed(), lambda a: not a, 60)
            here = await tel.position()
            north_m = (here.latitude_deg - home.latitude_deg) * 111_320
            east_m = (here.longitude_deg - home.longitude_deg) * 111_320 * math.cos(math.radians(home.latitude_deg))
            assert math.hypot(north_m, east_m) < 1.5, "RTL did not bring it home"
        finally:
            m.destroy()


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
async def test_mission_upload_download_fly(flavor: str) -> None:
    async with launch_world(1, flavor, "6", extra_args=["--prearm-delay", "2"]) as world:
        m, drone = await connect(world.vehicles[0].mavsdk_url, flavor)
        try:
            tel, act, mis = TelemetryAsync(drone), ActionAsync(drone), MissionRawAsync(drone)
            await until(tel.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok, 30)
            home = await tel.home()
            lat0, lon0 = home.latitude_deg, home.longitude_deg

            def wp(seq: int, cmd: int, dn: float, de: float, alt: float) -> MissionItem:
                lat = lat0 + dn / 111_320
                lon = lon0 + de / (111_320 * math.cos(math.radians(lat0)))
                return MissionItem(seq, 6, cmd, 1 if seq == 0 else 0, 1, 0.0, 1.0, 0.0, float("nan"),
                                   round(lat * 1e7), round(lon * 1e7), alt, 0)

            items = [wp(0, 22, 0, 0, 8.0), wp(1, 16, 15, 0, 8.0), wp(2, 16, 15, 10, 8.0), wp(3, 21, 15, 10, 0.0)]
            await mis.upload_mission(items)
            back = await mis.download_mission()
            assert [(i.seq, i.command, i.x, i.y) for i in back] == [(i.seq, i.command, i.x, i.y) for i in items]

            await act.arm()
            await mis.start_mission()
            # ArduPilot flies from item 1 (item 0 is home); PX4 flies item 0 (takeoff) too.
            progress = await until(mis.subscribe_mission_progress(), lambda p: p.current >= p.total - 1, 120)
            assert progress.total == len(items)
            await until(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", 120)
            here = await tel.position()
            north_m = (here.latitude_deg - lat0) * 111_320
            east_m = (here.longitude_deg - lon0) * 111_320 * math.cos(math.radians(lat0))
            assert abs(north_m - 15) < 1.5 and abs(east_m - 10) < 1.5, (north_m, east_m)
        finally:
            m.destroy()


@pytest.mark.parametrize(("flavor", "float_name", "int_name", "int_value"),
                         [("px4", "MIS_TAKEOFF_ALT", "COM_DL_LOSS_T", 7),
                          ("ardupilot", "GUID_TIMEOUT", "RTL_ALT", 2000)])
async def test_params_get_set_change_behaviour(flavor: str, float_name: str, int_name: str, int_value: int) -> None:
    async with launch_world(1, flavor, SPEED) as world:
        m, drone = await connect(world.vehicles[0].mavsdk_url)
        try:
            par = ParamAsync(drone)
            await par.set_param_float(float_name, 4.5)
            assert await par.get_param_float(float_name) == pytest.approx(4.5)
            await par.set_param_int(int_name, int_value)
            assert await par.get_param_int(int_name) == int_value
            all_params = await par.get_all_params()
            assert len(all_params.int_params) + len(all_params.float_params) >= 15
        finally:
            m.destroy()


async def test_px4_takeoff_altitude_param_changes_takeoff() -> None:
    async with launch_world(1, "px4", SPEED) as world:
        m, drone = await connect(world.vehicles[0].mavsdk_url)
        try:
            tel, act, par = TelemetryAsync(drone), ActionAsync(drone), ParamAsync(drone)
            await until(tel.subscribe_health(), lambda h: h.is_armable, 30)
            await par.set_param_float("MIS_TAKEOFF_ALT", 4.0)
            await act.arm()
            await act.takeoff()
            await until(tel.subscribe_flight_mode(), lambda f: f.name == "HOLD", 30)
            pos = await tel.position()
            assert abs(pos.relative_altitude_m - 4.0) < 0.5
        finally:
            m.destroy()
