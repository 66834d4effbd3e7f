"""Exact min-max makespan for small allocation instances (the benchmark's "physical limit").

Theory of operation
-------------------
allocation.md §3: for every drone i, Held–Karp over subsets of the open waypoints gives
``g_i(S, j)``, the shortest path from the drone's anchor through exactly the waypoints of S ending at
j ∈ S. The drone's best route for S is ``f_i(S) = min_j g_i(S, j) + tail_i(j)`` (tail = leg home when the
mission returns to base, else 0), restricted to endings j whose route through the leg home fits the
battery range; for a fixed last waypoint the shortest path also minimises path + leg home, so the
restriction is exact. Times are integer microseconds via :func:`onboard.allocation.routing.time_us`, exactly as the
allocators measure them, so no allocator can beat the optimum by rounding.

The min-max partition is a sub-mask DP over drones, ``h_k(T) = min_{S ⊆ T} max(h_{k−1}(T∖S), f_k(S))``
over all 3^M (T, S) pairs, vectorised with numpy (3×10: 59 049 pairs per drone). Work is
O(N·2^M·M² + N·3^M); memory O(3^M). Practical up to M ≈ 13.

Locked prefixes are honoured through the problem's anchors and offsets; unreachable waypoints are not
part of the cover. If some open waypoint cannot be covered by any drone within its battery, the result
has ``makespan_s = inf`` and no routes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from onboard.allocation.routing import UNLIMITED_MM, Problem

__all__ = ["MAX_EXACT_WAYPOINTS", "OptimalResult", "held_karp_costs", "solve_min_makespan"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

MAX_EXACT_WAYPOINTS = 14
"""Largest open-waypoint count :func:`solve_min_makespan` accepts (3^14 ≈ 4.8 M pairs)."""


@dataclass(frozen=True, slots=True)
class OptimalResult:
    """The exact min-max solution.

    Attributes
    ----------
    makespan_s : float
        Optimal makespan, s (``inf`` if no cover exists).
    makespan_us : int or None
        The same in integer µs (None if infeasible).
    routes : tuple of tuple of int
        Per drone index, waypoint *ids* in visiting order (locked prefix first); empty if infeasible.
    """

    makespan_s: float
    makespan_us: int | None
    routes: tuple[tuple[int, ...], ...]


@functools.lru_cache(maxsize=32)
def _layers(m: int) -> tuple[tuple[IntArray, ...], IntArray]:
    """Masks grouped by popcount (1..m), and the popcount of every mask."""
    masks = np.arange(1 << m, dtype=np.int64)
    pop = np.zeros(1 << m, dtype=np.int64)
    for j in range(m):
        pop += (masks >> j) & 1
    return tuple(masks[pop == c] for c in range(1, m + 1)), pop


@functools.lru_cache(maxsize=8)
def _pairs(m: int) -> tuple[IntArray, IntArray]:
    """All (T, S ⊆ T) mask pairs, sorted by T (digit 0: not in T, 1: in T∖S, 2: in S)."""
    codes = np.arange(3**m, dtype=np.int64)
    t = np.zeros_like(codes)
    s = np.zeros_like(codes)
    rest = codes.copy()
    for j in range(m):
        digit = rest % 3
        rest //= 3
        t |= (digit > 0).astype(np.int64) << j
        s |= (digit == 2).astype(np.int64) << j
    order = np.argsort(t, kind="stable")
    return t[order], s[order]


def held_karp_costs(
    problem: Problem, drone: int, waypoints: tuple[int, ...]
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Held–Karp over subsets of ``waypoints`` (indices) for drone index ``drone``.

    Returns
    -------
    f_mm : ndarray (2^m,)
        Best route-cost length (mm, offset and tail included) per subset mask; ``inf`` if infeasible.
    g_mm : ndarray (2^m, m)
        Shortest anchor → subset path ending at bit j (mm, without offset); ``inf`` where undefined.
    parent : ndarray (2^m, m)
        Predecessor bit of j in that path (−1: j is first).
    """
    m = len(waypoints)
    d = problem.dist_mm.astype(np.float64)
    w = np.asarray(waypoints, dtype=np.int64)
    anchor, base, end = problem.anchor[drone], problem.base[drone], problem.end[drone]
    offset = float(problem.offset_mm[drone])
    limit = math.inf if problem.range_mm[drone] >= UNLIMITED_MM else float(problem.range_mm[drone])
    g = np.full((1 << m, m), np.inf)
    parent = np.full((1 << m, m), -1, dtype=np.int64)
    dww = d[np.ix_(w, w)] if m else np.zeros((0, 0))
    if m:
        g[1 << np.arange(m), np.arange(m)] = d[anchor, w]
    layers, _ = _layers(m) if m else ((), np.zeros(1, dtype=np.int64))
    for masks in layers[1:]:
        for j in range(m):
            sel = masks[(masks >> j) & 1 == 1]
            if sel.size == 0:
                continue
            prev = sel ^ (1 << j)
            cand = g[prev] + dww[:, j][None, :]
            k = np.argmin(cand, axis=1)
            g[sel, j] = cand[np.arange(sel.size), k]
            parent[sel, j] = k
    f = np.full(1 << m, np.inf)
    f[0] = offset + d[anchor, end]
    if offset + d[anchor, base] > limit:
        f[0] = np.inf  # cannot even get home (only possible with a locked prefix cut elsewhere)
    if m:
        tail = d[w, end]
        home = d[w, base]
        total = g + tail[None, :]
        feasible = offset + g + home[None, :] <= limit
        total = np.where(feasible, total, np.inf)
        f[1:] = offset + total[1:].min(axis=1)
    return f, g, parent


