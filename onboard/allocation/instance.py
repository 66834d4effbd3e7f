"""Allocation instance: drones, waypoints, obstacles, and the ``skybid allocate`` JSON loader.

Theory of operation
-------------------
An :class:`Instance` is the complete, immutable input of one task-allocation epoch (allocation.md §5):
the member drones with their reported start state (position, base, cruise speed, battery), the open
waypoints, the known spherical obstacles and whether the mission ends at base. Every drone builds the
same instance from gossiped facts, so everything derived from it (distances, bids, the assignment) is a
pure function of it.

Frame: scenario ENU, metres, z up (style.md §2). Identifiers are integers (``drone_id`` is the MAVLink
sysid). The only I/O-like code here parses an already-read JSON string or dict.

Input JSON of ``skybid allocate``::

    {"drones": [{"id": 1, "position": [x, y, z], "base": [x, y, z]}],
     "waypoints": [{"id": 1, "position": [x, y, z]}],
     "speed_m_s": 3.0,
     "return_to_base": false,
     "obstacles": [{"center": [x, y, z], "radius": r}]}

Required keys: ``drones``, ``waypoints``, ``speed_m_s``. Optional: ``return_to_base`` (false),
``obstacles`` ([]), ``obstacle_margin_m`` (:data:`DEFAULT_OBSTACLE_MARGIN_M`); per drone
``speed_m_s`` (overrides the fleet speed) and ``battery`` (an object with the fields of
:class:`Battery`; without it the drone has no energy limit). Unknown keys are rejected. Every error is
one :class:`InstanceError` (a ``ValueError``) whose message names the offending path, e.g.
``drones[1].position: expected a list of 3 numbers, got "abc"``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_OBSTACLE_MARGIN_M",
    "Battery",
    "Drone",
    "Instance",
    "InstanceError",
    "Obstacle",
    "Point3",
    "Waypoint",
    "instance_document",
    "instance_from_dict",
    "instance_from_json",
    "random_instance",
]

Point3 = tuple[float, float, float]
"""A point in the scenario ENU frame, metres."""

DEFAULT_OBSTACLE_MARGIN_M = 0.5
"""Clearance added to every obstacle radius for route planning, metres.

