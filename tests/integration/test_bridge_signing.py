"""Ground-station links are signed-only unless opened with ``--gcs-allow-unsigned``: a command reaches the
system it addresses (a vehicle, or the fleet system 251) only if signed with that system's key and fresh;
unsigned, wrongly signed and replayed ones are dropped and counted per link; read-only requests and all
telemetry flow on every link. The policy core first (no I/O), then a bridge on its own (the fleet system),
then a whole ``skybid run --bridge`` with a vehicle that requires signing (slow)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from bridge.gcsauth import GroundAuth, Verdict, needs_signature
from bridge.status import bridge_commands, render_bridge
from skybid.mavcodec import MavCodec, SigningConfig, signing_timestamp
from skybid.signing import load_key, write_key
from skybid.testing import launch_fleet, stop_process
from tests.integration.mavclient import UdpClient

KEY_1, KEY_2, FLEET_KEY = bytes(range(32)), bytes(range(1, 33)), bytes(range(2, 34))
PX4_RTL = (4.0, 5.0)  # DO_SET_MODE main AUTO, sub RTL


def gcs(key: bytes | None = None, link_id: int = 3, at_unix_s: float | None = None) -> MavCodec:
    ts = signing_timestamp(time.time() if at_unix_s is None else at_unix_s)
    return MavCodec(255, 190, SigningConfig(key, link_id=link_id, initial_timestamp=ts) if key else None)


def client_signing(key: bytes, link_id: int) -> SigningConfig:
    """A signing ground station: signs what it sends, reads unsigned telemetry too."""
    return SigningConfig(key, link_id=link_id, initial_timestamp=signing_timestamp(time.time()), accept_unsigned=True)


def stamp_now(client: UdpClient) -> None:
    """A signing ground station stamps with the wall clock (MAVLink's rule); the codec alone keeps counting up
    from when the client was made, which a loaded machine can leave more than the allowed minute behind."""
    signing = client.codec.mav.signing
    signing.timestamp = max(signing.timestamp, signing_timestamp(time.time()))


def received(frame: bytes) -> Any:
    """What the bridge's key-less parser makes of a frame."""
    (msg,) = MavCodec(251, 1).receive_datagram(frame)
    return msg


def rtl(codec: MavCodec, target: int) -> bytes:
    return codec.encode(codec.mav.command_long_encode(target, 1, 20, 0, 0, 0, 0, 0, 0, 0, 0))


# -- the policy core ------------------------------------------------------------------------------------------

def test_commands_need_a_signature_and_reads_do_not() -> None:
    c = gcs()
    reads = [c.mav.heartbeat_encode(6, 8, 0, 0, 0), c.mav.param_request_list_encode(1, 1),
             c.mav.mission_request_list_encode(251, 1, 0), c.mav.mission_request_int_encode(251, 1, 0, 0),
             c.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)]
    writes = [c.mav.command_long_encode(1, 1, 20, 0, 0, 0, 0, 0, 0, 0, 0),
              c.mav.command_int_encode(1, 1, 0, 192, 0, 0, 0, 0, 0, 0, 0, 0, 0),
              c.mav.command_long_encode(1, 1, 511, 0, 33, 1e5, 0, 0, 0, 0, 0),  # SET_MESSAGE_INTERVAL
              c.mav.set_mode_encode(1, 1, 0), c.mav.param_set_encode(1, 1, b"X", 1.0, 9),
              c.mav.mission_count_encode(251, 1, 1, 0), c.mav.mission_clear_all_encode(1, 1, 0),
              c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
              c.mav.manual_control_encode(1, 0, 0, 500, 0, 0), c.mav.rc_channels_override_encode(1, 1, *[0] * 8),
              c.mav.system_time_encode(0, 0)]
    assert not any(needs_signature(received(c.encode(m))) for m in reads)
    assert all(needs_signature(received(c.encode(m))) for m in writes)


