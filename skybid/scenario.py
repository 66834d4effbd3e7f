"""Scenario values: one TOML document describes a world, its drones and their mission; these are its types.

The simulator reads ``[world]`` and ``[[drones]]``, the onboard module ``[mission]`` and its own drone, the
launcher all of it, so the schema lives here, once: frozen dataclasses and enums, no parsing and no files.
Coordinates are the local ENU frame in metres, z up, origin at ``world.origin``; the ground is the plane
z = 0. A TOML document becomes a :class:`Scenario` through :mod:`skybid.scenario_reader` (validation, one
`ScenarioError` per problem); built-in scenarios and files are found and loaded by :mod:`skybid.scenario_files`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Any

from skybid.flavors import Flavor
from skybid.frames import GeoOrigin

Vec3 = tuple[float, float, float]
G_M_S2 = 9.81


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file, the key and the problem."""


class MissionKind(enum.Enum):
    WAYPOINTS = "waypoints"  # visit each waypoint once (the monitoring mission)
    CIRCLE = "circle"  # track a circle (the paper's S1/S2 control scenarios)


class Allocator(enum.Enum):
    AUCTION = "auction"
    CHAOS_BID = "chaos-bid"


class ControllerKind(enum.Enum):
    CLBF = "clbf"
    PID_BF = "pid-bf"
    GRID = "grid"


@dataclass(frozen=True, slots=True)
class Obstacle:
    center_enu_m: Vec3
    radius_m: float


@dataclass(frozen=True, slots=True)
class BatteryModel:
    """The fitted rotor current model I = c·T^e per motor (control.md §1.3), for planning estimates."""

    current_coeff_a: float = 0.611
    current_exp: float = 1.385

    def hover_current_a(self, mass_kg: float) -> float:
        return float(4.0 * self.current_coeff_a * (mass_kg * G_M_S2 / 4.0) ** self.current_exp)


@dataclass(frozen=True, slots=True)
class DroneSpec:
    drone_id: int
    base_enu_m: Vec3
    flavor: Flavor = Flavor.PX4
    mass_kg: float = 0.65
    battery_capacity_ah: float = 2.0
    battery_reserve_frac: float = 0.1
    initial_soc_frac: float = 1.0
    charge_time_s: float = 0.0  # 0: no charging pad at the base
    collision_radius_m: float | None = None  # None: the airframe's radius; 0: a point mass
    prearm_delay_s: float | None = None
    params: tuple[tuple[str, float], ...] = ()
    yaw_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class Waypoint:
    waypoint_id: int
    pos_enu_m: Vec3


@dataclass(frozen=True, slots=True)
class CircleSpec:
    center_enu_m: Vec3 = (0.0, 0.0, 10.0)
    radius_m: float = 5.0
    period_s: float = 20.0
    start_enu_m: Vec3 = (0.0, 0.0, 5.0)  # where tracking starts (7.07 m from the reference at t = 0)
    duration_s: float = 40.0


@dataclass(frozen=True, slots=True)
class MissionSpec:
    kind: MissionKind = MissionKind.WAYPOINTS
    waypoints: tuple[Waypoint, ...] = ()
    circle: CircleSpec | None = None
    visit_radius_m: float = 0.5
    allocator: Allocator = Allocator.AUCTION
    controller: ControllerKind = ControllerKind.CLBF
    cruise_speed_m_s: float = 3.04
    takeoff_alt_m: float = 10.0
    return_to_base: bool = True
    rebid: bool = True
    recharge_time_s: float = 20.0
    safety_margin_m: float = 0.2  # δ of control.md §3.1
    vehicle_radius_m: float = 0.0  # r_q used by the barriers (0 = the paper's point mass)
    separation_m: float = 1.0  # D_s between drones
    time_limit_s: float = 600.0


class FailureKind(enum.Enum):
    KILL = "kill"  # the drone's onboard process is killed (SIGKILL): the vehicle loses its companion
    MOTORS_OFF = "motors_off"  # the simulated vehicle's motors stop for good (the world enforces it)


@dataclass(frozen=True, slots=True)
class GossipFaults:
    """Injected on every gossip sample a drone receives (i.i.d. per directed link)."""

    loss_frac: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Partition:
    """From ``start_s`` until ``heal_s`` (vehicle time) drones of different groups cannot hear each other."""

    groups: tuple[tuple[int, ...], ...]
    start_s: float
    heal_s: float

    def group_of(self, drone_id: int) -> int:
        return next(i for i, g in enumerate(self.groups) if drone_id in g)

    def separates(self, a: int, b: int, t_s: float) -> bool:
        return self.start_s <= t_s < self.heal_s and self.group_of(a) != self.group_of(b)


@dataclass(frozen=True, slots=True)
class LinkFaults:
    """Faults on one drone's onboard⇄vehicle MAVLink link (vehicle time)."""

    drone_id: int
    loss_frac: float = 0.0  # each frame, each way
    latency_s: float = 0.0  # added to vehicle → onboard frames
    outages: tuple[tuple[float, float], ...] = ()  # [start, end) windows without any frame either way

    @property
    def active(self) -> bool:
        return self.loss_frac > 0 or self.latency_s > 0 or bool(self.outages)


@dataclass(frozen=True, slots=True)
class Failure:
    drone_id: int
    at_s: float  # vehicle time
    kind: FailureKind


@dataclass(frozen=True, slots=True)
class BridgeFault:
    """The ground bridge crashes (SIGKILL) at ``kill_at_s`` of vehicle time; with ``restart`` a new one starts
    at once and resynchronises from the drones, as a supervisor (systemd) would do."""

    kill_at_s: float
    restart: bool = True


@dataclass(frozen=True, slots=True)
class Faults:
    """The ``[faults]`` section: everything injected into a run, seeded (``seed``) and on vehicle time."""

    seed: int = 0
    gossip: GossipFaults = field(default_factory=GossipFaults)
    partitions: tuple[Partition, ...] = ()
    links: tuple[LinkFaults, ...] = ()
    failures: tuple[Failure, ...] = ()
    bridge: BridgeFault | None = None

    @property
    def active(self) -> bool:
        return bool(self.gossip != GossipFaults() or self.partitions or self.links or self.failures
                    or self.bridge is not None)

    def link_of(self, drone_id: int) -> LinkFaults | None:
        return next((x for x in self.links if x.drone_id == drone_id), None)

    def failure_of(self, drone_id: int) -> Failure | None:
        return next((x for x in self.failures if x.drone_id == drone_id), None)


@dataclass(frozen=True, slots=True)
class Scenario:
    name: str
    description: str
    seed: int
    origin: GeoOrigin
    obstacles: tuple[Obstacle, ...]
    drones: tuple[DroneSpec, ...]
    mission: MissionSpec
    battery_model: BatteryModel = field(default_factory=BatteryModel)
    source: str = "<memory>"
    bridge: bool = False
    tables: tuple[str, ...] = ()  # other top-level tables present (faults ...), for their owners
    faults: Faults = field(default_factory=Faults)

    def drone(self, drone_id: int) -> DroneSpec:
        for d in self.drones:
            if d.drone_id == drone_id:
                return d
        raise KeyError(drone_id)

    def with_mission(self, **changes: Any) -> Scenario:
        return replace(self, mission=replace(self.mission, **changes))
