"""From a scenario to what every drone of the fleet shares (pure): the gossip `Mission` of epoch 0 and each
drone's energy model. Every drone builds these from the same scenario file, so they agree bit for bit."""

from __future__ import annotations

from onboard.allocation.energy import EnergyModel
from onboard.allocation.epoch import AllocatorConfig, AllocatorKind
from onboard.allocation.instance import Battery, Drone, Instance, Obstacle, Waypoint
from onboard.gossip.membership import Mission
from skybid.scenario import DroneSpec, Scenario

LANDING_TIME_S = 5.0
CRUISE_CURRENT_FACTOR = 1.15


def energy_model(scenario: Scenario, drone: DroneSpec) -> EnergyModel:
    return EnergyModel(
        capacity_ah=drone.battery_capacity_ah, reserve_frac=drone.battery_reserve_frac,
        hover_current_a=scenario.battery_model.hover_current_a(drone.mass_kg),
        cruise_speed_m_s=scenario.mission.cruise_speed_m_s, cruise_current_factor=CRUISE_CURRENT_FACTOR,
        land_time_s=LANDING_TIME_S)


def start_position(scenario: Scenario, drone: DroneSpec) -> tuple[float, float, float]:
    """Where a drone's route starts: above its base at take-off altitude."""
    b = drone.base_enu_m
    return (b[0], b[1], b[2] + scenario.mission.takeoff_alt_m)


def gossip_mission(scenario: Scenario, mission_id: str) -> Mission:
    m = scenario.mission
    drones = []
    for d in scenario.drones:
        em = energy_model(scenario, d)
        battery = Battery.from_currents(
            d.battery_capacity_ah, CRUISE_CURRENT_FACTOR * em.hover_current_a, reserve_frac=d.battery_reserve_frac,
            landing_current_a=em.hover_current_a, landing_time_s=LANDING_TIME_S + m.takeoff_alt_m,
            charge_ah=d.battery_capacity_ah * d.initial_soc_frac)
        drones.append(Drone(d.drone_id, start_position(scenario, d), start_position(scenario, d),
                            m.cruise_speed_m_s, battery))
    instance = Instance(
        tuple(drones), tuple(Waypoint(w.waypoint_id, w.pos_enu_m) for w in m.waypoints),
        tuple(Obstacle(o.center_enu_m, o.radius_m) for o in scenario.obstacles),
        return_to_base=m.return_to_base, obstacle_margin_m=m.safety_margin_m + m.vehicle_radius_m + 0.3)
    return Mission(mission_id, instance, AllocatorConfig.for_kind(AllocatorKind(m.allocator.value)), rebid=m.rebid)