def test_signed_with_the_addressees_key_fresh_and_once() -> None:
    auth, now = GroundAuth({1: KEY_1, 2: KEY_2, 251: FLEET_KEY}), time.time()
    signed = rtl(gcs(KEY_1), 1)
    assert auth.check(received(signed), 1, False, now) is Verdict.SIGNED
    assert auth.check(received(signed), 1, False, now) is Verdict.BAD_SIGNATURE  # replayed
    assert auth.check(received(rtl(gcs(KEY_1, link_id=4), 2)), 2, False, now) is Verdict.BAD_SIGNATURE  # other key
    assert auth.check(received(rtl(gcs(), 1)), 1, False, now) is Verdict.UNSIGNED
    assert auth.check(received(rtl(gcs(KEY_1, link_id=5), 7)), 7, False, now) is Verdict.NO_KEY
    stale = rtl(gcs(KEY_1, link_id=6, at_unix_s=now - 120), 1)  # a new stream two minutes old: captured long ago
    assert auth.check(received(stale), 1, False, now) is Verdict.BAD_SIGNATURE
    assert auth.check(received(rtl(gcs(), 1)), 1, True, now) is Verdict.UNCHECKED  # an allow-unsigned link
    heartbeat = gcs().encode(gcs().mav.heartbeat_encode(6, 8, 0, 0, 0))
    assert auth.check(received(heartbeat), 1, False, now) is Verdict.READ_ONLY
    # A forged frame with a future timestamp does not lock the genuine stream out.
    good = gcs(KEY_2, link_id=8)
    forged = bytearray(rtl(gcs(KEY_1, link_id=8, at_unix_s=now + 3600), 2))
    assert auth.check(received(bytes(forged)), 2, False, now) is Verdict.BAD_SIGNATURE
    assert auth.check(received(rtl(good, 2)), 2, False, now) is Verdict.SIGNED


def test_a_broadcast_command_goes_only_to_the_systems_whose_key_signed_it() -> None:
    auth, now = GroundAuth({1: KEY_1, 2: KEY_2}), time.time()
    assert auth.broadcast(received(rtl(gcs(KEY_2), 0)), [1, 2, 3], False, now) == ([2], Verdict.SIGNED)
    assert auth.broadcast(received(rtl(gcs(), 0)), [1, 2], False, now) == ([], Verdict.UNSIGNED)
    assert auth.broadcast(received(rtl(gcs(), 0)), [1, 2], True, now) == ([1, 2], Verdict.UNCHECKED)
    hb = received(gcs().encode(gcs().mav.heartbeat_encode(6, 8, 0, 0, 0)))
    assert auth.broadcast(hb, [1, 2], False, now) == ([1, 2], Verdict.READ_ONLY)


def test_status_shows_a_bridges_command_counters(tmp_path: Path) -> None:
    path = tmp_path / "bridge_stats.json"
    path.write_text(json.dumps({"gcs": {"udpin://127.0.0.1:1": {"allow_unsigned": False, "cmd_signed": 2,
                                                                 "cmd_dropped_unsigned": 5, "in": 9}}}))
    links = bridge_commands(path)
    assert links == {"udpin://127.0.0.1:1": {"allow_unsigned": False, "cmd_signed": 2, "cmd_dropped_unsigned": 5}}
    assert "signed-only" in render_bridge(links) and bridge_commands(tmp_path / "none.json") is None


# -- a bridge on its own: the fleet system ----------------------------------------------------------------------

@contextlib.asynccontextmanager
async def lone_bridge(tmp_path: Path) -> AsyncIterator[tuple[int, int, Path]]:
    """A bridge without drones, the fleet key given: (signed-only udpin port, allow-unsigned udpin port, stats)."""
    ports, stats, key = tmp_path / "ports.json", tmp_path / "stats.json", tmp_path / "fleet.key"
    write_key(key, FLEET_KEY)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "bridge.cli", "bridge", "--mission", "signing", "--gcs", "udpin://127.0.0.1:0",
        "--gcs-allow-unsigned", "udpin://127.0.0.1:0", "--signing-key", f"251={key}", "--ports-file", str(ports),
        "--stats-file", str(stats), "--quiet", stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL)
    try:
        async with asyncio.timeout(60):  # a loaded 2-core machine can take seconds to import
            while not ports.exists():
                assert proc.returncode is None
                await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
        links = json.loads(ports.read_text())["gcs"]
        strict = next(g["bound"][1] for g in links if not g["allow_unsigned"])
        lax = next(g["bound"][1] for g in links if g["allow_unsigned"])
        yield strict, lax, stats
    finally:
        assert await stop_process(proc) == 0


