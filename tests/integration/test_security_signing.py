"""MAVLink 2 signing between skybid's own parts: on by default in ``skybid run`` (a fresh owner-only key per
vehicle and run), and every unsigned, wrongly signed or replayed frame rejected and counted, on the vehicle's
port and on the onboard link's input; plus fuzzing of the onboard link input over real UDP."""

from __future__ import annotations

import asyncio
import json
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from bridge.launcher import RunRequest, run
from onboard.vehicle.link import open_link, signing_from_key_file
from onboard.vehicle.link_config import LinkConfig
from skybid.mavcodec import Drop, MavCodec, SigningConfig, signing_timestamp
from skybid.signing import load_key, write_run_keys
from skybid.testing import launch_world
from tests.integration.mavclient import UdpClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SMALL = """
name = "sign-small"
seed = 3
[[drones]]
id = 1
base = [0.0, -2.0, 0.0]
[[drones]]
id = 2
base = [0.0, 2.0, 0.0]
[mission]
takeoff_alt_m = 5.0
waypoints = [{ id = 1, position = [8.0, -4.0, 5.0] }, { id = 2, position = [8.0, 4.0, 5.0] }]
"""

REQUEST_AUTOPILOT_CAPABILITIES = 520


def _signed(frame: bytes) -> bool:
    return frame[0] == 0xFD and bool(frame[2] & 0x01)


def _tlog_frames(path: Path) -> list[bytes]:
    """Frames of a .tlog (8-byte timestamp, then the frame), decoded by our codec's framing rules."""
    data = path.read_bytes()
    out, i = [], 0
    while i + 8 < len(data):
        start = i + 8
        if data[start] != 0xFD:
            break
        n = 12 + data[start + 1] + (13 if data[start + 2] & 1 else 0)
        out.append(data[start:start + n])
        i = start + n
    return out


async def test_skybid_run_signs_by_default_with_owner_only_keys(tmp_path: Path) -> None:
    scenario = tmp_path / "small.toml"
    scenario.write_text(SMALL)
    result = await run(RunRequest(str(scenario), out_dir=tmp_path / "run", quiet=True))
    assert result["completed"], result
    keys = tmp_path / "run" / "keys"
    assert keys.stat().st_mode & 0o077 == 0, "the key folder must be owner-only"
    files = sorted(keys.iterdir())
    assert [f.name for f in files] == ["vehicle1.key", "vehicle2.key"]
    assert all(f.stat().st_mode & 0o077 == 0 for f in files)
    assert load_key(files[0]) != load_key(files[1]), "a key per vehicle"
    # Both directions signed (the tlog records what the vehicle sent and received), nothing rejected.
    frames = _tlog_frames(tmp_path / "run" / "vehicle1.tlog")
    assert len(frames) > 100 and all(_signed(f) for f in frames)
    assert {f[5] for f in frames} >= {1}  # the vehicle's own frames ...
    assert any(f[6] == 191 for f in frames)  # ... and the onboard module's (compid 191)
    for counters in result["mavlink"].values():
        assert counters["unsigned"] == 0 and counters["bad_signature"] == 0 and counters["frames_ok"] > 100


async def test_no_signing_flies_unsigned(tmp_path: Path) -> None:
    scenario = tmp_path / "small.toml"
    scenario.write_text(SMALL)
    result = await run(RunRequest(str(scenario), out_dir=tmp_path / "run", quiet=True, signing=False))
    assert result["completed"], result
    assert not (tmp_path / "run" / "keys").exists()
    assert not any(_signed(f) for f in _tlog_frames(tmp_path / "run" / "vehicle1.tlog"))


async def test_vehicle_rejects_and_counts_unsigned_wrong_key_and_replayed_commands(tmp_path: Path) -> None:
    key_file = write_run_keys(tmp_path / "keys", [1])[1]
    key = load_key(key_file)
    events = tmp_path / "events.jsonl"
    args = ["--signing-key", f"1={key_file}", "--require-signing", "--events-file", str(events)]
    ts = signing_timestamp(1.8e9)
    async with launch_world(1, "px4", "4", extra_args=args) as world:
        hp = world.vehicles[0].host_port
        async with UdpClient(hp, 245, 190) as unsigned, \
                UdpClient(hp, 246, 190, SigningConfig(os.urandom(32), initial_timestamp=ts)) as wrong, \
                UdpClient(hp, 247, 190, SigningConfig(key, initial_timestamp=ts)) as right:
            assert (await right.recv_type("HEARTBEAT", 5)).get_signed()
            for client in (unsigned, wrong):
                for _ in range(3):
                    client.send(client.mav.command_long_encode(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1,
                                                               0, 0, 0, 0, 0, 0))
            frame = right.codec.encode(right.mav.command_long_encode(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1,
                                                                     0, 0, 0, 0, 0, 0))
            right.send_raw(frame)
            ack = await right.recv_type("COMMAND_ACK", 5, command=REQUEST_AUTOPILOT_CAPABILITIES)
            assert ack.result == 0 and ack.target_system == 247
            for _ in range(3):
                right.send_raw(frame)  # a replay: same stream, same timestamp
            right.send(right.mav.command_long_encode(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0))
            await right.recv_type("COMMAND_ACK", 5, command=REQUEST_AUTOPILOT_CAPABILITIES)
            # Nobody without the key got an answer.
            for client in (unsigned, wrong):
                assert not any(m.get_type() == "COMMAND_ACK" and m.target_system == client.codec.mav.srcSystem
                               for m in _drain(client))
    counters = _mavlink_counters(events)["1"]
    assert counters["unsigned"] >= 3 + 1  # the unsigned client's commands and its HEARTBEAT
    assert counters["bad_signature"] >= 3 + 1 + 3  # wrong key (commands + HEARTBEAT) and the three replays


