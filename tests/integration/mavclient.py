"""A small asyncio MAVLink client for tests, on skybid's own codec (no mavutil, no blocking reads)."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator, Callable
from typing import Any, cast

from skybid.mavcodec import MavCodec, SigningConfig
from skybid.testing import FleetHandle


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, client: UdpClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.client.raw.append(data)
        for msg in self.client.codec.receive_datagram(data):
            self.client.queue.put_nowait(msg)


class UdpClient:
    """Sends to a vehicle's UDP port (udpout) and queues every decoded message it gets back."""

    def __init__(self, host_port: tuple[str, int], sysid: int = 245, compid: int = 190,
                 signing: SigningConfig | None = None) -> None:
        self.addr = host_port
        self.codec = MavCodec(sysid, compid, signing)
        self.queue: asyncio.Queue[Any] = asyncio.Queue()
        self.raw: list[bytes] = []
        self.transport: asyncio.DatagramTransport | None = None

    async def __aenter__(self) -> UdpClient:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), remote_addr=self.addr)
        self.transport = cast(asyncio.DatagramTransport, transport)
        self.send(self.codec.mav.heartbeat_encode(6, 8, 0, 0, 0, 3))
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self.transport is not None:
            self.transport.close()

    @property
    def mav(self) -> Any:
        return self.codec.mav

    def send(self, msg: Any) -> None:
        self.send_raw(self.codec.encode(msg))

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(data)

    async def recv(self, pred: Callable[[Any], bool], timeout_s: float = 5.0) -> Any:
        async with asyncio.timeout(timeout_s):
            while True:
                msg = await self.queue.get()
                if pred(msg):
                    return msg

    async def recv_type(self, name: str, timeout_s: float = 5.0, **fields: Any) -> Any:
        return await self.recv(lambda m: m.get_type() == name and all(getattr(m, k) == v for k, v in fields.items()),
                               timeout_s)

    async def messages(self) -> AsyncIterator[Any]:
        while True:
            yield await self.queue.get()

    async def command(self, target: int, command: int, *params: float, timeout_s: float = 3.0) -> int:
        """COMMAND_LONG with MAVSDK-like retries; returns MAV_RESULT."""
        p = [*params, *([0.0] * (7 - len(params)))]
        for attempt in range(4):
            self.send(self.mav.command_long_encode(target, 1, command, attempt, *p))
            with contextlib.suppress(TimeoutError):
                ack = await self.recv(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                                      timeout_s / 4)
                return int(ack.result)
        raise TimeoutError(f"no COMMAND_ACK for command {command}")

    def drain(self) -> None:
        while not self.queue.empty():
            self.queue.get_nowait()


async def bridge_port(fleet: FleetHandle, timeout_s: float = 90.0) -> int:
    """The bridge's udpin ground-station port of a ``skybid run --bridge`` (from its bridge_ports.json)."""
    path = fleet.out_dir / "bridge_ports.json"
    async with asyncio.timeout(timeout_s):
        while not path.exists():
            assert fleet.process.returncode is None, (fleet.out_dir / "run.log").read_text()
            await asyncio.sleep(0.05)  # polling a file the bridge writes once, bounded above
    doc = json.loads(path.read_text())
    return int(next(g["bound"][1] for g in doc["gcs"] if g["url"].startswith("udpin")))