About the vehicle radius plus the barrier margin of control.md §3.1 (r_q + δ ≈ 0.36 + 0.2 m), rounded.
"""


class InstanceError(ValueError):
    """Invalid allocation input: one message naming the offending field."""


@dataclass(frozen=True, slots=True)
class Battery:
    """Energy budget of one drone in charge units (control.md §1.5, §6.4).

    The charge needed to fly a route of length ``L`` metres at speed ``v`` is
    ``L·draw_ah_per_m + (L/v)·draw_ah_per_s + landing_ah``; a route is feasible when that does not
    exceed ``charge_ah − reserve_ah``. All figures are passed in; nothing is hard-coded.

    Attributes
    ----------
    capacity_ah : float
        Full charge, Ah (used by :meth:`recharged`).
    charge_ah : float
        Charge available now, Ah (``0 ≤ charge_ah ≤ capacity_ah``).
    reserve_ah : float
        Charge that must remain on landing at base, Ah.
    draw_ah_per_m : float
        Charge drawn per metre flown, Ah/m.
    draw_ah_per_s : float
        Charge drawn per second of cruise, Ah/s (e.g. Ī/3600 with Ī the mean cruise current in A).
    landing_ah : float
        Fixed charge of the final descent and landing, Ah (e.g. I_hover·t_land/3600).
    """

    capacity_ah: float
    charge_ah: float
    reserve_ah: float = 0.0
    draw_ah_per_m: float = 0.0
    draw_ah_per_s: float = 0.0
    landing_ah: float = 0.0

    def __post_init__(self) -> None:
        for name in ("capacity_ah", "charge_ah", "reserve_ah", "draw_ah_per_m", "draw_ah_per_s", "landing_ah"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise InstanceError(f"battery.{name}: must be a finite number >= 0, got {value!r}")
        if self.charge_ah > self.capacity_ah:
            raise InstanceError(f"battery.charge_ah: {self.charge_ah!r} exceeds capacity_ah {self.capacity_ah!r}")

    @classmethod
    def from_currents(
        cls,
        capacity_ah: float,
        cruise_current_a: float,
        *,
        reserve_frac: float = 0.1,
        landing_current_a: float = 0.0,
        landing_time_s: float = 0.0,
        charge_ah: float | None = None,
    ) -> Battery:
        """Battery budget from currents, as in control.md §6.4 (``Q_need = Ī·t + I_hover·t_land``).

        Parameters
        ----------
        capacity_ah : float
            Full charge, Ah.
        cruise_current_a : float
            Mean battery current in cruise Ī, A (control.md uses 1.15·I_hover).
        reserve_frac : float
            Reserve as a fraction of capacity (control.md: 10 %).
        landing_current_a, landing_time_s : float
            Current (A) and duration (s) of the landing, giving ``landing_ah``.
        charge_ah : float or None
            Charge available now, Ah; None means full.
        """
        return cls(
            capacity_ah=capacity_ah,
            charge_ah=capacity_ah if charge_ah is None else charge_ah,
            reserve_ah=reserve_frac * capacity_ah,
            draw_ah_per_s=cruise_current_a / 3600.0,
            landing_ah=landing_current_a * landing_time_s / 3600.0,
        )

    def recharged(self) -> Battery:
        """The same battery, fully charged (a drone rejoining from its base)."""
        return replace(self, charge_ah=self.capacity_ah)

    def range_m(self, speed_m_s: float) -> float:
        """Longest route (metres, including the leg home) this charge allows at ``speed_m_s``.

        ``math.inf`` when the battery draws nothing; a negative usable charge gives 0.
        """
        usable_ah = self.charge_ah - self.reserve_ah - self.landing_ah
        per_m = self.draw_ah_per_m + self.draw_ah_per_s / speed_m_s
        if usable_ah <= 0.0:
            return 0.0
        if per_m <= 0.0:
            return math.inf
        return usable_ah / per_m

    def charge_needed_ah(self, length_m: float, speed_m_s: float) -> float:
        """Charge (Ah) to fly ``length_m`` metres at ``speed_m_s`` and land."""
        return length_m * self.draw_ah_per_m + (length_m / speed_m_s) * self.draw_ah_per_s + self.landing_ah


@dataclass(frozen=True, slots=True)
class Drone:
    """One member drone's reported start state for an epoch.

    Attributes
    ----------
    drone_id : int
        MAVLink sysid; ties between equal bids are broken by the lower id.
    pos_enu_m : Point3
        Where its route starts (current position), ENU metres.
    base_enu_m : Point3
        Its base (landing/charging point), ENU metres.
    speed_m_s : float
        Cruise ground speed used to turn route length into flight time, m/s (> 0).
    battery : Battery or None
        Energy budget; None means unlimited.
    """

    drone_id: int
    pos_enu_m: Point3
    base_enu_m: Point3
    speed_m_s: float
    battery: Battery | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0.0):
            raise InstanceError(f"drone {self.drone_id}: speed_m_s must be > 0, got {self.speed_m_s!r}")
        _check_point(self.pos_enu_m, f"drone {self.drone_id} position")
        _check_point(self.base_enu_m, f"drone {self.drone_id} base")


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A monitoring waypoint to be visited once by one drone (ENU metres)."""

    waypoint_id: int
    pos_enu_m: Point3

    def __post_init__(self) -> None:
        _check_point(self.pos_enu_m, f"waypoint {self.waypoint_id} position")


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A known static sphere: centre (ENU metres) and physical radius (metres, > 0)."""

    center_enu_m: Point3
    radius_m: float

    def __post_init__(self) -> None:
        _check_point(self.center_enu_m, "obstacle center")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise InstanceError(f"obstacle radius must be > 0, got {self.radius_m!r}")


@dataclass(frozen=True, slots=True)
class Instance:
    """The shared inputs of one allocation epoch.

    Attributes
    ----------
    drones : tuple of Drone
        Member drones (at least one), unique ids.
    waypoints : tuple of Waypoint
        Waypoints to allocate, unique ids (may be empty in a late re-allocation epoch).
    obstacles : tuple of Obstacle
        Known spherical obstacles; legs are routed around them.
    return_to_base : bool
        Whether each route ends with the leg home (counted in route length and makespan). The leg home
        is *always* counted for battery feasibility.
    obstacle_margin_m : float
        Clearance added to each obstacle radius for planning, metres (≥ 0).
    """

    drones: tuple[Drone, ...]
    waypoints: tuple[Waypoint, ...]
    obstacles: tuple[Obstacle, ...] = ()
    return_to_base: bool = False
    obstacle_margin_m: float = DEFAULT_OBSTACLE_MARGIN_M

    def __post_init__(self) -> None:
        if not self.drones:
            raise InstanceError("drones: must not be empty")
        _check_unique([d.drone_id for d in self.drones], "drones")
        _check_unique([w.waypoint_id for w in self.waypoints], "waypoints")
        if not (math.isfinite(self.obstacle_margin_m) and self.obstacle_margin_m >= 0.0):
            raise InstanceError(f"obstacle_margin_m: must be >= 0, got {self.obstacle_margin_m!r}")
        for drone in self.drones:
            for what, point in (("position", drone.pos_enu_m), ("base", drone.base_enu_m)):
                for k, obstacle in enumerate(self.obstacles):
                    if math.dist(point, obstacle.center_enu_m) < obstacle.radius_m:
                        raise InstanceError(f"drone {drone.drone_id}: {what} lies inside obstacles[{k}]")

    def drone(self, drone_id: int) -> Drone:
        """The member with ``drone_id`` (KeyError if absent)."""
        for d in self.drones:
            if d.drone_id == drone_id:
                return d
        raise KeyError(drone_id)


def random_instance(
    rng: np.random.Generator,
    n_drones: int,
    n_waypoints: int,
    *,
    side_m: float = 10.0,
    base_start: bool = False,
    return_to_base: bool = False,
    speed_m_s: float = 1.0,
    altitude_m: float = 0.0,
) -> Instance:
    """Benchmark instance of allocation.md §4: waypoints uniform in a ``side_m`` square (speed 1).

    ``base_start=False`` ("random"): each drone starts at a uniform random point, which is also its base.
    ``base_start=True`` ("base"): every drone starts at, and has its base at, the origin. Drone and
    waypoint ids are 1..N and 1..M. All randomness comes from ``rng``.
    """
    pts = rng.uniform(0.0, side_m, size=(n_waypoints, 2))
    waypoints = tuple(Waypoint(k + 1, (float(x), float(y), altitude_m)) for k, (x, y) in enumerate(pts.tolist()))
    if base_start:
        starts = [(0.0, 0.0)] * n_drones
    else:
        starts = [(float(x), float(y)) for x, y in rng.uniform(0.0, side_m, size=(n_drones, 2)).tolist()]
    drones = tuple(Drone(i + 1, (x, y, altitude_m), (x, y, altitude_m), speed_m_s) for i, (x, y) in enumerate(starts))
    return Instance(drones, waypoints, return_to_base=return_to_base)


# ----------------------------------------------------------------------------------------------------
# JSON loader
# ----------------------------------------------------------------------------------------------------

_TOP_KEYS = {"drones", "waypoints", "speed_m_s", "return_to_base", "obstacles", "obstacle_margin_m"}
_DRONE_KEYS = {"id", "position", "base", "speed_m_s", "battery"}
_WAYPOINT_KEYS = {"id", "position"}
_OBSTACLE_KEYS = {"center", "radius"}
_BATTERY_KEYS = {"capacity_ah", "charge_ah", "reserve_ah", "draw_ah_per_m", "draw_ah_per_s", "landing_ah"}


def instance_from_json(text: str | bytes) -> Instance:
    """Parse the ``skybid allocate`` input JSON (already read into memory).

    Raises
    ------
    InstanceError
        On invalid JSON or any schema violation, with one message naming the field.
    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InstanceError(f"invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    except UnicodeDecodeError as exc:
        raise InstanceError(f"invalid JSON: not UTF-8 ({exc.reason})") from None
    return instance_from_dict(data)


def instance_from_dict(data: object) -> Instance:
    """Build an :class:`Instance` from the decoded ``skybid allocate`` JSON object.

    Raises
    ------
    InstanceError
        Missing key, wrong type, unknown key, duplicate id, empty list, non-positive speed or radius.
    """
    top = _mapping(data, "input")
    _check_keys(top, _TOP_KEYS, {"drones", "waypoints", "speed_m_s"}, "input")
    speed = _positive(top["speed_m_s"], "speed_m_s")
    return_to_base = _bool(top.get("return_to_base", False), "return_to_base")
    margin = _number(top.get("obstacle_margin_m", DEFAULT_OBSTACLE_MARGIN_M), "obstacle_margin_m")
    if margin < 0.0:
        raise InstanceError(f"obstacle_margin_m: must be >= 0, got {margin!r}")

    drones_raw = _list(top["drones"], "drones")
    waypoints_raw = _list(top["waypoints"], "waypoints")
    obstacles_raw = _list(top.get("obstacles", []), "obstacles", allow_empty=True)

    drones: list[Drone] = []
    for k, item in enumerate(drones_raw):
        where = f"drones[{k}]"
        d = _mapping(item, where)
        _check_keys(d, _DRONE_KEYS, {"id", "position", "base"}, where)
        battery = None
        if "battery" in d:
            battery = _battery(d["battery"], f"{where}.battery")
        drones.append(
            Drone(
                drone_id=_int(d["id"], f"{where}.id"),
                pos_enu_m=_point(d["position"], f"{where}.position"),
                base_enu_m=_point(d["base"], f"{where}.base"),
                speed_m_s=_positive(d["speed_m_s"], f"{where}.speed_m_s") if "speed_m_s" in d else speed,
                battery=battery,
            )
        )
    _check_unique_ids([dr.drone_id for dr in drones], "drones")

    waypoints: list[Waypoint] = []
    for k, item in enumerate(waypoints_raw):
        where = f"waypoints[{k}]"
        w = _mapping(item, where)
        _check_keys(w, _WAYPOINT_KEYS, _WAYPOINT_KEYS, where)
        waypoints.append(Waypoint(_int(w["id"], f"{where}.id"), _point(w["position"], f"{where}.position")))
    _check_unique_ids([wp.waypoint_id for wp in waypoints], "waypoints")

    obstacles: list[Obstacle] = []
    for k, item in enumerate(obstacles_raw):
        where = f"obstacles[{k}]"
        o = _mapping(item, where)
        _check_keys(o, _OBSTACLE_KEYS, _OBSTACLE_KEYS, where)
        obstacles.append(Obstacle(_point(o["center"], f"{where}.center"), _positive(o["radius"], f"{where}.radius")))

    return Instance(
        drones=tuple(drones),
        waypoints=tuple(waypoints),
        obstacles=tuple(obstacles),
        return_to_base=return_to_base,
        obstacle_margin_m=margin,
    )


def instance_document(instance: Instance) -> dict[str, Any]:
    """The ``skybid allocate`` input JSON object of ``instance`` (inverse of ``instance_from_dict``)."""
    drones: list[dict[str, Any]] = []
    for d in instance.drones:
        doc: dict[str, Any] = {
            "id": d.drone_id,
            "position": list(d.pos_enu_m),
            "base": list(d.base_enu_m),
            "speed_m_s": d.speed_m_s,
        }
        if d.battery is not None:
            b = d.battery
            doc["battery"] = {
                "capacity_ah": b.capacity_ah,
                "charge_ah": b.charge_ah,
                "reserve_ah": b.reserve_ah,
                "draw_ah_per_m": b.draw_ah_per_m,
                "draw_ah_per_s": b.draw_ah_per_s,
                "landing_ah": b.landing_ah,
            }
        drones.append(doc)
    return {
        "drones": drones,
        "waypoints": [{"id": w.waypoint_id, "position": list(w.pos_enu_m)} for w in instance.waypoints],
        "speed_m_s": instance.drones[0].speed_m_s,
        "return_to_base": instance.return_to_base,
        "obstacles": [{"center": list(o.center_enu_m), "radius": o.radius_m} for o in instance.obstacles],
        "obstacle_margin_m": instance.obstacle_margin_m,
    }


def _describe(value: object) -> str:
    """Short rendering of an offending JSON value for error messages."""
    if isinstance(value, Mapping):
        return "an object"
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = type(value).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _mapping(value: object, where: str) -> Mapping[str, object]:
    if not isinstance(value, Mapping):
        raise InstanceError(f"{where}: expected an object, got {_describe(value)}")
    return value


def _list(value: object, where: str, *, allow_empty: bool = False) -> Sequence[object]:
    if not isinstance(value, list | tuple):
        raise InstanceError(f"{where}: expected a list, got {_describe(value)}")
    if not value and not allow_empty:
        raise InstanceError(f"{where}: must not be empty")
    return value


def _check_keys(d: Mapping[str, object], allowed: set[str], required: set[str], where: str) -> None:
    for key in sorted(required):
        if key not in d:
            raise InstanceError(f"{where}: missing required key {key!r}")
    for key in d:
        if key not in allowed:
            raise InstanceError(f"{where}: unknown key {key!r} (allowed: {', '.join(sorted(allowed))})")


def _int(value: object, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InstanceError(f"{where}: expected an integer, got {_describe(value)}")
    return value


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InstanceError(f"{where}: expected a number, got {_describe(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise InstanceError(f"{where}: expected a finite number, got {_describe(value)}")
    return number


def _positive(value: object, where: str) -> float:
    number = _number(value, where)
    if number <= 0.0:
        raise InstanceError(f"{where}: must be > 0, got {_describe(value)}")
    return number


def _bool(value: object, where: str) -> bool:
    if not isinstance(value, bool):
        raise InstanceError(f"{where}: expected true or false, got {_describe(value)}")
    return value


def _point(value: object, where: str) -> Point3:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 3
        or any(isinstance(c, bool) or not isinstance(c, int | float) for c in value)
    ):
        raise InstanceError(f"{where}: expected a list of 3 numbers, got {_describe(value)}")
    x, y, z = (float(c) for c in value)
    if not all(math.isfinite(c) for c in (x, y, z)):
        raise InstanceError(f"{where}: coordinates must be finite, got {_describe(value)}")
    return (x, y, z)


def _battery(value: object, where: str) -> Battery:
    b = _mapping(value, where)
    _check_keys(b, _BATTERY_KEYS, {"capacity_ah"}, where)
    fields = {key: _number(b[key], f"{where}.{key}") for key in b}
    capacity = fields.pop("capacity_ah")
    charge = fields.pop("charge_ah", capacity)
    try:
        return Battery(capacity_ah=capacity, charge_ah=charge, **fields)
    except InstanceError as exc:
        # Battery's own messages start with "battery."; re-anchor them at the JSON path.
        raise InstanceError(where + str(exc).removeprefix("battery")) from None


def _check_unique_ids(ids: Sequence[int], where: str) -> None:
    seen: set[int] = set()
    for k, ident in enumerate(ids):
        if ident in seen:
            raise InstanceError(f"{where}[{k}].id: duplicate id {ident}")
        seen.add(ident)


def _check_unique(ids: Sequence[int], where: str) -> None:
    seen: set[int] = set()
    for ident in ids:
        if ident in seen:
            raise InstanceError(f"{where}: duplicate id {ident}")
        seen.add(ident)


def _check_point(point: Point3, where: str) -> None:
    if len(point) != 3 or not all(math.isfinite(c) for c in point):
        raise InstanceError(f"{where}: expected 3 finite coordinates, got {point!r}")
