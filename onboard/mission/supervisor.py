"""The field daemon's supervision (adapter): stop, crash and operator takeover around a mission runner.

Theory of operation
-------------------
`supervise` runs the mission as a child task and waits for the first of three things:

* **the mission ends** (done, or it raised): a crash is handled like a stop, then re-raised;
* **a stop is requested** (SIGTERM/SIGINT set ``stop``): the mission task is cancelled, which ends its
  ``link.samples()`` loop, so the link core answers the vehicle with hold-here setpoints from then on;
  the vehicle is handed back to the autopilot (`hand_back`: hold, brake, RTL or land, per flavour), the
  remaining tasks are given to the fleet (``Yielding.leave_fleet``) and the caller closes zenoh;
* **an operator takes over** (`OperatorTakeover` from the link: a mode change away from OFFBOARD/GUIDED, RTL or
  land from a GCS, RC override, a disarm): the mission task is cancelled at once, nothing is commanded, the
  tasks go to the fleet and the drone stays yielded (`stay_yielded`) until the vehicle is disarmed or a stop
  is requested.

The parent task is never cancelled itself, so every clean-up step can still await (bounded by wall time).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Protocol

from onboard.mission.events import EventLog
from onboard.mission.options import ExitAction, FleetUnreachableError, exit_mode
from onboard.vehicle.link import VehicleLink
from onboard.vehicle.link_errors import LinkError
from onboard.vehicle.link_events import OperatorTakeover
from onboard.vehicle.telemetry import LandedState
from skybid.flavors import Flavor, FlightMode, mode_name

HAND_BACK_WALL_S = 15.0  # wall seconds the hand-back may take before we give up and exit anyway
TAKEOVER_RACE_S = 0.2  # wall seconds to let a queued takeover event win over the action error it caused
YIELD_REPORT_S = 0.05  # wall seconds between pose reports while yielded (20 Hz, as when flying)


class Outcome(enum.Enum):
    COMPLETED = "completed"
    STOPPED = "stopped"
    TAKEOVER = "takeover"


@dataclass(frozen=True, slots=True)
class Supervised:
    outcome: Outcome
    detail: str = ""
    result: Any = None  # what the mission returned (COMPLETED only)


class Yielding(Protocol):
    """What the supervisor needs from a mission runner besides its coroutine."""

    async def leave_fleet(self, reason: str) -> None:
        """Give this drone's remaining tasks to the fleet and leave the allocation."""

    def report_yielded(self) -> None:
        """Publish the vehicle's pose while someone else flies it (other drones' barriers need it)."""


#: Modes in which the vehicle follows our setpoints (or is about to): only then does it need an exit mode.
_OURS = frozenset({FlightMode.OFFBOARD, None})


async def hand_back(link: VehicleLink, action: ExitAction, log: EventLog) -> None:
    """Leave the vehicle to its autopilot: airborne under our control (OFFBOARD/GUIDED) -> ``action``'s mode;
    armed on the ground -> disarm; in any other mode the autopilot already flies it and it is left alone.

    Bounded by ``HAND_BACK_WALL_S``; a failure is logged, never raised (the daemon is exiting anyway).
    """
    state = link.state
    flavor = link.flavor or Flavor.PX4
    t = state.vehicle_time_s
    if not state.armed:
        log("hand_back", t, action="none", reason="disarmed")
        return
    if state.mode not in _OURS and state.landed_state is not LandedState.ON_GROUND:
        # Already the autopilot's (landing or returning as we asked, a failsafe, the take-off climb ending in
        # a hold): changing it now would, e.g., stop a landing in mid-air.
        log("hand_back", t, action="none", mode=mode_name(flavor, state.mode) if state.mode else "?",
            reason="the autopilot is flying it")
        return
    try:
        async with asyncio.timeout(HAND_BACK_WALL_S):
            if state.landed_state is LandedState.ON_GROUND:
                await link.disarm()
                log("hand_back", link.state.vehicle_time_s, action="disarm", reason="on the ground")
                return
            mode = exit_mode(flavor, action)
            await link.set_mode(mode)
            log("hand_back", link.state.vehicle_time_s, action=action.value, mode=mode_name(flavor, mode))
    except (TimeoutError, LinkError) as err:
        log("hand_back_failed", link.state.vehicle_time_s, action=action.value, reason=str(err) or "timeout")