def _order(
    problem: Problem, drone: int, waypoints: tuple[int, ...], g: FloatArray, parent: IntArray, mask: int
) -> list[int]:
    """Waypoint indices of the best feasible route over ``mask``, reconstructed from Held–Karp."""
    if mask == 0:
        return []
    m = len(waypoints)
    d = problem.dist_mm
    limit = math.inf if problem.range_mm[drone] >= UNLIMITED_MM else float(problem.range_mm[drone])
    offset = problem.offset_mm[drone]
    best_j, best = -1, math.inf
    for j in range(m):
        if not mask >> j & 1 or not math.isfinite(g[mask, j]):
            continue
        if offset + g[mask, j] + d[waypoints[j], problem.base[drone]] > limit:
            continue
        value = g[mask, j] + d[waypoints[j], problem.end[drone]]
        if value < best:
            best_j, best = j, value
    order: list[int] = []
    j, cur = best_j, mask
    while j >= 0:
        order.append(waypoints[j])
        nxt = int(parent[cur, j]) if cur != 1 << j else -1
        cur ^= 1 << j
        j = nxt
    return order[::-1]


def _submasks(mask: int) -> IntArray:
    bits = [j for j in range(mask.bit_length()) if mask >> j & 1]
    subs = np.zeros(1 << len(bits), dtype=np.int64)
    for k, b in enumerate(bits):
        subs[(np.arange(1 << len(bits)) >> k) & 1 == 1] |= 1 << b
    return subs


def solve_min_makespan(problem: Problem) -> OptimalResult:
    """Exact minimum makespan over all assignments of the open waypoints (module notes).

    Raises
    ------
    ValueError
        More than :data:`MAX_EXACT_WAYPOINTS` open waypoints.
    """
    waypoints = problem.open_waypoints
    m = len(waypoints)
    if m > MAX_EXACT_WAYPOINTS:
        raise ValueError(f"{m} open waypoints: the exact solver handles at most {MAX_EXACT_WAYPOINTS}")
    n = problem.n_drones
    per_drone = [held_karp_costs(problem, i, waypoints) for i in range(n)]
    # Times in µs as the allocators compute them (round half even of mm·1000/speed).
    f_us = []
    for i, (f_mm, _, _) in enumerate(per_drone):
        t = np.full(f_mm.shape, np.inf)
        ok = np.isfinite(f_mm)
        t[ok] = np.rint(f_mm[ok] * 1000.0 / problem.speed_m_s[i])
        f_us.append(t)
    full = (1 << m) - 1
    h = [f_us[0]]
    if n > 1:
        t_pairs, s_pairs = _pairs(m)
        starts = np.flatnonzero(np.r_[True, t_pairs[1:] != t_pairs[:-1]])
        for i in range(1, n - 1):
            vals = np.maximum(h[-1][t_pairs ^ s_pairs], f_us[i][s_pairs])
            h.append(np.minimum.reduceat(vals, starts))
    # Last drone: only T = full matters; then backtrack.
    masks: list[int] = [0] * n
    remaining = full
    for i in range(n - 1, 0, -1):
        subs = _submasks(remaining)
        vals = np.maximum(h[i - 1][remaining ^ subs], f_us[i][subs])
        k = int(np.argmin(vals))
        if not np.isfinite(vals[k]):
            return OptimalResult(math.inf, None, ())
        masks[i] = int(subs[k])
        remaining ^= masks[i]
    masks[0] = remaining
    makespan = max(float(f_us[i][masks[i]]) for i in range(n))
    if not math.isfinite(makespan):
        return OptimalResult(math.inf, None, ())
    ids = problem.waypoint_ids
    routes = []
    for i in range(n):
        _, g, parent = per_drone[i]
        bits = _order(problem, i, waypoints, g, parent, masks[i])
        routes.append(tuple(ids[k] for k in (*problem.locked[i], *bits)))
    return OptimalResult(makespan / 1e6, int(makespan), tuple(routes))