async def answer(client: UdpClient, kinds: tuple[str, ...], timeout_s: float) -> Any:
    with contextlib.suppress(TimeoutError):
        return await client.recv(lambda m: m.get_type() in kinds and m.get_srcSystem() == 251, timeout_s)
    return None


async def stats_when(path: Path, pred: Any, timeout_s: float = 10.0) -> dict[str, Any]:
    async with asyncio.timeout(timeout_s):
        while True:
            with contextlib.suppress(OSError, ValueError):
                doc: dict[str, Any] = json.loads(path.read_text())
                if pred(doc):
                    return doc
            await asyncio.sleep(0.2)  # the bridge rewrites its stats file every second


def link_stats(doc: dict[str, Any], port: int) -> dict[str, Any]:
    return next(v for k, v in doc["gcs"].items() if k.split(" ")[0].endswith(f":{port}"))


@pytest.mark.integration
@pytest.mark.timeout(120)
async def test_the_fleet_system_takes_uploads_only_signed_with_the_fleet_key(tmp_path: Path) -> None:
    async with lone_bridge(tmp_path) as (strict, lax, stats):
        async with UdpClient(("127.0.0.1", strict)) as plain, \
                UdpClient(("127.0.0.1", strict), signing=client_signing(KEY_1, 1)) as wrong, \
                UdpClient(("127.0.0.1", strict), sysid=254, signing=client_signing(FLEET_KEY, 2)) as signer, \
                UdpClient(("127.0.0.1", lax), sysid=253) as mavsdk:
            # Telemetry (the fleet's HEARTBEAT) reaches every ground station, signing or not.
            for c in (plain, wrong, signer, mavsdk):
                await c.recv_type("HEARTBEAT", 10)
            count = plain.mav.mission_count_encode(251, 1, 1, 0)
            plain.send(count)
            wrong.send(count)
            assert await answer(plain, ("MISSION_REQUEST_INT", "MISSION_REQUEST"), 2.0) is None
            assert await answer(wrong, ("MISSION_REQUEST_INT", "MISSION_REQUEST"), 0.5) is None
            # A read-only request needs no key.
            plain.send(plain.mav.mission_request_list_encode(251, 1, 0))
            assert (await plain.recv_type("MISSION_COUNT", 5)).count == 0
            # Signed with the fleet key: the upload goes through.
            stamp_now(signer)
            frame = signer.codec.encode(signer.mav.mission_count_encode(251, 1, 1, 0))
            signer.send_raw(frame)
            req = await answer(signer, ("MISSION_REQUEST_INT",), 5.0)
            assert req is not None and req.seq == 0
            signer.send(signer.mav.mission_item_int_encode(251, 1, 0, 4, 16, 1, 1, 0, 0, 0, 0, 10_0000, 0, 5, 0))
            assert (await signer.recv_type("MISSION_ACK", 5)).type == 0
            # The same signed frame again: a replay.
            signer.send_raw(frame)
            # An allow-unsigned link (MAVSDK 4.1) uploads unsigned.
            mavsdk.send(mavsdk.mav.mission_count_encode(251, 1, 1, 0))
            assert await answer(mavsdk, ("MISSION_REQUEST_INT",), 5.0) is not None
            doc = await stats_when(stats, lambda d: d["bridge"]["gcs_cmd_dropped_bad_signature"] >= 2)
    s, lx = link_stats(doc, strict), link_stats(doc, lax)
    assert not s["allow_unsigned"] and lx["allow_unsigned"]
    assert s["cmd_dropped_unsigned"] >= 1 and s["cmd_dropped_bad_signature"] >= 2 and s["cmd_signed"] >= 2, s
    assert lx["cmd_unchecked"] >= 1 and lx["cmd_dropped_unsigned"] == 0, lx
    assert doc["bridge"]["gcs_cmd_dropped_unsigned"] == s["cmd_dropped_unsigned"]


