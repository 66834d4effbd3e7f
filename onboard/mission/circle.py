"""The onboard module's mission runner (adapter): vehicle link + controller + logs.

Circle missions (scenarios S1/S2) fly one drone: take off to the start point, settle, switch to
OFFBOARD/GUIDED, then answer every position sample with the controller's acceleration until the mission time
is over, and land. Every control step is answered in the tick it belongs to, so a lockstep world advances
exactly with the controller.
"""

from __future__ import annotations

import contextlib
import enum
import json
import math
from dataclasses import dataclass
from pathlib import Path

from onboard.control.baselines import make_controller
from onboard.control.clbf import Controller
from onboard.control.execution import Execution, ExecutionParams, ObserverParams
from onboard.control.gains import ClbfGains, VehicleState
from onboard.control.geometry import Sphere
from onboard.control.reference import CircleReference, HoldReference, Mission, RouteParams, WaypointRoute
from onboard.mission.certlog import CertificateLog
from onboard.mission.events import EventLog
from onboard.vehicle.link import VehicleLink
from onboard.vehicle.telemetry import Sample
from skybid.flavors import Flavor
from skybid.scenario import CircleSpec, ControllerKind, DroneSpec, MissionKind, Scenario

SETTLE_SPEED_M_S = 0.05
SETTLE_TIME_S = 1.0
SETTLE_TIMEOUT_S = 30.0
MAX_THRUST_N = 27.2  # the airframe of control.md §1.3 (4 b Ω_max²)


class OwnControl(enum.Enum):
    """The autopilot's own position controller as the yardstick for ours (docs/results.md, noise floors)."""

    HOLD = "hold"  # a position setpoint at the circle's start for the whole mission: its noise floor
    TRACK = "track"  # the circle as position + velocity + acceleration feed-forward: its own tracking


@dataclass(frozen=True, slots=True)
class RunOptions:
    controller: ControllerKind
    out_dir: Path | None = None
    bypass: bool = True  # the CLBF's reference bending around predicted conflicts
    #: Circle missions only, a measurement: let the autopilot's own position controller fly instead of ours.
    own_control: OwnControl | None = None
    #: The vehicle's acceleration response lag, s (None: the flavour's, RESPONSE_LAG_S).
    response_lag_s: float | None = None


def gains_for(scenario: Scenario, drone: DroneSpec, options: RunOptions) -> ClbfGains:
    m = scenario.mission
    base = (ClbfGains.circle if m.kind is MissionKind.CIRCLE else ClbfGains.waypoint)(
        drone.mass_kg, MAX_THRUST_N, bypass=options.bypass)
    return ClbfGains(**{**{f: getattr(base, f) for f in base.__dataclass_fields__},
                        "margin_m": m.safety_margin_m, "vehicle_radius_m": m.vehicle_radius_m,
                        "agent_separation_m": m.separation_m})


def circle_mission(circle: CircleSpec, kind: ControllerKind, obstacles: list[Sphere], gains: ClbfGains) -> Mission:
    ref = CircleReference(circle.center_enu_m, circle.radius_m, circle.period_s)
    if kind is not ControllerKind.GRID:
        return ref
    # The grid planner flies waypoints, not a clock: give it the circle as a polyline, lap after lap, without
    # the points that fall in cells it blocks around obstacles (radius + margins + half a cell diagonal).
    n = 24
    laps = math.ceil(circle.duration_s / abs(circle.period_s))
    keep_out = [(o.center_enu_m, o.radius_m + gains.vehicle_radius_m + gains.margin_m + 0.9) for o in obstacles]
    pts = tuple(p for k in range(1, n * laps + 1) if all(
        math.dist(p := ref.at(circle.period_s * k / n).pos_enu_m, c) > r for c, r in keep_out))
    return WaypointRoute(pts, RouteParams(cruise_m_s=2 * math.pi * circle.radius_m / abs(circle.period_s)))


#: The autopilots' acceleration response lag (attitude loop and input shaping), measured from the executed
#: against the commanded acceleration over S1 (docs/results.md): ArduCopter 70–140 ms, PX4 SIH 40–180 ms.
#: skybid's own vehicles respond in 40 ms; the launcher says so (``--response-lag-s``).
RESPONSE_LAG_S = {Flavor.ARDUPILOT: 0.1, Flavor.PX4: 0.1}


def execution_params(flavor: Flavor | None, response_lag_s: float | None = None) -> ExecutionParams:
    """How the controller meets this autopilot (onboard.control.execution).

    The response lag is predicted over (``response_lag_s``, else the flavour's measured one). PX4 executes
    an acceleration-only OFFBOARD setpoint open-loop (its position controller adds no feedback for a NaN
    position and velocity), so what it does not execute (SIH's drag, the hover-thrust model) is observed and
    cancelled: S1 RMS 28 → 19 cm on PX4 SIH. ArduPilot integrates an acceleration-only GUIDED setpoint
    into position and velocity targets of its own and stabilises on them, which already cancels its
    airframe's share; an observer there fights that loop (measured: the circle diverged to 3.6 m RMS, the S2
    run hit the sphere), so it is off."""
    lag = response_lag_s if response_lag_s is not None else RESPONSE_LAG_S.get(flavor, 0.0) if flavor else 0.0
    return ExecutionParams(response_lag_s=lag, observer=ObserverParams(enabled=flavor is Flavor.PX4))


