"""What each drone's autopilot is started with, from the scenario (pure: no I/O).

`VehiclePlan` is everything per drone: system id, home (the drone's scenario base, geodetic), speed-up and the
parameters that give the autopilot the scenario's battery (and, for PX4 SIH, its airframe mass). The battery
mapping differs per autopilot because their simulators differ (docs/autopilots.md):

* PX4's battery simulator drains by *time* while armed (``SIM_BAT_DRAIN`` seconds from full to empty) and
  stops at ``SIM_BAT_MIN_PCT``; it is full again whenever the vehicle is disarmed (the launcher's "swap").
  ``SIM_BAT_DRAIN`` is the scenario pack's hover endurance, capacity / hover current of the scenario's battery
  model at the drone's mass; ``SIM_BAT_MIN_PCT`` 0 lets it run low.
* ArduCopter's built-in ``+`` frame has a constant-voltage battery (this build ignores ``SIM_BATT_CAP_AH``);
  its monitor counts the simulated current: remaining = 1 - used / ``BATT_CAPACITY``. The capacity is scaled
  by the ratio of the frame's hover current to the scenario's, so that the remaining fraction falls at the
  scenario pack's rate; the launcher's swap on the pad is MAV_CMD_BATTERY_RESET.
"""

from __future__ import annotations

from dataclasses import dataclass

from skybid.scenario import G_M_S2, DroneSpec, Scenario

from .sitl import AutopilotKind

#: Current of ArduCopter's built-in ``+`` frame in flight: the median of its BATTERY_STATUS while airborne in
#: paper-battery (27.8 A and 27.9 A for its two drones, measured here 2026-12-22, docs/autopilots.md), A.
ARDUCOPTER_PLUS_HOVER_CURRENT_A = 27.8
#: PX4 SIH's maximum thrust per rotor (its SIH_T_MAX default), N.
SIH_T_MAX_N = 5.0
#: PX4 SIH's linear body drag for skybid's airframes (which have none; airframe_params), N per m/s.
SIH_KDV_N_S_M = 0.2


@dataclass(frozen=True, slots=True)
class VehiclePlan:
    drone_id: int
    home_lat_deg: float
    home_lon_deg: float
    home_alt_amsl_m: float
    yaw_deg: float
    speedup: float
    instance: int  # the autopilot's instance number (0 when it has namespaces of its own)
    params: tuple[tuple[str, float], ...]


#: Drone-speed-ups per core at which the onboard module still answered in time (measured here on 2 cores shared
#: with other work, docs/autopilots.md): ArduCopter 2 drones at 3 (at 10 it answered 1 sample in 15, ~4 Hz of
#: control, and cut through paper-multi's obstacle), PX4 SIH 2 drones at 2 (at 5 its HEARTBEATs fell more than
#: 3 s of its time apart while arming: link lost).
SPEEDUP_PER_CORE = {AutopilotKind.ARDUCOPTER: 3.0, AutopilotKind.PX4: 2.0}
MAX_SPEEDUP = {AutopilotKind.ARDUCOPTER: 20.0, AutopilotKind.PX4: 5.0}


def auto_speedup(kind: AutopilotKind, drones: int, cpus: int) -> float:
    """The default speed-up: a budget per core shared by the drones, between 1 and the autopilot's maximum."""
    share = SPEEDUP_PER_CORE[kind] * max(1, cpus) / max(1, drones)
    return float(max(1, min(MAX_SPEEDUP[kind], int(share))))


#: PX4's pre-arm GPS drift limits (defaults 0.1 m/s horizontal, 0.2 m/s vertical) relaxed: SIH's noisy GPS
#: failed "GPS Vertical Pos Drift too high" on the pad after a battery return for longer than the onboard
#: module's arming time-out (measured here in paper-battery), so the drone never rejoined.
PX4_REARM_PARAMS = {"EKF2_REQ_HDRIFT": 0.5, "EKF2_REQ_VDRIFT": 1.0}