# -- a whole run: a vehicle that requires signing ---------------------------------------------------------------

SCENARIO = """
name = "bridge-signing"
description = "1 drone with a far waypoint: time for ground-station commands before the mission ends"
bridge = true

[[drones]]
id = 1
base = [0.0, 0.0, 0.0]

[mission]
cruise_speed_m_s = 3.0
takeoff_alt_m = 6.0
waypoints = [{ id = 1, position = [400.0, 0.0, 6.0] }]
"""


async def vehicle_ack(client: UdpClient, timeout_s: float) -> Any:
    with contextlib.suppress(TimeoutError):
        # Only the answer to this client: the onboard module's own mode commands are acknowledged too.
        return await client.recv(lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1
                                 and m.command == 176 and m.target_system == client.mav.srcSystem, timeout_s)
    return None


def set_rtl(client: UdpClient) -> bytes:
    stamp_now(client)
    frame = client.codec.encode(client.mav.command_long_encode(1, 1, 176, 0, float(1 | 128), *PX4_RTL, 0, 0, 0, 0))
    client.send_raw(frame)
    return frame


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_vehicle_commands_through_the_bridge_need_the_vehicles_key(tmp_path: Path) -> None:
    scenario = tmp_path / "bridge-signing.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    async with launch_fleet(str(scenario), out, speed="max", extra_args=[
            "--bridge-arg=--gcs=udpin://127.0.0.1:0", "--bridge-arg=--gcs-allow-unsigned=udpin://127.0.0.1:0"]) \
            as fleet:
        path = out / "bridge_ports.json"
        async with asyncio.timeout(90):
            while not path.exists():
                assert fleet.process.returncode is None, (out / "run.log").read_text()
                await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
        links = json.loads(path.read_text())["gcs"]
        strict = next(g["bound"][1] for g in links if not g["allow_unsigned"])
        lax = next(g["bound"][1] for g in links if g["allow_unsigned"])
        key = load_key(out / "keys" / "vehicle1.key")
        async with UdpClient(("127.0.0.1", strict)) as plain, UdpClient(("127.0.0.1", lax), sysid=253) as mavsdk, \
                UdpClient(("127.0.0.1", strict), sysid=254, signing=client_signing(key, 9)) as signer:
            # The vehicle's telemetry reaches every ground station.
            for c in (plain, mavsdk, signer):
                await c.recv(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 60)
            # Unsigned on a signed-only link: dropped at the bridge; the vehicle never hears it.
            set_rtl(plain)
            assert await vehicle_ack(plain, 3.0) is None
            # Unsigned on an allow-unsigned link: the bridge forwards it, the vehicle (signing required) drops it.
            set_rtl(mavsdk)
            assert await vehicle_ack(mavsdk, 3.0) is None
            doc = await stats_when(out / "bridge_stats.json",
                                   lambda d: d["bridge"]["gcs_cmd_unchecked"] >= 1
                                   and d["bridge"]["gcs_cmd_dropped_unsigned"] >= 1)
            assert link_stats(doc, strict)["cmd_dropped_unsigned"] >= 1
            heartbeat = await plain.recv(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 10)
            mode = ((heartbeat.custom_mode >> 16) & 0xFF, heartbeat.custom_mode >> 24)
            assert mode != (4, 5), f"an unsigned command was obeyed: {mode}"
            # Signed with vehicle 1's key: forwarded unchanged, the vehicle accepts it.
            for _ in range(3):  # as a ground station does: resend until acknowledged
                frame = set_rtl(signer)
                if (ack := await vehicle_ack(signer, 5.0)) is not None:
                    break
            assert ack is not None and ack.result == 0, ack
            # The same frame replayed: dropped at the bridge.
            signer.send_raw(frame)
            doc = await stats_when(out / "bridge_stats.json",
                                   lambda d: link_stats(d, strict)["cmd_dropped_bad_signature"] >= 1)
            assert link_stats(doc, strict)["cmd_signed"] >= 1
        took = await fleet.wait_for_event("takeover", drone=1, timeout_s=60)
        assert "rtl" in str(took.get("reason", "")).lower(), took
