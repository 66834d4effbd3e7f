"""One drone's part of the monitoring mission, as a pure state machine (no I/O, no clock).

Theory of operation
-------------------
The app feeds it the agreed route of the current epoch (``assign``) and, every control tick, the drone's
position, its charge and the waypoints the fleet has visited (``step``). It answers with a `Step`: what to
fly (`route_enu_m`: the remaining waypoints in order, or the point above the base), the waypoints this
drone has just visited, and whether to release tasks, land, rejoin or stop.

Phases::

    PREFLIGHT --takeoff--> FLYING --route done or battery flag--> RETURNING --above base--> LANDING
    RETURNING (route done) --new waypoints agreed--> FLYING
    LANDING --landed--> CHARGING --charged and recharge time over--> PREFLIGHT (rejoin) ... or FINISHED

The battery flag (control.md §6.4, `onboard.allocation.energy.should_return`) fires when the charge above the reserve
no longer covers the next leg and the way home. With rebidding the drone releases its remaining waypoints
(the fleet re-auctions them in a new epoch); with ``rebid=False`` it keeps them and finishes them after
recharging (the paper's comparison). The mission is over for a drone when it has landed and every
waypoint of the mission has been visited.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from onboard.allocation.energy import EnergyModel, should_return

Vec3 = tuple[float, float, float]

LAND_RADIUS_M = 0.5  # horizontal distance from the point above the base at which LAND may start
LAND_SPEED_M_S = 0.5  # and the horizontal speed below which it may: the autopilot's LAND only brakes, so a
# drone switched to LAND at 2 m/s drifted 0.6 m off its pad, towards a neighbour flying home past it


class Phase(enum.Enum):
    PREFLIGHT = "preflight"
    FLYING = "flying"
    RETURNING = "returning"
    LANDING = "landing"
    CHARGING = "charging"
    FINISHED = "finished"


class ReturnReason(enum.Enum):
    DONE = "route_done"
    BATTERY = "battery"


@dataclass(frozen=True, slots=True)
class Step:
    route_enu_m: tuple[Vec3, ...]
    route_ids: tuple[int, ...]  # waypoint ids of route_enu_m (empty when heading home)
    visited: tuple[int, ...] = ()  # visited in this step
    release: tuple[int, ...] = ()  # give these up (rebid)
    land: bool = False
    rejoin: bool = False
    return_reason: ReturnReason | None = None


class WaypointMission:
    """A drone's mission state (see the module docstring)."""

    def __init__(self, drone_id: int, base_enu_m: Vec3, waypoints: dict[int, Vec3], energy: EnergyModel, *,
                 cruise_alt_m: float, visit_radius_m: float, rebid: bool, recharge_time_s: float,
                 has_charger: bool = True) -> None:
        self.drone_id = drone_id
        self.base_enu_m = base_enu_m
        self.waypoints = dict(waypoints)
        self.energy = energy
        self.cruise_alt_m = cruise_alt_m
        self.visit_radius_m = visit_radius_m
        self.rebid = rebid
        self.recharge_time_s = recharge_time_s
        self.has_charger = has_charger  # False: no pad at the base, it rejoins with what is left after the wait
        self.phase = Phase.PREFLIGHT
        self.route: tuple[int, ...] = ()
        self.visited: list[int] = []  # by this drone, in order
        self.returns: list[tuple[float, float, ReturnReason]] = []  # (t_s, charge_ah, why)
        self.landed_at_s: float | None = None
        self.kept: tuple[int, ...] = ()  # no-rebid: tasks kept while recharging

    @property
    def home_enu_m(self) -> Vec3:
        """The point above the base at cruise altitude (where the return leg ends)."""
        return (self.base_enu_m[0], self.base_enu_m[1], self.base_enu_m[2] + self.cruise_alt_m)

    def add_waypoints(self, waypoints: dict[int, Vec3]) -> None:
        self.waypoints.update(waypoints)

    def assign(self, route_ids: tuple[int, ...]) -> None:
        """The agreed route of a new epoch (waypoint ids in order)."""
        self.route = tuple(w for w in route_ids if w in self.waypoints)
        # The agreed assignment decides: a kept task the fleet gave to another drone is not flown twice.
        self.kept = tuple(w for w in self.kept if w in self.route)
        if self.phase is Phase.FLYING and not self.route and self.kept:
            self.route = self.kept

    def took_off(self) -> None:
        self.phase = Phase.FLYING
        if not self.rebid and self.kept:
            self.route = self.kept + tuple(w for w in self.route if w not in self.kept)
            self.kept = ()

    def _remaining(self, fleet_visited: set[int]) -> tuple[int, ...]:
        return tuple(w for w in self.route if w not in fleet_visited and w not in self.visited)

    def step(self, t_s: float, pos_enu_m: Vec3, charge_ah: float, fleet_visited: set[int], landed: bool,
             all_waypoint_ids: set[int], vel_enu_m_s: Vec3 = (0.0, 0.0, 0.0)) -> Step:
        done_fleet = all_waypoint_ids <= (fleet_visited | set(self.visited))
        if self.phase is Phase.FLYING:
            return self._flying(t_s, pos_enu_m, charge_ah, fleet_visited, done_fleet)
        if self.phase is Phase.RETURNING:
            if self.returns and self.returns[-1][2] is ReturnReason.DONE and self._remaining(fleet_visited):
                # Heading home idle, and a new epoch gave us waypoints (released by a drone returning for
                # charge): turn back now rather than land first. The battery flag of `_flying` still applies.
                self.phase = Phase.FLYING
                return self._flying(t_s, pos_enu_m, charge_ah, fleet_visited, done_fleet)
            home = self.home_enu_m
            if (math.hypot(pos_enu_m[0] - home[0], pos_enu_m[1] - home[1]) < LAND_RADIUS_M
                    and abs(pos_enu_m[2] - home[2]) < 1.0
                    and math.hypot(vel_enu_m_s[0], vel_enu_m_s[1]) < LAND_SPEED_M_S):
                self.phase = Phase.LANDING
                return Step((home,), (), land=True)
            return Step((home,), ())
        if self.phase is Phase.LANDING:
            if landed:
                self.phase = Phase.CHARGING
                self.landed_at_s = t_s
            return Step((self.home_enu_m,), ())
        if self.phase is Phase.CHARGING:
            if done_fleet:
                self.phase = Phase.FINISHED
                return Step((), ())
            assert self.landed_at_s is not None
            full = charge_ah >= 0.98 * self.energy.capacity_ah or not self.has_charger
            if full and t_s - self.landed_at_s >= self.recharge_time_s:
                self.phase = Phase.PREFLIGHT
                return Step((), (), rejoin=True)
            return Step((), ())
        return Step((), ())

    def _flying(self, t_s: float, pos: Vec3, charge_ah: float, fleet_visited: set[int], done_fleet: bool) -> Step:
        remaining = self._remaining(fleet_visited)
        newly: list[int] = []
        while remaining and math.dist(pos, self.waypoints[remaining[0]]) <= self.visit_radius_m:
            newly.append(remaining[0])
            self.visited.append(remaining[0])
            remaining = remaining[1:]
        # Fly-through: a later waypoint of the route passed within the radius counts too.
        for w in remaining:
            if math.dist(pos, self.waypoints[w]) <= self.visit_radius_m:
                newly.append(w)
                self.visited.append(w)
        remaining = tuple(w for w in remaining if w not in newly)
        if not remaining:
            self.phase = Phase.RETURNING
            self.returns.append((t_s, charge_ah, ReturnReason.DONE))
            return Step((self.home_enu_m,), (), tuple(newly), return_reason=ReturnReason.DONE)
        next_wp = self.waypoints[remaining[0]]
        if should_return(self.energy, charge_ah, pos, next_wp, self.base_enu_m):
            self.phase = Phase.RETURNING
            self.returns.append((t_s, charge_ah, ReturnReason.BATTERY))
            if self.rebid:
                return Step((self.home_enu_m,), (), tuple(newly), release=remaining,
                            return_reason=ReturnReason.BATTERY)
            self.kept = remaining
            return Step((self.home_enu_m,), (), tuple(newly), return_reason=ReturnReason.BATTERY)
        return Step(tuple(self.waypoints[w] for w in remaining), remaining, tuple(newly))
