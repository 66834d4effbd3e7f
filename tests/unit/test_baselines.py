"""Baselines PID-BF and grid A* (control.md §5), and selection of the three laws by name."""

from __future__ import annotations

import math

import pytest

from onboard.control.baselines import (
    ControlLaw,
    GridController,
    GridParams,
    PidBfController,
    PidGains,
    PlanningError,
    make_controller,
    pid_bf_nominal,
    plan_grid_path,
)
from onboard.control.clbf import ClbfController
from onboard.control.gains import ClbfGains, VehicleState
from onboard.control.geometry import Sphere, Vec3, norm
from onboard.control.reference import CircleReference, HoldReference, Reference, WaypointRoute
from tests.unit.test_clbf import S2_SPHERE, s2_metrics, settle_time, simulate_lagged


def test_pid_gains_match_the_clf_linearisation() -> None:
    p = PidGains.matched(ClbfGains())  # §2.2's gains (the circle preset doubles them)
    assert p.kp == pytest.approx(1.9) and p.kd == pytest.approx(2.1) and p.ki == pytest.approx(0.1)
    assert p.sat_error_m == pytest.approx(2.533 * 2.1 / 1.9, abs=1e-3)
    with pytest.raises(ValueError):
        PidGains(kp=0.0)


def test_pid_nominal_saturates_the_position_error() -> None:
    pid = PidGains.matched(ClbfGains.circle())
    far = pid_bf_nominal(VehicleState((100.0, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)), (0.0, 0.0, 0.0), pid)
    assert far == pytest.approx((-pid.kp * pid.sat_error_m, 0.0, 0.0))
    near = pid_bf_nominal(VehicleState((0.5, 0.0, 0.0), (0.1, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)),
                          (0.2, 0.0, 0.0), pid)
    assert near[0] == pytest.approx(-pid.kp * 0.5 - pid.kd * 0.1 - pid.ki * 0.2)


def test_pid_integrator_is_clamped() -> None:
    c = PidBfController(ClbfGains.circle())
    c.set_mission(0.0, VehicleState((0.0, 0.0, 10.0)), HoldReference((0.0, 0.0, 0.0)))
    for k in range(500):
        c.step(0.01 * k, VehicleState((0.0, 0.0, 10.0)))  # held 10 m off for 5 s
    assert c.integral_m_s == pytest.approx((0.0, 0.0, 0.5))
    c.set_mission(5.0, VehicleState((0.0, 0.0, 10.0)), HoldReference((0.0, 0.0, 10.0)))
    assert c.integral_m_s == (0.0, 0.0, 0.0)


def test_pid_bf_uses_the_hard_switch_and_is_safe_in_s2() -> None:
    ctrl = PidBfController(ClbfGains.circle())
    circle = CircleReference.s1()
    ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 5.0)), circle)
    log = simulate_lagged(lambda t, s: ctrl.step(t, s, (S2_SPHERE,)), (0.0, 0.0, 5.0), 30.0)
    for *_, o in log[::50]:
        c = o.certificate
        assert c.switch_m_s2[0] == pytest.approx(max(c.conflict_m_s2[0], 0.0)) or c.qp_used
        assert not c.bypass_active
    m = s2_metrics(log, circle, S2_SPHERE.center_enu_m, 0.5)
    assert m.clearance_m >= 0.2
    # Braking only (no bypass): back below 5 cm after about 3.9 s at the circle preset's gains, outside S2's
    # 3 s that BS-CLBF with its bypass meets (2.4 s, test_clbf); §2.2's gains gave 5+ s.
    assert m.back_5cm_s is not None and m.back_5cm_s > 3.0


# --------------------------------------------------------------------------------------------------
# Grid A*


def _min_clearance_along(points: tuple[Vec3, ...], start: Vec3, center: Vec3) -> float:
    best = math.inf
    prev = start
    for q in points:
        for i in range(101):
            x = tuple(prev[k] + (q[k] - prev[k]) * i / 100 for k in range(3))
            best = min(best, math.dist(x, center))
        prev = q
    return best


def test_astar_goes_around_an_obstacle_with_axis_aligned_corners() -> None:
    gains = ClbfGains.waypoint()
    sphere = Sphere((5.0, 0.0, 10.0), 1.0)
    start, goal = (0.0, 0.0, 10.0), (10.0, 0.0, 10.0)
    plan = plan_grid_path(start, goal, (sphere,), gains)
    assert plan[-1] == goal and len(plan) >= 3
    rho = 1.0 + gains.margin_m
    assert _min_clearance_along(plan, start, sphere.center_enu_m) >= rho  # the corner path misses it
    prev = start
    for q in plan:  # 6-connected: each leg changes one coordinate
        assert sum(1 for k in range(3) if abs(q[k] - prev[k]) > 1e-9) == 1
        prev = q
    length = sum(math.dist(a, b) for a, b in zip((start, *plan), plan, strict=False))
    assert length >= 10.0 + 2 * 2  # a detour: Manhattan around a blocked band


