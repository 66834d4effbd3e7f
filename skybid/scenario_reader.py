"""The scenario reader: a parsed TOML document becomes a validated :class:`~skybid.scenario.Scenario`.

Every problem is reported as one `ScenarioError` naming the file, the key and what is wrong (unknown keys,
types, ranges, references between sections, and the checks that need the whole scenario: batteries that
cannot serve any waypoint, pads too close together). Pure: no files (:mod:`skybid.scenario_files` reads
them); the random waypoints are seeded by the scenario's ``seed``.
"""

from __future__ import annotations

import enum
import math
from pathlib import Path
from typing import Any

import numpy as np

from skybid.flavors import Flavor
from skybid.frames import GeoOrigin
from skybid.scenario import (
    Allocator,
    BatteryModel,
    BridgeFault,
    CircleSpec,
    ControllerKind,
    DroneSpec,
    Failure,
    FailureKind,
    Faults,
    GossipFaults,
    LinkFaults,
    MissionKind,
    MissionSpec,
    Obstacle,
    Partition,
    Scenario,
    ScenarioError,
    Vec3,
    Waypoint,
)

_TOP = {"name", "description", "seed", "world", "drones", "mission", "battery_model", "bridge", "faults"}
_WORLD = {"origin", "obstacles"}
_DRONE = {"id", "base", "flavor", "mass_kg", "battery_capacity_ah", "battery_reserve_frac", "initial_soc",
          "charge_time_s", "collision_radius_m", "prearm_delay_s", "params", "yaw_deg"}
_MISSION = {"kind", "waypoints", "random_waypoints", "circle", "visit_radius_m", "allocator", "controller",
            "cruise_speed_m_s", "takeoff_alt_m", "return_to_base", "rebid", "recharge_time_s", "safety_margin_m",
            "vehicle_radius_m", "separation_m", "time_limit_s"}
