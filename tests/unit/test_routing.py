"""Obstacle-aware leg lengths, the compiled integer problem, route costs and battery feasibility."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.allocation.instance import Battery, Drone, Instance, Obstacle, Point3, Waypoint
from onboard.allocation.routing import (
    UNLIMITED_MM,
    closed_length_mm,
    compile_problem,
    cost_length_mm,
    is_feasible,
    leg_length_m,
    leg_lengths_m,
    sphere_path_length_m,
    time_us,
)

coord = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord)


def _segment_distance(a: Point3, b: Point3, c: Point3) -> float:
    pa, pb, pc = (np.asarray(p, dtype=float) for p in (a, b, c))
    ab = pb - pa
    denom = float(ab @ ab)
    t = 0.0 if denom == 0.0 else float(np.clip((pc - pa) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(pa + t * ab - pc))


def test_no_obstacle_is_straight_line() -> None:
    a, b = (1.0, 2.0, 3.0), (4.0, 6.0, 3.0)
    assert leg_length_m(a, b) == pytest.approx(5.0)
    far = [Obstacle((100.0, 100.0, 100.0), 1.0)]
    assert leg_length_m(a, b, far, 0.5) == pytest.approx(5.0)


def test_sphere_on_the_segment_analytic() -> None:
    # a and b at distance 10 on either side of a unit sphere: 2·sqrt(99) + arc(π − 2·acos(0.1)).
    expected = 2.0 * math.sqrt(99.0) + (math.pi - 2.0 * math.acos(0.1))
    got = sphere_path_length_m((-10.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    assert got == pytest.approx(expected, rel=1e-12)
    # Through leg_length_m: physical radius 0.5 + margin 0.5.
    obstacle = [Obstacle((0.0, 0.0, 0.0), 0.5)]
    assert leg_length_m((-10.0, 0.0, 0.0), (10.0, 0.0, 0.0), obstacle, 0.5) == pytest.approx(expected)


def test_tangent_endpoint_has_no_tangent_segment() -> None:
    # a on the sphere surface, b diametrically opposite: half a great circle.
    got = sphere_path_length_m((-1.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    assert got == pytest.approx(math.pi)


@settings(max_examples=200, deadline=None)
@given(a=point, b=point, c=point, r=st.floats(0.1, 5.0))
def test_around_sphere_bounds(a: Point3, b: Point3, c: Point3, r: float) -> None:
    straight = math.dist(a, b)
    got = sphere_path_length_m(a, b, c, r)
    assert got >= straight - 1e-9
    # Replacing the chord through the sphere by the arc over it is a valid path, so
    # the shortest path is at most straight + (π − 2)·R.
    assert got <= straight + (math.pi - 2.0) * r + 1e-9
    if _segment_distance(a, b, c) >= r:
        assert got == pytest.approx(straight, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(a=point, b=point, c=point, r=st.floats(0.1, 5.0))
def test_around_sphere_symmetric(a: Point3, b: Point3, c: Point3, r: float) -> None:
    assert sphere_path_length_m(a, b, c, r) == pytest.approx(sphere_path_length_m(b, a, c, r), rel=1e-9, abs=1e-9)


def test_endpoint_inside_margin_shrinks_radius_and_inside_obstacle_is_unreachable() -> None:
    obstacle = [Obstacle((0.0, 0.0, 0.0), 1.0)]
    # 1.2 m from the centre: outside the physical sphere, inside the 0.5 m margin.
    length = leg_length_m((-1.2, 0.0, 0.0), (10.0, 0.0, 0.0), obstacle, 0.5)
    assert math.isfinite(length)
    assert length > 11.2
    assert math.isinf(leg_length_m((-0.5, 0.0, 0.0), (10.0, 0.0, 0.0), obstacle, 0.5))


def test_vectorised_matches_scalar() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(12, 3))
    obstacles = [Obstacle((0.0, 0.0, 0.0), 1.0), Obstacle((3.0, -2.0, 1.0), 0.7)]
    matrix = leg_lengths_m(pts, pts, obstacles, 0.3)
    for i, j in itertools.product(range(12), repeat=2):
        a, b = tuple(pts[i]), tuple(pts[j])
        expected = math.dist(a, b) + sum(
            sphere_path_length_m(a, b, o.center_enu_m, o.radius_m + 0.3) - math.dist(a, b) for o in obstacles
        )
        if any(math.dist(p, o.center_enu_m) < o.radius_m for p in (a, b) for o in obstacles) and i != j:
            assert math.isinf(matrix[i, j])
        else:
            assert matrix[i, j] == pytest.approx(expected, abs=1e-9)


def _instance(obstacles: Sequence[Obstacle] = (), rtb: bool = False, battery: Battery | None = None) -> Instance:
    drones = (
        Drone(2, (0.0, 0.0, 10.0), (0.0, -2.0, 10.0), 3.0, battery),
        Drone(1, (0.0, 5.0, 10.0), (0.0, 5.0, 10.0), 2.0),
    )
    wps = tuple(Waypoint(10 - k, (float(3 * k), float(k % 3), 10.0)) for k in range(6))
    return Instance(drones, wps, tuple(obstacles), rtb)


def test_compiled_matrix_is_an_integer_metric() -> None:
    problem = compile_problem(_instance([Obstacle((6.0, 1.0, 10.0), 0.5)]))
    d = problem.dist_mm
    assert d.dtype == np.int64
    n = d.shape[0] - 1  # without the dummy node
    assert (d[:n, :n] == d[:n, :n].T).all()
    assert (np.diag(d) == 0).all()
    assert (d[problem.dummy] == 0).all() and (d[:, problem.dummy] == 0).all()
    core = d[:n, :n]
    assert (core[:, None, :] <= core[:, :, None] + core[None, :, :]).all()  # d(i,k) <= d(i,j) + d(j,k)
    # Ids are sorted: index order is id order.
    assert problem.waypoint_ids == tuple(sorted(problem.waypoint_ids))
    assert problem.drone_ids == (1, 2)


def test_obstacle_lengthens_only_crossing_legs() -> None:
    plain = compile_problem(_instance())
    blocked = compile_problem(_instance([Obstacle((6.0, 1.0, 10.0), 0.5)]))
    assert (blocked.dist_mm >= plain.dist_mm).all()
    assert (blocked.dist_mm > plain.dist_mm).any()


def test_route_costs_open_and_closed() -> None:
    problem = compile_problem(_instance())
    i = problem.drone_index(2)
    seq = [0, 1, 2]
    rows = problem.dist_rows
    start, base = problem.anchor[i], problem.base[i]
    open_len = rows[start][0] + rows[0][1] + rows[1][2]
    assert cost_length_mm(problem, i, seq) == open_len
    assert closed_length_mm(problem, i, seq) == open_len + rows[2][base]
    assert time_us(problem, i, open_len) == round(open_len * 1000 / 3.0)
    rtb = compile_problem(_instance(rtb=True))
    assert cost_length_mm(rtb, i, seq) == open_len + rows[2][base]


def test_battery_range_and_feasibility() -> None:
    battery = Battery(capacity_ah=2.0, charge_ah=1.0, reserve_ah=0.2, draw_ah_per_m=0.001, landing_ah=0.1)
    assert battery.range_m(3.0) == pytest.approx((1.0 - 0.2 - 0.1) / 0.001)
    assert Battery(1.0, 1.0).range_m(2.0) == math.inf
    assert Battery(1.0, 0.1, reserve_ah=0.2, draw_ah_per_s=0.001).range_m(2.0) == 0.0
    timed = Battery.from_currents(2.0, 9.74, reserve_frac=0.1, landing_current_a=8.47, landing_time_s=5.0)
    assert timed.reserve_ah == pytest.approx(0.2)
    assert timed.draw_ah_per_s == pytest.approx(9.74 / 3600)
    assert timed.range_m(3.0) == pytest.approx((2.0 - 0.2 - 8.47 * 5 / 3600) / (9.74 / 3600 / 3.0))
    assert timed.recharged().charge_ah == 2.0

    problem = compile_problem(_instance(battery=Battery(1.0, 1.0, draw_ah_per_m=1.0 / 30.0)))  # 30 m range
    i = problem.drone_index(2)
    assert problem.range_mm[i] == 30_000
    assert problem.range_mm[problem.drone_index(1)] == UNLIMITED_MM
    for seq in ([], [0], [0, 1], [0, 1, 2, 3], [5, 4, 3, 2, 1, 0]):
        assert is_feasible(problem, i, seq) == (closed_length_mm(problem, i, seq) <= 30_000)


def test_locked_prefix_sets_anchor_and_offset_and_is_cut_to_battery() -> None:
    inst = _instance()
    problem = compile_problem(inst, {2: (10, 9)})
    i = problem.drone_index(2)
    k10, k9 = problem.waypoint_index(10), problem.waypoint_index(9)
    assert problem.locked[i] == (k10, k9)
    assert problem.anchor[i] == k9
    start = len(problem.waypoint_ids) + i
    assert problem.offset_mm[i] == problem.dist_rows[start][k10] + problem.dist_rows[k10][k9]
    assert k10 not in problem.open_waypoints and k9 not in problem.open_waypoints
    # A battery too small for the whole prefix keeps only what fits.
    small = _instance(battery=Battery(1.0, 1.0, draw_ah_per_m=1.0 / 12.0))  # 12 m
    cut = compile_problem(small, {2: (10, 9, 8, 7)})
    assert len(cut.locked[cut.drone_index(2)]) < 4
    with pytest.raises(ValueError, match="locked twice"):
        compile_problem(inst, {2: (10,), 1: (10,)})
    with pytest.raises(ValueError, match="not in the instance"):
        compile_problem(inst, {2: (99,)})


def test_waypoint_inside_obstacle_is_unreachable() -> None:
    inst = Instance(
        (Drone(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),),
        (Waypoint(1, (5.0, 0.0, 0.0)), Waypoint(2, (10.0, 0.0, 0.0))),
        (Obstacle((10.0, 0.0, 0.0), 1.0),),
    )
    problem = compile_problem(inst)
    assert problem.unreachable == (problem.waypoint_index(2),)
    assert problem.open_waypoints == (problem.waypoint_index(1),)
