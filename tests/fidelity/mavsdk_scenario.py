"""The MAVSDK side of the differential suites (issue #16): one MAVSDK client script, run against a real
autopilot (``record_mavsdk``) and against skybid's flavour (``test_mavsdk_alike``), step by step.

Each step's outcome has ``observed`` (compared exactly: MAVSDK result names, flight modes, counts, whether the
vehicle climbed / landed / disarmed, a timing class) and ``info`` (never compared). Waits are bounded by the
wall clock because MAVSDK's own timers are; the speed-up of either side shortens the flights, not the answers.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.offboard import VelocityNedYaw

# Parameters of each flavour the scenario uses: a REAL32 one and an integer one.
FLOAT_PARAM = {"px4": "MPC_XY_VEL_MAX", "ardupilot": "WPNAV_SPEED"}
INT_PARAM = {"px4": "COM_DL_LOSS_T", "ardupilot": "RTL_ALT"}
TAKEOFF_ALT_M = 5.0


@dataclass(frozen=True)
class Step:
    id: str
    note: str = ""


STEPS = (
    Step("connect"), Step("health_armable"),
    Step("param_get_float"), Step("param_get_int"), Step("param_get_int_of_float", "MAVSDK checks the type"),
    Step("param_set_int_of_float", "the issue's set_param_int on an ArduPilot REAL32 parameter"),
    Step("param_set_float_of_int"), Step("param_get_unknown"), Step("param_set_float_and_back"),
    Step("mission_count_initial"), Step("mission_upload_good"), Step("mission_download_good"),
    Step("mission_upload_unknown_command"), Step("mission_upload_bad_latitude"),
    Step("mission_upload_4_items", "the 4 items of tests/integration/test_sim_mavsdk.py (param4 NaN, no home item)"),
    Step("mission_clear"),
    Step("offboard_start_without_setpoint"), Step("arm"), Step("takeoff"), Step("mode_after_takeoff"),
    Step("hold"), Step("offboard_velocity_start"), Step("offboard_stop"),
    Step("land"), Step("auto_disarm_after_land"), Step("rtl_on_ground"),
)


async def _until(agen: AsyncIterator[Any], pred: Callable[[Any], bool], timeout_s: float) -> Any | None:
    try:
        async with asyncio.timeout(timeout_s):
            async for value in agen:
                if pred(value):
                    return value
    except TimeoutError:
        return None
    return None


async def _result(coro: Awaitable[Any]) -> tuple[str, Any, float]:
    """The MAVSDK result name of a call ("SUCCESS" when it returns), its value, and the wall time it took."""
    t0 = time.monotonic()
    try:
        value = await coro
        return "SUCCESS", value, time.monotonic() - t0
    except Exception as err:  # every MAVSDK plugin raises its own error class, each with .result
        res = getattr(err, "result", None)  # an IntEnum (Param) or a result object with .result (the others)
        name = getattr(res, "name", None) or getattr(getattr(res, "result", None), "name", None) or type(err).__name__
        return str(name), None, time.monotonic() - t0


def _timing(dt: float) -> str:
    return "immediate" if dt < 1.0 else "delayed"


async def connect(url: str, flavor: str, timeout_s: float = 60.0) -> tuple[Mavsdk, Any]:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await m.add_any_connection(url)
    drone = await m.first_autopilot(timeout_s)
    if drone is None:
        m.destroy()
        raise RuntimeError(f"no autopilot at {url}")
    if flavor == "ardupilot":  # ArduPilot streams nothing unasked; a MAVSDK user asks for what they use
        tel = TelemetryAsync(drone)
        for set_rate in (tel.set_rate_health, tel.set_rate_home, tel.set_rate_landed_state, tel.set_rate_battery):
            await set_rate(2.0)
        for set_rate in (tel.set_rate_position, tel.set_rate_velocity_ned, tel.set_rate_attitude_euler):
            await set_rate(10.0)
    return m, drone


async def run_scenario(drone: Any, flavor: str, speedup: float,
                       log: Callable[[str], None] = lambda _line: None) -> list[dict[str, Any]]:
    """Every step of `STEPS` against one connected autopilot; ``speedup`` scales the flight waits."""
    tel, act, par = TelemetryAsync(drone), ActionAsync(drone), ParamAsync(drone)
    mis, off = MissionRawAsync(drone), OffboardAsync(drone)
    fp, ip = FLOAT_PARAM[flavor], INT_PARAM[flavor]
    fly_s = 120.0 / max(1.0, speedup) + 20.0
    out: list[dict[str, Any]] = []

    def record(step_id: str, observed: dict[str, Any], info: dict[str, Any] | None = None) -> None:
        step = next(s for s in STEPS if s.id == step_id)
        out.append({"step": {"id": step.id, "note": step.note}, "observed": observed, "info": info or {}})
        log(f"{step_id}: {observed}")

    async def mode() -> str:
        fm = await tel.flight_mode()
        return str(fm.name)

    async def mode_after(before: str) -> str:
        """The flight mode once it has left ``before`` (a mode command's effect shows in the next HEARTBEAT),
        or ``before`` if it stays."""
        fm = await _until(tel.subscribe_flight_mode(), lambda f: f.name != before, 3.0)
        return before if fm is None else str(fm.name)

    record("connect", {"discovered": True})
    health = await _until(tel.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok, fly_s)
    record("health_armable", {"armable": health is not None})
    home = await tel.home()
    lat0, lon0 = home.latitude_deg, home.longitude_deg

    # -- parameters --
    res, v, dt = await _result(par.get_param_float(fp))
    record("param_get_float", {"result": res, "value": None if v is None else round(v, 3)})
    res, v, dt = await _result(par.get_param_int(ip))
    record("param_get_int", {"result": res, "value": v})
    res, v, dt = await _result(par.get_param_int(fp))
    record("param_get_int_of_float", {"result": res})
    res, v, dt = await _result(par.set_param_int(fp, 7))
    record("param_set_int_of_float", {"result": res})
    res, v, dt = await _result(par.set_param_float(ip, 7.0))
    record("param_set_float_of_int", {"result": res})
    res, v, dt = await _result(par.get_param_float("NO_SUCH_PARAM"))
    record("param_get_unknown", {"result": res, "timing": _timing(dt)}, {"seconds": round(dt, 2)})
    _, before, _ = await _result(par.get_param_float(fp))
    res, _, _ = await _result(par.set_param_float(fp, 9.5 if flavor == "px4" else 950.0))
    _, after, _ = await _result(par.get_param_float(fp))
    if before is not None:
        await _result(par.set_param_float(fp, before))
    record("param_set_float_and_back", {"result": res, "value": None if after is None else round(after, 3)})

    # -- missions (MissionRaw: what a mission planner sends) --
    def item(seq: int, cmd: int, dn: float, alt: float, frame: int = 6, lat: float | None = None) -> MissionItem:
        la = lat0 + dn / 111_320 if lat is None else lat
        return MissionItem(seq, frame, cmd, 1 if seq == 0 else 0, 1, 0.0, 0.0, 0.0, 0.0,
                           round(la * 1e7), round(lon0 * 1e7), alt, 0)

    res, items, _ = await _result(mis.download_mission())
    record("mission_count_initial", {"result": res, "count": None if items is None else len(items)})
    wps = [item(0, 22, 0.0, 10.0), item(1, 16, 20.0, 10.0), item(2, 21, 20.0, 0.0)]
    if flavor == "ardupilot":  # ArduPilot keeps home in item 0
        wps = [item(0, 16, 0.0, home.absolute_altitude_m, frame=0)] + [
            MissionItem(i.seq + 1, i.frame, i.command, 0, 1, 0.0, 0.0, 0.0, 0.0, i.x, i.y, i.z, 0) for i in wps]
    res, _, _ = await _result(mis.upload_mission(wps))
    record("mission_upload_good", {"result": res})
    res, items, _ = await _result(mis.download_mission())
    record("mission_download_good", {"result": res, "items": None if items is None else
                                     [[i.seq, i.command, i.frame] for i in items]})
    bad = wps[-1]
    bad_cmd = [*wps[:-1], MissionItem(bad.seq, bad.frame, 31999, 0, 1, 0.0, 0.0, 0.0, 0.0, bad.x, bad.y, bad.z, 0)]
    res, _, _ = await _result(mis.upload_mission(bad_cmd))
    record("mission_upload_unknown_command", {"result": res})
    bad_lat = [*wps[:-1], MissionItem(bad.seq, bad.frame, bad.command, 0, 1, 0.0, 0.0, 0.0, 0.0, 1_230_000_000,
                                      bad.y, bad.z, 0)]
    res, _, _ = await _result(mis.upload_mission(bad_lat))
    record("mission_upload_bad_latitude", {"result": res})
    four = [MissionItem(s, 6, c, 1 if s == 0 else 0, 1, 0.0, 1.0, 0.0, math.nan, round((lat0 + dn / 111_320) * 1e7),
                        round(lon0 * 1e7), a, 0)
            for s, c, dn, a in ((0, 22, 0.0, 8.0), (1, 16, 15.0, 8.0), (2, 16, 15.0, 8.0), (3, 21, 15.0, 0.0))]
    res, _, _ = await _result(mis.upload_mission(four))
    record("mission_upload_4_items", {"result": res})
    res, _, _ = await _result(mis.clear_mission())
    _, items, _ = await _result(mis.download_mission())
    record("mission_clear", {"result": res, "count_after": None if items is None else len(items)})

    # -- flight: offboard entry, arm, take-off, hold, offboard velocity, land, auto-disarm --
    res, _, _ = await _result(off.start())
    record("offboard_start_without_setpoint", {"result": res})
    res, _, _ = await _result(act.set_takeoff_altitude(TAKEOFF_ALT_M))
    res, _, _ = await _result(act.arm())
    record("arm", {"result": res})
    res, _, _ = await _result(act.takeoff())
    pos = await _until(tel.subscribe_position(), lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 1.5, fly_s)
    record("takeoff", {"result": res, "climbed": pos is not None})
    # PX4 leaves TAKEOFF for Hold when it is up; ArduPilot stays in GUIDED.
    await _until(tel.subscribe_flight_mode(), lambda f: f.name != "TAKEOFF", 20.0 / max(1.0, speedup) + 5.0)
    record("mode_after_takeoff", {"mode": await mode()})
    before = await mode()
    res, _, _ = await _result(act.hold())
    record("hold", {"result": res, "mode": await mode_after(before)})
    await _result(off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
    before = await mode()
    res, _, _ = await _result(off.start())
    record("offboard_velocity_start", {"result": res, "mode": await mode_after(before)})
    res, _, _ = await _result(off.stop())
    record("offboard_stop", {"result": res})
    res, _, _ = await _result(act.land())
    landed = await _until(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", fly_s)
    record("land", {"result": res, "landed": landed is not None})
    disarmed = await _until(tel.subscribe_armed(), lambda a: not a, 20.0 / max(1.0, speedup) + 5.0)
    record("auto_disarm_after_land", {"disarmed_soon": disarmed is not None, "mode": await mode()})

    # RTL on the ground, disarmed (a second flight is left out: a landed ArduCopter stays in LAND, where it does
    # not arm, and MAVSDK's server aborts on a take-off after a refused arming).
    res, _, _ = await _result(act.return_to_launch())
    record("rtl_on_ground", {"result": res})
    return out
    await _result(off.stop())
    res, _, _ = await _result(act.takeoff())
    pos = await _until(tel.subscribe_position(), lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 1.5, fly_s)
    record("takeoff_again", {"result": res, "climbed": pos is not None})
    res, _, _ = await _result(act.return_to_launch())
    rtl_mode = await mode()
    landed = await _until(tel.subscribe_landed_state(), lambda s: s.name == "ON_GROUND", 2 * fly_s)
    record("rtl", {"result": res, "mode": rtl_mode, "landed": landed is not None})
    disarmed = await _until(tel.subscribe_armed(), lambda a: not a, 20.0 / max(1.0, speedup) + 5.0)
    record("auto_disarm_after_rtl", {"disarmed_soon": disarmed is not None})
    return out
