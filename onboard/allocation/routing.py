"""Leg lengths around spherical obstacles, route costs and battery feasibility.

Theory of operation
-------------------
* **Legs.** The shortest path between two points around one sphere (centre c, planning radius
  R = r + margin) lies in the plane through the two points and c: a tangent segment, an arc of the great
  circle, a tangent segment (:func:`sphere_path_length_m`). It is the straight line when the segment does
  not meet the sphere. With several obstacles a leg is the straight line plus the sum of the single-sphere
  detours; this is exact for one crossed sphere and an approximation when detours interact (the tangent
  path around one sphere entering another). An endpoint inside the planning radius but outside the
  physical sphere shrinks the planning radius to that endpoint's distance (the path then leaves the
  sphere tangentially). An endpoint inside a *physical* sphere is unreachable (infinite length).
* **Integer millimetres.** :func:`compile_problem` rounds every leg to integer millimetres once and takes
  the metric closure (Floyd–Warshall), so that route lengths are exact integer sums and the triangle
  inequality holds exactly: dropping a waypoint from a route never lengthens it. Everything downstream
  (bids, local search, feasibility) is then integer arithmetic and identical on every drone that built the
  same matrix; only the one-off rounding of each leg depends on floating point (``sqrt`` is correctly
  rounded, ``acos``/``atan2`` for arcs are not guaranteed to be across libms; the final assignment hash
  check catches any difference).
* **Time.** Flight time is ``length / speed`` in integer microseconds (:func:`time_us`), a correctly
  rounded IEEE division, so drones with different speeds compare bids exactly.
* **Battery.** A route is feasible when its *closed* length (through the leg home, whether or not the
  mission returns to base) is at most the drone's range ``range_mm``, derived once from its
  :class:`~onboard.allocation.instance.Battery` (charge minus reserve and landing, over the per-metre draw).

A :class:`Problem` is the compiled, index-based form of an :class:`~onboard.allocation.instance.Instance` for one
epoch: waypoint indices ``0..M-1`` in increasing id order, drone indices ``0..N-1`` in increasing id
order, and per drone an *anchor* node (its position, or its last locked waypoint), a fixed offset (the
locked prefix's length), its base node and its route *end* node (its base when the mission returns to
base, else a dummy node at distance 0 from everything).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from onboard.allocation.instance import Battery, Drone, Instance, Obstacle, Point3

__all__ = [
    "INF_MM",
    "UNLIMITED_MM",
    "Problem",
    "closed_length_mm",
    "compile_problem",
    "cost_length_mm",
    "is_feasible",
    "leg_length_m",
    "leg_lengths_m",
    "route_length_m",
    "sphere_path_length_m",
    "time_us",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

INF_MM = 10**12
"""Length (mm) standing for "unreachable" in the integer matrix (10⁹ km; sums stay far from int64 overflow)."""

UNLIMITED_MM = 2**62
"""Range (mm) of a drone without an energy limit."""


def sphere_path_length_m(a: Point3, b: Point3, center: Point3, radius_m: float) -> float:
    """Shortest path length from ``a`` to ``b`` around one sphere (metres).

    Tangent segment + great-circle arc + tangent segment in the plane of ``a``, ``b`` and the centre; the
    straight distance when segment ab does not meet the sphere. An endpoint inside the sphere shrinks the
    radius to that endpoint's distance from the centre (see the module notes).

    Parameters
    ----------
    a, b : Point3
        Leg endpoints, ENU metres.
    center : Point3
        Sphere centre, ENU metres.
    radius_m : float
        Planning radius (physical radius + margin), metres.
    """
    out = _detour_lengths(np.asarray([a], dtype=np.float64), np.asarray([b], dtype=np.float64), center, radius_m)
    return float(out[0, 0])


def leg_length_m(a: Point3, b: Point3, obstacles: Sequence[Obstacle] = (), margin_m: float = 0.0) -> float:
    """Planned length of one leg (metres) around ``obstacles`` inflated by ``margin_m``.

    ``math.inf`` when an endpoint lies strictly inside an obstacle's physical radius.
    """
    out = leg_lengths_m(np.asarray([a], dtype=np.float64), np.asarray([b], dtype=np.float64), obstacles, margin_m)
    return float(out[0, 0])


def leg_lengths_m(
    points_a: FloatArray, points_b: FloatArray, obstacles: Sequence[Obstacle] = (), margin_m: float = 0.0
) -> FloatArray:
    """All pairwise leg lengths (metres) from ``points_a`` (n, 3) to ``points_b`` (m, 3): shape (n, m).

    Straight line plus, per obstacle, the single-sphere detour (module notes); ``inf`` for pairs with an
    endpoint inside a physical sphere.
    """
    pa = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    pb = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    straight = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    total = straight.copy()
    for obstacle in obstacles:
        c = np.asarray(obstacle.center_enu_m, dtype=np.float64)
        around = _detour_lengths(pa, pb, obstacle.center_enu_m, obstacle.radius_m + margin_m)
        total += np.maximum(around - straight, 0.0)
        inside_a = np.linalg.norm(pa - c, axis=1) < obstacle.radius_m
        inside_b = np.linalg.norm(pb - c, axis=1) < obstacle.radius_m
        blocked = inside_a[:, None] | inside_b[None, :]
        same = np.all(pa[:, None, :] == pb[None, :, :], axis=2)
        total[blocked & ~same] = np.inf
    out: FloatArray = total
    return out


def _detour_lengths(pa: FloatArray, pb: FloatArray, center: Point3, radius_m: float) -> FloatArray:
    """Vectorised :func:`sphere_path_length_m` over all pairs (n, m)."""
    c = np.asarray(center, dtype=np.float64)
    u = pa - c  # (n, 3)
    v = pb - c  # (m, 3)
    du = np.linalg.norm(u, axis=1)[:, None]  # (n, 1)
    dv = np.linalg.norm(v, axis=1)[None, :]  # (1, m)
    r_eff = np.minimum(np.minimum(radius_m, du), dv)  # endpoint inside: shrink
    ab = pb[None, :, :] - pa[:, None, :]  # (n, m, 3)
    straight = np.linalg.norm(ab, axis=2)
    # Closest point of the segment to the centre.
    denom = np.where(straight > 0.0, straight**2, 1.0)
    t = np.clip(np.einsum("nmk,nk->nm", ab, -u) / denom, 0.0, 1.0)
    closest = u[:, None, :] + t[..., None] * ab  # relative to the centre
    miss = np.linalg.norm(closest, axis=2)
    crosses = (miss < r_eff) & (straight > 0.0) & (r_eff > 0.0)
    # Around the sphere (only meaningful where it crosses; guard the math elsewhere).
    cross_norm = np.linalg.norm(np.cross(u[:, None, :], v[None, :, :]), axis=2)
    dot = np.einsum("nk,mk->nm", u, v)
    theta = np.arctan2(cross_norm, dot)
    safe_r = np.where(crosses, r_eff, 0.0)
    du_b = np.broadcast_to(du, theta.shape)
    dv_b = np.broadcast_to(dv, theta.shape)
    ratio_a = np.divide(safe_r, du_b, out=np.zeros_like(theta), where=du_b > 0.0)
    ratio_b = np.divide(safe_r, dv_b, out=np.zeros_like(theta), where=dv_b > 0.0)
    alpha_a = np.arccos(np.clip(ratio_a, -1.0, 1.0))
    alpha_b = np.arccos(np.clip(ratio_b, -1.0, 1.0))
    tangent_a = np.sqrt(np.maximum(du_b**2 - safe_r**2, 0.0))
    tangent_b = np.sqrt(np.maximum(dv_b**2 - safe_r**2, 0.0))
    wrap = theta - alpha_a - alpha_b
    arc = safe_r * np.maximum(wrap, 0.0)
    around = tangent_a + tangent_b + arc
    # The tangent construction needs the arc angle to be positive; when it is not, the segment only grazes the
    # sphere (e.g. an endpoint exactly on the surface, where `miss < r` can hold by rounding) and is the path.
    detour = crosses & (wrap > 0.0)
    out: FloatArray = np.where(detour, np.maximum(around, straight), straight)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class Problem:
    """Compiled, index-based allocation problem for one epoch (module notes).

    Attributes
    ----------
    waypoint_ids : tuple of int
        Waypoint id of each waypoint index (increasing).
    drone_ids : tuple of int
        Drone id of each drone index (increasing).
    speed_m_s : tuple of float
        Cruise speed per drone index, m/s.
    batteries : tuple of (Battery or None)
        Battery per drone index (None: unlimited).
    dist_mm : ndarray of int64, shape (M + 2N + 1, M + 2N + 1)
        Metric-closed leg lengths in mm between nodes: waypoints ``0..M-1``, drone starts
        ``M..M+N-1``, bases ``M+N..M+2N-1``, and the dummy end node ``M+2N`` (0 to everything).
    dist_rows : tuple of tuple of int
        The same matrix as nested tuples, for fast scalar access in Python loops.
    anchor : tuple of int
        Node each drone's free route starts from (its position or its last locked waypoint).
    base : tuple of int
        Base node per drone.
    end : tuple of int
        End node of the route cost per drone: its base if ``return_to_base`` else the dummy node.
    offset_mm : tuple of int
        Length of each drone's locked prefix (position → locked waypoints), mm.
    range_mm : tuple of int
        Longest feasible *closed* route per drone (through the leg home), mm; :data:`UNLIMITED_MM`
        without an energy limit.
    locked : tuple of tuple of int
        Locked prefix (waypoint indices, flying order) per drone, kept as is by every allocator.
    open_waypoints : tuple of int
        Waypoint indices to allocate (reachable and not locked), increasing.
    unreachable : tuple of int
        Waypoint indices inside a physical obstacle (never assigned; reported).
    return_to_base : bool
        Whether route cost includes the leg home.
    """

    waypoint_ids: tuple[int, ...]
    drone_ids: tuple[int, ...]
    speed_m_s: tuple[float, ...]
    batteries: tuple[Battery | None, ...]
    dist_mm: IntArray
    dist_rows: tuple[tuple[int, ...], ...]
    anchor: tuple[int, ...]
    base: tuple[int, ...]
    end: tuple[int, ...]
    offset_mm: tuple[int, ...]
    range_mm: tuple[int, ...]
    locked: tuple[tuple[int, ...], ...]
    open_waypoints: tuple[int, ...]
    unreachable: tuple[int, ...]
    return_to_base: bool

    @property
    def n_drones(self) -> int:
        """Number of member drones N."""
        return len(self.drone_ids)

    @property
    def n_waypoints(self) -> int:
        """Number of waypoints M in the matrix (open, locked and unreachable)."""
        return len(self.waypoint_ids)

    @property
    def dummy(self) -> int:
        """Index of the zero-distance dummy end node."""
        return len(self.waypoint_ids) + 2 * len(self.drone_ids)

    def drone_index(self, drone_id: int) -> int:
        """Index of ``drone_id`` (KeyError if not a member)."""
        try:
            return self.drone_ids.index(drone_id)
        except ValueError:
            raise KeyError(drone_id) from None

    def waypoint_index(self, waypoint_id: int) -> int:
        """Index of ``waypoint_id`` (KeyError if absent)."""
        try:
            return self.waypoint_ids.index(waypoint_id)
        except ValueError:
            raise KeyError(waypoint_id) from None


def _range_mm(drone: Drone) -> int:
    if drone.battery is None:
        return UNLIMITED_MM
    range_m = drone.battery.range_m(drone.speed_m_s)
    if math.isinf(range_m):
        return UNLIMITED_MM
    return min(UNLIMITED_MM, math.floor(range_m * 1000.0))


def _metric_closure(d: IntArray) -> IntArray:
    out = d.copy()
    for k in range(out.shape[0]):
        np.minimum(out, out[:, k, None] + out[None, k, :], out=out)
    return out


def compile_problem(instance: Instance, locked: Mapping[int, Sequence[int]] | None = None) -> Problem:
    """Compile an instance into the integer-millimetre :class:`Problem` every allocator works on.

    Parameters
    ----------
    instance : Instance
        The epoch's shared inputs.
    locked : mapping drone id -> waypoint ids, optional
        Per drone a prefix it keeps and flies first, in this order (re-allocation: its current target,
        or all its tasks with ``rebid=False``). Each id must be a waypoint of the instance and locked at
        most once. A prefix that breaks the drone's battery budget is cut to its longest feasible prefix;
        the cut waypoints are allocated normally. Unreachable waypoints are never locked.

    Raises
    ------
    ValueError
        A locked id that is not a waypoint or a drone, or a waypoint locked twice.
    """
    drones = sorted(instance.drones, key=lambda d: d.drone_id)
    waypoints = sorted(instance.waypoints, key=lambda w: w.waypoint_id)
    n_w, n_d = len(waypoints), len(drones)
    points = np.asarray(
        [w.pos_enu_m for w in waypoints] + [d.pos_enu_m for d in drones] + [d.base_enu_m for d in drones],
        dtype=np.float64,
    ).reshape(-1, 3)
    legs_m = leg_lengths_m(points, points, instance.obstacles, instance.obstacle_margin_m)
    finite = np.isfinite(legs_m)
    mm = np.where(finite, np.rint(np.where(finite, legs_m, 0.0) * 1000.0), float(INF_MM))
    dist = _metric_closure(np.minimum(mm, float(INF_MM)).astype(np.int64))
    np.fill_diagonal(dist, 0)
    n_nodes = dist.shape[0]
    full = np.zeros((n_nodes + 1, n_nodes + 1), dtype=np.int64)
    full[:n_nodes, :n_nodes] = dist
    dummy = n_nodes
    rows = tuple(tuple(int(x) for x in row) for row in full.tolist())

    wp_ids = tuple(w.waypoint_id for w in waypoints)
    index_of = {wid: k for k, wid in enumerate(wp_ids)}
    drone_ids = tuple(d.drone_id for d in drones)
    # A waypoint is unreachable if no drone start can reach it (it sits inside a physical obstacle).
    starts = list(range(n_w, n_w + n_d))
    unreachable = tuple(k for k in range(n_w) if min(rows[s][k] for s in starts) >= INF_MM)
    unreachable_set = set(unreachable)

    locked = locked or {}
    for drone_id in locked:
        if drone_id not in drone_ids:
            raise ValueError(f"locked: drone {drone_id} is not a member")
    seen: set[int] = set()
    range_mm = tuple(_range_mm(d) for d in drones)
    anchors: list[int] = []
    offsets: list[int] = []
    locked_idx: list[tuple[int, ...]] = []
    for i, drone in enumerate(drones):
        prefix: list[int] = []
        node = n_w + i
        length = 0
        base = n_w + n_d + i
        for wid in locked.get(drone.drone_id, ()):
            if wid not in index_of:
                raise ValueError(f"locked: waypoint {wid} of drone {drone.drone_id} is not in the instance")
            if wid in seen:
                raise ValueError(f"locked: waypoint {wid} is locked twice")
            seen.add(wid)
        for wid in locked.get(drone.drone_id, ()):
            k = index_of[wid]
            if k in unreachable_set or length + rows[node][k] + rows[k][base] > range_mm[i]:
                break
            prefix.append(k)
            length += rows[node][k]
            node = k
        anchors.append(node)
        offsets.append(length)
        locked_idx.append(tuple(prefix))
    taken = {k for p in locked_idx for k in p}
    open_wps = tuple(k for k in range(n_w) if k not in taken and k not in unreachable_set)
    return Problem(
        waypoint_ids=wp_ids,
        drone_ids=drone_ids,
        speed_m_s=tuple(d.speed_m_s for d in drones),
        batteries=tuple(d.battery for d in drones),
        dist_mm=full,
        dist_rows=rows,
        anchor=tuple(anchors),
        base=tuple(n_w + n_d + i for i in range(n_d)),
        end=tuple((n_w + n_d + i) if instance.return_to_base else dummy for i in range(n_d)),
        offset_mm=tuple(offsets),
        range_mm=range_mm,
        locked=tuple(locked_idx),
        open_waypoints=open_wps,
        unreachable=unreachable,
        return_to_base=instance.return_to_base,
    )


def _path_mm(rows: tuple[tuple[int, ...], ...], start: int, seq: Sequence[int], end: int) -> int:
    total = 0
    prev = start
    for node in seq:
        total += rows[prev][node]
        prev = node
    return total + rows[prev][end]


def cost_length_mm(problem: Problem, drone: int, seq: Sequence[int]) -> int:
    """Route length (mm) that counts for the makespan: locked prefix + free ``seq`` (+ leg home if the
    mission returns to base). ``drone`` is a drone index, ``seq`` waypoint indices."""
    return problem.offset_mm[drone] + _path_mm(problem.dist_rows, problem.anchor[drone], seq, problem.end[drone])


def closed_length_mm(problem: Problem, drone: int, seq: Sequence[int]) -> int:
    """Route length (mm) through the leg home, which battery feasibility is checked against."""
    return problem.offset_mm[drone] + _path_mm(problem.dist_rows, problem.anchor[drone], seq, problem.base[drone])


def is_feasible(problem: Problem, drone: int, seq: Sequence[int]) -> bool:
    """Whether drone index ``drone`` can fly locked prefix + ``seq`` and get home with its reserve."""
    return closed_length_mm(problem, drone, seq) <= problem.range_mm[drone]


def time_us(problem: Problem, drone: int, length_mm: int) -> int:
    """Flight time of ``length_mm`` for drone index ``drone``, integer microseconds.

    mm / (m/s) = ms; one correctly rounded IEEE division and round-half-even, identical on every CPU.
    """
    return round(length_mm * 1000.0 / problem.speed_m_s[drone])


def route_length_m(problem: Problem, drone: int, seq: Sequence[int]) -> float:
    """:func:`cost_length_mm` in metres."""
    return cost_length_mm(problem, drone, seq) / 1000.0
