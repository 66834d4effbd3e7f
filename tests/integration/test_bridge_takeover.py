"""Operator takeover through the bridge. A ground station holding vehicle 1's signing key switches it to RTL
through ``skybid bridge``: the signed frame reaches the vehicle unchanged (the bridge never re-signs), the
drone yields and leaves the allocation, the other drone re-bids and flies its waypoints. The same command
unsigned is dropped by the vehicle (``skybid run`` signs every vehicle link), so the bridge gives no one
authority they did not have."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from skybid.signing import load_key
from skybid.testing import launch_fleet
from tests.integration.mavclient import bridge_port
from tests.integration.test_bridge_mission import UNSIGNED_GCS

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

PX4_RTL = (4.0, 5.0)  # DO_SET_MODE main AUTO, sub RTL


def ack_from(gcs: Any, sysid: int, command: int, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == sysid and m.command == command and m.target_system == 255:
            return m
    return None


@contextlib.contextmanager
def mavlink2() -> Iterator[None]:
    """pymavlink's mavutil speaks MAVLink 1 unless told otherwise, and only MAVLink 2 frames can be signed."""
    old = os.environ.get("MAVLINK20")
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
    try:
        yield
    finally:
        if old is None:
            del os.environ["MAVLINK20"]
        else:
            os.environ["MAVLINK20"] = old
        mavutil.set_dialect("ardupilotmega")


def drain(gcs: Any) -> None:
    """Read what piled up: a full socket buffer would drop the answer we are about to wait for."""
    while gcs.recv_match(blocking=False) is not None:
        pass


def set_mode(gcs: Any, sysid: int) -> None:
    drain(gcs)
    gcs.mav.command_long_send(sysid, 1, 176, 0, float(1 | 128), *PX4_RTL, 0, 0, 0, 0)


async def test_operator_rtl_through_the_bridge_makes_the_drone_yield_and_the_fleet_rebid(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # Lockstep: the world waits for the drones' setpoints, so a loaded machine cannot starve a drone into its
    # offboard-loss failsafe (which would look like a takeover too); the operator acts right after a visit.
    async with launch_fleet("paper-multi", out, speed="max", extra_args=["--bridge"]) as fleet:
        port = await bridge_port(fleet)
        with mavlink2():
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
            unsigned = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                                  source_component=190)
        gcs.setup_signing(load_key(out / "keys" / "vehicle1.key"), sign_outgoing=True, link_id=7,
                          allow_unsigned_callback=lambda _mav, _msg_id: True)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        await fleet.wait_for_event("visited", drone=1, timeout_s=120)
        ack = None
        for _ in range(3):  # as a GCS does: resend until ACKed
            set_mode(gcs, 1)
            ack = await asyncio.to_thread(ack_from, gcs, 1, 176, 1.0)
            if ack is not None:
                break
        gcs.close()
        assert ack is not None and ack.result == 0, ack

        took = await fleet.wait_for_event("takeover", drone=1, timeout_s=60)
        assert "rtl" in str(took.get("reason", "")).lower(), took
        left = await fleet.wait_for_event("left_fleet", drone=1, timeout_s=60)
        assert left["reason"] == "takeover"
        released = [int(w) for w in left.get("released", [])]
        assert released, left

        # Without the key the same command is dropped by the vehicle: the bridge adds no authority.
        unsigned.mav.heartbeat_send(6, 8, 0, 0, 0)
        set_mode(unsigned, 2)
        assert await asyncio.to_thread(ack_from, unsigned, 2, 176, 2.0) is None, "an unsigned command was obeyed"
        unsigned.close()

        for wp in released:
            await fleet.wait_for_event("visited", drone=2, timeout_s=120, waypoint=wp)
        # The bridge saw the re-bid without drone 1 and said so (as STATUSTEXT, and in its log).
        log = (out / "bridge.log").read_text()
        assert "drones 2 bid" in log, log
    events = fleet.events()
    assert not any(e.get("event") == "visited" and e.get("waypoint") in released for e in events
                   if e.get("drone") == 1)
    assert not any(e.get("event") == "takeover" and "rtl" in str(e.get("reason")) for e in events
                   if e.get("drone") == 2)


async def test_rtl_all_through_the_fleet_system_brings_every_drone_home(tmp_path: Path) -> None:
    out = tmp_path / "run"
    async with launch_fleet("paper-multi", out, speed="max", extra_args=["--bridge", UNSIGNED_GCS]) as fleet:
        port = await bridge_port(fleet)
        with mavlink2():  # COMMAND_ACK's target fields are MAVLink 2 extensions
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        await fleet.wait_for_event("visited", timeout_s=120)
        # MAV_CMD_NAV_RETURN_TO_LAUNCH to the fleet (251): the bridge re-issues it, signed with each vehicle's
        # key (skybid run hands the bridge the run's keys), to every drone.
        drain(gcs)
        gcs.mav.command_long_send(251, 1, 20, 0, 0, 0, 0, 0, 0, 0, 0)
        assert (await asyncio.to_thread(ack_from, gcs, 251, 20, 3.0)).result == 0
        gcs.close()
        for drone in (1, 2):
            took = await fleet.wait_for_event("takeover", drone=drone, timeout_s=60)
            assert "rtl" in str(took.get("reason", "")).lower(), took
    assert "all drones: return to launch" in (out / "bridge.log").read_text()
