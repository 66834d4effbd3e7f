"""A small third-party MAVSDK script: take off, fly a square in OFFBOARD, land. (The code under test in
docs/testing.md; it knows nothing about skybid.)"""

from __future__ import annotations

import asyncio

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import PositionNedYaw


async def fly_square(url: str, side_m: float = 5.0, alt_m: float = 5.0) -> list[tuple[float, float]]:
    """Fly a square of ``side_m`` at ``alt_m`` from the take-off point; return the corners reached (N, E)."""
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(url)
    drone = await mavsdk.first_autopilot(10.0)
    if drone is None:
        raise RuntimeError("no autopilot")
    try:
        telemetry, action, offboard = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)
        async for health in telemetry.subscribe_health():
            if health.is_armable and health.is_home_position_ok:
                break
        await action.set_takeoff_altitude(alt_m)
        await action.arm()
        await action.takeoff()
        async for pos in telemetry.subscribe_position():
            if pos.relative_altitude_m > alt_m - 0.3:
                break
        start = await telemetry.position_velocity_ned()
        n0, e0 = start.position.north_m, start.position.east_m
        await offboard.set_position_ned(PositionNedYaw(n0, e0, -alt_m, 0.0))
        await offboard.start()
        reached = []
        for dn, de in ((side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)):
            await offboard.set_position_ned(PositionNedYaw(n0 + dn, e0 + de, -alt_m, 0.0))
            while True:
                pv = await telemetry.position_velocity_ned()
                if abs(pv.position.north_m - n0 - dn) < 0.3 and abs(pv.position.east_m - e0 - de) < 0.3:
                    reached.append((pv.position.north_m - n0, pv.position.east_m - e0))
                    break
                await asyncio.sleep(0.05)
        await offboard.stop()
        await action.land()
        async for armed in telemetry.subscribe_armed():
            if not armed:
                break
        return reached
    finally:
        mavsdk.destroy()