async def _next_takeover(link: VehicleLink) -> OperatorTakeover | None:
    async with contextlib.aclosing(link.events()) as events:
        async for ev in events:
            if isinstance(ev, OperatorTakeover):
                return ev
    return None  # the link closed


async def stay_yielded(link: VehicleLink, runner: Yielding, stop: asyncio.Event) -> str:
    """Until the vehicle is disarmed (the operator landed it) or a stop is requested; why it ended."""
    while not stop.is_set():
        if not link.state.armed:
            return "disarmed"
        runner.report_yielded()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(YIELD_REPORT_S):
                await stop.wait()
    return "stop requested"


async def _finish(task: asyncio.Task[Any]) -> None:
    """Cancel ``task`` and wait for it to unwind (its own exception, if any, is the supervisor's to log)."""
    task.cancel()
    with contextlib.suppress(BaseException):
        await task


async def supervise(mission: Coroutine[Any, Any, Any], link: VehicleLink, runner: Yielding | None,
                    stop: asyncio.Event, on_exit: ExitAction, log: EventLog,
                    after_stop: Callable[[], Awaitable[None]] | None = None) -> Supervised:
    """Run ``mission`` until it ends, ``stop`` is set or an operator takes over (see the module notes).

    Raises whatever the mission raised, after the vehicle was handed back and the tasks released.
    """
    task = asyncio.create_task(mission, name="skybid-mission")
    takeover = asyncio.create_task(_next_takeover(link), name="skybid-takeover-watch")
    stopped = asyncio.create_task(stop.wait(), name="skybid-stop-wait")
    try:
        await asyncio.wait({task, takeover, stopped}, return_when=asyncio.FIRST_COMPLETED)
        if task.done() and not task.cancelled() and isinstance(task.exception(), LinkError):
            # A takeover also cancels the action the mission was awaiting, so the mission fails in the same
            # instant; the takeover event is already queued: let the watcher take it (the takeover is what
            # happened, not a crash).
            await asyncio.wait({takeover}, timeout=TAKEOVER_RACE_S)
    finally:
        stopped.cancel()
    ev = takeover.result() if takeover.done() and not takeover.cancelled() else None
    await _finish(takeover)
    t = link.state.vehicle_time_s
    if ev is not None:
        await _finish(task)
        flavor = link.flavor or Flavor.PX4
        log("takeover", t, reason=ev.reason, mode=mode_name(flavor, ev.mode) if ev.mode else "?", armed=ev.armed)
        if runner is not None:
            await runner.leave_fleet("takeover")
            why = await stay_yielded(link, runner, stop)
        else:
            why = "no fleet"
        log("yielded", link.state.vehicle_time_s, until=why)
        return Supervised(Outcome.TAKEOVER, ev.reason)
    if task.done():
        err = task.exception() if not task.cancelled() else None
        if err is None:
            return Supervised(Outcome.COMPLETED, result=task.result())
        if not isinstance(err, FleetUnreachableError):  # logged as not_armed where it was decided
            log("crashed", t, error=f"{type(err).__name__}: {err}")
        await hand_back(link, on_exit, log)
        if runner is not None:
            await runner.leave_fleet("crash")
        raise err
    await _finish(task)
    log("stopping", t, on_exit=on_exit.value)
    await hand_back(link, on_exit, log)
    if runner is not None:
        await runner.leave_fleet("stop")
    if after_stop is not None:
        await after_stop()
    return Supervised(Outcome.STOPPED)