def controlled_state(execution: Execution, t_s: float, sample: Sample) -> tuple[VehicleState, VehicleState, float]:
    """(the state to log, the state to control, the time to control at) for one sample."""
    yaw = sample.yaw_rad if math.isfinite(sample.yaw_rad) else 0.0
    pos, vel, p_ctl, v_ctl, t_ctl = execution.state(t_s, sample.pos_enu_m, sample.vel_enu_m_s)
    return VehicleState(pos, vel, yaw), VehicleState(p_ctl, v_ctl, yaw), t_ctl


async def settle_at(link: VehicleLink, point: tuple[float, float, float], log: EventLog) -> Sample:
    """Hold position setpoints at ``point`` until the vehicle is at rest there; returns the last sample."""
    still_since: float | None = None
    first: float | None = None
    async with contextlib.aclosing(link.samples()) as samples:
        async for sample in samples:
            t = sample.time_boot_ms / 1000.0
            first = t if first is None else first
            link.send_position(sample, point, 0.0)
            at_rest = (math.dist(sample.pos_enu_m, point) < 0.1
                       and math.hypot(*sample.vel_enu_m_s) < SETTLE_SPEED_M_S)
            still_since = (t if still_since is None else still_since) if at_rest else None
            if still_since is not None and t - still_since >= SETTLE_TIME_S:
                return sample
            if t - first > SETTLE_TIMEOUT_S:
                log("settle_timeout", t, distance_m=math.dist(sample.pos_enu_m, point))
                return sample
    raise RuntimeError("sample stream ended")


async def run_circle(link: VehicleLink, scenario: Scenario, drone: DroneSpec, options: RunOptions,
                     log: EventLog) -> dict[str, object]:
    m = scenario.mission
    circle = m.circle
    assert circle is not None
    obstacles = [Sphere(o.center_enu_m, o.radius_m) for o in scenario.obstacles]
    gains = gains_for(scenario, drone, options)
    controller: Controller = make_controller(options.controller.value, gains)
    reference = CircleReference(circle.center_enu_m, circle.radius_m, circle.period_s)

    await link.wait_ready()
    log("ready", link.state.vehicle_time_s, flavor=link.flavor.value if link.flavor else "?")
    await link.arm()
    alt = circle.start_enu_m[2] - drone.base_enu_m[2]
    await link.takeoff(alt)
    log("takeoff_done", link.state.vehicle_time_s, alt_m=alt)
    await link.start_offboard()
    log("offboard", link.state.vehicle_time_s)
    start = await settle_at(link, circle.start_enu_m, log)
    t0 = start.time_boot_ms / 1000.0
    log("mission_start", t0, controller=options.controller.value)
    certs = CertificateLog(options.out_dir / "certificates.csv", len(obstacles)) if options.out_dir else None
    steps = 0
    execution = Execution(execution_params(link.flavor, options.response_lag_s))
    try:
        async with contextlib.aclosing(link.samples()) as samples:
            async for sample in samples:
                t = sample.time_boot_ms / 1000.0 - t0
                measured, state, t_control = controlled_state(execution, t, sample)
                if steps == 0:
                    controller.set_mission(0.0, state, circle_mission(circle, options.controller, obstacles, gains),
                                           obstacles)
                out = controller.step(t_control, state, obstacles)
                logged = reference.at(t)
                if options.own_control is OwnControl.HOLD:
                    logged = HoldReference(circle.start_enu_m).at(t)
                    link.send_position(sample, circle.start_enu_m, 0.0)
                elif options.own_control is OwnControl.TRACK:
                    link.send_trajectory(sample, logged.pos_enu_m, logged.vel_enu_m_s, logged.acc_enu_m_s2,
                                         logged.yaw_rad)
                else:
                    link.send_acceleration(sample, execution.command(t, measured.vel_enu_m_s, out.acc_enu_m_s2),
                                           out.yaw_rad)
                if certs is not None:
                    certs.write(t, sample.time_boot_ms, measured, logged, out)
                steps += 1
                if t >= circle.duration_s:
                    break
    finally:
        if certs is not None:
            certs.close()
    log("mission_end", t0 + circle.duration_s, steps=steps)
    await link.land(wait_disarmed=True)
    log("landed", link.state.vehicle_time_s)
    return {"steps": steps, "mission_start_s": t0}


def write_json(path: Path, doc: dict[str, object]) -> None:
    path.write_text(json.dumps(doc, indent=2, default=str))
