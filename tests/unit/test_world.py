"""The world: many vehicles on one clock, collisions recorded once per contact, batteries that stop motors,
charging pads, and bit-identical repeat runs. Vehicles are commanded through their autopilots directly."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from simvehicle.autopilot.interface import MavResult, Setpoint, StatusText
from simvehicle.world.world import (
    Collision,
    CollisionKind,
    Obstacle,
    SimVehicle,
    VehicleSpec,
    World,
    WorldConfig,
)
from skybid.flavors import Flavor, FlightMode

PX4, AP = Flavor.PX4, Flavor.ARDUPILOT


def world(*specs: VehicleSpec, obstacles: tuple[Obstacle, ...] = ()) -> World:
    return World(WorldConfig(tuple(specs), obstacles))


def run(w: World, seconds: float, each: Callable[[World], None] | None = None) -> list[Collision]:
    out: list[Collision] = []
    for _ in range(round(seconds / w.config.tick_s)):
        if each is not None:
            each(w)
        out += w.step()
    return out


def texts(v: SimVehicle) -> list[str]:
    return [e.text for e in v.autopilot.events if isinstance(e, StatusText)]


def take_off(w: World, sysid: int, alt: float) -> None:
    v = w.by_sysid[sysid]
    ap = v.autopilot
    if ap.flavor is PX4:
        ap.params.set("MIS_TAKEOFF_ALT", alt)
        assert ap.arm(w.t_s) is MavResult.ACCEPTED
        assert ap.takeoff(w.t_s, math.nan) is MavResult.ACCEPTED
    else:
        assert ap.set_mode(w.t_s, FlightMode.OFFBOARD) is MavResult.ACCEPTED
        assert ap.arm(w.t_s) is MavResult.ACCEPTED
        assert ap.takeoff(w.t_s, alt) is MavResult.ACCEPTED


def alt(v: SimVehicle) -> float:
    assert v.telemetry is not None
    return v.telemetry.pos_enu_m[2] - v.spec.home_enu_m[2]


def pos(v: SimVehicle) -> tuple[float, float, float]:
    assert v.telemetry is not None
    return v.telemetry.pos_enu_m


Each = Callable[[World], None]


def velocity_stream(sysid: int, vel: tuple[float, float, float], yaw_rate: float | None = None) -> Each:
    def each(w: World) -> None:
        if w.tick_count % 5 == 0:
            w.by_sysid[sysid].autopilot.setpoint(w.t_s, Setpoint(vel_enu_m_s=vel, yaw_rate_rad_s=yaw_rate))
    return each


def offboard(w: World, sysid: int, vel: tuple[float, float, float], yaw_rate: float | None = None) -> Each:
    each = velocity_stream(sysid, vel, yaw_rate)
    each(w)
    ap = w.by_sysid[sysid].autopilot
    if ap.flavor is PX4:
        assert ap.set_mode(w.t_s, FlightMode.OFFBOARD) is MavResult.ACCEPTED
    return each


# -- one clock -----------------------------------------------------------------------------------------
def test_n_vehicles_share_one_clock() -> None:
    w = world(VehicleSpec(1), VehicleSpec(2, AP, home_enu_m=(5.0, 0.0, 0.0)),
              VehicleSpec(3, home_enu_m=(0.0, 5.0, 2.0), prearm_delay_s=0.0))
    assert w.t_s == 0.0 and w.config.tick_s == pytest.approx(0.01)
    run(w, 1.0)
    assert w.tick_count == 100 and w.t_s == pytest.approx(1.0) and w.time_boot_ms == 1000
    assert {v.telemetry.t_s for v in w.vehicles if v.telemetry} == {w.t_s}
    take_off(w, 3, 3.0)
    run(w, 6.0)
    assert alt(w.by_sysid[3]) == pytest.approx(3.0, abs=0.15)
    assert alt(w.by_sysid[1]) == 0.0 and alt(w.by_sysid[2]) == 0.0  # the others did not move
    assert pos(w.by_sysid[3])[2] == pytest.approx(5.0, abs=0.15)  # home on a 2 m roof


def test_vehicles_start_level_at_home_with_their_yaw() -> None:
    w = world(VehicleSpec(1, home_enu_m=(1.0, 2.0, 0.0), yaw_rad=0.7))
    tel = w.by_sysid[1].telemetry
    assert tel is not None and tel.on_ground and tel.pos_enu_m == (1.0, 2.0, 0.0)
    assert tel.yaw_rad == pytest.approx(0.7)
    run(w, 2.0)
    tel = w.by_sysid[1].telemetry
    assert tel is not None and tel.on_ground and tel.pos_enu_m == pytest.approx((1.0, 2.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("vehicles", [(), (VehicleSpec(1), VehicleSpec(1))])
def test_world_config_is_validated(vehicles: tuple[VehicleSpec, ...]) -> None:
    with pytest.raises(ValueError):
        WorldConfig(vehicles)


@pytest.mark.parametrize("kw", [{"sysid": 0}, {"sysid": 251}, {"sysid": 1, "battery_capacity_ah": 0.0},
                                {"sysid": 1, "initial_soc_frac": 1.5}])
def test_vehicle_spec_is_validated(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        VehicleSpec(**kw)  # type: ignore[arg-type]


def test_obstacle_radius_must_be_positive() -> None:
    with pytest.raises(ValueError, match="radius"):
        Obstacle((0.0, 0.0, 0.0), 0.0)


# -- collisions ----------------------------------------------------------------------------------------
def test_obstacle_collision_is_recorded_once_per_contact() -> None:
    w = world(VehicleSpec(1, prearm_delay_s=0.0, collision_radius_m=0.3),
              obstacles=(Obstacle((6.0, 0.0, 3.0), 1.0),))
    take_off(w, 1, 3.0)
    run(w, 5.0)
    assert w.collisions == []
    through = offboard(w, 1, (2.0, 0.0, 0.0))
    hits = run(w, 6.0, through)  # flies through the sphere and out the other side
    assert [(c.kind, c.sysid, c.other) for c in hits] == [(CollisionKind.OBSTACLE, 1, 0)]
    c = hits[0]
    assert 0 < c.value < 0.1  # penetration depth at the first tick of contact
    assert any("Collision with obstacle 0" in t for t in texts(w.by_sysid[1]))
    back = offboard(w, 1, (-2.0, 0.0, 0.0))
    hits = run(w, 6.0, back)  # a second pass is a second contact
    assert [(c.kind, c.other) for c in hits] == [(CollisionKind.OBSTACLE, 0)]
    assert len(w.collisions) == 2


def test_vehicle_vehicle_collision_is_recorded_once_for_the_pair() -> None:
    w = world(VehicleSpec(1, prearm_delay_s=0.0, collision_radius_m=0.3),
              VehicleSpec(2, home_enu_m=(8.0, 0.0, 0.0), prearm_delay_s=0.0, collision_radius_m=0.3))
    take_off(w, 1, 3.0)
    take_off(w, 2, 3.0)
    run(w, 5.0)
    ram = offboard(w, 1, (2.0, 0.0, 0.0))
    hits = run(w, 5.0, ram)
    assert [(c.kind, c.sysid, c.other) for c in hits] == [(CollisionKind.VEHICLE, 1, 2)]
    assert any("Collision with vehicle 2" in t for t in texts(w.by_sysid[1]))


def test_point_mass_vehicles_do_not_collide_when_near() -> None:
    w = world(VehicleSpec(1, collision_radius_m=0.0), VehicleSpec(2, home_enu_m=(0.01, 0.0, 0.0),
                                                                 collision_radius_m=0.0))
    assert run(w, 0.5) == []


def test_vehicles_starting_in_contact_count_once() -> None:
    w = world(VehicleSpec(1), VehicleSpec(2, home_enu_m=(0.1, 0.0, 0.0)))
    assert len(run(w, 2.0)) == 1 and len(w.collisions) == 1


def test_hard_ground_impact_is_recorded_once_and_a_landing_is_not() -> None:
    w = world(VehicleSpec(1, prearm_delay_s=0.0))
    v = w.by_sysid[1]
    take_off(w, 1, 3.0)
    run(w, 5.0)
    v.autopilot.land(w.t_s)
    assert run(w, 12.0) == []  # a 0.7 m/s touchdown is not a crash
    assert not v.autopilot.in_air
    take_off(w, 1, 8.0)
    run(w, 10.0)
    w.kill_motors(1)
    hits = run(w, 4.0)
    assert [(c.kind, c.sysid, c.other) for c in hits] == [(CollisionKind.GROUND, 1, -1)]
    assert hits[0].value == pytest.approx(math.sqrt(2 * 9.81 * 8.0), rel=0.15)  # impact speed, some drag
    assert run(w, 2.0) == []  # lying on the ground is not a new impact
    assert v.telemetry is not None and v.telemetry.on_ground


# -- batteries -----------------------------------------------------------------------------------------
def test_depleted_battery_stops_the_motors_and_the_vehicle_falls() -> None:
    w = world(VehicleSpec(1, prearm_delay_s=0.0, battery_capacity_ah=2.0))
    v = w.by_sysid[1]
    take_off(w, 1, 6.0)
    run(w, 8.0)
    assert v.telemetry is not None and v.telemetry.current_a > 1.0 and v.telemetry.charge_used_ah > 0.0
    v.charge_used_ah = 2.0 - 1e-4  # a fraction of a second left
    run(w, 0.2)
    assert v.depleted and v.telemetry.depleted and v.telemetry.soc_frac == 0.0
    assert "Battery depleted: motors stopped" in texts(v)
    z0 = pos(v)[2]
    run(w, 0.5)
    assert pos(v)[2] < z0 - 0.5 and v.telemetry.vel_enu_m_s[2] < -2.0  # falling
    hits = run(w, 3.0)
    assert [c.kind for c in hits] == [CollisionKind.GROUND]
    assert v.charge_used_ah == 2.0  # no more charge drawn
    v.autopilot.disarm(w.t_s, force=True)
    assert v.autopilot.arm(w.t_s) is MavResult.DENIED  # an empty battery cannot arm


def test_battery_drains_with_current() -> None:
    w = world(VehicleSpec(1, prearm_delay_s=0.0))
    v = w.by_sysid[1]
    run(w, 1.0)
    idle_used = v.charge_used_ah
    take_off(w, 1, 3.0)
    run(w, 10.0)
    tel = v.telemetry
    assert tel is not None
    assert v.charge_used_ah > idle_used
    # Over the last second at hover the charge drawn is current x time.
    before = v.charge_used_ah
    currents = []
    for _ in range(100):
        w.step()
        assert v.telemetry is not None
        currents.append(v.telemetry.current_a)
    assert v.charge_used_ah - before == pytest.approx(np.mean(currents) / 3600.0, rel=0.02)


def test_charging_pad_refills_a_disarmed_vehicle_at_home() -> None:
    w = world(VehicleSpec(1, initial_soc_frac=0.0, charge_time_s=2.0),
              VehicleSpec(2, home_enu_m=(5.0, 0.0, 0.0), initial_soc_frac=0.5))
    v1, v2 = w.by_sysid[1], w.by_sysid[2]
    run(w, 0.02)
    assert v1.depleted
    run(w, 1.0)
    assert v1.telemetry is not None and v1.telemetry.soc_frac == pytest.approx(0.5, abs=0.02)
    run(w, 1.1)
    assert v1.charge_used_ah == 0.0 and not v1.depleted and "Battery charged" in texts(v1)
    assert v2.telemetry is not None and v2.telemetry.soc_frac <= 0.5  # no charger on its pad


def test_charging_needs_the_pad_and_disarmed() -> None:
    w = world(VehicleSpec(1, initial_soc_frac=0.5, charge_time_s=1.0, prearm_delay_s=0.0))
    v = w.by_sysid[1]
    v.autopilot.arm(w.t_s)
    run(w, 1.0)
    assert v.telemetry is not None and v.telemetry.soc_frac < 0.5  # armed: draws, does not charge
    assert v.autopilot.takeoff(w.t_s, math.nan) is MavResult.ACCEPTED
    run(w, 4.0)
    assert v.autopilot.in_air and v.telemetry.soc_frac < 0.5


def test_recharge_re_arms_the_battery_failsafe() -> None:
    w = world(VehicleSpec(1, initial_soc_frac=0.1, charge_time_s=1.0))
    v = w.by_sysid[1]
    run(w, 0.1)
    assert sum("Low battery" in t for t in texts(v)) == 1
    run(w, 1.5)
    assert v.charge_used_ah == 0.0
    v.charge_used_ah = 0.9 * v.spec.battery_capacity_ah
    run(w, 0.1)
    assert sum("Low battery" in t for t in texts(v)) == 2


# -- yaw -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flavor", [PX4, AP])
def test_yaw_rate_setpoint_gives_that_yaw_rate(flavor: Flavor) -> None:
    w = world(VehicleSpec(1, flavor, prearm_delay_s=0.0))
    v = w.by_sysid[1]
    take_off(w, 1, 3.0)
    run(w, 6.0)
    spin = offboard(w, 1, (0.0, 0.0, 0.0), yaw_rate=0.5)
    run(w, 1.0, spin)
    rates = []
    for _ in range(200):
        spin(w)
        w.step()
        assert v.telemetry is not None
        rates.append(v.telemetry.rates_flu_rad_s[2])
    assert np.mean(rates) == pytest.approx(0.5, rel=0.05)


# -- determinism ---------------------------------------------------------------------------------------
def _scripted_run() -> np.ndarray:
    w = world(VehicleSpec(1, prearm_delay_s=0.0), VehicleSpec(2, AP, home_enu_m=(4.0, 0.0, 0.0),
                                                              prearm_delay_s=0.0),
              obstacles=(Obstacle((3.0, 3.0, 3.0), 0.5),))
    take_off(w, 1, 3.0)
    take_off(w, 2, 4.0)
    rows = []
    for k in range(400):
        if k == 150:
            offboard(w, 1, (1.0, 1.0, 0.0))
        if k >= 150 and k % 5 == 0:
            w.by_sysid[1].autopilot.setpoint(w.t_s, Setpoint(vel_enu_m_s=(1.0, 1.0, 0.0), yaw_rate_rad_s=0.2))
        if k == 300:
            w.by_sysid[2].autopilot.land(w.t_s)
        w.step()
        for v in w.vehicles:
            t = v.telemetry
            assert t is not None
            rows.append([*t.pos_enu_m, *t.vel_enu_m_s, *t.acc_enu_m_s2, t.roll_rad, t.pitch_rad, t.yaw_rad,
                         *t.rates_flu_rad_s, t.current_a, t.charge_used_ah, t.thrust_n])
    return np.array(rows)


def test_two_identical_runs_are_bit_identical() -> None:
    a, b = _scripted_run(), _scripted_run()
    assert a.shape == b.shape and np.array_equal(a, b)
    assert np.ptp(a[:, 2]) > 1.0  # the run did something


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_a_mission_that_ends_with_land_stays_landed_and_disarms(flavor: Flavor) -> None:
    from simvehicle.autopilot.interface import LandedState
    from skybid.missionproto import MissionItem

    w = world(VehicleSpec(1, flavor, prearm_delay_s=0.0))
    v = w.by_sysid[1]
    ap = v.autopilot
    origin = w.config.origin

    def item(seq: int, cmd: int, e: float, n: float, alt: float) -> MissionItem:
        lat, lon, _ = origin.to_geodetic((e, n, 0.0))
        return MissionItem(seq, 6, cmd, int(seq == 0), 1, 0.0, 1.0, 0.0, math.nan, round(lat * 1e7),
                           round(lon * 1e7), alt)

    # What the MAVSDK integration test flies: takeoff, two waypoints, land.
    ap.replace_mission([item(0, 22, 0, 0, 8.0), item(1, 16, 0, 15, 8.0), item(2, 16, 10, 15, 8.0),
                        item(3, 21, 10, 15, 0.0)])
    assert ap.arm(w.t_s) is MavResult.ACCEPTED
    assert ap.mission_start(w.t_s) is MavResult.ACCEPTED
    for _ in range(6000):
        w.step()
        if not ap.in_air and v.telemetry is not None and v.telemetry.on_ground and w.t_s > 5.0:
            break
    t_down = w.t_s
    # PX4 disarms COM_DISARM_LAND after touchdown; ArduCopter's mission landing once its land detector has held
    # land_complete for 1 s (not DISARM_DELAY, which is for a vehicle armed on the ground and left idle).
    delay = ap.params.get("COM_DISARM_LAND") if flavor is PX4 else 1.0
    states = set()
    for _ in range(round((delay + 1.0) / w.config.tick_s)):
        w.step()
        states.add(ap.landed_state)
        if not ap.armed:
            break
    assert not ap.armed, "a vehicle that finished its mission on the ground must auto-disarm"
    assert w.t_s - t_down == pytest.approx(delay, abs=0.1)
    assert states == {LandedState.ON_GROUND}  # no hopping after touchdown
