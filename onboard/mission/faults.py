"""A drone's share of a scenario's ``[faults]`` (``python -m onboard --inject-faults``; `skybid run` passes it).

* gossip loss and latency → the bus adapter's seeded `FaultConfig`;
* a ``kill`` failure → the process kills itself with SIGKILL once its vehicle's time reaches ``at_s`` (a
  crashed companion computer: no goodbye on the bus, the liveliness token vanishes with the TCP links);
* partitions → `PartitionView`: which peers this drone can hear at a given vehicle time;
* `log_link_events`: the link's losses, restorations and failsafe resumes as event lines (always on).

Faults are never read from a scenario unless asked for, so a field drone cannot inject them by accident.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from onboard.mission.events import EventLog
from onboard.vehicle.link import VehicleLink
from onboard.vehicle.link_events import ActionFinished, ActionKind, FailsafeResume, LinkLost, LinkRestored
from skybid.flavors import Flavor, mode_name
from skybid.scenario import FailureKind, Faults, Partition

if TYPE_CHECKING:  # zenoh and the gossip stack: imported when a fleet mission needs them, not for a circle
    from onboard.gossip.zenoh_bus import FaultConfig

KILL_POLL_S = 0.002  # wall seconds between looks at the vehicle clock (lockstep waits for our answers anyway)


def bus_faults(faults: Faults, drone_id: int) -> FaultConfig:
    g = faults.gossip
    from onboard.gossip.zenoh_bus import FaultConfig

    return FaultConfig(g.loss_frac, g.latency_s, g.jitter_s, faults.seed)


def bus_options(faults: Faults, drone_id: int, vehicle_time_s: Callable[[], float | None]) -> dict[str, Any]:
    """Keyword arguments of `onboard.gossip.zenoh_bus.open_bus` for a drone's gossip faults and partitions."""
    options: dict[str, Any] = {"faults": bus_faults(faults, drone_id)}
    if faults.partitions:
        view = PartitionView(drone_id, faults.partitions)
        options["hears"] = lambda sender: view.hears(sender, vehicle_time_s() or 0.0)
    return options


def kill_time_s(faults: Faults, drone_id: int) -> float | None:
    f = faults.failure_of(drone_id)
    return f.at_s if f is not None and f.kind is FailureKind.KILL else None


async def kill_at(vehicle_time_s: Callable[[], float | None], at_s: float,
                  announce: Callable[[float], None]) -> None:
    """SIGKILL this process once ``vehicle_time_s()`` reaches ``at_s``."""
    while True:
        t = vehicle_time_s()
        if t is not None and t >= at_s:
            announce(t)
            os.kill(os.getpid(), signal.SIGKILL)
        await asyncio.sleep(KILL_POLL_S)


class PartitionView:
    """Whom this drone hears under the scenario's partitions (pure: vehicle time in, answers out)."""

    def __init__(self, drone_id: int, partitions: tuple[Partition, ...]) -> None:
        self.drone_id = drone_id
        self.partitions = partitions

    def active(self, t_s: float) -> Partition | None:
        return next((p for p in self.partitions if p.start_s <= t_s < p.heal_s), None)

    def hears(self, sender: int, t_s: float) -> bool:
        p = self.active(t_s)
        return p is None or not p.separates(self.drone_id, sender, t_s)


async def log_link_events(link: VehicleLink, log: EventLog) -> None:
    """Log how the vehicle link rides out faults: losses, restorations and failsafe resumes."""
    async with contextlib.aclosing(link.events()) as events:
        async for ev in events:
            t = link.state.vehicle_time_s
            if isinstance(ev, LinkLost):
                log("link_lost", t, reason=ev.reason)
            elif isinstance(ev, LinkRestored):
                log("link_restored", t)
            elif isinstance(ev, FailsafeResume):
                flavor = link.flavor or Flavor.PX4
                log("failsafe_resume", t, mode=mode_name(flavor, ev.mode) if ev.mode else "?", reason=ev.reason)
            elif isinstance(ev, ActionFinished) and ev.kind is ActionKind.RESUME:
                log("resumed" if ev.ok else "resume_failed", t, detail=ev.detail)
