"""One world, many vehicles, one clock: physics, autopilots, batteries and collisions, with no I/O.

Theory of operation
-------------------
The world advances in control ticks of ``tick_s`` (10 ms). At tick k (time t_k) every vehicle's autopilot
reads the state at t_k and the setpoints received so far and returns an inner-loop command; the physics
kernel then integrates all vehicles together to t_{k+1} (five 2 ms RK4 steps with the attitude loop at every
step). After the step the world checks batteries (a depleted battery stops the motors), charging pads,
ground contact and collisions (vehicle–obstacle, vehicle–vehicle, hard ground impact), which are recorded as
edge-triggered `Collision` events. Nothing here knows about MAVLink or sockets; the simulation time is
``t_s`` and nothing else.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from simvehicle.autopilot.factory import autopilot_class
from simvehicle.autopilot.interface import InnerCommand, SensedState, Severity, StatusText, VehicleOptions
from simvehicle.autopilot.parameters import ParamTable
from simvehicle.world import contacts, physics, quadrotor
from simvehicle.world.params import QuadParams, pack_params
from skybid.flavors import Flavor
from skybid.frames import GeoOrigin

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A static sphere."""

    center_enu_m: Vec3
    radius_m: float

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ValueError(f"obstacle radius must be positive, got {self.radius_m}")


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    """One simulated vehicle.

    ``collision_radius_m`` is the radius used for collision detection (None: the airframe's physical radius;
    0: a point mass, as the paper's figures assume). ``charge_time_s`` > 0 makes the home pad a charger that
    refills an empty battery in that time while the vehicle is disarmed on it.
    """

    sysid: int
    flavor: Flavor = Flavor.PX4
    home_enu_m: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    quad: QuadParams = field(default_factory=QuadParams.paper)
    battery_capacity_ah: float = 2.0
    initial_soc_frac: float = 1.0
    prearm_delay_s: float | None = None
    real_boot: bool = False  # the real autopilot's boot delays (``--boot-timeline real``) instead of prearm_delay_s
    collision_radius_m: float | None = None
    charge_time_s: float = 0.0
    param_overrides: tuple[tuple[str, float], ...] = ()
    real_dynamics: bool = False  # see VehicleOptions.real_dynamics

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 250:
            raise ValueError(f"sysid must be in 1..250, got {self.sysid}")
        if not self.battery_capacity_ah > 0:
            raise ValueError(f"vehicle {self.sysid}: battery capacity must be positive")
        if not 0.0 <= self.initial_soc_frac <= 1.0:
            raise ValueError(f"vehicle {self.sysid}: initial state of charge must be in [0, 1]")

    @property
    def radius_m(self) -> float:
        return self.quad.radius_m if self.collision_radius_m is None else self.collision_radius_m


