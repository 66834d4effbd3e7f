"""Baseline control laws (control.md §5) and the by-name selection of all three laws.

* **PID-BF** (§5.1, stand-in for the paper's ref. [30]): a_nom = p̈_r − Kp sat_E(e) − Kd(v − ṗ_r) − Ki∫e,
  with the CLF's linearisation as gains (Kp = 1 + k1k2, Kd = k1 + k2), Ki = 0.1, |∫e_i| ≤ 0.5 m·s and
  sat_E(e) = e·min(1, E/|e|), E = v_cruise·Kd/Kp so cruise speeds match BS-CLBF. Safety filter: the *same*
  barrier rows as :mod:`onboard.control.clbf` with the hard min-norm switch λ = max(0, c_j) (the closed-form
  CBF-QP; the exact QP for obtuse rows), then the same prioritised saturation. No reference bypass: the
  comparison isolates the nominal law.
* **Grid A\\*** (§5.2, stand-in for PICO [26]): A* on a 6-connected 3-D grid of 1 m cells with the
  Manhattan heuristic, bounds [−30, 50]² × [0, 20] m, every cell whose centre lies within ρ + (√3/2)·cell
  of an obstacle centre blocked. Among the shortest paths the search prefers fewer turns (a 1e-3 turn
  cost, smaller than one step, so path length stays optimal), then keeps only the corner cells plus the
  mission waypoints, and follows them with the CLF in regulation mode (no barrier by default, as
  specified), switching target when |p − w| < 0.5 m.

:func:`make_controller` returns any of the three behind :class:`onboard.control.clbf.Controller`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from itertools import pairwise

from onboard.control.certificate import ControlOutput
from onboard.control.clbf import ClbfController, Controller, clbf_step, filtered_step, next_source
from onboard.control.gains import ClbfGains, Neighbour, VehicleState
from onboard.control.geometry import Geofence, Sphere, Vec3, distance, vec3
from onboard.control.reference import (
    CircleReference,
    HoldReference,
    Mission,
    Reference,
    ReferenceSource,
)

__all__ = [
    "ControlLaw",
    "GridController",
    "GridParams",
    "PidBfController",
    "PidGains",
    "PlanningError",
    "make_controller",
    "pid_bf_nominal",
    "plan_grid_path",
]


# --------------------------------------------------------------------------------------------------
# PID-BF


@dataclass(frozen=True, slots=True)
class PidGains:
    """PID-BF nominal gains (§5.1).

    Parameters
    ----------
    kp
        Position gain, 1/s².
    kd
        Velocity gain, 1/s.
    ki
        Integral gain, 1/s³.
    integral_clamp_m_s
        Clamp on each component of ∫e, m·s.
    sat_error_m
        E of sat_E, m.
    """

    kp: float = 1.9
    kd: float = 2.1
    ki: float = 0.1
    integral_clamp_m_s: float = 0.5
    sat_error_m: float = 2.8

    def __post_init__(self) -> None:
        if not (self.kp > 0.0 and self.kd > 0.0 and self.ki >= 0.0):
            raise ValueError(f"need kp > 0, kd > 0, ki >= 0, got {self.kp}, {self.kd}, {self.ki}")
        if not (self.integral_clamp_m_s >= 0.0 and self.sat_error_m > 0.0):
            raise ValueError("integral_clamp_m_s must be >= 0 and sat_error_m > 0")

    @classmethod
    def matched(cls, gains: ClbfGains, ki: float = 0.1) -> PidGains:
        """Gains matched to a CLF (§5.1): Kp = 1 + k1k2, Kd = k1 + k2, E = v_cruise·Kd/Kp."""
        kp = 1.0 + gains.k1 * gains.k2
        kd = gains.k1 + gains.k2
        return cls(kp=kp, kd=kd, ki=ki, sat_error_m=gains.cruise_speed_m_s * kd / kp)


def pid_bf_nominal(state: VehicleState, ref: Reference, integral_m_s: Vec3, pid: PidGains) -> Vec3:
    """a_nom = p̈_r − Kp sat_E(e) − Kd(v − ṗ_r) − Ki∫e (§5.1), ENU, m/s²."""
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    rx, ry, rz = ref.pos_enu_m
    rvx, rvy, rvz = ref.vel_enu_m_s
    ax, ay, az = ref.acc_enu_m_s2
    ex, ey, ez = px - rx, py - ry, pz - rz
    en = math.sqrt(ex * ex + ey * ey + ez * ez)
    k = min(1.0, pid.sat_error_m / en) if en > 0.0 else 1.0
    ix, iy, iz = integral_m_s
    return (
        ax - pid.kp * k * ex - pid.kd * (vx - rvx) - pid.ki * ix,
        ay - pid.kp * k * ey - pid.kd * (vy - rvy) - pid.ki * iy,
        az - pid.kp * k * ez - pid.kd * (vz - rvz) - pid.ki * iz,
    )


class PidBfController:
    """PID-BF behind the :class:`onboard.control.clbf.Controller` interface (§5.1).

    The integrator is advanced with the time between steps (rectangle rule, gaps clipped to 0.1 s) and
    reset when a mission is set.

    Parameters
    ----------
    gains
        Barrier gains and limits (and the CLF used for the certificate's V); bypass is ignored.
    pid
        PID gains; default :meth:`PidGains.matched` to ``gains``.
    fence
        Optional geofence.
    """

    name = "pid-bf"

    def __init__(self, gains: ClbfGains | None = None, pid: PidGains | None = None,
                 fence: Geofence | None = None) -> None:
        self.gains = gains if gains is not None else ClbfGains.circle()
        self.pid = pid if pid is not None else PidGains.matched(self.gains)
        self.fence = fence
        self._source: ReferenceSource | None = None
        self._integral: Vec3 = (0.0, 0.0, 0.0)
        self._t_last: float | None = None

    @property
    def integral_m_s(self) -> Vec3:
        """Current integrator state ∫e, m·s."""
        return self._integral

    def set_mission(
        self, t_s: float, state: VehicleState, mission: Mission, obstacles: Sequence[Sphere] = ()
    ) -> None:
        """Start or replace the mission (integrator reset)."""
        self._source = next_source(self._source, t_s, state, mission)
        self._integral = (0.0, 0.0, 0.0)
        self._t_last = None

    def step(
        self,
        t_s: float,
        state: VehicleState,
        obstacles: Sequence[Sphere] = (),
        neighbours: Sequence[Neighbour] = (),
    ) -> ControlOutput:
        """One PID-BF step at ``t_s`` (s)."""
        if self._source is None:
            self._source = HoldReference(state.pos_enu_m, state.yaw_rad)
        ref = self._source.sample(t_s, state.pos_enu_m)
        dt = 0.0 if self._t_last is None else min(max(t_s - self._t_last, 0.0), 0.1)
        self._t_last = t_s
        lim = self.pid.integral_clamp_m_s
        p, r, i = state.pos_enu_m, ref.pos_enu_m, self._integral
        self._integral = (
            min(max(i[0] + dt * (p[0] - r[0]), -lim), lim),
            min(max(i[1] + dt * (p[1] - r[1]), -lim), lim),
            min(max(i[2] + dt * (p[2] - r[2]), -lim), lim),
        )
        a_nom = pid_bf_nominal(state, ref, self._integral, self.pid)
        return filtered_step(state, ref, a_nom, obstacles, neighbours, self.gains, self.fence, hard_switch=True)


# --------------------------------------------------------------------------------------------------
# Grid A*


class PlanningError(ValueError):
    """No grid path exists (goal blocked or outside the bounds, or the search space is exhausted)."""


@dataclass(frozen=True, slots=True)
class GridParams:
    """Grid-search baseline parameters (§5.2).

    Parameters
    ----------
    cell_m
        Cell size, m; cell centres lie at ``bounds_min_enu_m + i·cell_m``.
    bounds_min_enu_m, bounds_max_enu_m
        Search box, local ENU, m.
    switch_radius_m
        Distance at which the follower switches to the next corner, m.
    turn_cost
        Tie-break cost of one turn (in cells); keep it < 1 so path length stays optimal.
    max_expansions
        Search budget (states popped) before :class:`PlanningError`.
    use_barrier
        Apply the barrier rows (spheres and neighbours) while following; §5.2 says no barrier.
    """

    cell_m: float = 1.0
    bounds_min_enu_m: Vec3 = (-30.0, -30.0, 0.0)
    bounds_max_enu_m: Vec3 = (50.0, 50.0, 20.0)
    switch_radius_m: float = 0.5
    turn_cost: float = 1e-3
    max_expansions: int = 2_000_000
    use_barrier: bool = False

    def __post_init__(self) -> None:
        if not self.cell_m > 0.0:
            raise ValueError(f"cell_m must be > 0, got {self.cell_m}")
        if any(hi <= lo for lo, hi in zip(self.bounds_min_enu_m, self.bounds_max_enu_m, strict=True)):
            raise ValueError("bounds_max_enu_m must exceed bounds_min_enu_m on every axis")
        if not 0.0 <= self.turn_cost < 1.0:
            raise ValueError(f"turn_cost must be in [0, 1), got {self.turn_cost}")


_DIRS: tuple[tuple[int, int, int], ...] = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
_Cell = tuple[int, int, int]


def _blocked_cells(obstacles: Sequence[Sphere], gains: ClbfGains, grid: GridParams,
                   shape: _Cell) -> set[_Cell]:
    """Cells whose centre lies within ρ + (√3/2)·cell of an obstacle centre."""
    blocked: set[_Cell] = set()
    c = grid.cell_m
    lo = grid.bounds_min_enu_m
    inflate = gains.vehicle_radius_m + gains.margin_m
    for ob in obstacles:
        rad = ob.radius_m + inflate + 0.5 * math.sqrt(3.0) * c
        ranges = []
        for ax in range(3):
            a = max(0, math.floor((ob.center_enu_m[ax] - rad - lo[ax]) / c))
            b = min(shape[ax] - 1, math.ceil((ob.center_enu_m[ax] + rad - lo[ax]) / c))
            ranges.append(range(a, b + 1))
        r2 = rad * rad
        for i in ranges[0]:
            dx = lo[0] + i * c - ob.center_enu_m[0]
            for j in ranges[1]:
                dy = lo[1] + j * c - ob.center_enu_m[1]
                for k in ranges[2]:
                    dz = lo[2] + k * c - ob.center_enu_m[2]
                    if dx * dx + dy * dy + dz * dz <= r2:
                        blocked.add((i, j, k))
    return blocked


def plan_grid_path(
    start_enu_m: Vec3,
    goal_enu_m: Vec3,
    obstacles: Sequence[Sphere] = (),
    gains: ClbfGains | None = None,
    grid: GridParams | None = None,
) -> tuple[Vec3, ...]:
    """A* on the 6-connected grid from ``start_enu_m`` to ``goal_enu_m`` (§5.2).

    Parameters
    ----------
    start_enu_m, goal_enu_m
        Start and goal, local ENU, m; snapped to the nearest cell centre for the search.
    obstacles
        Spheres, inflated by ``gains.vehicle_radius_m + gains.margin_m`` and half a cell diagonal.
    gains
        For the inflation (default :class:`ClbfGains`).
    grid
        Grid parameters (default :class:`GridParams`).

    Returns
    -------
    tuple[Vec3, ...]
        The corner-cell centres (direction changes) followed by the exact goal (just ``(goal,)`` when
        start and goal share a cell).

    Raises
    ------
    PlanningError
        If the goal is outside the bounds or blocked, or no path exists.
    """
    g = gains if gains is not None else ClbfGains()
    gp = grid if grid is not None else GridParams()
    c = gp.cell_m
    lo, hi = gp.bounds_min_enu_m, gp.bounds_max_enu_m
    shape: _Cell = (
        int(math.floor((hi[0] - lo[0]) / c)) + 1,
        int(math.floor((hi[1] - lo[1]) / c)) + 1,
        int(math.floor((hi[2] - lo[2]) / c)) + 1,
    )

    def snap(p: Vec3) -> _Cell:
        return (round((p[0] - lo[0]) / c), round((p[1] - lo[1]) / c), round((p[2] - lo[2]) / c))

    def inside(cell: _Cell) -> bool:
        return 0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1] and 0 <= cell[2] < shape[2]

    start, goal = vec3(start_enu_m), vec3(goal_enu_m)
    s_cell, g_cell = snap(start), snap(goal)
    if not inside(g_cell):
        raise PlanningError(f"goal {goal} outside the grid bounds")
    if not inside(s_cell):
        raise PlanningError(f"start {start} outside the grid bounds")
    blocked = _blocked_cells(obstacles, g, gp, shape)
    if g_cell in blocked:
        raise PlanningError(f"goal {goal} lies in a blocked cell")
    blocked.discard(s_cell)  # the vehicle is where it is; let it leave an inflated cell
    if s_cell == g_cell:
        return (goal,)

    def h(cell: _Cell) -> float:
        return float(abs(cell[0] - g_cell[0]) + abs(cell[1] - g_cell[1]) + abs(cell[2] - g_cell[2]))

    # States are (cell, incoming direction index); -1 for the start.
    State = tuple[_Cell, int]
    start_state: State = (s_cell, -1)
    best: dict[State, float] = {start_state: 0.0}
    parent: dict[State, State] = {}
    heap: list[tuple[float, float, int, State]] = [(h(s_cell), 0.0, 0, start_state)]
    counter = 0
    expansions = 0
    end: State | None = None
    while heap:
        _f, gcost, _, st = heapq.heappop(heap)
        if gcost > best.get(st, math.inf):
            continue
        cell, d_in = st
        if cell == g_cell:
            end = st
            break
        expansions += 1
        if expansions > gp.max_expansions:
            raise PlanningError("grid search budget exhausted")
        for d, (di, dj, dk) in enumerate(_DIRS):
            nxt = (cell[0] + di, cell[1] + dj, cell[2] + dk)
            if not inside(nxt) or nxt in blocked:
                continue
            ng = gcost + 1.0 + (gp.turn_cost if d_in not in (-1, d) else 0.0)
            ns: State = (nxt, d)
            if ng < best.get(ns, math.inf):
                best[ns] = ng
                parent[ns] = st
                counter += 1
                heapq.heappush(heap, (ng + h(nxt), ng, counter, ns))
    if end is None:
        raise PlanningError(f"no grid path from {start} to {goal}")
    chain: list[State] = [end]
    while chain[-1] in parent:
        chain.append(parent[chain[-1]])
    chain.reverse()
    corners: list[Vec3] = []
    for a, b in pairwise(chain[1:]):
        if a[1] != b[1]:
            i, j, k = a[0]
            corners.append((lo[0] + i * c, lo[1] + j * c, lo[2] + k * c))
    corners.append(goal)
    return tuple(corners)


class GridController:
    """Grid A* planner + CLF regulation follower behind the :class:`onboard.control.clbf.Controller` interface.

    Parameters
    ----------
    gains
        CLF gains used for regulation (default :meth:`ClbfGains.waypoint`); bypass is not used.
    grid
        Grid parameters.
    fence
        Optional geofence (applied only with ``grid.use_barrier``).
    """

    name = "grid"

    def __init__(self, gains: ClbfGains | None = None, grid: GridParams | None = None,
                 fence: Geofence | None = None) -> None:
        self.gains = (gains if gains is not None else ClbfGains.waypoint()).with_bypass(False)
        self.grid = grid if grid is not None else GridParams()
        self.fence = fence
        self._plan: tuple[Vec3, ...] = ()
        self._mission_points: frozenset[int] = frozenset()
        self._index = 0
        self._yaw = 0.0

    @property
    def plan(self) -> tuple[Vec3, ...]:
        """Points to fly through: corner cells and mission waypoints, in order."""
        return self._plan

    @property
    def target_index(self) -> int:
        """Index in :attr:`plan` of the current target."""
        return self._index

    def set_mission(
        self, t_s: float, state: VehicleState, mission: Mission, obstacles: Sequence[Sphere] = ()
    ) -> None:
        """Plan corner paths between consecutive points (current position, then each waypoint).

        Raises
        ------
        PlanningError
            If a leg cannot be planned.
        TypeError
            For a circle mission (the grid law flies waypoint and hold missions only).
        """
        if isinstance(mission, CircleReference):
            raise TypeError("the grid law flies waypoint or hold missions, not a time-parameterised circle")
        if isinstance(mission, HoldReference):
            points: tuple[Vec3, ...] = (mission.pos_enu_m,)
            self._yaw = mission.yaw_rad
        else:
            points = mission.waypoints_enu_m
            self._yaw = mission.params.yaw_rad
        plan: list[Vec3] = []
        marks: list[int] = []
        here = state.pos_enu_m
        for w in points:
            plan.extend(plan_grid_path(here, w, obstacles, self.gains, self.grid))
            marks.append(len(plan) - 1)
            here = w
        self._plan = tuple(plan)
        self._mission_points = frozenset(marks)
        self._index = 0

    def step(
        self,
        t_s: float,
        state: VehicleState,
        obstacles: Sequence[Sphere] = (),
        neighbours: Sequence[Neighbour] = (),
    ) -> ControlOutput:
        """Regulate to the current plan point; switch within ``switch_radius_m``."""
        if not self._plan:
            self._plan = (state.pos_enu_m,)
            self._index = 0
        while self._index < len(self._plan) - 1 and (
            distance(state.pos_enu_m, self._plan[self._index]) < self.grid.switch_radius_m
        ):
            self._index += 1
        ref = HoldReference(self._plan[self._index], self._yaw).at(t_s)
        if self.grid.use_barrier:
            return clbf_step(state, ref, obstacles, neighbours, self.gains, self.fence)
        return clbf_step(state, ref, (), (), self.gains, None)


# --------------------------------------------------------------------------------------------------
# Selection by name


class ControlLaw(Enum):
    """The three outer-loop laws, by their configuration names."""

    CLBF = "clbf"
    PID_BF = "pid-bf"
    GRID = "grid"


def make_controller(
    law: ControlLaw | str,
    gains: ClbfGains | None = None,
    fence: Geofence | None = None,
    grid: GridParams | None = None,
) -> Controller:
    """Build the controller for ``law`` (``"clbf"``, ``"pid-bf"`` or ``"grid"``).

    Raises
    ------
    ValueError
        For an unknown law name.
    """
    kind = law if isinstance(law, ControlLaw) else ControlLaw(law)
    if kind is ControlLaw.CLBF:
        return ClbfController(gains, fence)
    if kind is ControlLaw.PID_BF:
        return PidBfController(gains, None, fence)
    return GridController(gains, grid, fence)
