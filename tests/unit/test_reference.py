"""Reference generators: circle, hold, governed waypoint route (onboard/control/reference.py)."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control.geometry import Vec3, dot, norm, sub
from onboard.control.reference import (
    CircleReference,
    HoldReference,
    RouteParams,
    RoutePath,
    RouteTracker,
    WaypointRoute,
    hold_here,
)


@settings(max_examples=100, deadline=None)
@given(
    t=st.floats(0.0, 100.0),
    radius=st.floats(0.5, 20.0),
    period=st.floats(2.0, 60.0) | st.floats(-60.0, -2.0),
    phase=st.floats(-math.pi, math.pi),
)
def test_circle_derivatives_match_finite_differences(t: float, radius: float, period: float, phase: float) -> None:
    c = CircleReference((1.0, -2.0, 10.0), radius, period, phase)
    h = 1e-5
    r, rp, rm = c.at(t), c.at(t + h), c.at(t - h)
    for k in range(3):
        assert (rp.pos_enu_m[k] - rm.pos_enu_m[k]) / (2 * h) == pytest.approx(r.vel_enu_m_s[k], abs=1e-5 * radius)
        assert (rp.vel_enu_m_s[k] - rm.vel_enu_m_s[k]) / (2 * h) == pytest.approx(r.acc_enu_m_s2[k], abs=1e-5 * radius)
    assert math.dist(r.pos_enu_m, (1.0, -2.0, 10.0)) == pytest.approx(radius)
    assert c.sample(t, (0.0, 0.0, 0.0)) == r


def test_circle_s1_preset_and_validation() -> None:
    c = CircleReference.s1()
    r0 = c.at(0.0)
    assert r0.pos_enu_m == pytest.approx((5.0, 0.0, 10.0))
    assert norm(r0.vel_enu_m_s) == pytest.approx(2 * math.pi * 5 / 20)
    assert c.at(10.0).pos_enu_m == pytest.approx((-5.0, 0.0, 10.0), abs=1e-12)  # reaches the S2 sphere at 10 s
    with pytest.raises(ValueError):
        CircleReference((0.0, 0.0, 0.0), 0.0, 10.0)
    with pytest.raises(ValueError):
        CircleReference((0.0, 0.0, 0.0), 1.0, 0.0)


def test_hold_reference_is_constant() -> None:
    h = hold_here([1, 2, 3], 0.5)
    assert isinstance(h, HoldReference)
    for t in (0.0, 5.0, 1e4):
        r = h.sample(t, (9.0, 9.0, 9.0))
        assert r.pos_enu_m == (1.0, 2.0, 3.0) and r.vel_enu_m_s == (0.0, 0.0, 0.0)
        assert r.acc_enu_m_s2 == (0.0, 0.0, 0.0) and r.yaw_rad == 0.5


WPS: tuple[Vec3, ...] = ((10.0, 10.0, 10.0), (30.0, 10.0, 10.0), (35.0, -8.0, 10.0), (20.0, -10.0, 10.0))
START: Vec3 = (0.0, -2.0, 10.0)


def test_route_path_geometry_is_c1_and_cuts_corners_within_limit() -> None:
    prm = RouteParams()
    path = RoutePath.build(START, WaypointRoute(WPS, prm))
    n = 4000
    pts = [path.point(path.length_m * i / n) for i in range(n + 1)]
    ds = path.length_m / n
    for (p0, t0, _), (p1, t1, _) in itertools.pairwise(pts):
        assert math.dist(p0, p1) <= ds * (1 + 1e-6)  # continuous, unit speed in s
        assert math.dist(t0, t1) < 0.05  # tangent continuous (C¹ path)
        assert norm(t0) == pytest.approx(1.0)
    assert pts[0][0] == pytest.approx(START)
    assert pts[-1][0] == pytest.approx(WPS[-1])
    for w, s_w in zip(WPS[:-1], path.waypoint_s_m[:-1], strict=True):
        d = min(math.dist(p, w) for p, _, _ in pts)
        assert d <= prm.corner_cut_m + 1e-4  # sampled minimum
        assert math.dist(path.point(s_w)[0], w) == pytest.approx(d, abs=0.02)
    assert path.waypoint_s_m == tuple(sorted(path.waypoint_s_m))


def _fly_perfectly(tracker: RouteTracker, t_end: float, dt: float = 0.01) -> list[tuple[float, Vec3, Vec3, Vec3]]:
    out = []
    pos = tracker.path.point(0.0)[0]
    for k in range(round(t_end / dt) + 1):
        t = k * dt
        r = tracker.sample(t, pos)
        pos = r.pos_enu_m  # a vehicle that tracks perfectly
        out.append((t, r.pos_enu_m, r.vel_enu_m_s, r.acc_enu_m_s2))
    return out


def test_route_tracker_speed_profile_continuity_and_stop() -> None:
    prm = RouteParams()
    tr = RouteTracker(WaypointRoute(WPS, prm), 0.0, START)
    log = _fly_perfectly(tr, 40.0)
    speeds = [norm(v) for _, _, v, _ in log]
    assert max(speeds) <= prm.cruise_m_s + 1e-9
    assert max(speeds) == pytest.approx(prm.cruise_m_s)
    for (t0, p0, v0, a0), (t1, p1, v1, _) in itertools.pairwise(log):
        dt = t1 - t0
        assert math.dist(p0, p1) <= prm.cruise_m_s * dt + 1e-9
        # velocity continuous: changes by at most (braking + centripetal limit)·dt (creep floor at stops)
        assert math.dist(v0, v1) <= (2.0 * prm.acc_tan_m_s2 + prm.acc_lat_max_m_s2) * dt + 1e-9
        # feed-forward is consistent with the velocity actually produced, up to the curvature jump at
        # a fillet's ends (circular fillets are C¹, not C²) and the final arrival step (≤ 5 cm/s)
        fd = tuple((v1[k] - v0[k]) / dt for k in range(3))
        if norm(v1) > 0.0:
            assert math.dist(fd, a0) <= prm.acc_lat_max_m_s2 + 0.1
        else:
            assert norm(v0) <= 0.05
    assert max(norm(a) for *_, a in log) <= math.hypot(prm.acc_tan_m_s2, prm.acc_lat_max_m_s2) + 1e-6
    assert tr.finished and tr.next_waypoint_index == len(WPS)
    assert log[-1][1] == pytest.approx(WPS[-1]) and speeds[-1] == 0.0
    # the reference passes every waypoint within the corner cut
    for w in WPS:
        assert min(math.dist(p, w) for _, p, _, _ in log) <= prm.corner_cut_m + 0.02


def test_route_reference_waits_for_a_vehicle_that_falls_behind() -> None:
    prm = RouteParams()
    tr = RouteTracker(WaypointRoute(((50.0, 0.0, 10.0),), prm), 0.0, (0.0, 0.0, 10.0))
    stuck = (0.0, 0.0, 10.0)  # the vehicle does not move (e.g. held by a barrier)
    for k in range(1, 2001):
        r = tr.sample(0.01 * k, stuck)
    # It brakes between lag_free and lag_stop and then waits: no runaway.
    assert prm.lag_free_m < tr.progress_m <= prm.lag_stop_m + 0.5
    assert norm(r.vel_enu_m_s) < 0.01  # creeps towards lag_stop, g → 0
    # The vehicle catches up: the reference resumes.
    for k in range(2001, 2301):
        r = tr.sample(0.01 * k, r.pos_enu_m)
    assert norm(r.vel_enu_m_s) > 1.0


def test_governor_ignores_a_deliberate_bend() -> None:
    tr = RouteTracker(WaypointRoute(((50.0, 0.0, 10.0),)), 0.0, (0.0, 0.0, 10.0))
    pos = (0.0, 0.0, 10.0)
    for k in range(1, 501):
        r = tr.sample(0.01 * k, (pos[0], pos[1] + 2.5, pos[2]), bend_enu_m=(0.0, 2.5, 0.0))
        pos = r.pos_enu_m
    assert norm(r.vel_enu_m_s) == pytest.approx(RouteParams().cruise_m_s)
    assert tr.governor(0.5) == 1.0 and tr.governor(10.0) == 0.0 and 0.0 < tr.governor(2.0) < 1.0


def test_route_replacement_mid_flight_starts_from_current_position_and_speed() -> None:
    tr = RouteTracker(WaypointRoute(((50.0, 0.0, 10.0),)), 0.0, (0.0, 0.0, 10.0))
    for k in range(1, 301):
        r = tr.sample(0.01 * k, tr.path.point(tr.progress_m)[0])
    here, v_here = r.pos_enu_m, r.vel_enu_m_s
    tr.replace(WaypointRoute(((here[0], 20.0, 10.0),)), 3.0, here, v_here)
    r2 = tr.sample(3.0, here)
    assert r2.pos_enu_m == pytest.approx(here)
    assert norm(r2.vel_enu_m_s) == 0.0  # moving along x, new leg along +y: projection 0
    tr.replace(WaypointRoute(((here[0] + 30.0, 0.0, 10.0),)), 3.0, here, v_here)
    r3 = tr.sample(3.0, here)
    assert norm(r3.vel_enu_m_s) == pytest.approx(norm(v_here))  # same direction: keeps its speed
    assert tr.next_waypoint_index == 0


def test_route_edge_cases() -> None:
    with pytest.raises(ValueError):
        WaypointRoute(())
    with pytest.raises(ValueError):
        RouteParams(lag_free_m=3.0, lag_stop_m=2.0)
    here = (1.0, 1.0, 1.0)
    tr = RouteTracker(WaypointRoute((here, here)), 0.0, here)  # all points coincide
    r = tr.sample(1.0, here)
    assert r.pos_enu_m == here and tr.finished
    # duplicated waypoint and a 180° reversal: the reference stops and comes back
    tr = RouteTracker(WaypointRoute(((5.0, 0.0, 0.0), (5.0, 0.0, 0.0), (0.0, 0.0, 0.0))), 0.0, (0.0, 0.0, 0.0))
    log = _fly_perfectly(tr, 20.0)
    assert max(p[0] for _, p, _, _ in log) == pytest.approx(5.0, abs=1e-3)
    assert tr.finished and log[-1][1] == pytest.approx((0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        tr.sample(1.0, here)  # time went backwards


@settings(max_examples=40, deadline=None)
@given(
    pts=st.lists(
        st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0, 15)), min_size=1, max_size=5
    )
)
def test_random_routes_are_continuous_and_end_at_the_last_waypoint(pts: list[Vec3]) -> None:
    tr = RouteTracker(WaypointRoute(tuple(pts)), 0.0, (0.0, 0.0, 5.0))
    log = _fly_perfectly(tr, 80.0, dt=0.02)
    cruise = RouteParams().cruise_m_s
    for (_, p0, _, _), (_, p1, _, _) in itertools.pairwise(log):
        assert math.dist(p0, p1) <= cruise * 0.02 + 1e-9
    total = sum(norm(sub(b, a)) for a, b in zip([(0.0, 0.0, 5.0), *pts], pts, strict=False))
    if total / cruise + 20.0 < 80.0:
        assert log[-1][1] == pytest.approx(pts[-1], abs=1e-6)
    # velocity is along the path tangent at the reference's progress
    tr2 = RouteTracker(WaypointRoute(tuple(pts)), 0.0, (0.0, 0.0, 5.0))
    pos: Vec3 = (0.0, 0.0, 5.0)
    for k in range(1, 400):
        r = tr2.sample(0.02 * k, pos)
        pos = r.pos_enu_m
        _, tangent, _ = tr2.path.point(tr2.progress_m)
        v = r.vel_enu_m_s
        if norm(v) > 1e-9:
            assert dot(v, tangent) == pytest.approx(norm(v), rel=1e-9)
