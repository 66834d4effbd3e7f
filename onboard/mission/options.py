"""The field daemon's options as values (pure): exit action per flavour, fleet requirement, route geofence.

``skybid onboard`` turns its flags into a `FleetOptions`; `onboard.mission.supervisor` and
`onboard.mission.runner` act on it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from onboard.control.geometry import Geofence, Vec3
from skybid.flavors import Flavor, FlightMode
from skybid.frames import GeoOrigin

FLEET_WAIT_S = 60.0  # wall seconds to wait for the fleet to appear on the bus before giving up (never arming)
FLOOR_ALT_M = 3.0  # the route is flown above this height over the base (or half the take-off altitude)


class ExitAction(enum.Enum):
    """What the autopilot is asked to do when the daemon stops or crashes while flying (``--on-exit``)."""

    HOLD = "hold"  # PX4 Hold (AUTO.LOITER), ArduPilot LOITER
    BRAKE = "brake"  # ArduPilot BRAKE (holds without pilot input), PX4 Hold
    RTL = "rtl"
    LAND = "land"


def exit_mode(flavor: Flavor, action: ExitAction) -> FlightMode:
    """The flight mode that carries out ``action`` on ``flavor`` (`skybid.flavors` encodes it)."""
    if action is ExitAction.BRAKE:
        return FlightMode.BRAKE if flavor is Flavor.ARDUPILOT else FlightMode.HOLD
    return {ExitAction.HOLD: FlightMode.HOLD, ExitAction.RTL: FlightMode.RTL, ExitAction.LAND: FlightMode.LAND}[action]


@dataclass(frozen=True, slots=True)
class FleetOptions:
    """The daemon's safety options for a fleet mission (``skybid onboard`` flags).

    ``require_peers``: other drones of the mission that must be alive on zenoh before the first arming
    (None: every other drone of the mission; 0: fly alone, ``--no-fleet``), within ``fleet_timeout_s`` wall
    seconds. ``max_alt_m`` (above the base) and ``fence_radius_m`` (horizontal, from the base) become
    barrier rows of the controller's geofence while the route is flown. ``on_exit``: what the autopilot is
    asked to do when the daemon stops or crashes in flight. ``frame_offset_m``: the vehicle's local frame
    (LOCAL_POSITION_NED, its EKF origin) translated into the fleet's (`frame_offset`). ``idle_timeout_s``:
    once every waypoint the fleet knows is visited, stay landed at the base and take new tasks (a mission
    uploaded through the ground bridge) for up to this many wall seconds of idleness (an operator's time, not
    the simulation's; ``inf``: until stopped); None ends the mission then, as without a bridge.
    ``agree_hold_s``: wall seconds a lockstep tick's answer may be held while the fleet agrees an epoch (None:
    the runner's default, below a multi-process world's grace; an in-process run has no grace and waits longer).
    """

    require_peers: int | None = None
    fleet_timeout_s: float = FLEET_WAIT_S
    max_alt_m: float | None = None
    fence_radius_m: float | None = None
    on_exit: ExitAction = ExitAction.HOLD
    frame_offset_m: Vec3 = (0.0, 0.0, 0.0)  # fleet frame = vehicle frame + this (`frame_offset`)
    idle_timeout_s: float | None = None
    agree_hold_s: float | None = None


class FleetUnreachableError(RuntimeError):
    """Not enough of the fleet is reachable over zenoh to arm."""


def route_fence(base_enu_m: Vec3, takeoff_alt_m: float, max_alt_m: float | None,
                fence_radius_m: float | None) -> Geofence:
    """The keep-in volume of the route: a floor above the base (other drones' and obstacles' barriers can push a
    drone down, and without a floor row nothing would stop it before the ground, seen in fleet-10x100), and the
    optional ceiling (``max_alt_m`` above the base) and cylinder (``fence_radius_m`` around it).

    Raises
    ------
    ValueError
        A ceiling below the take-off altitude (the autopilot's take-off would end outside the fence).
    """
    floor_m = base_enu_m[2] + min(FLOOR_ALT_M, 0.5 * takeoff_alt_m)
    if max_alt_m is not None and not max_alt_m >= takeoff_alt_m:
        raise ValueError(f"--max-alt-m {max_alt_m:g} is below the take-off altitude {takeoff_alt_m:g} m")
    return Geofence(base_enu_m, radius_m=fence_radius_m,
                    alt_max_m=None if max_alt_m is None else base_enu_m[2] + max_alt_m, alt_min_m=floor_m)


def inside_fence(fence: Geofence, p: Vec3) -> bool:
    """``p`` is within the fence's ceiling and cylinder (the floor is not checked: waypoints are above it)."""
    if fence.alt_max_m is not None and p[2] > fence.alt_max_m:
        return False
    r = fence.radius_m
    return r is None or math.hypot(p[0] - fence.base_enu_m[0], p[1] - fence.base_enu_m[1]) <= r


def frame_offset(origin: GeoOrigin, home_lat_deg: float, home_lon_deg: float, home_alt_amsl_m: float,
                 home_local_enu_m: Vec3) -> Vec3:
    """Fleet frame minus vehicle frame, from one point known in both: the vehicle's HOME_POSITION, geodetic
    (-> the fleet's ENU frame around ``origin``) and local (its EKF frame). A translation: the two tangent
    planes' rotation is negligible over a mission's few km (< 1e-3 rad at 5 km)."""
    fleet = origin.to_enu(home_lat_deg, home_lon_deg, home_alt_amsl_m)
    return (fleet[0] - home_local_enu_m[0], fleet[1] - home_local_enu_m[1], fleet[2] - home_local_enu_m[2])
