"""Test kit: start real skybid processes on free loopback ports and clean them up on every exit path.

``launch_world`` runs ``skybid sim`` as a child process (so what is tested is what users run), waits until
its endpoints exist and yields their addresses. ``launch_fleet`` runs a whole ``skybid run`` (world, one
onboard process per drone, zenoh mesh) and lets a test wait for the drones' events and the run's result.
The ``assert_*`` helpers check a result; ``read_tlog`` reads a vehicle's log. The pytest plugin
(`skybid.pytest_plugin`) wraps these as fixtures. This module is a test kit, not a core: it starts processes.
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
from typing import Any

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


# -- fleets ---------------------------------------------------------------------------------------------------

@dataclass(slots=True)
class FleetHandle:
    """A running ``skybid run``: wait for drones' events while it flies, then for its result."""

    process: asyncio.subprocess.Process
    out_dir: Path
    scenario: str

    def events(self) -> list[dict[str, Any]]:
        """Every event the drones logged so far (``t_s``, ``drone``, ``event``, fields), in file order."""
        out: list[dict[str, Any]] = []
        for path in sorted(self.out_dir.glob("drone*/events.jsonl")):
            for line in path.read_text().splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    out.append(json.loads(line))
        return out

    async def wait_for_event(self, event: str, drone: int | None = None, timeout_s: float = 120.0,
                             **fields: Any) -> dict[str, Any]:
        """The first event named ``event`` (of ``drone``, with these field values) once it has happened."""
        async with asyncio.timeout(timeout_s):
            while True:
                for e in self.events():
                    if e.get("event") == event and (drone is None or e.get("drone") == drone) and all(
                            e.get(k) == v for k, v in fields.items()):
                        return e
                if self.process.returncode is not None:
                    raise LaunchError(f"the run ended without a {event!r} event (exit {self.process.returncode})")
                await asyncio.sleep(0.05)  # polling files the drones append to, bounded by the timeout

    async def result(self, timeout_s: float = 600.0) -> dict[str, Any]:
        """Wait for the run to end and return its ``result.json``."""
        async with asyncio.timeout(timeout_s):
            await self.process.wait()
        path = self.out_dir / "result.json"
        if not path.exists():
            raise LaunchError(f"skybid run exited with {self.process.returncode} and wrote no result.json")
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc


@contextlib.asynccontextmanager
async def launch_fleet(scenario: str, out_dir: Path, *, speed: str = "max", controller: str | None = None,
                       flavor: str | None = None, extra_args: Sequence[str] = ()) -> AsyncIterator[FleetHandle]:
    """Run ``skybid run SCENARIO`` (world + one onboard process per drone + zenoh mesh) into ``out_dir``."""
    args = [sys.executable, "-m", "bridge.cli", "run", scenario, "--out", str(out_dir), "--speed", speed, "--quiet"]
    if controller:
        args += ["--controller", controller]
    if flavor:
        args += ["--flavor", flavor]
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "run.log", "wb") as log:
        proc = await asyncio.create_subprocess_exec(*args, *extra_args, stdout=log, stderr=log,
                                                    stdin=asyncio.subprocess.DEVNULL,
                                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        yield FleetHandle(proc, out_dir, scenario)
    finally:
        # SIGTERM lets the launcher stop its children; it has a bounded shutdown of its own.
        await stop_process(proc, timeout_s=30.0)


# -- assertions over results and logs ---------------------------------------------------------------------------

def assert_mission_completed(result: dict[str, Any]) -> None:
    """Every waypoint visited, everyone landed, no collision, no depleted battery."""
    assert result.get("completed"), f"mission not completed: {_summary(result)}"


def assert_no_collision(result: dict[str, Any]) -> None:
    assert result.get("collisions", 0) == 0, f"collisions: {result.get('collision_events')}"


def assert_all_visited(result: dict[str, Any]) -> None:
    missing = [w["id"] for w in result.get("waypoints", []) if w.get("visited_by") is None]
    assert not missing, f"waypoints never visited: {missing}"


def assert_separation_kept(result: dict[str, Any], min_m: float) -> None:
    sep = result.get("min_separation_m")
    assert sep is None or sep >= min_m, f"drones came {sep} m apart (< {min_m} m)"


def assert_charge_never_below(result: dict[str, Any], min_soc_frac: float) -> None:
    low = {d["id"]: d["min_soc"] for d in result.get("drones", []) if d.get("min_soc") is not None
           and d["min_soc"] < min_soc_frac}
    assert not low, f"charge fell below {min_soc_frac:.0%}: {low}"


def _summary(result: dict[str, Any]) -> str:
    keys = ("scenario", "completed", "collisions", "depleted", "exit_codes", "out_dir")
    return ", ".join(f"{k}={result.get(k)}" for k in keys)


def read_tlog(path: Path) -> list[tuple[float, Any]]:
    """Messages of a ``.tlog`` as (unix time s, pymavlink message), in order."""
    from skybid.mavcodec import MavCodec

    data = path.read_bytes()
    codec = MavCodec(255, 190)
    out: list[tuple[float, Any]] = []
    i = 0
    while i + 8 < len(data):
        stamp = int.from_bytes(data[i:i + 8], "big") / 1e6
        i += 8
        length = (12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)) if data[i] == 0xFD else 8 + data[i + 1]
        for msg in codec.receive_datagram(data[i:i + length]):
            out.append((stamp, msg))
        i += length
    return out
