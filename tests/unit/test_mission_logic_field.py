"""The field daemon's pure parts: exit modes per flavour, the route geofence (a route beyond it is held
inside by the CLBF), and the roster entries exchanged when flying without a scenario file."""

from __future__ import annotations

import math

import pytest

from onboard.control.baselines import make_controller
from onboard.control.gains import ClbfGains, VehicleState
from onboard.control.reference import RouteParams, WaypointRoute
from onboard.gossip.roster import RosterEntry, RosterError, roster_scenario
from onboard.mission.options import ExitAction, exit_mode, inside_fence, route_fence
from skybid.flavors import Flavor, encode_mode, mode_name
from skybid.scenario import MissionSpec


@pytest.mark.parametrize(("flavor", "action", "name"), [
    (Flavor.PX4, ExitAction.HOLD, "AUTO.LOITER"), (Flavor.ARDUPILOT, ExitAction.HOLD, "LOITER"),
    (Flavor.PX4, ExitAction.BRAKE, "AUTO.LOITER"), (Flavor.ARDUPILOT, ExitAction.BRAKE, "BRAKE"),
    (Flavor.PX4, ExitAction.RTL, "AUTO.RTL"), (Flavor.ARDUPILOT, ExitAction.RTL, "RTL"),
    (Flavor.PX4, ExitAction.LAND, "AUTO.LAND"), (Flavor.ARDUPILOT, ExitAction.LAND, "LAND"),
])
def test_exit_action_maps_to_a_mode_each_flavour_has(flavor: Flavor, action: ExitAction, name: str) -> None:
    mode = exit_mode(flavor, action)
    assert mode_name(flavor, mode) == name
    encode_mode(flavor, mode)  # the autopilot can be asked for it


def test_route_fence_rows_and_checks() -> None:
    fence = route_fence((0.0, -2.0, 1.0), 10.0, 12.0, 15.0)
    assert fence.alt_max_m == 13.0 and fence.radius_m == 15.0 and fence.alt_min_m == 4.0
    assert inside_fence(fence, (10.0, 5.0, 10.0))
    assert not inside_fence(fence, (20.0, -2.0, 10.0)) and not inside_fence(fence, (0.0, 0.0, 13.5))
    assert route_fence((0.0, 0.0, 0.0), 10.0, None, None).radius_m is None
    with pytest.raises(ValueError, match="below the take-off altitude"):
        route_fence((0.0, 0.0, 0.0), 10.0, 8.0, None)


def test_a_route_beyond_the_fence_is_held_inside() -> None:
    """The controller the fleet runner builds (CLBF + route fence) flying a route whose second waypoint is 30 m
    beyond a 12 m fence and 8 m above its ceiling: a double integrator never leaves the fence."""
    base = (0.0, -2.0, 0.0)
    fence = route_fence(base, 10.0, 12.0, 12.0)
    controller = make_controller("clbf", ClbfGains.waypoint(), fence=fence)
    pos, vel = (0.0, -2.0, 10.0), (0.0, 0.0, 0.0)
    route = WaypointRoute(((5.0, 0.0, 10.0), (40.0, 10.0, 20.0)), RouteParams(cruise_m_s=3.04))
    controller.set_mission(0.0, VehicleState(pos, vel, 0.0), route, [])
    dt, far_m, top_m = 0.01, 0.0, 0.0
    for k in range(int(40.0 / dt)):
        out = controller.step(k * dt, VehicleState(pos, vel, 0.0), [], [])
        vel = tuple(v + a * dt for v, a in zip(vel, out.acc_enu_m_s2, strict=True))  # type: ignore[assignment]
        pos = tuple(p + v * dt for p, v in zip(pos, vel, strict=True))  # type: ignore[assignment]
        far_m = max(far_m, math.hypot(pos[0] - base[0], pos[1] - base[1]))
        top_m = max(top_m, pos[2])
    assert far_m <= 12.0 + 1e-2 and top_m <= 12.0 + 1e-2
    assert far_m > 11.0 and top_m > 11.0  # it went for the waypoint and stopped at the fence


def test_roster_entry_round_trip_and_bad_input() -> None:
    e = RosterEntry(3, (1.5, -2.25, 0.1), 2.0, 0.1, 0.87)
    assert RosterEntry.decode(e.encode()) == e
    for bad in (b"\xff", b"[]", b'{"id": 1}', e.encode().replace(b'"id": 3', b'"id": 0'),
                e.encode().replace(b'"soc_frac": 0.87', b'"soc_frac": 2'),
                e.encode().replace(b'"base": [1.5, -2.25, 0.1]', b'"base": [1, 2]')):
        with pytest.raises(RosterError):
            RosterEntry.decode(bad)


def test_every_drone_builds_the_same_scenario_from_the_roster() -> None:
    a = RosterEntry(2, (0.0, 2.0, 0.0), 2.0, 0.1, 1.0)
    b = RosterEntry(1, (0.0, -2.0, 0.0), 3.0, 0.2, 0.9)
    s1 = roster_scenario("m", [a, b], MissionSpec(takeoff_alt_m=8.0))
    s2 = roster_scenario("m", [b, a], MissionSpec(takeoff_alt_m=8.0))
    assert s1 == s2 and [d.drone_id for d in s1.drones] == [1, 2] and s1.mission.waypoints == ()
    assert s1.drone(1).battery_capacity_ah == 3.0 and s1.drone(1).initial_soc_frac == 0.9
