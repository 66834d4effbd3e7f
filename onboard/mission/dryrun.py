"""``skybid onboard --dry-run``: connect to the autopilot and the fleet, report readiness, never arm.

What a field user checks before the first flight: which autopilot answers (id, flavour, sysid), which modes it
offers, which telemetry streams arrive, the battery and home position, whether the pre-arm checks pass, and
which drones of the mission are reachable over zenoh. Exit status 0 only when the vehicle is ready and (unless
``--no-fleet`` is given) the fleet is reachable.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.gossip import bus
from onboard.vehicle.link import open_link, signing_from_key_file
from onboard.vehicle.link_config import LinkConfig
from onboard.vehicle.link_errors import ActionError
from skybid.flavors import Flavor, FlightMode, decode_mode, encode_mode, mode_name


@dataclass(frozen=True, slots=True)
class DryRunRequest:
    vehicle_url: str
    drone_id: int | None
    mission_id: str
    zenoh_config: Any | None  # None: do not look for the fleet
    signing_key: Path | None = None
    ready_timeout_s: float = 90.0  # wall seconds; ArduPilot's EKF needs ~40 s of vehicle time after boot
    fleet_wait_s: float = 3.0


STREAM_WAIT_S = 3.0


def _all_streams(state: Any) -> bool:
    return all(x is not None for x in (state.sample, state.attitude, state.battery, state.home,
                                       state.global_position))


def modes_of(flavor: Flavor) -> list[str]:
    """The flavour's own modes (those that encode to a custom mode decoding back to themselves)."""
    out = []
    for mode in FlightMode:
        try:
            value = encode_mode(flavor, mode)
        except KeyError:
            continue
        if decode_mode(flavor, value) is mode:
            out.append(mode_name(flavor, mode))
    return out


async def _peers(zenoh_config: Any, mission_id: str, wait_s: float) -> list[str]:
    """Liveliness tokens of the mission seen within ``wait_s`` (a plain session: nothing is declared)."""
    import zenoh

    from onboard.gossip.zenoh_config import to_zenoh

    loop = asyncio.get_running_loop()
    session = await loop.run_in_executor(None, zenoh.open, to_zenoh(zenoh_config))
    try:
        await asyncio.sleep(wait_s)  # let the mesh form; then ask who is alive
        replies = await loop.run_in_executor(None, lambda: list(
            session.liveliness().get(bus.key_pattern(mission_id, bus.Topic.ALIVE), timeout=2.0)))
        return sorted({str(r.ok.key_expr).split("/")[2] for r in replies if r.ok is not None})
    finally:
        await loop.run_in_executor(None, session.close)


async def dry_run(req: DryRunRequest) -> dict[str, Any]:
    signing = signing_from_key_file(req.signing_key) if req.signing_key else None
    config = LinkConfig(vehicle_sysid=req.drone_id, signing=signing)
    report: dict[str, Any] = {"vehicle": req.vehicle_url}
    wall0 = time.monotonic()
    async with open_link(req.vehicle_url, config) as link:
        try:
            async with asyncio.timeout(req.ready_timeout_s):
                await link.wait_ready()
            ready, why = True, ""
        except (TimeoutError, ActionError) as err:
            ready, why = False, str(err) or "not ready in time"
        # Streams requested at connect may still be starting: give them a bounded moment to show up.
        deadline = time.monotonic() + STREAM_WAIT_S
        while time.monotonic() < deadline and not _all_streams(link.state):
            await asyncio.sleep(0.05)
        state = link.state
        flavor = state.flavor
        report.update({
            "sysid": state.sysid, "flavor": flavor.value if flavor else None,
            "autopilot": flavor.mav_autopilot if flavor else None,
            "mode": mode_name(flavor, state.mode) if flavor and state.mode else None,
            "modes_available": modes_of(flavor) if flavor else [],
            "armed": state.armed, "ready": ready, "prearm_ok": state.prearm_ok, "not_ready_reason": why,
            "streams": {"position": state.sample is not None, "attitude": state.attitude is not None,
                        "battery": state.battery is not None, "home": state.home is not None,
                        "global_position": state.global_position is not None},
            "battery": None if state.battery is None else {
                "voltage_v": state.battery.voltage_v, "soc_frac": state.battery.soc_frac},
            "home_enu_m": None if state.home is None else list(state.home.pos_enu_m),
            "vehicle_time_s": state.vehicle_time_s,
        })
    if req.zenoh_config is not None:
        try:
            report["peers_seen"] = await _peers(req.zenoh_config, req.mission_id, req.fleet_wait_s)
        except Exception as err:  # zenoh raises its own error types; a dry run reports them
            report["peers_seen"] = []
            report["fleet_error"] = str(err)
    report["wall_s"] = round(time.monotonic() - wall0, 2)
    return report


def print_report(report: dict[str, Any]) -> None:
    for key in ("vehicle", "sysid", "flavor", "autopilot", "mode", "armed", "ready", "prearm_ok",
                "not_ready_reason", "streams", "battery", "home_enu_m", "modes_available", "peers_seen",
                "fleet_error"):
        if key in report and report[key] not in ("", None):
            print(f"event=dry_run {key}={json.dumps(report[key])}", flush=True)


def main_dry_run(req: DryRunRequest, need_fleet: bool) -> int:
    report = asyncio.run(dry_run(req))
    print_report(report)
    fleet_ok = (not need_fleet) or bool(report.get("peers_seen"))
    return 0 if report["ready"] and fleet_ok else 1