def hover_current_a(scenario: Scenario, drone: DroneSpec) -> float:
    return scenario.battery_model.hover_current_a(drone.mass_kg)


def battery_params(kind: AutopilotKind, scenario: Scenario, drone: DroneSpec) -> dict[str, float]:
    """The scenario's pack as the autopilot's simulated battery (module docstring)."""
    if kind is AutopilotKind.PX4:
        endurance_s = drone.battery_capacity_ah / hover_current_a(scenario, drone) * 3600.0
        return {"SIM_BAT_ENABLE": 1, "SIM_BAT_DRAIN": round(min(86400.0, max(1.0, endurance_s)), 1),
                "SIM_BAT_MIN_PCT": 0.0, "COM_LOW_BAT_ACT": 0}
    scale = ARDUCOPTER_PLUS_HOVER_CURRENT_A / hover_current_a(scenario, drone)
    return {"BATT_MONITOR": 4, "BATT_CAPACITY": round(drone.battery_capacity_ah * 1000.0 * scale, 1),
            "BATT_FS_LOW_ACT": 0, "BATT_FS_CRT_ACT": 0, "BATT_LOW_MAH": 0, "BATT_CRT_MAH": 0,
            "BATT_LOW_VOLT": 0, "BATT_CRT_VOLT": 0}


def airframe_params(kind: AutopilotKind, drone: DroneSpec) -> dict[str, float]:
    """The scenario's airframe where the autopilot's simulator takes one: PX4 SIH's mass, with the hover thrust
    that goes with it (``MPC_THR_HOVER`` = m g / 4 ``SIH_T_MAX``; acceleration setpoints become thrust through
    it), and little linear body drag: ``SIH_KDV`` 0.2 N per m/s where skybid's airframe has none (SIH's default
    1 N per m/s, which acceleration setpoints do not compensate, halved the speed; at 0 the SIH vehicle
    diverged, kilometres off within a minute; 0.2 is the smallest value tried that flies, measured here).
    ArduCopter's built-in frames take no airframe from parameters."""
    if kind is AutopilotKind.PX4:
        hover = drone.mass_kg * G_M_S2 / (4.0 * SIH_T_MAX_N)
        return {"SIH_MASS": drone.mass_kg, "MPC_THR_HOVER": round(min(0.8, max(0.1, hover)), 3),
                "SIH_KDV": SIH_KDV_N_S_M}
    return {}


#: What the onboard module's controller expects of ArduCopter (docs/autopilots.md, "Parameters"): the jerk limit
#: of its horizontal input shaping, which in acceleration-only GUIDED limits how fast the setpoint may change,
#: at its maximum (20 m/s³; default 5). The CLBF commands up to 11–25 m/s³ (95th percentile) around S2's
#: sphere: at 5 the vehicle swung 3.6 m wide and took 5 s back to the circle, at 20 1.0 m and 2.0 s (measured).
ARDUCOPTER_CONTROL_PARAMS = {"PSC_JERK_XY": 20.0}


def vehicle_plans(kind: AutopilotKind, scenario: Scenario, speedup: float, isolated: bool) -> list[VehiclePlan]:
    """One plan per drone: home at its base in the scenario's frame, system id = drone id."""
    plans = []
    for k, d in enumerate(scenario.drones):
        lat, lon, alt = scenario.origin.to_geodetic(d.base_enu_m)
        params = {**battery_params(kind, scenario, d), **airframe_params(kind, d)}
        if kind is AutopilotKind.ARDUCOPTER:
            params |= ARDUCOPTER_CONTROL_PARAMS
        if kind is AutopilotKind.PX4:
            params |= {"MAV_SYS_ID": d.drone_id, "SIH_LOC_LAT0": lat, "SIH_LOC_LON0": lon, "SIH_LOC_H0": alt,
                       **PX4_REARM_PARAMS}
        plans.append(VehiclePlan(d.drone_id, lat, lon, alt, d.yaw_deg, speedup, 0 if isolated else k,
                                 tuple(sorted(params.items()))))
    return plans
