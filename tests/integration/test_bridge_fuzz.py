"""Malformed ground-station input is counted and dropped by the bridge, on UDP and TCP; it keeps serving."""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest

from skybid.mavcodec import MavCodec
from skybid.testing import stop_process

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


@asynccontextmanager
async def bridge(tmp_path: Path) -> AsyncIterator[tuple[dict[str, Any], Path]]:
    """A bridge on a mesh of its own (no drones): its ground-station side is what is under test."""
    ports, stats = tmp_path / "ports.json", tmp_path / "stats.json"
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "bridge.cli", "bridge", "--mission", "fuzz", "--gcs", "udpin://127.0.0.1:0",
        "--gcs", "tcpin://127.0.0.1:0", "--ports-file", str(ports), "--stats-file", str(stats), "--quiet",
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
    try:
        async with asyncio.timeout(60):  # a loaded 2-core machine can take seconds to import
            while not ports.exists():
                assert proc.returncode is None
                await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
        yield json.loads(ports.read_text()), stats
    finally:
        assert await stop_process(proc) == 0


def valid_request(codec: MavCodec) -> bytes:
    return codec.encode(codec.mav.mission_request_list_encode(251, 1, 0))


def garbage(rng: random.Random, good: bytes) -> list[bytes]:
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    return [
        bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))),  # noise
        good[: len(good) // 2],  # truncated
        bytes(bad_crc),  # bad CRC
        b"\xfd" + bytes(rng.randrange(256) for _ in range(40)),  # a marker and junk
        bytes(60_000),  # oversized
        b"\xfe\x05" + bytes(3),  # MAVLink 1 header, cut short
    ]


def fleet_answers(sock: socket.socket, timeout_s: float = 3.0) -> list[Any]:
    codec = MavCodec(255, 190)
    deadline = time.monotonic() + timeout_s
    out: list[Any] = []
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(65536)
        except TimeoutError:
            break
        out += [m for m in codec.receive_datagram(data) if m.get_type() == "MISSION_COUNT"]
        if out:
            break
    return out


async def _stats_when(path: Path, ready: Callable[[dict[str, Any]], bool], timeout_s: float = 15.0
                      ) -> dict[str, Any]:
    """The bridge's stats file once ``ready`` holds for it (bounded), else the last one read."""
    deadline = time.monotonic() + timeout_s
    stats: dict[str, Any] = {}
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, ValueError, KeyError):
            stats = json.loads(path.read_text())
            if ready(stats):
                break
        await asyncio.sleep(0.1)
    return stats


async def test_malformed_gcs_frames_are_counted_and_dropped(tmp_path: Path) -> None:
    rng = random.Random(7)
    gcs = MavCodec(255, 190)
    async with bridge(tmp_path) as (ports, stats_path):
        udp_port = next(g["bound"][1] for g in ports["gcs"] if g["url"].startswith("udpin"))
        tcp_port = next(g["bound"][1] for g in ports["gcs"] if g["url"].startswith("tcpin"))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for _ in range(50):
                for junk in garbage(rng, valid_request(gcs)):
                    sock.sendto(junk, ("127.0.0.1", udp_port))
            # A valid frame wrapped in garbage still gets through, and the fleet system still answers. It is
            # re-sent as a ground station would: the 3 MB burst can overflow the socket and drop a datagram.
            wrapped = b"\x00junk" + valid_request(gcs) + b"\xfd\x01"
            answered = False
            for _ in range(10):
                sock.sendto(wrapped, ("127.0.0.1", udp_port))
                if answered := bool(await asyncio.to_thread(fleet_answers, sock, 1.0)):
                    break
            assert answered, "no MISSION_COUNT after the fuzz"
        reader, writer = await asyncio.open_connection("127.0.0.1", tcp_port)
        for _ in range(20):
            for junk in garbage(rng, valid_request(gcs)):
                writer.write(junk)
        writer.write(valid_request(gcs) + valid_request(gcs))
        await writer.drain()
        codec, counts = MavCodec(255, 190), []
        async with asyncio.timeout(5):
            while not counts:
                counts = [m for m in codec.receive_data(await reader.read(65536)) if m.get_type() == "MISSION_COUNT"]
        writer.close()
        await writer.wait_closed()
        stats = await _stats_when(stats_path, lambda st: all(  # the file is rewritten once a second
            v["garbage"] > 0 for k, v in st["gcs"].items() if k.startswith(("udpin", "tcpin"))))
    udp = next(v for k, v in stats["gcs"].items() if k.startswith("udpin"))
    assert udp["garbage"] > 1000 and udp["bad_crc"] + udp["bad_header"] >= 50, udp
    assert stats["bridge"]["gcs_frames_in"] >= 1
