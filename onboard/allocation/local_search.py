"""Local search over the routes of an assignment (pure, deterministic, integer arithmetic).

Every drone runs it identically on the agreed assignment, so the result is the same on every drone. Moves:
re-order within a route (``_intra_opt``) and move or swap waypoints between two routes, screened per pair
of routes with numpy and kept until one of the two routes changes (``improve_routes``). Used by
`onboard.allocation.result` after the bidding rounds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from onboard.allocation.routing import UNLIMITED_MM, IntArray, Problem, cost_length_mm, is_feasible, time_us

__all__ = ["cheapest_feasible_insertion", "improve_routes"]

_BIG = np.int64(UNLIMITED_MM)  # longer than any feasible route: masks infeasible insertions

class _Routes:
    """Mutable working copy of free routes with cached lengths and times."""

    def __init__(self, problem: Problem, routes: Sequence[Sequence[int]]) -> None:
        self.p = problem
        self.seqs = [list(s) for s in routes]
        self.length = [cost_length_mm(problem, i, s) for i, s in enumerate(self.seqs)]
        self.time = [time_us(problem, i, length) for i, length in enumerate(self.length)]

    def set(self, i: int, seq: list[int]) -> None:
        self.seqs[i] = seq
        self.length[i] = cost_length_mm(self.p, i, seq)
        self.time[i] = time_us(self.p, i, self.length[i])


def _limited(problem: Problem, i: int) -> bool:
    return problem.range_mm[i] < UNLIMITED_MM


def _intra_opt(problem: Problem, i: int, seq: list[int]) -> list[int]:
    """2-opt and or-opt (segments of 1–3, both orientations) until no strict length decrease: each pass
    takes the first improving feasible 2-opt move, else the first or-opt move, and starts again."""
    seq = list(seq)
    while (cand := _first_two_opt(problem, i, seq)) is not None or \
            (cand := _first_or_opt(problem, i, seq)) is not None:
        seq = cand
    return seq


def _first_two_opt(problem: Problem, i: int, seq: list[int]) -> list[int] | None:
    """The first reversal of seq[a..b] that shortens the route and stays feasible, or None."""
    rows = problem.dist_rows
    start, end = problem.anchor[i], problem.end[i]
    limited = _limited(problem, i)
    k = len(seq)
    for a in range(k - 1):
        prev = start if a == 0 else seq[a - 1]
        for b in range(a + 1, k):
            nxt = end if b == k - 1 else seq[b + 1]
            if rows[prev][seq[b]] + rows[seq[a]][nxt] - rows[prev][seq[a]] - rows[seq[b]][nxt] < 0:
                cand = seq[:a] + seq[a : b + 1][::-1] + seq[b + 1 :]
                if not limited or is_feasible(problem, i, cand):
                    return cand
    return None


def _first_or_opt(problem: Problem, i: int, seq: list[int]) -> list[int] | None:
    """The first move of a segment of 1..3 elsewhere (either orientation) that shortens the route and stays
    feasible, or None."""
    rows = problem.dist_rows
    start, end = problem.anchor[i], problem.end[i]
    limited = _limited(problem, i)
    k = len(seq)
    for length in (1, 2, 3):
        for s in range(k - length + 1):
            seg = seq[s : s + length]
            prev = start if s == 0 else seq[s - 1]
            nxt = end if s + length == k else seq[s + length]
            gain = rows[prev][seg[0]] + rows[seg[-1]][nxt] - rows[prev][nxt]
            rest = seq[:s] + seq[s + length :]
            nodes = [start, *rest, end]
            for e in range(len(rest) + 1):
                if e == s:
                    continue  # the original place
                x, y = nodes[e], nodes[e + 1]
                for piece in (seg, seg[::-1]):
                    if rows[x][piece[0]] + rows[piece[-1]][y] - rows[x][y] - gain < 0:
                        cand = rest[:e] + piece + rest[e:]
                        if not limited or is_feasible(problem, i, cand):
                            return cand
    return None


def cheapest_feasible_insertion(problem: Problem, i: int, seq: list[int], k: int) -> list[int] | None:
    rows = problem.dist_rows
    nodes = [problem.anchor[i], *seq, problem.end[i]]
    order = sorted(
        range(len(seq) + 1), key=lambda e: (rows[nodes[e]][k] + rows[k][nodes[e + 1]] - rows[nodes[e]][nodes[e + 1]], e)
    )
    limited = _limited(problem, i)
    for e in order:
        cand = [*seq[:e], k, *seq[e:]]
        if not limited or is_feasible(problem, i, cand):
            return cand
    return None


def _pair_better(new_a: int, new_b: int, old_a: int, old_b: int) -> bool:
    """Whether replacing times {old_a, old_b} by {new_a, new_b} decreases the sorted-descending vector."""
    return (max(new_a, new_b), min(new_a, new_b)) < (max(old_a, old_b), min(old_a, old_b))


def _edge_data(problem: Problem, i: int, seq: Sequence[int]) -> tuple[IntArray, IntArray]:
    nodes = np.asarray([problem.anchor[i], *seq, problem.end[i]], dtype=np.int64)
    return nodes[:-1], nodes[1:]


def _screen_pair(problem: Problem, r: _Routes, a: int, b: int) -> list[tuple[int, int, int, int, int]]:
    """Improving relocate (a→b) and swap (a↔b) candidates by the pair criterion, cheapest-insertion screen.

    Returns tuples (new_max, new_min, kind, i, j): kind 0 = relocate a[i] to b, 1 = swap a[i] with b[j].
    """
    d = problem.dist_mm
    sa, sb = r.seqs[a], r.seqs[b]
    if not sa:
        return []
    speed_a, speed_b = problem.speed_m_s[a], problem.speed_m_s[b]
    old_max, old_min = max(r.time[a], r.time[b]), min(r.time[a], r.time[b])
    xa, ya = _edge_data(problem, a, sa)
    xb, yb = _edge_data(problem, b, sb)
    na = np.asarray(sa, dtype=np.int64)
    # Removal gains: node na[i] sits between xa[i] and ya[i+1].
    rem_a = d[xa[:-1], na] + d[na, ya[1:]] - d[xa[:-1], ya[1:]]
    # Relocate a[i] into b at the cheapest edge.
    ins_b_a = d[xb[:, None], na[None, :]] + d[na[None, :], yb[:, None]] - d[xb, yb][:, None]  # (kb+1, ka)
    new_la = r.length[a] - rem_a
    new_lb = r.length[b] + ins_b_a.min(axis=0)
    ta = np.rint(new_la * 1000.0 / speed_a).astype(np.int64)
    tb = np.rint(new_lb * 1000.0 / speed_b).astype(np.int64)
    out: list[tuple[int, int, int, int, int]] = []
    hi, lo = np.maximum(ta, tb), np.minimum(ta, tb)
    good = (hi < old_max) | ((hi == old_max) & (lo < old_min))
    for i in np.flatnonzero(good):
        out.append((int(hi[i]), int(lo[i]), 0, int(i), -1))
    if sb:
        nb = np.asarray(sb, dtype=np.int64)
        rem_b = d[xb[:-1], nb] + d[nb, yb[1:]] - d[xb[:-1], yb[1:]]
        ins_a_b = d[xa[:, None], nb[None, :]] + d[nb[None, :], ya[:, None]] - d[xa, ya][:, None]  # (ka+1, kb)
        best_in_a = _best_insertion_without(d, xa, ya, ins_a_b, nb)  # (ka, kb): insert b[j] into a \ a[i]
        best_in_b = _best_insertion_without(d, xb, yb, ins_b_a, na)  # (kb, ka): insert a[i] into b \ b[j]
        la2 = r.length[a] - rem_a[:, None] + best_in_a
        lb2 = r.length[b] - rem_b[None, :] + best_in_b.T
        ta2 = np.rint(la2 * 1000.0 / speed_a).astype(np.int64)
        tb2 = np.rint(lb2 * 1000.0 / speed_b).astype(np.int64)
        hi2, lo2 = np.maximum(ta2, tb2), np.minimum(ta2, tb2)
        good2 = (hi2 < old_max) | ((hi2 == old_max) & (lo2 < old_min))
        for i, j in zip(*np.nonzero(good2), strict=True):
            out.append((int(hi2[i, j]), int(lo2[i, j]), 1, int(i), int(j)))
    return out


def _best_insertion_without(d: IntArray, x: IntArray, y: IntArray, ins: IntArray, others: IntArray) -> IntArray:
    """Cheapest insertion cost of each of ``others`` into a route with its i-th waypoint removed.

    Edges are (x[e], y[e]); removing waypoint i (= y[i] = x[i+1]) kills edges i and i+1 and adds
    (x[i], y[i+1]). ``ins`` is (edges, len(others)). Returns (k, len(others)).
    """
    n_edges = ins.shape[0]
    k = n_edges - 1
    big = np.full((1, ins.shape[1]), _BIG, dtype=np.int64)
    pre = np.vstack([big, np.minimum.accumulate(ins, axis=0)])  # pre[e] = min over edges < e
    suf = np.vstack([np.minimum.accumulate(ins[::-1], axis=0)[::-1], big])  # suf[e] = min over edges >= e
    idx = np.arange(k)
    keep = np.minimum(pre[idx], suf[idx + 2])
    xs, ys = x[idx], y[idx + 1]
    bridge = d[xs[:, None], others[None, :]] + d[others[None, :], ys[:, None]] - d[xs, ys][:, None]
    out: IntArray = np.minimum(keep, bridge)
    return out


def _apply_candidate(problem: Problem, r: _Routes, a: int, b: int, cand: tuple[int, int, int, int, int]) -> bool:
    """Exactly evaluate a screened candidate (cheapest *feasible* insertion) and apply it if improving."""
    _, _, kind, i, j = cand
    sa, sb = r.seqs[a], r.seqs[b]
    w = sa[i]
    new_a = sa[:i] + sa[i + 1 :]
    if kind == 0:
        new_b = cheapest_feasible_insertion(problem, b, sb, w)
        if new_b is None:
            return False
    else:
        u = sb[j]
        ins_a = cheapest_feasible_insertion(problem, a, new_a, u)
        new_b0 = sb[:j] + sb[j + 1 :]
        ins_b = cheapest_feasible_insertion(problem, b, new_b0, w)
        if ins_a is None or ins_b is None:
            return False
        new_a, new_b = ins_a, ins_b
    if _limited(problem, a) and not is_feasible(problem, a, new_a):
        return False
    ta = time_us(problem, a, cost_length_mm(problem, a, new_a))
    tb = time_us(problem, b, cost_length_mm(problem, b, new_b))
    if not _pair_better(ta, tb, r.time[a], r.time[b]):
        return False
    r.set(a, _intra_opt(problem, a, new_a))
    r.set(b, _intra_opt(problem, b, new_b))
    return True


def improve_routes(problem: Problem, routes: Sequence[Sequence[int]], max_moves: int | None = None) -> list[list[int]]:
    """Deterministic local search for the makespan over free routes (waypoint indices per drone index).

    1. 2-opt + or-opt inside every route.
    2. Repeatedly, for source drones in order of decreasing flight time (ties: lower id), find the best
       improving inter-route move from the source: *relocate* one of its waypoints to another drone
       (cheapest feasible insertion) or *swap* one with another drone's waypoint. A move between drones a
       and b is improving when it lowers (max, min) of their two times lexicographically, which strictly
       lowers the sorted vector of all route times (so the makespan never rises and the search ends).
       Candidates are screened in numpy by cheapest insertion, then checked exactly (battery included)
       in (new max, new min, move, position) order; after a move both routes are re-optimised.
    3. Stop when no source has an improving move (or after ``max_moves`` moves).

    Integer arithmetic throughout: identical on every drone given the same problem and routes.
    """
    r = _Routes(problem, routes)
    for i in range(problem.n_drones):
        r.set(i, _intra_opt(problem, i, r.seqs[i]))
    limit = 20 * problem.n_waypoints + 100 if max_moves is None else max_moves
    moves = 0
    # A pair's screen depends only on its two routes: keep it until one of them changes (a move touches two
    # routes; re-screening all n² pairs per move was 95 % of a 20×200 allocation). Same candidates in the
    # same order: the same moves.
    screens: dict[tuple[int, int], list[tuple[int, int, int, int, int]]] = {}
    while moves < limit:
        order = sorted(range(problem.n_drones), key=lambda i: (-r.time[i], problem.drone_ids[i]))
        applied: tuple[int, int] | None = None
        for a in order:
            cands: list[tuple[int, int, int, int, int, int]] = []
            for b in range(problem.n_drones):
                if b == a:
                    continue
                screened = screens.get((a, b))
                if screened is None:
                    screened = screens[(a, b)] = _screen_pair(problem, r, a, b)
                cands.extend((hi, lo, kind, b, i, j) for hi, lo, kind, i, j in screened)
            cands.sort()
            for hi, lo, kind, b, i, j in cands:
                if _apply_candidate(problem, r, a, b, (hi, lo, kind, i, j)):
                    applied = (a, b)
                    break
            if applied is not None:
                break
        if applied is None:
            break
        changed = set(applied)
        screens = {k: v for k, v in screens.items() if not changed.intersection(k)}
        moves += 1
    return r.seqs


