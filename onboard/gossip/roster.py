"""Flying without a scenario file: the fleet roster, exchanged over zenoh before the mission starts.

Every drone of a mission must build the same epoch 0 (`onboard.gossip.membership.Mission`: every drone's base, speed and
battery). With a scenario file they read it there; without one, each drone publishes its own entry (base from
its vehicle's HOME_POSITION or ``--base``, battery from the options and its BATTERY_STATUS) and collects the
others' until the fleet is complete, then builds the mission from the sorted entries, so every drone that saw
the same drones builds the same bytes. Waypoints then come from the fleet: a `onboard.gossip.bus.TaskAnnounce` on
``skybid/<mission>/ground/tasks`` (the ground bridge, or any peer speaking for it) starts a new epoch.

Keys: ``skybid-roster/<mission>/<drone>`` holds a queryable answering that drone's entry and its liveliness
token (outside ``skybid/<mission>/**``, so the gossip subscribers never see it). Entries are small JSON
objects, strictly checked; a bad one is counted and dropped. The roster is fixed once collected: a drone that
starts later is not part of this mission (restart the fleet, or use a scenario file that lists it).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, replace
from typing import Any

from onboard.gossip.bus import validate_mission_id
from skybid.frames import GeoOrigin
from skybid.scenario import DroneSpec, MissionSpec, Scenario

log = logging.getLogger(__name__)

ROOT = "skybid-roster"
POLL_S = 0.2  # wall seconds between roster queries while collecting
QUERY_TIMEOUT_S = 1.0


class RosterError(ValueError):
    """A roster entry that cannot be used."""


@dataclass(frozen=True, slots=True)
class RosterEntry:
    """What the others need to know about a drone to allocate with it (scenario ENU frame, metres)."""

    drone_id: int
    base_enu_m: tuple[float, float, float]
    battery_capacity_ah: float
    battery_reserve_frac: float
    initial_soc_frac: float
    mass_kg: float = 0.65

    def encode(self) -> bytes:
        return json.dumps({"id": self.drone_id, "base": list(self.base_enu_m), "capacity_ah": self.battery_capacity_ah,
                           "reserve_frac": self.battery_reserve_frac, "soc_frac": self.initial_soc_frac,
                           "mass_kg": self.mass_kg}, sort_keys=True).encode()

    @classmethod
    def decode(cls, payload: bytes) -> RosterEntry:
        try:
            doc = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise RosterError(f"not JSON: {err}") from None
        keys = {"id", "base", "capacity_ah", "reserve_frac", "soc_frac", "mass_kg"}
        if not isinstance(doc, dict) or set(doc) != keys:
            raise RosterError(f"expected an object with keys {sorted(keys)}")
        drone_id, base = doc["id"], doc["base"]
        if isinstance(drone_id, bool) or not isinstance(drone_id, int) or not 1 <= drone_id <= 255:
            raise RosterError(f"id: expected 1..255, got {drone_id!r}")
        if not (isinstance(base, list) and len(base) == 3 and all(_finite(v) for v in base)):
            raise RosterError(f"base: expected 3 finite numbers, got {base!r}")
        nums = {k: doc[k] for k in ("capacity_ah", "reserve_frac", "soc_frac", "mass_kg")}
        if not all(_finite(v) for v in nums.values()):
            raise RosterError(f"expected finite numbers: {nums}")
        if not (nums["capacity_ah"] > 0 and 0 <= nums["reserve_frac"] < 1 and 0 <= nums["soc_frac"] <= 1
                and nums["mass_kg"] > 0):
            raise RosterError(f"out of range: {nums}")
        return cls(drone_id, (float(base[0]), float(base[1]), float(base[2])), float(nums["capacity_ah"]),
                   float(nums["reserve_frac"]), float(nums["soc_frac"]), float(nums["mass_kg"]))


def _finite(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)


def roster_scenario(mission_id: str, entries: list[RosterEntry], mission: MissionSpec,
                    origin: GeoOrigin = GeoOrigin()) -> Scenario:
    """The in-memory scenario every drone of the roster builds alike: the drones, no obstacles, no waypoints yet."""
    drones = tuple(DroneSpec(e.drone_id, e.base_enu_m, mass_kg=e.mass_kg, battery_capacity_ah=e.battery_capacity_ah,
                             battery_reserve_frac=e.battery_reserve_frac, initial_soc_frac=e.initial_soc_frac)
                   for e in sorted(entries, key=lambda e: e.drone_id))
    return Scenario(mission_id, "fleet roster (no scenario file)", 0, origin, (), drones,
                    replace(mission, waypoints=()), source="<roster>")


@dataclass(slots=True)
class Roster:
    entries: dict[int, RosterEntry]
    malformed: int = 0

    def peers(self, me: int) -> list[int]:
        return sorted(d for d in self.entries if d != me)


@contextlib.asynccontextmanager
async def exchange(zenoh_config: Any, mission_id: str, me: RosterEntry, need_peers: int, timeout_s: float,
                   settle_s: float = 1.0) -> AsyncIterator[Roster]:
    """Publish ``me`` and collect the others' entries until ``need_peers`` are in and nothing changed for
    ``settle_s`` (or ``timeout_s`` wall seconds passed: the caller checks the count). Our entry stays
    answerable until the context exits, for drones that are still collecting."""
    import zenoh

    from onboard.gossip.zenoh_config import to_zenoh

    validate_mission_id(mission_id)
    loop = asyncio.get_running_loop()
    session = await loop.run_in_executor(None, zenoh.open, to_zenoh(zenoh_config))
    own_key = f"{ROOT}/{mission_id}/{me.drone_id}"
    payload = me.encode()

    def answer(query: zenoh.Query) -> None:  # zenoh thread
        with contextlib.suppress(zenoh.ZError):
            query.reply(own_key, payload)

    roster = Roster({me.drone_id: me})
    entities: list[Any] = []
    try:
        entities.append(session.declare_queryable(own_key, answer))
        entities.append(session.liveliness().declare_token(own_key))

        def query() -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(f"{ROOT}/{mission_id}/*", timeout=QUERY_TIMEOUT_S)
                    if r.ok is not None]

        deadline = time.monotonic() + timeout_s
        stable_since = time.monotonic()
        while time.monotonic() < deadline:
            before = set(roster.entries)
            for raw in await loop.run_in_executor(None, query):
                try:
                    entry = RosterEntry.decode(raw)
                except RosterError as err:
                    roster.malformed += 1
                    log.warning("roster entry dropped: %s", err)
                    continue
                roster.entries.setdefault(entry.drone_id, entry)
            now = time.monotonic()
            if set(roster.entries) != before:
                stable_since = now
            if len(roster.peers(me.drone_id)) >= need_peers and now - stable_since >= settle_s:
                break
            await asyncio.sleep(POLL_S)  # the next query: peers appear on their own schedule
        yield roster
    finally:
        for entity in reversed(entities):  # the token first: the others see us leave at once
            with contextlib.suppress(Exception):
                entity.undeclare()
        await loop.run_in_executor(None, session.close)