_CIRCLE = {"center", "radius_m", "period_s", "start", "duration_s"}
_RANDOM = {"count", "x_m", "y_m", "z_m", "first_id", "min_spacing_m"}


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {problem}")

    def table(self, value: Any, key: str, allowed: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {type(value).__name__}")
        for k in value:
            if k not in allowed:
                raise self.fail(f"{key}.{k}" if key else k, f"unknown key (known: {', '.join(sorted(allowed))})")
        return value

    def number(self, t: dict[str, Any], key: str, where: str, default: float | None = None, *,
               positive: bool = False, non_negative: bool = False, upper: float | None = None) -> float:
        if key not in t:
            if default is None:
                raise self.fail(f"{where}.{key}", "missing")
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(f"{where}.{key}", f"expected a number, got {v!r}")
        if positive and not v > 0:
            raise self.fail(f"{where}.{key}", f"must be > 0, got {v!r}")
        if non_negative and v < 0:
            raise self.fail(f"{where}.{key}", f"must be >= 0, got {v!r}")
        if upper is not None and v > upper:
            raise self.fail(f"{where}.{key}", f"must be <= {upper}, got {v!r}")
        return float(v)

    def integer(self, t: dict[str, Any], key: str, where: str, default: int | None = None) -> int:
        if key not in t:
            if default is None:
                raise self.fail(f"{where}.{key}", "missing")
            return default
        v = t[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"{where}.{key}", f"expected an integer, got {v!r}")
        return v

    def boolean(self, t: dict[str, Any], key: str, where: str, default: bool) -> bool:
        v = t.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(f"{where}.{key}", f"expected true or false, got {v!r}")
        return v

    def vec3(self, v: Any, key: str) -> Vec3:
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise self.fail(key, f"expected [x, y, z] in metres, got {v!r}")
        return (float(v[0]), float(v[1]), float(v[2]))

    def choice(self, t: dict[str, Any], key: str, where: str, enum_type: type[enum.Enum], default: enum.Enum) -> Any:
        if key not in t:
            return default
        try:
            return enum_type(t[key])
        except ValueError:
            options = ", ".join(repr(e.value) for e in enum_type)
            raise self.fail(f"{where}.{key}", f"expected one of {options}, got {t[key]!r}") from None

    def range2(self, v: Any, key: str) -> tuple[float, float]:
        if (not isinstance(v, list) or len(v) != 2 or not all(isinstance(x, int | float) for x in v)
                or not v[0] <= v[1]):
            raise self.fail(key, f"expected [low, high] in metres, got {v!r}")
        return float(v[0]), float(v[1])


def scenario_from_dict(doc: dict[str, Any], source: str = "<memory>", name: str | None = None) -> Scenario:
    """Validate a parsed TOML document; raise `ScenarioError` on the first problem."""
    r = _Reader(source)
    r.table(doc, "", _TOP)
    seed = r.integer(doc, "seed", "scenario", 0)
    world = r.table(doc.get("world", {}), "world", _WORLD)
    origin = GeoOrigin()
    if "origin" in world:
        o = r.table(world["origin"], "world.origin", {"lat_deg", "lon_deg", "alt_amsl_m"})
        origin = GeoOrigin(r.number(o, "lat_deg", "world.origin", origin.lat_deg),
                           r.number(o, "lon_deg", "world.origin", origin.lon_deg),
                           r.number(o, "alt_amsl_m", "world.origin", origin.alt_amsl_m))
        if not (-90 <= origin.lat_deg <= 90 and -180 <= origin.lon_deg <= 180):
            raise r.fail("world.origin", "latitude/longitude out of range")
    obstacles = []
    raw_obstacles = world.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise r.fail("world.obstacles", "expected an array of tables")
    for i, ob in enumerate(raw_obstacles):
        where = f"world.obstacles[{i}]"
        t = r.table(ob, where, {"center", "radius_m"})
        if "center" not in t:
            raise r.fail(f"{where}.center", "missing")
        obstacles.append(Obstacle(r.vec3(t["center"], f"{where}.center"),
                                  r.number(t, "radius_m", where, positive=True)))

    raw_drones = doc.get("drones")
    if not isinstance(raw_drones, list) or not raw_drones:
        raise r.fail("drones", "needs at least one [[drones]] table")
    drones: list[DroneSpec] = []
    for i, d in enumerate(raw_drones):
        where = f"drones[{i}]"
        t = r.table(d, where, _DRONE)
        drone_id = r.integer(t, "id", where)
        if not 1 <= drone_id <= 250:
            raise r.fail(f"{where}.id", f"must be 1..250 (it is the MAVLink system id), got {drone_id}")
        if any(x.drone_id == drone_id for x in drones):
            raise r.fail(f"{where}.id", f"duplicate drone id {drone_id}")
        if "base" not in t:
            raise r.fail(f"{where}.base", "missing")
        base = r.vec3(t["base"], f"{where}.base")
        if base[2] < 0:
            raise r.fail(f"{where}.base", f"below ground (z = {base[2]})")
        params = r.table(t.get("params", {}), f"{where}.params", set(t.get("params", {})))
        drones.append(DroneSpec(
            drone_id=drone_id, base_enu_m=base,
            flavor=r.choice(t, "flavor", where, Flavor, Flavor.PX4),
            mass_kg=r.number(t, "mass_kg", where, 0.65, positive=True),
            battery_capacity_ah=r.number(t, "battery_capacity_ah", where, 2.0, positive=True),
            battery_reserve_frac=r.number(t, "battery_reserve_frac", where, 0.1, non_negative=True, upper=0.9),
            initial_soc_frac=r.number(t, "initial_soc", where, 1.0, non_negative=True, upper=1.0),
            charge_time_s=r.number(t, "charge_time_s", where, 0.0, non_negative=True),
            collision_radius_m=(None if "collision_radius_m" not in t
                                else r.number(t, "collision_radius_m", where, non_negative=True)),
            prearm_delay_s=None if "prearm_delay_s" not in t else r.number(t, "prearm_delay_s", where,
                                                                              non_negative=True),
            params=tuple((str(k).upper(), r.number(params, k, f"{where}.params")) for k in params),
            yaw_deg=r.number(t, "yaw_deg", where, 0.0),
        ))

    bm = r.table(doc.get("battery_model", {}), "battery_model", {"current_coeff_a", "current_exp"})
    battery_model = BatteryModel(r.number(bm, "current_coeff_a", "battery_model", 0.611, positive=True),
                                 r.number(bm, "current_exp", "battery_model", 1.385, positive=True))
    mission = _mission(r, r.table(doc.get("mission", {}), "mission", _MISSION), seed, obstacles)
    scenario = Scenario(
        name=name or (doc["name"] if isinstance(doc.get("name"), str) else Path(source).stem),
        description=doc["description"] if isinstance(doc.get("description"), str) else "",
        seed=seed, origin=origin, obstacles=tuple(obstacles), drones=tuple(drones), mission=mission,
        battery_model=battery_model, source=source, bridge=r.boolean(doc, "bridge", "scenario", False),
        tables=tuple(k for k in doc if k == "faults"),
        faults=_faults(r, doc.get("faults", {}), seed, [d.drone_id for d in drones]),
    )
    _check_batteries(r, scenario)
    _check_bases(r, scenario)
    return scenario


def _mission(r: _Reader, t: dict[str, Any], seed: int, obstacles: list[Obstacle]) -> MissionSpec:
    w = "mission"
    kind = r.choice(t, "kind", w, MissionKind, MissionKind.WAYPOINTS)
    waypoints: list[Waypoint] = []
    raw = t.get("waypoints", [])
    if not isinstance(raw, list):
        raise r.fail("mission.waypoints", "expected an array of tables")
    for i, wp in enumerate(raw):
        where = f"mission.waypoints[{i}]"
        wt = r.table(wp, where, {"id", "position"})
        wid = r.integer(wt, "id", where)
        if "position" not in wt:
            raise r.fail(f"{where}.position", "missing")
        waypoints.append(Waypoint(wid, r.vec3(wt["position"], f"{where}.position")))
    if "random_waypoints" in t:
        rt = r.table(t["random_waypoints"], "mission.random_waypoints", _RANDOM)
        waypoints += _random_waypoints(r, rt, seed, obstacles, first_id=max((x.waypoint_id for x in waypoints),
                                                                             default=0) + 1)
    ids = [x.waypoint_id for x in waypoints]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise r.fail("mission.waypoints", f"duplicate waypoint id(s) {dup}")
    for i, wp in enumerate(waypoints):
        if wp.pos_enu_m[2] <= 0:
            raise r.fail(f"mission.waypoints[{i}]", f"waypoint {wp.waypoint_id} is at or below ground "
                         f"(z = {wp.pos_enu_m[2]})")
        for j, ob in enumerate(obstacles):
            if math.dist(wp.pos_enu_m, ob.center_enu_m) <= ob.radius_m:
                raise r.fail(f"mission.waypoints[{i}]", f"waypoint {wp.waypoint_id} is inside world.obstacles[{j}]")
    circle = None
    if "circle" in t:
        ct = r.table(t["circle"], "mission.circle", _CIRCLE)
        cd = CircleSpec()
        circle = CircleSpec(
            center_enu_m=r.vec3(ct["center"], "mission.circle.center") if "center" in ct else cd.center_enu_m,
            radius_m=r.number(ct, "radius_m", "mission.circle", cd.radius_m, positive=True),
            period_s=r.number(ct, "period_s", "mission.circle", cd.period_s, positive=True),
            start_enu_m=r.vec3(ct["start"], "mission.circle.start") if "start" in ct else cd.start_enu_m,
            duration_s=r.number(ct, "duration_s", "mission.circle", cd.duration_s, positive=True),
        )
    if kind is MissionKind.WAYPOINTS and not waypoints:
        raise r.fail("mission.waypoints", "a waypoint mission needs at least one waypoint")
    if kind is MissionKind.CIRCLE and circle is None:
        raise r.fail("mission.circle", "a circle mission needs a [mission.circle] table")
    d = MissionSpec()
    return MissionSpec(
        kind=kind, waypoints=tuple(waypoints), circle=circle,
        visit_radius_m=r.number(t, "visit_radius_m", w, d.visit_radius_m, positive=True),
        allocator=r.choice(t, "allocator", w, Allocator, d.allocator),
        controller=r.choice(t, "controller", w, ControllerKind, d.controller),
        cruise_speed_m_s=r.number(t, "cruise_speed_m_s", w, d.cruise_speed_m_s, positive=True, upper=15.0),
        takeoff_alt_m=r.number(t, "takeoff_alt_m", w, d.takeoff_alt_m, positive=True, upper=120.0),
        return_to_base=r.boolean(t, "return_to_base", w, d.return_to_base),
        rebid=r.boolean(t, "rebid", w, d.rebid),
        recharge_time_s=r.number(t, "recharge_time_s", w, d.recharge_time_s, non_negative=True),
        safety_margin_m=r.number(t, "safety_margin_m", w, d.safety_margin_m, non_negative=True),
        vehicle_radius_m=r.number(t, "vehicle_radius_m", w, d.vehicle_radius_m, non_negative=True),
        separation_m=r.number(t, "separation_m", w, d.separation_m, positive=True),
        time_limit_s=r.number(t, "time_limit_s", w, d.time_limit_s, positive=True),
    )


_FAULTS = {"seed", "gossip", "partitions", "links", "failures", "bridge"}
MAX_LATENCY_S = 2.0


def _latency(r: _Reader, t: dict[str, Any], key: str, where: str) -> float:
    ms = r.number(t, key, where, 0.0, non_negative=True, upper=MAX_LATENCY_S * 1000)
    return ms / 1000.0


def _drone_ref(r: _Reader, v: Any, key: str, drone_ids: list[int]) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise r.fail(key, f"expected a drone id, got {v!r}")
    if v not in drone_ids:
        raise r.fail(key, f"no drone {v} in this scenario (drones: {', '.join(map(str, drone_ids))})")
    return v


def _array(r: _Reader, t: dict[str, Any], key: str, where: str) -> list[Any]:
    v = t.get(key, [])
    if not isinstance(v, list):
        raise r.fail(f"{where}.{key}", "expected an array of tables")
    return v


def _faults(r: _Reader, raw: Any, seed: int, drone_ids: list[int]) -> Faults:
    """The ``[faults]`` table: gossip loss/latency, partitions, MAVLink link faults, drone failures."""
    t = r.table(raw, "faults", _FAULTS)
    fseed = r.integer(t, "seed", "faults", seed)
    g = r.table(t.get("gossip", {}), "faults.gossip", {"loss", "latency_ms", "jitter_ms"})
    gossip = GossipFaults(r.number(g, "loss", "faults.gossip", 0.0, non_negative=True, upper=0.9),
                          _latency(r, g, "latency_ms", "faults.gossip"), _latency(r, g, "jitter_ms", "faults.gossip"))
    if gossip.jitter_s > gossip.latency_s:
        raise r.fail("faults.gossip.jitter_ms", "must be <= latency_ms (a delay is never negative)")
    partitions: list[Partition] = []
    for i, raw_p in enumerate(_array(r, t, "partitions", "faults")):
        where = f"faults.partitions[{i}]"
        p = r.table(raw_p, where, {"groups", "start_s", "heal_s"})
        groups = p.get("groups")
        if not isinstance(groups, list) or len(groups) < 2 or not all(isinstance(x, list) and x for x in groups):
            raise r.fail(f"{where}.groups", f"expected two or more non-empty arrays of drone ids, got {groups!r}")
        ids = [_drone_ref(r, d, f"{where}.groups", drone_ids) for grp in groups for d in grp]
        dup = sorted({d for d in ids if ids.count(d) > 1})
        if dup:
            raise r.fail(f"{where}.groups", f"drone(s) {dup} in more than one group")
        missing = sorted(set(drone_ids) - set(ids))
        if missing:
            raise r.fail(f"{where}.groups", f"drone(s) {missing} in no group (list every drone once)")
        start = r.number(p, "start_s", where, non_negative=True)
        heal = r.number(p, "heal_s", where, positive=True)
        if not heal > start:
            raise r.fail(f"{where}.heal_s", f"must be after start_s ({start:g} s), got {heal:g}")
        if partitions and start < partitions[-1].heal_s:
            raise r.fail(f"{where}.start_s", f"partitions must not overlap: the previous one heals at "
                         f"{partitions[-1].heal_s:g} s")
        partitions.append(Partition(tuple(tuple(int(d) for d in grp) for grp in groups), start, heal))
    links: list[LinkFaults] = []
    for i, raw_l in enumerate(_array(r, t, "links", "faults")):
        where = f"faults.links[{i}]"
        lt = r.table(raw_l, where, {"drones", "loss", "latency_ms", "outages"})
        targets = lt.get("drones", drone_ids)
        if not isinstance(targets, list) or not targets:
            raise r.fail(f"{where}.drones", f"expected a non-empty array of drone ids, got {targets!r}")
        loss = r.number(lt, "loss", where, 0.0, non_negative=True, upper=0.9)
        latency = _latency(r, lt, "latency_ms", where)
        outages: list[tuple[float, float]] = []
        for j, raw_o in enumerate(_array(r, lt, "outages", where)):
            ow = f"{where}.outages[{j}]"
            o = r.table(raw_o, ow, {"start_s", "end_s"})
            start, end = r.number(o, "start_s", ow, non_negative=True), r.number(o, "end_s", ow, positive=True)
            if not end > start:
                raise r.fail(f"{ow}.end_s", f"must be after start_s ({start:g} s), got {end:g}")
            if outages and start < outages[-1][1]:
                raise r.fail(f"{ow}.start_s", "outages must be in time order and not overlap")
            outages.append((start, end))
        for d in targets:
            drone = _drone_ref(r, d, f"{where}.drones", drone_ids)
            if any(x.drone_id == drone for x in links):
                raise r.fail(f"{where}.drones", f"drone {drone} already has link faults")
            links.append(LinkFaults(drone, loss, latency, tuple(outages)))
    failures: list[Failure] = []
    for i, raw_f in enumerate(_array(r, t, "failures", "faults")):
        where = f"faults.failures[{i}]"
        ft = r.table(raw_f, where, {"drone", "at_s", "kind"})
        if "drone" not in ft:
            raise r.fail(f"{where}.drone", "missing")
        drone = _drone_ref(r, ft["drone"], f"{where}.drone", drone_ids)
        if any(x.drone_id == drone for x in failures):
            raise r.fail(f"{where}.drone", f"drone {drone} already fails")
        if "kind" not in ft:
            raise r.fail(f"{where}.kind", f"missing (one of {', '.join(repr(k.value) for k in FailureKind)})")
        failures.append(Failure(drone, r.number(ft, "at_s", where, non_negative=True),
                                r.choice(ft, "kind", where, FailureKind, FailureKind.KILL)))
    if failures and len(failures) == len(drone_ids):
        raise r.fail("faults.failures", "every drone fails: nobody would be left to finish the mission")
    bridge: BridgeFault | None = None
    if "bridge" in t:
        bt = r.table(t["bridge"], "faults.bridge", {"kill_at_s", "restart"})
        bridge = BridgeFault(r.number(bt, "kill_at_s", "faults.bridge", non_negative=True),
                             r.boolean(bt, "restart", "faults.bridge", True))
    return Faults(fseed, gossip, tuple(partitions), tuple(links), tuple(failures), bridge)


def _random_waypoints(r: _Reader, t: dict[str, Any], seed: int, obstacles: list[Obstacle],
                      first_id: int) -> list[Waypoint]:
    w = "mission.random_waypoints"
    count = r.integer(t, "count", w)
    if not 1 <= count <= 10_000:
        raise r.fail(f"{w}.count", f"must be 1..10000, got {count}")
    xs = r.range2(t.get("x_m", [-50, 50]), f"{w}.x_m")
    ys = r.range2(t.get("y_m", [-50, 50]), f"{w}.y_m")
    zs = r.range2(t.get("z_m", [8, 12]), f"{w}.z_m")
    spacing = r.number(t, "min_spacing_m", w, 2.0, non_negative=True)
    if seed < 0:  # numpy's generator takes only non-negative seeds
        raise r.fail("seed", f"must be >= 0 to generate {w}, got {seed}")
    rng = np.random.default_rng(seed)
    out: list[Waypoint] = []
    tries = 0
    while len(out) < count:
        tries += 1
        if tries > 200 * count:
            raise r.fail(w, f"cannot place {count} waypoints {spacing} m apart in the given box")
        p = (float(rng.uniform(*xs)), float(rng.uniform(*ys)), float(rng.uniform(*zs)))
        if any(math.dist(p, ob.center_enu_m) <= ob.radius_m + 1.0 for ob in obstacles):
            continue
        if any(math.dist(p, q.pos_enu_m) < spacing for q in out):
            continue
        out.append(Waypoint(first_id + len(out), (round(p[0], 3), round(p[1], 3), round(p[2], 3))))
    return out


PAD_MARGIN_M = 1.0  # landing drift allowed on top of the separation between two drones' pads


def _check_bases(r: _Reader, s: Scenario) -> None:
    """Take-offs and landings are vertical over each drone's own pad, where no barrier acts (the autopilot
    flies them): pads must be farther apart than the separation plus a margin."""
    need_m = s.mission.separation_m + PAD_MARGIN_M
    for i, a in enumerate(s.drones):
        for b in s.drones[i + 1:]:
            gap_m = math.hypot(a.base_enu_m[0] - b.base_enu_m[0], a.base_enu_m[1] - b.base_enu_m[1])
            if gap_m < need_m:
                raise r.fail(f"drones[{s.drones.index(b)}].base",
                             f"drone {b.drone_id}'s base is {gap_m:.2f} m from drone {a.drone_id}'s; pads must be "
                             f"at least {need_m:g} m apart (separation_m + {PAD_MARGIN_M:g} m), as take-offs and "
                             "landings are flown straight up and down")


def _check_batteries(r: _Reader, s: Scenario) -> None:
    """Reject batteries that cannot serve any waypoint: to the nearest one and back, with the reserve."""
    m = s.mission
    for i, d in enumerate(s.drones):
        usable_ah = d.battery_capacity_ah * (d.initial_soc_frac - d.battery_reserve_frac)
        current_a = 1.15 * s.battery_model.hover_current_a(d.mass_kg)
        if m.kind is MissionKind.WAYPOINTS:
            nearest = min(math.dist(d.base_enu_m, w.pos_enu_m) for w in m.waypoints)
            need_s = 2 * nearest / m.cruise_speed_m_s + 2 * m.takeoff_alt_m / 1.0
        else:
            assert m.circle is not None
            need_s = m.circle.duration_s + 2 * m.takeoff_alt_m / 1.0
        need_ah = current_a * need_s / 3600.0
        if usable_ah < need_ah:
            raise r.fail(f"drones[{i}].battery_capacity_ah",
                         f"drone {d.drone_id}'s battery ({d.battery_capacity_ah:g} Ah, "
                         f"{d.battery_reserve_frac:.0%} reserve) cannot fly even the shortest task and back "
                         f"(needs about {need_ah:.3f} Ah usable at {current_a:.1f} A)")
