"""The end of an epoch's auction and its result (pure): local search, then the leftover insertion; the metrics
of an assignment; the ``skybid allocate`` output object.

Termination: the auction ends when no waypoint is open or every member has passed. With local search
(:func:`finish`), waypoints left open are re-offered after the search (shorter routes may now fit them
within the battery; cheapest feasible insertion by the same min key as the auction) and the search re-run;
whatever still fits nowhere is reported as *unassigned*. Each drone then publishes the
:func:`~onboard.allocation.assignment.assignment_hash` of its result; the mission starts when every member's
hash matches.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import TypedDict

from onboard.allocation.assignment import Assignment, DroneRoute, assignment_hash
from onboard.allocation.epoch import AllocatorConfig
from onboard.allocation.local_search import cheapest_feasible_insertion, improve_routes
from onboard.allocation.rounds import RoundState
from onboard.allocation.routing import Problem, closed_length_mm, cost_length_mm, time_us

__all__ = [
    "AllocationOutput",
    "AllocationResult",
    "RouteMetrics",
    "allocation_output",
    "evaluate_assignment",
    "finish",
    "improve_assignment",
]


@dataclass(frozen=True, slots=True)
class RouteMetrics:
    """Length, time and (if the drone has a battery) charge of one drone's route."""

    drone_id: int
    length_m: float
    time_s: float
    time_us: int
    charge_needed_ah: float | None


@dataclass(frozen=True, slots=True)
class AllocationResult:
    """An assignment with its hash and metrics (makespan includes the leg home if ``return_to_base``)."""

    assignment: Assignment
    assignment_hash: str
    makespan_s: float
    makespan_us: int
    metrics: tuple[RouteMetrics, ...]

    def route_length_m(self) -> dict[int, float]:
        """``{drone_id: route length in metres}``."""
        return {m.drone_id: m.length_m for m in self.metrics}


# ----------------------------------------------------------------------------------------------------
# Metrics and local search on an assignment
# ----------------------------------------------------------------------------------------------------


def _to_assignment(problem: Problem, routes: Sequence[Sequence[int]], open_left: Collection[int]) -> Assignment:
    ids = problem.waypoint_ids
    out = []
    for i, seq in enumerate(routes):
        out.append(DroneRoute(problem.drone_ids[i], tuple(ids[k] for k in (*problem.locked[i], *seq))))
    unassigned = sorted(ids[k] for k in (*open_left, *problem.unreachable))
    return Assignment(tuple(out), tuple(unassigned))


def _free_routes(problem: Problem, assignment: Assignment) -> list[list[int]]:
    routes: list[list[int]] = []
    for i, drone_id in enumerate(problem.drone_ids):
        ks = [problem.waypoint_index(w) for w in assignment.route_of(drone_id)]
        n_locked = len(problem.locked[i])
        if tuple(ks[:n_locked]) != problem.locked[i]:
            raise ValueError(f"drone {drone_id}: route does not start with its locked prefix")
        routes.append(ks[n_locked:])
    return routes


def evaluate_assignment(problem: Problem, assignment: Assignment) -> AllocationResult:
    """Metrics of ``assignment`` on ``problem`` (integer mm → metres; times via :func:`time_us`).

    ``charge_needed_ah`` is the charge of the closed route (through the leg home) for drones with a
    battery, None otherwise.
    """
    metrics: list[RouteMetrics] = []
    for i, seq in enumerate(_free_routes(problem, assignment)):
        length = cost_length_mm(problem, i, seq)
        t_us = time_us(problem, i, length)
        battery = problem.batteries[i]
        charge = None
        if battery is not None:
            charge = battery.charge_needed_ah(closed_length_mm(problem, i, seq) / 1000.0, problem.speed_m_s[i])
        metrics.append(RouteMetrics(problem.drone_ids[i], length / 1000.0, t_us / 1e6, t_us, charge))
    makespan_us = max((m.time_us for m in metrics), default=0)
    return AllocationResult(assignment, assignment_hash(assignment), makespan_us / 1e6, makespan_us, tuple(metrics))


def improve_assignment(problem: Problem, assignment: Assignment, max_moves: int | None = None) -> Assignment:
    """:func:`improve_routes` on an assignment (locked prefixes and unassigned waypoints untouched)."""
    routes = improve_routes(problem, _free_routes(problem, assignment), max_moves)
    return Assignment(_to_assignment(problem, routes, ()).routes, assignment.unassigned)


# ----------------------------------------------------------------------------------------------------
# The end of the auction
# ----------------------------------------------------------------------------------------------------


def _insert_leftovers(problem: Problem, routes: list[list[int]], left: set[int]) -> bool:
    """Insert waypoints that became feasible (local search shortened routes), SSI-style by min key.

    Repeatedly takes the minimum (route time after cheapest feasible insertion, drone id, waypoint id)
    over all leftovers and drones. Returns whether anything was inserted.
    """
    inserted = False
    while left:
        best: tuple[int, int, int] | None = None
        best_route: list[int] = []
        for k in sorted(left):
            for i in range(problem.n_drones):
                cand = cheapest_feasible_insertion(problem, i, routes[i], k)
                if cand is None:
                    continue
                key = (time_us(problem, i, cost_length_mm(problem, i, cand)), problem.drone_ids[i], k)
                if best is None or key < best:
                    best, best_route = key, cand
        if best is None:
            break
        i = problem.drone_index(best[1])
        routes[i] = best_route
        left.discard(best[2])
        inserted = True
    return inserted


def finish(problem: Problem, config: AllocatorConfig, state: RoundState) -> Assignment:
    """Local search (if configured), then re-insert leftovers that now fit, and repeat while that helps."""
    routes = [list(s) for s in state.routes]
    left = set(state.open)
    if config.local_search:
        routes = improve_routes(problem, routes, config.max_moves)
        while left and _insert_leftovers(problem, routes, left):
            routes = improve_routes(problem, routes, config.max_moves)
    return _to_assignment(problem, routes, left)


# ----------------------------------------------------------------------------------------------------
# The skybid allocate output object
# ----------------------------------------------------------------------------------------------------


class AllocationOutput(TypedDict):
    """The ``skybid allocate`` output object (JSON-serialisable; drone ids as string keys).

    Lengths and the makespan include the leg home when the mission returns to base.
    """

    assignment: dict[str, list[int]]
    makespan_s: float
    route_length_m: dict[str, float]
    unassigned: list[int]
    assignment_hash: str


def allocation_output(result: AllocationResult) -> AllocationOutput:
    """The ``skybid allocate`` output object for ``result`` (see :class:`AllocationOutput`)."""
    return {
        "assignment": {str(r.drone_id): list(r.waypoint_ids) for r in result.assignment.routes},
        "makespan_s": result.makespan_s,
        "route_length_m": {str(m.drone_id): m.length_m for m in result.metrics},
        "unassigned": list(result.assignment.unassigned),
        "assignment_hash": result.assignment_hash,
    }
