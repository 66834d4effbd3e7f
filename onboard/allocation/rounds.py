"""The replicated round state and the bid-rule interface (pure): what every drone holds after the rounds closed so
far, and how a round is closed from its bids and applied (allocation.md §5).

* **Rounds.** In round ``r`` every *active* member publishes one :class:`~onboard.allocation.messages.Bid`,
  computed only from the state agreed after round ``r − 1``. A bid with no items is a *pass*: the drone has
  no feasible waypoint, and since its route cannot change without winning, a pass is final (the drone takes
  no part in later rounds, so it need not stay reachable).
* **Closing a round** (:func:`close_round`). Round ``r`` closes when a bid from every active member is
  known, or when a neighbour's :class:`~onboard.allocation.messages.RoundAward` for ``r`` arrives (both
  give the same result: the award is a deterministic function of the bid set). The winner of a waypoint is
  the minimum key ``(cost_us, drone_id, waypoint_id)`` (:func:`min_key_awards`): integers only, ties by
  ids, never by chance. :func:`advance` applies a closed round, validated, and detects the end.

The rules themselves: :mod:`onboard.allocation.auction_rule` and :mod:`onboard.allocation.chaos_bid`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

from onboard.allocation.epoch import AllocatorKind
from onboard.allocation.messages import Award, BidItem, RemoteProtocolError, RoundAward
from onboard.allocation.routing import Problem

__all__ = [
    "BidRule",
    "Bidder",
    "RoundState",
    "advance",
    "check_items",
    "close_round",
    "member_index",
    "min_key_awards",
    "open_index",
]


class RoundState:
    """The agreed auction state after the rounds closed so far (identical on every drone).

    ``routes[i]`` is drone index i's free route (waypoint indices, after its locked prefix); ``open``
    the waypoint indices still unallocated; ``passed`` the drone indices that have passed.
    """

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.routes: list[list[int]] = [[] for _ in range(problem.n_drones)]
        self.versions: list[int] = [0] * problem.n_drones
        self.open: set[int] = set(problem.open_waypoints)
        self.passed: set[int] = set()
        self.round_index = 0
        self.done = not self.open

    def active(self) -> list[int]:
        """Drone indices expected to bid in the current round."""
        return [i for i in range(self.problem.n_drones) if i not in self.passed]


class Bidder(Protocol):
    """Computes one drone's bid items from the agreed state (pure, apart from private caches)."""

    def bid(self, state: RoundState) -> tuple[BidItem, ...]:
        """Items of this drone's bid for ``state.round_index`` (empty: pass)."""
        ...


class BidRule(Protocol):
    """A bid rule: how drones bid, how a round is resolved and applied."""

    kind: AllocatorKind

    def bidder(self, problem: Problem, drone: int) -> Bidder:
        """A bidder for drone index ``drone``."""
        ...

    def resolve(self, state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> tuple[Award, ...]:
        """Awards of the current round from the bids of every active drone index (by drone index)."""
        ...

    def apply(self, state: RoundState, awards: Sequence[Award]) -> None:
        """Apply a round's awards to ``state`` (validated; RemoteProtocolError if inconsistent)."""
        ...


def min_key_awards(state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> dict[int, Award]:
    """Per waypoint id, the award to the lowest (cost_us, drone_id, waypoint_id) key."""
    problem = state.problem
    best: dict[int, tuple[tuple[int, int, int], Award]] = {}
    for i, items in bids.items():
        drone_id = problem.drone_ids[i]
        for item in items:
            key = (item.cost_us, drone_id, item.waypoint_id)
            current = best.get(item.waypoint_id)
            if current is None or key < current[0]:
                best[item.waypoint_id] = (key, Award(item.waypoint_id, drone_id, item.cost_us, item.position))
    return {wid: award for wid, (_, award) in best.items()}


def check_items(state: RoundState, drone: int, items: tuple[BidItem, ...], horizon: int) -> None:
    problem = state.problem
    seen: set[int] = set()
    if len(items) > horizon:
        raise RemoteProtocolError(f"drone {problem.drone_ids[drone]}: {len(items)} bid items, at most {horizon}")
    for item in items:
        try:
            k = problem.waypoint_index(item.waypoint_id)
        except KeyError:
            raise RemoteProtocolError(f"bid on unknown waypoint {item.waypoint_id}") from None
        if k not in state.open or k in seen:
            raise RemoteProtocolError(
                f"drone {problem.drone_ids[drone]}: round {state.round_index} bid on waypoint "
                f"{item.waypoint_id} that is not open (or bid twice)"
            )
        seen.add(k)


def member_index(problem: Problem, drone_id: int) -> int:
    try:
        return problem.drone_index(drone_id)
    except KeyError:
        raise RemoteProtocolError(f"drone {drone_id} is not a member of this epoch") from None


def open_index(state: RoundState, waypoint_id: int) -> int:
    try:
        k = state.problem.waypoint_index(waypoint_id)
    except KeyError:
        raise RemoteProtocolError(f"unknown waypoint {waypoint_id}") from None
    if k not in state.open:
        raise RemoteProtocolError(f"round {state.round_index}: waypoint {waypoint_id} is not open")
    return k


def close_round(rule: BidRule, state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> RoundAward:
    """Resolve the current round from every active drone's bid (keyed by drone index)."""
    passes = tuple(sorted(state.problem.drone_ids[i] for i, items in bids.items() if not items))
    return RoundAward(state.round_index, rule.resolve(state, bids), passes)


def advance(rule: BidRule, state: RoundState, closed: RoundAward) -> None:
    """Apply a closed round (awards, final passes) and detect the end of the auction."""
    if closed.round_index != state.round_index:
        raise RemoteProtocolError(f"award for round {closed.round_index} applied in round {state.round_index}")
    active = set(state.active())
    passed = {member_index(state.problem, d) for d in closed.passes}
    if not passed <= active:
        raise RemoteProtocolError(f"round {closed.round_index}: a pass from a drone that was not bidding")
    if not closed.awards and passed != active:
        raise RemoteProtocolError(f"round {closed.round_index}: no award although some drone did not pass")
    for award in closed.awards:
        if member_index(state.problem, award.drone_id) in passed:
            raise RemoteProtocolError(f"round {closed.round_index}: award to drone {award.drone_id}, which passed")
    rule.apply(state, closed.awards)
    state.passed.update(passed)
    state.round_index += 1
    state.done = not state.open or not state.active()