def _drain(client: UdpClient) -> list[Any]:
    out = []
    while not client.queue.empty():
        out.append(client.queue.get_nowait())
    return out


def _mavlink_counters(events: Path) -> dict[str, dict[str, int]]:
    docs = [json.loads(line) for line in events.read_text().splitlines()]
    last = [d for d in docs if d["event"] == "mavlink"]
    assert last, docs[-3:]
    counters: dict[str, dict[str, int]] = last[-1]["vehicles"]
    return counters


async def _until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.005)  # polling a counter, bounded above


class FakeVehicle(asyncio.DatagramProtocol):
    """A bare UDP 'autopilot' (sysid 1) that answers the onboard link with whatever a test sends."""

    def __init__(self, key: bytes) -> None:
        self.codec = MavCodec(1, 1, SigningConfig(key, initial_timestamp=signing_timestamp(1.8e9)))
        self.peer: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.heard = asyncio.Event()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.peer is None:
            self.peer = addr
            self.send(self.heartbeat())  # the link's first frame: answer as an autopilot would
        self.heard.set()

    def send(self, data: bytes) -> None:
        assert self.transport is not None and self.peer is not None
        self.transport.sendto(data, self.peer)

    def heartbeat(self, codec: MavCodec | None = None) -> bytes:
        c = codec or self.codec
        return c.encode(c.mav.heartbeat_encode(2, 12, 0x81, 0, 4, 3))  # quadrotor, PX4, custom mode, armed bit off


async def test_onboard_link_counts_and_drops_hostile_vehicle_input(tmp_path: Path) -> None:
    """Random, truncated, bad-CRC, oversized, unsigned, wrong-key and replayed frames at the onboard link's
    port: each is counted by cause and dropped; the link keeps working on the genuine frames."""
    key_file = write_run_keys(tmp_path / "keys", [1])[1]
    key = load_key(key_file)
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    transport, vehicle = await loop.create_datagram_endpoint(lambda: FakeVehicle(key), sock=sock)
    port = sock.getsockname()[1]
    try:
        async with open_link(f"udpout://127.0.0.1:{port}", LinkConfig(signing=signing_from_key_file(key_file)),
                             connect_timeout_s=10.0) as link:
            genuine = vehicle.heartbeat()
            ok_before = link.stats.codec.frames_ok
            vehicle.send(genuine)
            await _until(lambda: link.stats.codec.frames_ok > ok_before)
            before = dict(link.stats.codec.dropped)
            ok_before = link.stats.codec.frames_ok
            unsigned = vehicle.heartbeat(MavCodec(1, 1))
            wrong = vehicle.heartbeat(MavCodec(1, 1, SigningConfig(os.urandom(32),
                                                                   initial_timestamp=signing_timestamp(1.8e9))))
            bad_crc = bytearray(vehicle.heartbeat())
            bad_crc[12] ^= 0x55  # a payload byte: the CRC no longer matches
            rng = np.random.default_rng(11)
            hostile: list[bytes] = [unsigned, wrong, genuine, bytes(bad_crc), genuine[:7], genuine[:-3],
                                    b"\xfd\xff\x00" + rng.bytes(60_000)]  # oversized: a length the datagram lacks
            hostile += [rng.bytes(int(rng.integers(1, 400))) for _ in range(200)]
            for data in hostile:
                vehicle.send(data)
                await asyncio.sleep(0)  # let the link read it: one loop, and a flood would overflow the socket
            marker = vehicle.heartbeat()
            vehicle.send(marker)
            await _until(lambda: link.stats.codec.frames_ok > ok_before)  # in order: everything before is in
            after = link.stats.codec.dropped
            assert after[Drop.UNSIGNED] - before[Drop.UNSIGNED] >= 1
            assert after[Drop.BAD_SIGNATURE] - before[Drop.BAD_SIGNATURE] >= 2  # wrong key and the replay
            assert after[Drop.BAD_CRC] - before[Drop.BAD_CRC] >= 1
            assert after[Drop.BAD_HEADER] - before[Drop.BAD_HEADER] >= 2  # truncated and oversized
            assert after[Drop.GARBAGE] - before[Drop.GARBAGE] > 1000
            # Only the marker got through after the first genuine frame (the replay of it did not).
            assert link.stats.codec.frames_ok == ok_before + 1
            assert link.sysid == 1
    finally:
        transport.close()


async def test_pymavlink_clients_need_the_vehicles_key(tmp_path: Path) -> None:
    """The same with pymavlink's own connection objects (mavutil), as a third-party GCS script would use."""
    from pymavlink import mavutil

    key_file = write_run_keys(tmp_path / "keys", [1])[1]
    key = load_key(key_file)
    events = tmp_path / "events.jsonl"
    args = ["--signing-key", f"1={key_file}", "--require-signing", "--events-file", str(events)]
    async with launch_world(1, "px4", "4", extra_args=args) as world:
        url = world.vehicles[0].pymavlink_url

        def attempt(signing_key: bytes | None, sysid: int) -> bool:
            conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=190, dialect="common")
            try:
                if signing_key is not None:
                    conn.setup_signing(signing_key, sign_outgoing=True, initial_timestamp=signing_timestamp(1.8e9))
                for _ in range(3):
                    conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                    conn.mav.command_long_send(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0)
                    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                    if ack is not None and ack.target_system == sysid:
                        return True
                return False
            finally:
                conn.close()

        assert not await asyncio.to_thread(attempt, None, 241)
        assert not await asyncio.to_thread(attempt, os.urandom(32), 242)
        assert await asyncio.to_thread(attempt, key, 243)
    counters = _mavlink_counters(events)["1"]
    assert counters["unsigned"] >= 6 and counters["bad_signature"] >= 6, counters
