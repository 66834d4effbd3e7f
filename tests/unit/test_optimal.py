"""Exact min-max solver: brute force agreement, feasibility, reconstruction, speed."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest

from onboard.allocation.assignment import Assignment, DroneRoute
from onboard.allocation.auction import allocate
from onboard.allocation.epoch import AllocatorConfig
from onboard.allocation.instance import Battery, Drone, Instance, random_instance
from onboard.allocation.optimal import MAX_EXACT_WAYPOINTS, solve_min_makespan
from onboard.allocation.result import evaluate_assignment
from onboard.allocation.routing import Problem, compile_problem, cost_length_mm, is_feasible, time_us


def brute_force_us(problem: Problem) -> float:
    """Min over all assignments and all visiting orders of the max route time (µs)."""
    wps = problem.open_waypoints
    n = problem.n_drones
    best_per_drone: list[dict[frozenset[int], float]] = []
    subsets = [frozenset(c) for r in range(len(wps) + 1) for c in itertools.combinations(wps, r)]
    for i in range(n):
        table = {}
        for s in subsets:
            best = math.inf
            for perm in itertools.permutations(sorted(s)):
                if is_feasible(problem, i, list(perm)):
                    best = min(best, time_us(problem, i, cost_length_mm(problem, i, list(perm))))
            table[s] = best
        best_per_drone.append(table)
    best = math.inf
    for labels in itertools.product(range(n), repeat=len(wps)):
        parts = [frozenset(w for w, lab in zip(wps, labels, strict=True) if lab == i) for i in range(n)]
        best = min(best, max(best_per_drone[i][parts[i]] for i in range(n)))
    return best


@pytest.mark.parametrize(
    ("n", "m", "base", "rtb"),
    [(2, 5, False, False), (2, 5, True, True), (3, 5, False, False), (3, 5, True, True), (1, 6, False, False)],
)
def test_matches_brute_force(n: int, m: int, base: bool, rtb: bool) -> None:
    for seed in range(6):
        problem = compile_problem(
            random_instance(np.random.default_rng(seed), n, m, base_start=base, return_to_base=rtb)
        )
        result = solve_min_makespan(problem)
        assert result.makespan_us == brute_force_us(problem)


def test_matches_brute_force_with_battery_limits() -> None:
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        inst = random_instance(rng, 2, 5)
        # Per-drone ranges of 12–25 m: some subsets and some orders become infeasible.
        drones = tuple(
            Drone(d.drone_id, d.pos_enu_m, d.base_enu_m, d.speed_m_s, Battery(1.0, 1.0, draw_ah_per_m=1.0 / r))
            for d, r in zip(inst.drones, rng.uniform(12.0, 25.0, size=2), strict=True)
        )
        problem = compile_problem(Instance(drones, inst.waypoints))
        expected = brute_force_us(problem)
        result = solve_min_makespan(problem)
        if math.isinf(expected):
            assert math.isinf(result.makespan_s) and result.routes == ()
        else:
            assert result.makespan_us == expected
            for i, route in enumerate(result.routes):
                assert is_feasible(problem, i, [problem.waypoint_index(w) for w in route])


def test_reconstructed_routes_achieve_the_makespan_and_cover_everything() -> None:
    for seed in range(10):
        inst = random_instance(np.random.default_rng(seed), 3, 9, return_to_base=seed % 2 == 0)
        problem = compile_problem(inst)
        result = solve_min_makespan(problem)
        assignment = Assignment(tuple(DroneRoute(d, r) for d, r in zip(problem.drone_ids, result.routes, strict=True)))
        assert sorted(w for r in result.routes for w in r) == sorted(problem.waypoint_ids)
        assert evaluate_assignment(problem, assignment).makespan_us == result.makespan_us


def test_no_allocator_beats_the_optimum() -> None:
    for seed in range(15):
        inst = random_instance(np.random.default_rng(seed), 3, 8)
        optimum = solve_min_makespan(compile_problem(inst)).makespan_us
        assert optimum is not None
        for config in (
            AllocatorConfig.auction(),
            AllocatorConfig.auction(local_search=False),
            AllocatorConfig.chaos_bid(),
        ):
            assert allocate(inst, config).makespan_us >= optimum


def test_infeasible_cover_and_size_limit() -> None:
    inst = random_instance(np.random.default_rng(0), 1, 4)
    tiny = Instance(
        (Drone(1, inst.drones[0].pos_enu_m, inst.drones[0].base_enu_m, 1.0, Battery(1.0, 1.0, draw_ah_per_m=1.0)),),
        inst.waypoints,
    )  # 1 m range
    result = solve_min_makespan(compile_problem(tiny))
    assert math.isinf(result.makespan_s) and result.makespan_us is None
    with pytest.raises(ValueError, match="at most"):
        solve_min_makespan(compile_problem(random_instance(np.random.default_rng(0), 2, MAX_EXACT_WAYPOINTS + 1)))


def test_3x10_is_fast() -> None:
    problem = compile_problem(random_instance(np.random.default_rng(7), 3, 10))
    solve_min_makespan(problem)  # warm the pair cache
    t0 = time.perf_counter()
    solve_min_makespan(problem)
    assert time.perf_counter() - t0 < 0.5
