"""One real autopilot per drone for a run (adapter: processes, sockets, files): start them in run directories
of their own (``OUT/droneN/autopilot``), wait until each is ready, hand the onboard processes their URLs, record
telemetry, and stop everything on every exit path (the context manager's ``finally``; the processes also die
with the launcher, `sitl.start_sitl`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import time
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skybid.scenario import Scenario

from . import arducopter, px4
from .ground import GroundLink, TraceWriter
from .plan import VehiclePlan, vehicle_plans
from .sitl import AutopilotError, AutopilotKind, SitlProcess, TcpRelay, UdpRelay, namespaces_available, start_sitl

READY_TIMEOUT_S = 120.0  # wall seconds for boot to ready (ArduCopter needs ~40 s of its own time for its EKF)


@dataclass(slots=True)
class AutopilotVehicle:
    plan: VehiclePlan
    process: SitlProcess
    ground: GroundLink
    relay: UdpRelay | TcpRelay | None = None
    url: str = ""
    started_wall_s: float = 0.0
    ready_wall_s: float | None = None  # wall seconds from start to ready
    ready_vehicle_s: float | None = None  # the autopilot's own time at ready

    def summary(self) -> dict[str, Any]:
        s = self.ground.state
        return {"drone": self.plan.drone_id, "pid": self.process.proc.pid, "run_dir": str(self.process.run_dir),
                "isolated": self.process.netns_pid is not None, "url": self.url,
                "ready_wall_s": None if self.ready_wall_s is None else round(self.ready_wall_s, 2),
                "ready_vehicle_s": None if self.ready_vehicle_s is None else round(self.ready_vehicle_s, 2),
                "exit_code": self.process.proc.returncode, "battery_swaps": s.swaps, "depleted": s.depleted,
                "max_heartbeat_gap_s": round(s.max_heartbeat_gap_s, 3),
                "params": dict(self.plan.params),
                "relay": None if self.relay is None else {"to_vehicle": self.relay.stats.to_vehicle,
                                                          "from_vehicle": self.relay.stats.from_vehicle,
                                                          "dropped": self.relay.stats.dropped}}


@dataclass(slots=True)
class AutopilotFleet:
    kind: AutopilotKind
    binary: Path
    speedup: float
    vehicles: dict[int, AutopilotVehicle] = field(default_factory=dict)

    @property
    def urls(self) -> dict[int, str]:
        return {k: v.url for k, v in self.vehicles.items()}

    def summary(self) -> dict[str, Any]:
        return {"autopilot": self.kind.value, "binary": str(self.binary), "speedup": self.speedup,
                "vehicles": [v.summary() for v in self.vehicles.values()]}


async def _start_one(kind: AutopilotKind, binary: Path, plan: VehiclePlan, run_dir: Path, isolated: bool,
                     env: Mapping[str, str]) -> SitlProcess:
    run_dir.mkdir(parents=True, exist_ok=True)
    if kind is AutopilotKind.ARDUCOPTER:
        (run_dir / arducopter.PARAM_FILE).write_text(arducopter.param_file_text(plan))
        return await start_sitl(plan.drone_id, arducopter.command(binary, plan, run_dir.resolve()), run_dir,
                                dict(env), isolated)
    rootfs = px4.prepare_rundir(binary, run_dir)
    return await start_sitl(plan.drone_id, px4.command(run_dir.resolve(), plan), run_dir,
                            px4.environment(plan, dict(env)), isolated, workdir=rootfs.name)


async def _connect(kind: AutopilotKind, v: AutopilotVehicle) -> None:
    pid, plan = v.process.netns_pid, v.plan
    if kind is AutopilotKind.ARDUCOPTER:
        await v.ground.open_tcp(pid, arducopter.ground_port(plan))
        if pid is None:
            v.url = f"tcp://127.0.0.1:{arducopter.onboard_port(plan)}"
        else:
            relay = TcpRelay(pid, arducopter.onboard_port(plan))
            await relay.start()
            v.relay, v.url = relay, f"tcp://127.0.0.1:{relay.port}"
    else:
        target, listen = px4.gcs_ports(plan)
        await v.ground.open_udp(pid, target, listen)
        api_target, api_listen = px4.api_ports(plan)
        udp = UdpRelay(pid, api_target, api_listen)
        await udp.start()
        v.relay, v.url = udp, f"tcp://127.0.0.1:{udp.port}"
    v.ground.start()


async def _until_ready(v: AutopilotVehicle, timeout_s: float) -> None:
    waiter = asyncio.ensure_future(v.ground.wait_ready(timeout_s))
    died = asyncio.ensure_future(v.process.proc.wait())
    try:
        await asyncio.wait({waiter, died}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        died.cancel()
    if not waiter.done():
        waiter.cancel()
        raise AutopilotError(f"drone {v.plan.drone_id}: the autopilot exited with {v.process.proc.returncode} "
                             f"while starting; see {v.process.log_path}")
    waiter.result()
    v.ready_wall_s = time.monotonic() - v.started_wall_s
    v.ready_vehicle_s = v.ground.state.vehicle_s


def _switch_off_unused_streams(v: AutopilotVehicle) -> None:
    for frame in v.ground.switch_off_frames(px4.UNUSED_STREAMS):
        v.ground.send(frame)
    if isinstance(v.relay, UdpRelay):
        for frame in v.ground.switch_off_frames(px4.UNUSED_STREAMS):
            v.relay.send_to_vehicle(frame)


@contextlib.asynccontextmanager
async def autopilot_fleet(kind: AutopilotKind, scenario: Scenario, out: Path, binary: Path, speedup: float,
                          ready_timeout_s: float = READY_TIMEOUT_S,
                          env: Mapping[str, str] | None = None) -> AsyncIterator[AutopilotFleet]:
    """Start, connect and wait for one autopilot per drone of ``scenario``; stop them all on exit. Writes
    ``OUT/trace.csv`` (telemetry) and ``OUT/autopilots.json`` (what was started, boot times, swaps)."""
    isolated = namespaces_available()
    if not isolated and kind is AutopilotKind.PX4:
        raise AutopilotError("PX4 SITL runs only in namespaces of its own (its /tmp lock files and UDP ports are "
                             "fixed): run as root with unshare, ip and mount available")
    fleet = AutopilotFleet(kind, binary, speedup)
    base_env = dict(os.environ if env is None else env)
    out.mkdir(parents=True, exist_ok=True)
    trace_file = open(out / "trace.csv", "w", newline="")  # noqa: SIM115  (closed in the finally below)
    trace = TraceWriter(trace_file)
    try:
        for plan in vehicle_plans(kind, scenario, speedup, isolated):
            t0 = time.monotonic()
            proc = await _start_one(kind, binary, plan, out / f"drone{plan.drone_id}" / "autopilot", isolated,
                                    base_env)
            ground = GroundLink(kind, plan.drone_id, scenario.origin, trace)
            ground.status_log = open(proc.run_dir / "statustext.log", "w")  # noqa: SIM115  (closed by ground.close)
            fleet.vehicles[plan.drone_id] = AutopilotVehicle(plan, proc, ground, started_wall_s=t0)
        for v in fleet.vehicles.values():
            await _connect(kind, v)
        await asyncio.gather(*(_until_ready(v, ready_timeout_s) for v in fleet.vehicles.values()))
        if kind is AutopilotKind.PX4:
            for v in fleet.vehicles.values():
                _switch_off_unused_streams(v)
        yield fleet
    finally:
        for v in fleet.vehicles.values():
            await v.ground.close()
            if v.relay is not None:
                v.relay.close()
        for v in fleet.vehicles.values():
            await v.process.stop()
        trace_file.close()
        (out / "autopilots.json").write_text(json.dumps(fleet.summary(), indent=2))