@dataclass(frozen=True, slots=True)
class WorldConfig:
    vehicles: tuple[VehicleSpec, ...]
    obstacles: tuple[Obstacle, ...] = ()
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    dt_s: float = physics.DEFAULT_DT_S
    steps_per_tick: int = 5
    ground_impact_m_s: float = 2.0  # a touchdown faster than this counts as a crash

    def __post_init__(self) -> None:
        ids = [v.sysid for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate vehicle ids in {ids}")
        if not self.vehicles:
            raise ValueError("a world needs at least one vehicle")

    @property
    def tick_s(self) -> float:
        return self.dt_s * self.steps_per_tick


class CollisionKind(enum.Enum):
    OBSTACLE = "obstacle"
    VEHICLE = "vehicle"
    GROUND = "ground"


# contacts.find_contacts' row kinds, in its code order.
_CONTACT_KINDS = {int(contacts.KIND_OBSTACLE): CollisionKind.OBSTACLE, int(contacts.KIND_GROUND): CollisionKind.GROUND,
                  int(contacts.KIND_VEHICLE): CollisionKind.VEHICLE}

@dataclass(frozen=True, slots=True)
class Collision:
    t_s: float
    kind: CollisionKind
    sysid: int
    other: int  # obstacle index, other sysid, or -1 for the ground
    value: float  # penetration depth [m] or impact speed [m/s]


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Ground truth of one vehicle after a tick (ENU/FLU, SI units)."""

    t_s: float
    pos_enu_m: Vec3
    vel_enu_m_s: Vec3
    acc_enu_m_s2: Vec3
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_flu_rad_s: Vec3
    on_ground: bool
    current_a: float
    charge_used_ah: float
    capacity_ah: float
    depleted: bool
    thrust_n: float

    @property
    def soc_frac(self) -> float:
        return max(0.0, 1.0 - self.charge_used_ah / self.capacity_ah)


class SimVehicle:
    """A vehicle of the world: its spec, autopilot and latest ground truth."""

    def __init__(self, index: int, spec: VehicleSpec, origin: GeoOrigin) -> None:
        self.index = index
        self.spec = spec
        flavor = autopilot_class(spec.flavor)
        # The autopilot is told the battery it flies with (as a user sets BAT1_CAPACITY / BATT_CAPACITY); an
        # explicit parameter override still wins.
        params = flavor.battery_params(spec.battery_capacity_ah * 1000.0)
        params |= dict(spec.param_overrides)
        self.params = ParamTable(spec.flavor, spec.sysid, params)
        prearm = spec.prearm_delay_s
        if prearm is None:
            prearm = flavor.DEFAULT_PREARM_S
        boot = flavor.REAL_BOOT if spec.real_boot else None
        self.autopilot = flavor(self.params, spec.home_enu_m, spec.yaw_rad,
                                VehicleOptions(prearm, spec.quad.max_thrust_n, spec.quad.mass_kg, spec.real_dynamics,
                                               boot), origin)
        self.charge_used_ah = (1.0 - spec.initial_soc_frac) * spec.battery_capacity_ah
        self.depleted = False
        self.telemetry: Telemetry | None = None
        self.motors_killed = False  # a scripted failure: motors off for good

    @property
    def sysid(self) -> int:
        return self.spec.sysid


class World:
    """All vehicles and obstacles on one simulation clock."""

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.vehicles = [SimVehicle(i, spec, config.origin) for i, spec in enumerate(config.vehicles)]
        self.by_sysid = {v.sysid: v for v in self.vehicles}
        n = len(self.vehicles)
        self._quads = [v.spec.quad for v in self.vehicles]
        self._params = pack_params(self._quads)
        self._state = np.zeros((n, physics.STATE_SIZE))
        self._filt = np.zeros((n, physics.FILTER_SIZE))
        self._cmd = np.zeros((n, physics.CMD_SIZE))
        self._out = np.zeros((n, physics.OUT_SIZE))
        self._ground = np.array([v.spec.home_enu_m[2] for v in self.vehicles], dtype=np.float64)
        for i, v in enumerate(self.vehicles):
            self._state[i] = quadrotor.make_state(v.spec.home_enu_m,
                                                  q_wxyz=quadrotor.quat_from_euler(0, 0, v.spec.yaw_rad))
            self._filt[i] = quadrotor.level_filter(v.spec.yaw_rad)
        self._demand = np.zeros((n, physics.DEMAND_SIZE))
        self._att = np.zeros((n, physics.ATT_SIZE))
        self._out[:, physics.OUT_ON_GROUND] = 1.0  # everyone starts resting on the ground
        self._prev_vel: list[Vec3] = [(0.0, 0.0, 0.0)] * n
        self.tick_count = 0
        self.collisions: list[Collision] = []
        self.depletions: list[tuple[float, int]] = []  # (t_s, sysid) when a battery ran empty
        self._in_contact: set[tuple[CollisionKind, int, int]] = set()
        self._radii = np.array([v.spec.radius_m for v in self.vehicles])
        self._obstacle_centers = np.array([ob.center_enu_m for ob in config.obstacles], dtype=np.float64).reshape(-1, 3)
        self._obstacle_radii = np.array([ob.radius_m for ob in config.obstacles], dtype=np.float64)
        self._contacts = np.zeros((contacts.capacity(len(self.vehicles), len(config.obstacles)), 4))
        physics.read_attitudes(self._state, self._att)
        self._publish_telemetry()

    @property
    def t_s(self) -> float:
        return self.tick_count * self.config.tick_s

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.t_s * 1000.0))

    def warm_up(self) -> None:
        """Compile the kernels once, on scratch copies (the simulation's own arrays are untouched), so that a
        world that announces its ports can tick at once: on a cold numba cache the first tick took seconds, in
        which a client saw no HEARTBEAT."""
        cmd, out = self._cmd.copy(), self._out.copy()
        physics.commands_from_demands(self._demand.copy(), self._params, cmd)
        physics.advance(self._state.copy(), self._filt.copy(), cmd, self._params, self._ground, self.config.dt_s,
                        self.config.steps_per_tick, out)
        contacts.find_contacts(self._state[:, physics.POS].copy(), self._radii, self._obstacle_centers,
                               self._obstacle_radii, out[:, physics.OUT_IMPACT_SPEED_M_S],
                               self.config.ground_impact_m_s, self._contacts.copy())

    def step(self) -> list[Collision]:
        """Advance one control tick; return the collisions that began during it."""
        now = self.t_s
        demand = self._demand
        for v in self.vehicles:
            tel = v.telemetry
            assert tel is not None
            sensed = SensedState(tel.pos_enu_m, tel.vel_enu_m_s, tel.roll_rad, tel.pitch_rad, tel.yaw_rad,
                                 tel.on_ground, v.charge_used_ah)
            demand[v.index] = self._demand_row(v, v.autopilot.update(now, sensed))
        physics.commands_from_demands(demand, self._params, self._cmd)
        physics.advance(self._state, self._filt, self._cmd, self._params, self._ground,
                        self.config.dt_s, self.config.steps_per_tick, self._out)
        physics.read_attitudes(self._state, self._att)
        self.tick_count += 1
        self._publish_telemetry()
        return self._collisions()

    def _demand_row(self, v: SimVehicle, cmd: InnerCommand) -> tuple[float, float, float, float, float, float]:
        on = 1.0 if cmd.motors_on and not v.depleted and not v.motors_killed else 0.0
        att = cmd.attitude
        if att is not None:
            thrust = max(0.0, min(1.0, att.thrust_frac)) * v.spec.quad.max_thrust_n
            return (physics.DEMAND_ATTITUDE, att.roll_rad, att.pitch_rad, thrust, att.yaw_rad, on)
        if cmd.idle:
            return (physics.DEMAND_IDLE, 0.0, 0.0, 0.0, cmd.yaw_rad, on)
        a = cmd.acc_enu_m_s2
        return (physics.DEMAND_ACCEL, a[0], a[1], a[2], cmd.yaw_rad, on)

    def _publish_telemetry(self) -> None:
        # One conversion of each array to Python floats per tick (tolist is C speed), then plain tuples.
        tick = self.config.tick_s
        states = self._state.tolist()
        atts = self._att.tolist()
        outs = self._out.tolist()
        prev = self._prev_vel
        t_s = self.t_s
        for v in self.vehicles:
            i = v.index
            s, out = states[i], outs[i]
            # An empty battery supplies nothing more (not even the avionics): used charge stops at capacity.
            v.charge_used_ah = min(v.spec.battery_capacity_ah, v.charge_used_ah + out[physics.OUT_CHARGE_AH])
            self._battery(v, tick)
            pv = prev[i]
            vel = (s[3], s[4], s[5])
            roll, pitch, yaw = atts[i]
            v.telemetry = Telemetry(
                t_s=t_s,
                pos_enu_m=(s[0], s[1], s[2]),
                vel_enu_m_s=vel,
                acc_enu_m_s2=((vel[0] - pv[0]) / tick, (vel[1] - pv[1]) / tick, (vel[2] - pv[2]) / tick),
                roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
                rates_flu_rad_s=(s[10], s[11], s[12]),
                on_ground=out[physics.OUT_ON_GROUND] > 0.5,
                current_a=out[physics.OUT_CURRENT_A],
                charge_used_ah=v.charge_used_ah,
                capacity_ah=v.spec.battery_capacity_ah,
                depleted=v.depleted,
                thrust_n=out[physics.OUT_THRUST_N],
            )
            prev[i] = vel

    def _battery(self, v: SimVehicle, tick_s: float) -> None:
        cap = v.spec.battery_capacity_ah
        if not v.depleted and v.charge_used_ah >= cap:
            v.depleted = True
            v.charge_used_ah = cap
            self.depletions.append((self.t_s, v.sysid))
            v.autopilot.events.append(StatusText(Severity.EMERGENCY, "Battery depleted: motors stopped"))
        tel = v.telemetry
        if (v.spec.charge_time_s > 0 and not v.autopilot.armed and tel is not None and tel.on_ground
                and math.hypot(tel.pos_enu_m[0] - v.spec.home_enu_m[0], tel.pos_enu_m[1] - v.spec.home_enu_m[1]) < 1.5
                and v.charge_used_ah > 0):
            v.charge_used_ah = max(0.0, v.charge_used_ah - cap * tick_s / v.spec.charge_time_s)
            if v.charge_used_ah == 0.0:
                v.depleted = False
                v.autopilot.reset_battery()
                v.autopilot.events.append(StatusText(Severity.INFO, "Battery charged"))

    def _collisions(self) -> list[Collision]:
        now = self.t_s
        new: list[Collision] = []
        contact: set[tuple[CollisionKind, int, int]] = set()

        def hit(kind: CollisionKind, sysid: int, other: int, value: float) -> None:
            key = (kind, sysid, other)
            contact.add(key)
            if key not in self._in_contact:
                new.append(Collision(now, kind, sysid, other, value))

        vehicles = self.vehicles
        rows = self._contacts
        count = contacts.find_contacts(self._state[:, physics.POS], self._radii, self._obstacle_centers,
                                       self._obstacle_radii, self._out[:, physics.OUT_IMPACT_SPEED_M_S],
                                       self.config.ground_impact_m_s, rows)
        for kind_code, i, other, value in rows[:count].tolist():
            kind = _CONTACT_KINDS[int(kind_code)]
            j = int(other)
            hit(kind, vehicles[int(i)].sysid, vehicles[j].sysid if kind is CollisionKind.VEHICLE else j, value)
        # A ground impact is an instant, not a contact; keep only lasting contacts for edge detection.
        self._in_contact = {k for k in contact if k[0] is not CollisionKind.GROUND}
        for c in new:
            where = {CollisionKind.OBSTACLE: f"obstacle {c.other}", CollisionKind.VEHICLE: f"vehicle {c.other}",
                     CollisionKind.GROUND: "the ground"}[c.kind]
            self.by_sysid[c.sysid].autopilot.events.append(StatusText(Severity.CRITICAL, f"Collision with {where}"))
        self.collisions.extend(new)
        return new

    def kill_motors(self, sysid: int) -> None:
        """Scripted failure: this vehicle's motors stop and stay stopped."""
        self.by_sysid[sysid].motors_killed = True
