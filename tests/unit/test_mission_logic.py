"""The drone's pure mission state machine: visits, returns, release or keep, landing, recharge and rejoin."""

from __future__ import annotations

from onboard.allocation.energy import EnergyModel
from onboard.mission.phases import Phase, ReturnReason, WaypointMission

ENERGY = EnergyModel(capacity_ah=1.0, reserve_frac=0.1, hover_current_a=8.0, cruise_speed_m_s=3.0)
WAYPOINTS = {1: (10.0, 0.0, 10.0), 2: (20.0, 0.0, 10.0), 3: (30.0, 0.0, 10.0)}
BASE = (0.0, 0.0, 0.0)
ALL = set(WAYPOINTS)


def mission(*, rebid: bool = True, has_charger: bool = True) -> WaypointMission:
    m = WaypointMission(1, BASE, WAYPOINTS, ENERGY, cruise_alt_m=10.0, visit_radius_m=0.5, rebid=rebid,
                        recharge_time_s=5.0, has_charger=has_charger)
    m.assign((1, 2, 3))
    m.took_off()
    return m


def land(m: WaypointMission, t_s: float, charge_ah: float, fleet_visited: frozenset[int] = frozenset()) -> None:
    step = m.step(t_s, m.home_enu_m, charge_ah, set(fleet_visited), landed=False, all_waypoint_ids=ALL)
    assert step.land and m.phase is Phase.LANDING
    m.step(t_s, BASE, charge_ah, set(fleet_visited), landed=True, all_waypoint_ids=ALL)
    assert m.phase is Phase.CHARGING


def test_visits_in_order_then_returns_when_the_route_is_done() -> None:
    m = mission()
    assert m.step(0.0, (0.0, 0.0, 10.0), 1.0, set(), landed=False, all_waypoint_ids=ALL).route_ids == (1, 2, 3)
    assert m.step(1.0, (10.2, 0.0, 10.0), 1.0, set(), landed=False, all_waypoint_ids=ALL).visited == (1,)
    # Another drone visited 2 meanwhile: it drops out of the route.
    assert m.step(2.0, (15.0, 0.0, 10.0), 1.0, {2}, landed=False, all_waypoint_ids=ALL).route_ids == (3,)
    done = m.step(3.0, (30.0, 0.3, 10.0), 1.0, {2}, landed=False, all_waypoint_ids=ALL)
    assert done.visited == (3,) and done.return_reason is ReturnReason.DONE
    assert done.route_enu_m == (m.home_enu_m,) and m.visited == [1, 3]


def test_heading_home_idle_it_turns_back_for_waypoints_a_new_epoch_gives_it() -> None:
    m = mission()
    m.step(0.0, (30.0, 0.0, 10.0), 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL)
    assert m.phase is Phase.RETURNING
    m.add_waypoints({4: (5.0, 5.0, 10.0)})
    m.assign((4,))  # released by a drone returning for charge
    step = m.step(1.0, (25.0, 0.0, 10.0), 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL | {4})
    assert m.phase is Phase.FLYING and step.route_ids == (4,) and not step.land
    # Visiting it ends the route again: home.
    done = m.step(9.0, (5.0, 5.2, 10.0), 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL | {4})
    assert done.visited == (4,) and done.return_reason is ReturnReason.DONE and m.phase is Phase.RETURNING


def test_heading_home_for_charge_it_does_not_turn_back() -> None:
    m = mission()
    m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    m.assign((2, 3))  # an epoch decided before the release still lists them
    step = m.step(1.0, (8.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    assert m.phase is Phase.RETURNING and step.route_enu_m == (m.home_enu_m,)


def test_a_low_battery_releases_the_rest_when_rebidding() -> None:
    m = mission()
    step = m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    assert step.visited == (1,) and step.return_reason is ReturnReason.BATTERY and step.release == (2, 3)
    assert m.phase is Phase.RETURNING


def test_without_rebidding_a_low_battery_keeps_the_rest_for_after_the_recharge() -> None:
    m = mission(rebid=False)
    step = m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    assert step.return_reason is ReturnReason.BATTERY and step.release == () and m.kept == (2, 3)
    land(m, 10.0, 0.11)
    assert m.step(20.0, BASE, 1.0, set(), landed=True, all_waypoint_ids=ALL).rejoin
    m.assign((2, 3))
    m.took_off()
    assert m.route == (2, 3)


def test_a_kept_task_the_fleet_gave_away_is_not_flown_twice() -> None:
    m = mission(rebid=False)
    m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    m.assign((3,))  # the agreed assignment gave 2 to another drone
    assert m.kept == (3,)


def test_rejoin_waits_for_a_full_battery_and_the_recharge_time() -> None:
    m = mission()
    m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    land(m, 10.0, 0.11)
    assert not m.step(12.0, BASE, 1.0, set(), landed=True, all_waypoint_ids=ALL).rejoin  # full, too early
    assert not m.step(16.0, BASE, 0.5, set(), landed=True, all_waypoint_ids=ALL).rejoin  # late enough, not full
    assert m.step(16.0, BASE, 0.99, set(), landed=True, all_waypoint_ids=ALL).rejoin
    assert m.phase is Phase.PREFLIGHT


def test_without_a_charging_pad_it_rejoins_with_what_is_left() -> None:
    m = mission(has_charger=False)
    m.step(0.0, (10.0, 0.0, 10.0), 0.5, {2, 3}, landed=False, all_waypoint_ids=ALL | {4})
    land(m, 10.0, 0.5, frozenset({2, 3}))
    assert not m.step(12.0, BASE, 0.5, set(), landed=True, all_waypoint_ids=ALL | {4}).rejoin
    assert m.step(15.0, BASE, 0.5, set(), landed=True, all_waypoint_ids=ALL | {4}).rejoin


def test_the_mission_ends_on_the_pad_once_the_fleet_has_visited_everything() -> None:
    m = mission()
    m.step(0.0, (10.0, 0.0, 10.0), 0.11, set(), landed=False, all_waypoint_ids=ALL)
    land(m, 10.0, 0.11)
    m.step(11.0, BASE, 0.2, {1, 2, 3}, landed=True, all_waypoint_ids=ALL)
    assert m.phase is Phase.FINISHED


def test_landing_starts_only_once_settled_above_the_base() -> None:
    # The autopilot's LAND only brakes: switched to it at 2 m/s, a drone drifted 0.6 m off its pad towards
    # a neighbour (soak seed 1064). Above the base but still moving, it keeps flying home.
    m = mission()
    m.step(0.0, (30.0, 0.0, 10.0), 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL)
    above = (0.3, 0.0, 10.0)
    moving = m.step(1.0, above, 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL, vel_enu_m_s=(-2.0, 0.0, 0.0))
    assert not moving.land and m.phase is Phase.RETURNING and moving.route_enu_m == (m.home_enu_m,)
    settled = m.step(2.0, above, 1.0, {1, 2}, landed=False, all_waypoint_ids=ALL, vel_enu_m_s=(0.3, 0.0, -0.6))
    assert settled.land and m.phase is Phase.LANDING