def test_astar_straight_line_and_errors() -> None:
    assert plan_grid_path((0.0, 0.0, 10.0), (7.0, 0.0, 10.0)) == ((7.0, 0.0, 10.0),)
    l_path = plan_grid_path((0.0, -2.0, 10.0), (10.0, 10.0, 10.0))
    assert len(l_path) == 2  # fewest turns among the shortest paths: one corner (an "L")
    with pytest.raises(PlanningError):
        plan_grid_path((0.0, 0.0, 10.0), (5.0, 0.0, 10.0), (Sphere((5.0, 0.0, 10.0), 0.5),))
    with pytest.raises(PlanningError):
        plan_grid_path((0.0, 0.0, 10.0), (100.0, 0.0, 10.0))
    corridor = GridParams(bounds_min_enu_m=(-1.0, -1.0, 9.0), bounds_max_enu_m=(20.0, 1.0, 11.0))
    with pytest.raises(PlanningError, match="no grid path"):  # a sphere walls the corridor off
        plan_grid_path((0.0, 0.0, 10.0), (20.0, 0.0, 10.0), (Sphere((10.0, 0.0, 10.0), 2.0),), grid=corridor)
    with pytest.raises(ValueError):
        GridParams(turn_cost=1.5)


WPS: tuple[Vec3, ...] = ((10.0, 10.0, 10.0), (30.0, 10.0, 10.0), (35.0, -8.0, 10.0), (20.0, -10.0, 10.0))
S3_OBS = (Sphere((20.0, 10.0, 10.0), 0.5),)
S3_START: Vec3 = (0.0, -2.0, 10.0)


def _fly_route(name: str, t_end: float = 50.0) -> tuple[list[float], float]:
    ctrl = make_controller(name, ClbfGains.waypoint())
    ctrl.set_mission(0.0, VehicleState(S3_START), WaypointRoute(WPS), S3_OBS)
    log = simulate_lagged(lambda t, s: ctrl.step(t, s, S3_OBS), S3_START, t_end)
    reached: list[float] = []
    for t, p, _, _ in log:
        if len(reached) < len(WPS) and math.dist(p, WPS[len(reached)]) < 0.5:
            reached.append(t)
    clearance = min(math.dist(p, S3_OBS[0].center_enu_m) - 0.5 for _, p, _, _ in log)
    return reached, clearance


def test_s3_q1_legs_all_laws_complete_safely_and_grid_is_slowest() -> None:
    done = {}
    for name in ("clbf", "pid-bf", "grid"):
        reached, clearance = _fly_route(name)
        assert len(reached) == len(WPS), name
        assert clearance >= 0.2, name
        done[name] = reached[-1]
    assert done["grid"] > 1.2 * max(done["clbf"], done["pid-bf"])


def test_grid_follower_switches_at_half_a_metre_and_holds_at_the_end() -> None:
    ctrl = GridController(ClbfGains.waypoint())
    ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 10.0)), HoldReference((4.0, 3.0, 10.0)))
    assert ctrl.plan == ((4.0, 0.0, 10.0), (4.0, 3.0, 10.0)) or ctrl.plan == ((0.0, 3.0, 10.0), (4.0, 3.0, 10.0))
    log = simulate_lagged(lambda t, s: ctrl.step(t, s), (0.0, 0.0, 10.0), 15.0)
    corner = ctrl.plan[0]
    closest = min(math.dist(p, corner) for _, p, _, _ in log)
    assert closest < 0.5  # it reached the switch radius of the corner
    assert ctrl.target_index == 1
    assert math.dist(log[-1][1], (4.0, 3.0, 10.0)) < 0.02
    with pytest.raises(TypeError):
        ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 10.0)), CircleReference.s1())


# --------------------------------------------------------------------------------------------------
# Selection by name


def test_make_controller_by_name() -> None:
    assert isinstance(make_controller("clbf"), ClbfController)
    assert isinstance(make_controller("pid-bf"), PidBfController)
    assert isinstance(make_controller(ControlLaw.GRID), GridController)
    assert {law.value for law in ControlLaw} == {"clbf", "pid-bf", "grid"}
    with pytest.raises(ValueError):
        make_controller("lqr")


def test_controllers_hold_position_before_a_mission() -> None:
    for name in ("clbf", "pid-bf", "grid"):
        ctrl = make_controller(name)
        out = ctrl.step(0.0, VehicleState((1.0, 2.0, 3.0)))
        assert norm(out.acc_enu_m_s2) == pytest.approx(0.0, abs=1e-12)
        assert out.reference.pos_enu_m == (1.0, 2.0, 3.0)


def test_clbf_s1_faster_to_2cm_than_pid() -> None:
    circle = CircleReference.s1()
    t2 = {}
    for name in ("clbf", "pid-bf"):
        ctrl = make_controller(name, ClbfGains.circle())
        ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 5.0)), circle)
        log = simulate_lagged(lambda t, s: ctrl.step(t, s), (0.0, 0.0, 5.0), 30.0)  # noqa: B023
        t2[name] = settle_time([(t, math.dist(p, circle.at(t).pos_enu_m)) for t, p, _, _ in log], 0.02)
    assert t2["clbf"] is not None and t2["clbf"] < 8.0
    assert t2["pid-bf"] is None or t2["pid-bf"] > t2["clbf"] + 5.0
