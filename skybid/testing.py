"""Test kit: start real skybid processes on free loopback ports and clean them up on every exit path.

``launch_world`` runs ``skybid sim`` as a child process (so what is tested is what users run), waits until
its endpoints exist and yields their addresses. It is the base of the pytest plugin.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import tempfile
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from pathlib import Path

STARTUP_TIMEOUT_S = 60.0


@dataclass(frozen=True, slots=True)
class VehicleEndpoint:
    sysid: int
    flavor: str
    udp: str  # host:port
    tcp: str | None

    @property
    def mavsdk_url(self) -> str:
        return f"udpout://{self.udp}"

    @property
    def pymavlink_url(self) -> str:
        return f"udpout:{self.udp}"

    @property
    def host_port(self) -> tuple[str, int]:
        host, port = self.udp.rsplit(":", 1)
        return host, int(port)


@dataclass(slots=True)
class WorldHandle:
    process: asyncio.subprocess.Process
    vehicles: list[VehicleEndpoint]
    log_path: Path
    final_log: str | None = None  # kept when the process has stopped and its folder is gone

    def log(self) -> str:
        if self.final_log is not None:
            return self.final_log
        return self.log_path.read_text(errors="replace")


class LaunchError(RuntimeError):
    """A skybid process did not come up; the message carries its log."""


async def _wait_for_file(path: Path, proc: asyncio.subprocess.Process, log_path: Path, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not path.exists():
            if proc.returncode is not None:
                raise LaunchError(f"skybid sim exited with {proc.returncode}:\n{log_path.read_text()}")
            await asyncio.sleep(0.02)  # polling a condition, bounded by the timeout above


@contextlib.asynccontextmanager
async def launch_world(vehicles: int = 1, flavor: str = "px4", speed: str = "1", *,
                       extra_args: Sequence[str] = (), tcp: bool = False) -> AsyncIterator[WorldHandle]:
    """Run ``skybid sim`` with ``vehicles`` vehicles on free ports; yield their endpoints."""
    with tempfile.TemporaryDirectory(prefix="skybid-world-") as tmp:
        ports = Path(tmp) / "ports.json"
        log_path = Path(tmp) / "sim.log"
        args = [sys.executable, "-m", "simvehicle", "--port", "0", "--ports-file", str(ports),
                "--speed", speed, "--flavor", flavor, *extra_args]
        if "--scenario" not in extra_args:
            args += ["--vehicles", str(vehicles)]
        if tcp:
            args += ["--tcp", "--tcp-port", "0"]
        with open(log_path, "wb") as log:
            proc = await asyncio.create_subprocess_exec(*args, stdout=log, stderr=log, stdin=asyncio.subprocess.DEVNULL,
                                                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
        handle: WorldHandle | None = None
        try:
            await _wait_for_file(ports, proc, log_path, STARTUP_TIMEOUT_S)
            doc = json.loads(ports.read_text())
            eps = [VehicleEndpoint(v["sysid"], v["flavor"], v["udp"], v.get("tcp")) for v in doc["vehicles"]]
            handle = WorldHandle(proc, eps, log_path)
            yield handle
        finally:
            await stop_process(proc)
            if handle is not None:
                handle.final_log = log_path.read_text(errors="replace")


async def stop_process(proc: asyncio.subprocess.Process, timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            async with asyncio.timeout(timeout_s):
                await proc.wait()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    assert proc.returncode is not None
    return proc.returncode
