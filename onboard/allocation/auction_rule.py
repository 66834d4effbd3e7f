"""The ``AUCTION`` bid rule (default; pure): SSI MiniMax with cheapest feasible insertion.

A drone bids its single best waypoint, cost = its whole route's flight time after inserting the waypoint
at its cheapest feasible position (from its current position through everything it holds, plus the leg
home when the mission ends at base). One waypoint is awarded per round: the global minimum key. After the
last round every drone runs the same deterministic local search
(:func:`onboard.allocation.result.finish`).

It skips waypoints the drone cannot reach and still get home from with its battery reserve, and works on
obstacle-aware integer-millimetre distances (:mod:`onboard.allocation.routing`). The insertion costs of
every waypoint at every position are computed at once with numpy and cached until the drone's route changes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from onboard.allocation.epoch import AllocatorKind
from onboard.allocation.messages import Award, BidItem, RemoteProtocolError
from onboard.allocation.rounds import Bidder, RoundState, check_items, member_index, min_key_awards, open_index
from onboard.allocation.routing import UNLIMITED_MM, Problem, cost_length_mm

__all__ = ["AuctionRule"]

IntArray = npt.NDArray[np.int64]

_BIG = np.int64(2**62)


class _AuctionBidder:
    """Cheapest feasible insertion of every waypoint into one drone's route, cached per route version."""

    def __init__(self, problem: Problem, drone: int) -> None:
        self._problem = problem
        self._drone = drone
        self._version = -1
        self._best_len: IntArray = np.zeros(0, dtype=np.int64)
        self._best_pos: IntArray = np.zeros(0, dtype=np.int64)

    def _recompute(self, seq: Sequence[int]) -> None:
        p, i = self._problem, self._drone
        d = p.dist_mm
        m = p.n_waypoints
        starts = np.asarray([p.anchor[i], *seq], dtype=np.int64)
        ends = np.asarray([*seq, p.end[i]], dtype=np.int64)
        w = np.arange(m)
        ins = d[starts[:, None], w[None, :]] + d[w[None, :], ends[:, None]] - d[starts, ends][:, None]
        cur = cost_length_mm(p, i, seq)
        new_len = cur + ins  # (k+1, M)
        if p.range_mm[i] >= UNLIMITED_MM:
            feasible = np.ones_like(new_len, dtype=bool)
        elif p.return_to_base:
            feasible = new_len <= p.range_mm[i]
        else:
            last = seq[-1] if seq else p.anchor[i]
            closed = new_len + d[last, p.base[i]]
            closed[-1, :] = new_len[-1, :] + d[w, p.base[i]]  # appended: the waypoint is the new last node
            feasible = closed <= p.range_mm[i]
        masked = np.where(feasible, new_len, _BIG)
        self._best_pos = np.argmin(masked, axis=0).astype(np.int64)
        self._best_len = masked[self._best_pos, w]

    def bid(self, state: RoundState) -> tuple[BidItem, ...]:
        i = self._drone
        if self._version != state.versions[i] or self._best_len.shape[0] == 0:
            self._recompute(state.routes[i])
            self._version = state.versions[i]
        cand = np.asarray(sorted(state.open), dtype=np.int64)
        if cand.size == 0:
            return ()
        lengths = self._best_len[cand]
        ok = lengths < _BIG
        if not ok.any():
            return ()
        cand, lengths = cand[ok], lengths[ok]
        times = np.rint(lengths * 1000.0 / self._problem.speed_m_s[i]).astype(np.int64)
        j = int(np.lexsort((cand, times))[0])  # min time, then lowest waypoint index (= lowest id)
        k = int(cand[j])
        return (BidItem(self._problem.waypoint_ids[k], int(times[j]), int(self._best_pos[k])),)


class AuctionRule:
    """SSI MiniMax: bid = whole-route flight time after cheapest feasible insertion; one award per round.

    Resolution: the minimum ``(cost_us, drone_id, waypoint_id)`` over all active drones' bids wins; the
    winner inserts the waypoint at the bid's position.
    """

    kind = AllocatorKind.AUCTION

    def bidder(self, problem: Problem, drone: int) -> Bidder:
        return _AuctionBidder(problem, drone)

    def resolve(self, state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> tuple[Award, ...]:
        for i, items in bids.items():
            check_items(state, i, items, 1)
        awards = min_key_awards(state, bids)
        if not awards:
            return ()
        return (min(awards.values(), key=lambda a: (a.cost_us, a.drone_id, a.waypoint_id)),)

    def apply(self, state: RoundState, awards: Sequence[Award]) -> None:
        problem = state.problem
        if len(awards) > 1:
            raise RemoteProtocolError(f"round {state.round_index}: {len(awards)} awards, the auction awards one")
        for award in awards:
            i = member_index(problem, award.drone_id)
            k = open_index(state, award.waypoint_id)
            seq = state.routes[i]
            if not 0 <= award.position <= len(seq):
                raise RemoteProtocolError(f"award of waypoint {award.waypoint_id}: bad position {award.position}")
            seq.insert(award.position, k)
            state.open.discard(k)
            state.versions[i] += 1
