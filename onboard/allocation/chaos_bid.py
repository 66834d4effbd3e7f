"""The ``CHAOS_BID`` bid rule (pure): the paper's Algorithm 1, see :class:`ChaosBidRule` for the reading.

A drone bids a trajectory of up to ``horizon`` (3) waypoints, each item priced with the cumulative path
length J of eq. 29; every waypoint that received a bid goes to its lowest key; all of a round's winners are
applied together; repeat while waypoints remain. Like the auction it skips waypoints the drone cannot reach
and still get home from with its battery reserve, on the obstacle-aware integer-millimetre distances of
:mod:`onboard.allocation.routing`. Run "as written": no local search afterwards.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from onboard.allocation.epoch import AllocatorKind
from onboard.allocation.messages import Award, BidItem, RemoteProtocolError
from onboard.allocation.rounds import Bidder, RoundState, check_items, member_index, min_key_awards, open_index
from onboard.allocation.routing import Problem, cost_length_mm, time_us

__all__ = ["ChaosBidRule"]


class _ChaosBidder:
    def __init__(self, problem: Problem, drone: int, horizon: int, from_route_end: bool) -> None:
        self._problem = problem
        self._drone = drone
        self._horizon = horizon
        self._from_end = from_route_end

    def bid(self, state: RoundState) -> tuple[BidItem, ...]:
        p, i = self._problem, self._drone
        seq = state.routes[i]
        rows = p.dist_rows
        base = p.base[i]
        prev = seq[-1] if seq else p.anchor[i]
        travelled = cost_length_mm(p, i, seq) - rows[prev][p.end[i]]  # committed path, without the leg home
        j_mm = 0 if self._from_end else travelled
        limit = p.range_mm[i]
        candidates = sorted(state.open)
        items: list[BidItem] = []
        chosen: set[int] = set()
        for position in range(self._horizon):
            best_k, best_d = -1, 0
            for k in candidates:
                if k in chosen:
                    continue
                leg = rows[prev][k]
                if travelled + leg + rows[k][base] > limit:
                    continue
                if best_k < 0 or leg < best_d:  # nearest to the previously chosen node; ties: lowest id
                    best_k, best_d = k, leg
            if best_k < 0:
                break
            travelled += best_d
            j_mm += best_d
            chosen.add(best_k)
            items.append(BidItem(p.waypoint_ids[best_k], time_us(p, i, j_mm), position))
            prev = best_k
        return tuple(items)


class ChaosBidRule:
    """The paper's Algorithm 1 ("chaos-based bidding consensus"), simultaneous reading.

    Reading of §2.3 / Algorithm 1 (documented interpretation):

    * Each round, every drone builds a trajectory of up to ``horizon`` = 3 remaining waypoints by
      repeatedly taking the waypoint nearest to the previously chosen node ("D being the distance
      between a previously chosen node and the next", eq. 29; D_{i min j} = "the smallest distance"),
      starting from the end of its committed route. The pseudo-code's if/else-if chain is a (buggy)
      three-smallest scan; we take it to mean the three nearest in that chain. The text's "A* … minimum
      distance of travel for the n targets" could also mean the optimal 3-sequence; the greedy chain is
      what the pseudo-code computes.
    * Each item's bid value T is J = cumulative path length (eq. 29) up to that item, as flight time,
      including the drone's committed route (its whole travelled path, allocation.md §4's better variant;
      ``j_from_route_end`` gives the other). The leg home is not part of J (the paper's Algorithm 1
      never adds it), but it is always part of battery feasibility: the chain only extends to waypoints
      from which the drone can still get home with its reserve.
    * "If bid quadrotor 1 < bid quadrotor 2 give … else give to quadrotor 2": every waypoint that
      received at least one bid goes to its lowest bid; waypoints nobody bid on stay for later rounds
      (the literal ``else`` would hand them to the last drone). Exact ties go to the lower drone id
      (key (J, drone id, waypoint id)), not to the last drone as the literal ``else`` does.
    * The pseudo-code lets quadrotor 2 skip waypoints on which it cannot beat quadrotor 1's bid
      (``D_Q2 < T_i``), i.e. drones bid in id order within a round. Here all drones bid simultaneously
      against the same state (a waypoint a drone would lose is simply lost at resolution), which keeps a
      round a single gossip step; the brief specifies it this way.
    * A drone appends the waypoints it won, in trajectory order, to its route; nothing is re-optimised.
    """

    kind = AllocatorKind.CHAOS_BID

    def __init__(self, horizon: int = 3, j_from_route_end: bool = False) -> None:
        self.horizon = horizon
        self.j_from_route_end = j_from_route_end

    def bidder(self, problem: Problem, drone: int) -> Bidder:
        return _ChaosBidder(problem, drone, self.horizon, self.j_from_route_end)

    def resolve(self, state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> tuple[Award, ...]:
        for i, items in bids.items():
            check_items(state, i, items, self.horizon)
        awards = min_key_awards(state, bids)
        return tuple(sorted(awards.values(), key=lambda a: (a.drone_id, a.position)))

    def apply(self, state: RoundState, awards: Sequence[Award]) -> None:
        problem = state.problem
        by_drone: dict[int, list[Award]] = {}
        for award in awards:
            by_drone.setdefault(member_index(problem, award.drone_id), []).append(award)
        seen: set[int] = set()
        for i in sorted(by_drone):
            for award in sorted(by_drone[i], key=lambda a: a.position):
                k = open_index(state, award.waypoint_id)
                if k in seen:
                    raise RemoteProtocolError(f"waypoint {award.waypoint_id} awarded twice in one round")
                seen.add(k)
                state.routes[i].append(k)
                state.versions[i] += 1
        state.open.difference_update(seen)
