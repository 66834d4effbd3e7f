"""A scenario's faults applied to a running simulation (assembly, no I/O): link faults on every vehicle's
MAVLink server, and scripted failures (``motors_off``) on the world's clock; plus the per-vehicle counters
(link losses, codec drops) the run reports at its end.

The link faults themselves (seeded, on vehicle time, lockstep-safe) are `simvehicle.mavlink.link_faults`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from simvehicle.mavlink.link_faults import LinkFaultInjector
from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import Collision, World
from skybid.scenario import FailureKind, Faults

log = logging.getLogger(__name__)


class _Recorder(Protocol):
    def event(self, name: str, /, **fields: Any) -> None: ...


TickHook = Callable[[list[Collision]], None]


def install(faults: Faults, world: World, servers: Sequence[VehicleServer], recorder: _Recorder | None,
            chained: TickHook | None) -> TickHook:
    """Apply a scenario's faults to a world: link faults on the servers, and a tick hook (returned; it calls
    ``chained`` after its own work) that stops the motors of ``motors_off`` failures at their time."""
    for server in servers:
        spec = faults.link_of(server.sysid)
        if spec is not None and spec.active:
            server.link_fault = LinkFaultInjector(spec, faults.seed)
    pending = sorted((f.at_s, f.drone_id) for f in faults.failures
                     if f.kind is FailureKind.MOTORS_OFF and f.drone_id in world.by_sysid)

    def on_tick(collisions: list[Collision]) -> None:
        while pending and world.t_s >= pending[0][0] - 1e-9:
            _, sysid = pending.pop(0)
            world.kill_motors(sysid)
            # What a failure detector does (PX4 flight termination): the motors stay off and the vehicle
            # reports itself disarmed, so its companion sees an uncommanded disarm and gives up its tasks.
            world.by_sysid[sysid].autopilot.disarm(world.t_s, force=True)
            log.warning("fault: vehicle %d motors off at t=%.2f s", sysid, world.t_s)
            if recorder is not None:
                recorder.event("motors_off", sysid=sysid)
        if chained is not None:
            chained(collisions)

    return on_tick


def link_stats(servers: Sequence[VehicleServer]) -> dict[str, dict[str, int]]:
    return {str(s.sysid): s.link_fault.stats.as_dict() for s in servers if s.link_fault is not None}


def codec_stats(servers: Sequence[VehicleServer]) -> dict[str, dict[str, int]]:
    """Per vehicle, its codecs' counters summed over channels (frames ok/sent, drops by cause)."""
    out: dict[str, dict[str, int]] = {}
    for s in servers:
        total: dict[str, int] = {}
        for ch in s.channels.values():
            for k, v in ch.codec.stats.as_dict().items():
                total[k] = total.get(k, 0) + v
        out[str(s.sysid)] = total
    return out
