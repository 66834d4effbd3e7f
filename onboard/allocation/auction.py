"""Decentralized task allocation: bid rules, deterministic round resolution, local search.

Theory of operation
-------------------
The allocation of an epoch is a pure function of the epoch's shared inputs (:class:`EpochInputs`: member
set with each member's reported start state, open waypoints, obstacles, locked prefixes, allocator
config). It is computed as a replicated *sequential auction* (allocation.md §5):

* **Rounds.** In round ``r`` every *active* member publishes one :class:`Bid`, computed only from the
  state agreed after round ``r − 1``. A bid with no items is a *pass*: the drone has no feasible
  waypoint, and since its route cannot change without winning, a pass is final (the drone takes no part
  in later rounds, so it need not stay reachable).
* **Closing a round.** Round ``r`` closes when a bid from every active member is known, or when a
  neighbour's :class:`RoundAward` for ``r`` arrives (both give the same result: the award is a
  deterministic function of the bid set). The winner of a waypoint is the minimum key
  ``(cost_us, drone_id, waypoint_id)``: integers only, ties by ids, never by chance.
* **Bid rules** (:class:`BidRule`):

  - ``AUCTION`` (default; SSI MiniMax with cheapest insertion): a drone bids its single best waypoint,
    cost = its whole route's flight time after inserting the waypoint at its cheapest feasible position
    (from its current position through everything it holds, plus the leg home when the mission ends at
    base). One waypoint is awarded per round: the global minimum key. After the last round every drone
    runs the same deterministic local search (:func:`improve_routes`).
  - ``CHAOS_BID`` (the paper's Algorithm 1, see :class:`ChaosBidRule` for the reading): a drone bids a
    trajectory of up to ``horizon`` (3) waypoints, each item priced with the cumulative path length J of
    eq. 29; every waypoint that received a bid goes to its lowest key; all of a round's winners are
    applied together; repeat while waypoints remain.

  Both rules skip waypoints the drone cannot reach and still get home from with its battery reserve,
  and work on obstacle-aware integer-millimetre distances (:mod:`onboard.allocation.routing`).
* **Messages** (:class:`StateMessage`) carry the sender's whole state for the epoch: every round award
  it has closed, every bid it knows for rounds it has not closed (its own and relayed ones), and the final
  assignment hashes it knows. Merging is a union of immutable facts, so loss (with periodic re-publish),
  duplication, reordering and relaying are harmless. Conflicting facts raise
  :class:`RemoteProtocolError`.
* **Termination.** The auction ends when no waypoint is open or every member has passed. With local
  search, waypoints left open are re-offered after the search (shorter routes may now fit them within
  the battery; cheapest feasible insertion by the same min key) and the search re-run; whatever still
  fits nowhere is reported as *unassigned*. Each drone then publishes :func:`assignment_hash` of its result;
  the mission starts when every member's hash matches (:class:`HashesAgreed`).

:func:`centralised_replay` runs exactly the same rounds in one process; :class:`AllocationNode` is the
h11-style per-drone object (``handle(message) -> outputs``; no I/O, clock or randomness).

Re-allocation (:func:`reallocation_inputs`): a new epoch over the unvisited waypoints among the new
member set. With ``rebid=True`` every unvisited waypoint is re-auctioned (allocation.md §4, strategy C),
except that each surviving drone keeps the waypoint it is currently flying to as a locked first waypoint
(changing target mid-leg wastes the leg flown so far; a released waypoint is never kept). With
``rebid=False`` every member keeps all its unvisited tasks, in order, as a locked prefix (the paper's
"without rebidding": a drone returning to recharge keeps its tasks, so it is planned with a recharged
battery when its charge cannot fly them) and only orphans of departed drones and previously unassigned
waypoints are auctioned, after the locked prefixes.
"""

from __future__ import annotations

import enum
import hashlib
import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, TypedDict

import numpy as np
import numpy.typing as npt

from onboard.allocation.instance import Instance, instance_from_dict, instance_from_json
from onboard.allocation.local_search import cheapest_feasible_insertion, improve_routes
from onboard.allocation.routing import (
    UNLIMITED_MM,
    Problem,
    closed_length_mm,
    compile_problem,
    cost_length_mm,
    time_us,
)

__all__ = [
    "AllocationDone",
    "AllocationNode",
    "AllocationOutput",
    "AllocationResult",
    "AllocatorConfig",
    "AllocatorKind",
    "Assignment",
    "AuctionRule",
    "Award",
    "Bid",
    "BidItem",
    "BidRule",
    "Bidder",
    "ChaosBidRule",
    "DroneRoute",
    "EpochInputs",
    "HashMismatch",
    "HashesAgreed",
    "LocalProtocolError",
    "NodeOutput",
    "Publish",
    "RemoteProtocolError",
    "RoundAward",
    "RoundState",
    "RouteMetrics",
    "StateMessage",
    "allocate",
    "allocate_json",
    "allocation_output",
    "assignment_hash",
    "bid_rule",
    "centralised_replay",
    "evaluate_assignment",
    "improve_assignment",
    "improve_routes",
    "inputs_digest",
    "reallocation_inputs",
]

IntArray = npt.NDArray[np.int64]

_BIG = np.int64(2**62)


class LocalProtocolError(RuntimeError):
    """This drone's own use of the protocol object is wrong (e.g. asking for a result too early)."""


class RemoteProtocolError(ValueError):
    """A peer's message contradicts known facts or the epoch inputs."""


class AllocatorKind(enum.Enum):
    """Which bid rule allocates the waypoints."""

    AUCTION = "auction"
    CHAOS_BID = "chaos-bid"


@dataclass(frozen=True, slots=True)
class AllocatorConfig:
    """Allocator choice and parameters (part of the shared epoch inputs).

    Attributes
    ----------
    kind : AllocatorKind
        Bid rule.
    local_search : bool
        Run :func:`improve_routes` after the last round (default for ``AUCTION``; the paper's rule is
        run "as written", without it, by :meth:`chaos_bid`).
    horizon : int
        ``CHAOS_BID`` only: waypoints per trajectory bid (the paper: 3).
    j_from_route_end : bool
        ``CHAOS_BID`` only: price J from the end of the drone's committed route instead of including the
        committed route (allocation.md §4 measures both; including it is better and is the default).
    max_moves : int or None
        Cap on accepted inter-route local-search moves (None: 20·M + 100); a safety net, since every
        move strictly decreases a well-founded objective.
    """

    kind: AllocatorKind = AllocatorKind.AUCTION
    local_search: bool = True
    horizon: int = 3
    j_from_route_end: bool = False
    max_moves: int | None = None

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.max_moves is not None and self.max_moves < 0:
            raise ValueError(f"max_moves must be >= 0, got {self.max_moves}")

    @classmethod
    def auction(cls, *, local_search: bool = True) -> AllocatorConfig:
        """The default rule: SSI MiniMax with cheapest insertion, then local search."""
        return cls(kind=AllocatorKind.AUCTION, local_search=local_search)

    @classmethod
    def chaos_bid(cls, *, horizon: int = 3, j_from_route_end: bool = False) -> AllocatorConfig:
        """The paper's Algorithm 1 as written (no local search)."""
        return cls(kind=AllocatorKind.CHAOS_BID, local_search=False, horizon=horizon, j_from_route_end=j_from_route_end)

    @classmethod
    def for_kind(cls, kind: AllocatorKind) -> AllocatorConfig:
        """Default config of ``kind``."""
        return cls.auction() if kind is AllocatorKind.AUCTION else cls.chaos_bid()


# ----------------------------------------------------------------------------------------------------
# Values: assignments, bids, messages
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DroneRoute:
    """One drone's waypoints in visiting order (locked prefix first)."""

    drone_id: int
    waypoint_ids: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Assignment:
    """Result of an epoch: one route per member (sorted by drone id) and the unassigned waypoints.

    Every waypoint of the epoch appears exactly once: in one route or in ``unassigned`` (sorted).
    """

    routes: tuple[DroneRoute, ...]
    unassigned: tuple[int, ...] = ()

    def route_of(self, drone_id: int) -> tuple[int, ...]:
        """Waypoint ids of ``drone_id`` (KeyError if not a member)."""
        for route in self.routes:
            if route.drone_id == drone_id:
                return route.waypoint_ids
        raise KeyError(drone_id)

    def as_dict(self) -> dict[int, tuple[int, ...]]:
        """``{drone_id: waypoint ids}``."""
        return {r.drone_id: r.waypoint_ids for r in self.routes}

    def owner_of(self, waypoint_id: int) -> int | None:
        """Drone id holding ``waypoint_id``, or None if unassigned or absent."""
        for route in self.routes:
            if waypoint_id in route.waypoint_ids:
                return route.drone_id
        return None


@dataclass(frozen=True, slots=True)
class BidItem:
    """One priced waypoint of a bid.

    Attributes
    ----------
    waypoint_id : int
        The waypoint.
    cost_us : int
        Bid value J as flight time, integer microseconds (``AUCTION``: whole route after insertion;
        ``CHAOS_BID``: cumulative path up to this item, eq. 29).
    position : int
        ``AUCTION``: insertion index into the bidder's free route; ``CHAOS_BID``: index in the trajectory.
    """

    waypoint_id: int
    cost_us: int
    position: int


@dataclass(frozen=True, slots=True)
class Bid:
    """A member's bid for one round; no items means a final pass."""

    round_index: int
    drone_id: int
    items: tuple[BidItem, ...]


@dataclass(frozen=True, slots=True)
class Award:
    """One waypoint won in a round (``position`` as in :class:`BidItem`)."""

    waypoint_id: int
    drone_id: int
    cost_us: int
    position: int


@dataclass(frozen=True, slots=True)
class RoundAward:
    """The outcome of a closed round.

    ``passes`` lists the drones whose bid was empty (they take no part in later rounds); it is part of
    the fact so that a drone adopting a neighbour's award derives the next round's bidders identically.
    No awards means every active drone passed and the auction ended.
    """

    round_index: int
    awards: tuple[Award, ...]
    passes: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class StateMessage:
    """A drone's whole allocation state for an epoch (what it gossips, idempotent to merge).

    Attributes
    ----------
    epoch : int
        Epoch number; messages of other epochs are ignored.
    inputs_digest : str
        :func:`inputs_digest` of the sender's epoch inputs; a mismatch is a remote protocol error.
    sender_id : int
        Drone id of the sender.
    closed : tuple of RoundAward
        Every round the sender has closed, in round order.
    bids : tuple of Bid
        Bids the sender knows for rounds it has not closed (own and relayed).
    hashes : tuple of (drone_id, hash)
        Final assignment hashes the sender knows, its own included.
    """

    epoch: int
    inputs_digest: str
    sender_id: int
    closed: tuple[RoundAward, ...] = ()
    bids: tuple[Bid, ...] = ()
    hashes: tuple[tuple[int, str], ...] = ()


@dataclass(frozen=True, slots=True, eq=False)
class Publish:
    """Output: the node learnt or decided something; publish its state to the neighbours (and keep
    re-publishing the latest periodically).

    :attr:`message` is built when read (the node's :meth:`~AllocationNode.state_message` at that moment,
    never older than this output): adapters that coalesce publishes and send the latest state once per
    batch do not pay for a full state per output. Facts only accumulate (a closed round's award stands
    for its bids), so a later state tells a peer everything an earlier one did.
    """

    node: AllocationNode = field(repr=False)

    @property
    def message(self) -> StateMessage:
        return self.node.state_message()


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


@dataclass(frozen=True, slots=True)
class AllocationDone:
    """Output: this drone finished the epoch's allocation (and has published its hash)."""

    result: AllocationResult


@dataclass(frozen=True, slots=True)
class HashesAgreed:
    """Output: every member reported the same assignment hash; the mission may start."""

    assignment_hash: str


@dataclass(frozen=True, slots=True)
class HashMismatch:
    """Output: members computed different assignments (a determinism failure to escalate)."""

    hashes: tuple[tuple[int, str], ...]


NodeOutput = Publish | AllocationDone | HashesAgreed | HashMismatch


@dataclass(frozen=True, slots=True)
class EpochInputs:
    """The shared inputs of one allocation epoch; every drone must hold identical ones.

    Attributes
    ----------
    epoch : int
        Epoch number (allocation.md §5.4: the highest epoch wins).
    instance : Instance
        Members with their reported start states, open waypoints, obstacles, ``return_to_base``.
    config : AllocatorConfig
        Bid rule and parameters.
    locked : tuple of (drone_id, waypoint ids)
        Prefixes kept by their drone (see :func:`onboard.allocation.routing.compile_problem`).
    """

    epoch: int
    instance: Instance
    config: AllocatorConfig = field(default_factory=AllocatorConfig)
    locked: tuple[tuple[int, tuple[int, ...]], ...] = ()

    def compile(self) -> Problem:
        """The integer-millimetre problem of this epoch."""
        return compile_problem(self.instance, dict(self.locked))


# ----------------------------------------------------------------------------------------------------
# Hashes
# ----------------------------------------------------------------------------------------------------


def assignment_hash(assignment: Assignment) -> str:
    """Stable hash of an assignment: blake2b-128 (hex) over a canonical JSON encoding of integer ids.

    Routes are encoded sorted by drone id with waypoints in visiting order, then the sorted unassigned ids.
    """
    canonical = {
        "routes": [[r.drone_id, list(r.waypoint_ids)] for r in sorted(assignment.routes, key=lambda r: r.drone_id)],
        "unassigned": sorted(assignment.unassigned),
    }
    payload = b"skybid/assignment/v1\n" + json.dumps(canonical, separators=(",", ":"), sort_keys=True).encode()
    return hashlib.blake2b(payload, digest_size=16).hexdigest()


def inputs_digest(inputs: EpochInputs) -> str:
    """Stable hash of the epoch inputs (floats encoded exactly with ``float.hex``)."""

    def p(point: tuple[float, float, float]) -> list[str]:
        return [float(c).hex() for c in point]

    inst = inputs.instance
    canonical = {
        "epoch": inputs.epoch,
        "drones": [
            [
                d.drone_id,
                p(d.pos_enu_m),
                p(d.base_enu_m),
                float(d.speed_m_s).hex(),
                None
                if d.battery is None
                else [
                    float(x).hex()
                    for x in (
                        d.battery.capacity_ah,
                        d.battery.charge_ah,
                        d.battery.reserve_ah,
                        d.battery.draw_ah_per_m,
                        d.battery.draw_ah_per_s,
                        d.battery.landing_ah,
                    )
                ],
            ]
            for d in sorted(inst.drones, key=lambda d: d.drone_id)
        ],
        "waypoints": [[w.waypoint_id, p(w.pos_enu_m)] for w in sorted(inst.waypoints, key=lambda w: w.waypoint_id)],
        "obstacles": [[p(o.center_enu_m), float(o.radius_m).hex()] for o in inst.obstacles],
        "return_to_base": inst.return_to_base,
        "margin": float(inst.obstacle_margin_m).hex(),
        "config": [
            inputs.config.kind.value,
            inputs.config.local_search,
            inputs.config.horizon,
            inputs.config.j_from_route_end,
            inputs.config.max_moves,
        ],
        "locked": sorted([d, list(w)] for d, w in inputs.locked),
    }
    payload = b"skybid/epoch-inputs/v1\n" + json.dumps(canonical, separators=(",", ":"), sort_keys=True).encode()
    return hashlib.blake2b(payload, digest_size=16).hexdigest()


# ----------------------------------------------------------------------------------------------------
# Replicated round state and bid rules
# ----------------------------------------------------------------------------------------------------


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


def _min_key_awards(state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> dict[int, Award]:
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


def _check_items(state: RoundState, drone: int, items: tuple[BidItem, ...], horizon: int) -> None:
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
            _check_items(state, i, items, 1)
        awards = _min_key_awards(state, bids)
        if not awards:
            return ()
        return (min(awards.values(), key=lambda a: (a.cost_us, a.drone_id, a.waypoint_id)),)

    def apply(self, state: RoundState, awards: Sequence[Award]) -> None:
        problem = state.problem
        if len(awards) > 1:
            raise RemoteProtocolError(f"round {state.round_index}: {len(awards)} awards, the auction awards one")
        for award in awards:
            i = _member_index(problem, award.drone_id)
            k = _open_index(state, award.waypoint_id)
            seq = state.routes[i]
            if not 0 <= award.position <= len(seq):
                raise RemoteProtocolError(f"award of waypoint {award.waypoint_id}: bad position {award.position}")
            seq.insert(award.position, k)
            state.open.discard(k)
            state.versions[i] += 1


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
            _check_items(state, i, items, self.horizon)
        awards = _min_key_awards(state, bids)
        return tuple(sorted(awards.values(), key=lambda a: (a.drone_id, a.position)))

    def apply(self, state: RoundState, awards: Sequence[Award]) -> None:
        problem = state.problem
        by_drone: dict[int, list[Award]] = {}
        for award in awards:
            by_drone.setdefault(_member_index(problem, award.drone_id), []).append(award)
        seen: set[int] = set()
        for i in sorted(by_drone):
            for award in sorted(by_drone[i], key=lambda a: a.position):
                k = _open_index(state, award.waypoint_id)
                if k in seen:
                    raise RemoteProtocolError(f"waypoint {award.waypoint_id} awarded twice in one round")
                seen.add(k)
                state.routes[i].append(k)
                state.versions[i] += 1
        state.open.difference_update(seen)


def bid_rule(config: AllocatorConfig) -> BidRule:
    """The :class:`BidRule` selected by ``config``."""
    if config.kind is AllocatorKind.AUCTION:
        return AuctionRule()
    return ChaosBidRule(config.horizon, config.j_from_route_end)


def _member_index(problem: Problem, drone_id: int) -> int:
    try:
        return problem.drone_index(drone_id)
    except KeyError:
        raise RemoteProtocolError(f"drone {drone_id} is not a member of this epoch") from None


def _open_index(state: RoundState, waypoint_id: int) -> int:
    try:
        k = state.problem.waypoint_index(waypoint_id)
    except KeyError:
        raise RemoteProtocolError(f"unknown waypoint {waypoint_id}") from None
    if k not in state.open:
        raise RemoteProtocolError(f"round {state.round_index}: waypoint {waypoint_id} is not open")
    return k


def _close_round(rule: BidRule, state: RoundState, bids: Mapping[int, tuple[BidItem, ...]]) -> RoundAward:
    """Resolve the current round from every active drone's bid (keyed by drone index)."""
    passes = tuple(sorted(state.problem.drone_ids[i] for i, items in bids.items() if not items))
    return RoundAward(state.round_index, rule.resolve(state, bids), passes)


def _advance(rule: BidRule, state: RoundState, closed: RoundAward) -> None:
    """Apply a closed round (awards, final passes) and detect the end of the auction."""
    if closed.round_index != state.round_index:
        raise RemoteProtocolError(f"award for round {closed.round_index} applied in round {state.round_index}")
    active = set(state.active())
    passed = {_member_index(state.problem, d) for d in closed.passes}
    if not passed <= active:
        raise RemoteProtocolError(f"round {closed.round_index}: a pass from a drone that was not bidding")
    if not closed.awards and passed != active:
        raise RemoteProtocolError(f"round {closed.round_index}: no award although some drone did not pass")
    for award in closed.awards:
        if _member_index(state.problem, award.drone_id) in passed:
            raise RemoteProtocolError(f"round {closed.round_index}: award to drone {award.drone_id}, which passed")
    rule.apply(state, closed.awards)
    state.passed.update(passed)
    state.round_index += 1
    state.done = not state.open or not state.active()


# ----------------------------------------------------------------------------------------------------
# Results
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
# Centralised replay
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


def _finish(problem: Problem, config: AllocatorConfig, state: RoundState) -> Assignment:
    """Local search (if configured), then re-insert leftovers that now fit, and repeat while that helps."""
    routes = [list(s) for s in state.routes]
    left = set(state.open)
    if config.local_search:
        routes = improve_routes(problem, routes, config.max_moves)
        while left and _insert_leftovers(problem, routes, left):
            routes = improve_routes(problem, routes, config.max_moves)
    return _to_assignment(problem, routes, left)


def centralised_replay(inputs: EpochInputs | Instance) -> AllocationResult:
    """Run the epoch's rounds in one process: the same bids, resolutions and local search as the nodes.

    A bare :class:`~onboard.allocation.instance.Instance` means epoch 0, default config, nothing locked.
    """
    if isinstance(inputs, Instance):
        inputs = EpochInputs(0, inputs)
    problem = inputs.compile()
    rule = bid_rule(inputs.config)
    state = RoundState(problem)
    bidders = [rule.bidder(problem, i) for i in range(problem.n_drones)]
    while not state.done:
        bids = {i: bidders[i].bid(state) for i in state.active()}
        _advance(rule, state, _close_round(rule, state, bids))
    return evaluate_assignment(problem, _finish(problem, inputs.config, state))


def allocate(instance: Instance, config: AllocatorConfig | None = None) -> AllocationResult:
    """Allocate ``instance`` (epoch 0, nothing locked) with ``config`` (default: auction + local search)."""
    return centralised_replay(EpochInputs(0, instance, config or AllocatorConfig()))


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


def allocate_json(data: str | bytes | Mapping[str, object], config: AllocatorConfig | None = None) -> AllocationOutput:
    """Pure ``skybid allocate``: input JSON text or decoded object → output object.

    Raises
    ------
    onboard.allocation.instance.InstanceError
        Invalid input (one clear message).
    """
    instance = instance_from_json(data) if isinstance(data, str | bytes) else instance_from_dict(data)
    return allocation_output(allocate(instance, config))


# ----------------------------------------------------------------------------------------------------
# Re-allocation
# ----------------------------------------------------------------------------------------------------


def reallocation_inputs(
    instance: Instance,
    previous: Assignment,
    *,
    epoch: int,
    visited: Collection[int] = (),
    released: Collection[int] = (),
    current_targets: Mapping[int, int] | None = None,
    rebid: bool = True,
    config: AllocatorConfig | None = None,
) -> EpochInputs:
    """Inputs of a new epoch after visits, releases or a membership change.

    Parameters
    ----------
    instance : Instance
        The new member set with each member's *current* start state (a drone that returned to base and
        rejoins: position = base, ``battery.recharged()``) and the mission's waypoints (visited ones are
        dropped here).
    previous : Assignment
        The assignment being flown.
    epoch : int
        The new epoch number.
    visited : collection of int
        Waypoint ids already visited (immutable facts; never re-allocated).
    released : collection of int
        Waypoint ids given up (e.g. on a return-to-base flag); never kept as a current target.
    current_targets : mapping drone id -> waypoint id, optional
        The waypoint each member is flying to right now. None: for every member, the first unvisited,
        unreleased waypoint of its previous route. Pass ``{}`` for a full re-auction.
    rebid : bool
        True: re-auction every unvisited waypoint, each member keeping only its current target
        (locked first). False (``--no-rebid``): every member keeps all its unvisited previous tasks, in
        order, released ones included; only orphans of drones that left and previously unassigned
        waypoints are auctioned, after the kept prefixes. A member whose reported charge cannot fly its
        kept prefix (it is returning for battery or charging) is planned with a recharged battery, so
        that the prefix is never cut as battery-infeasible and given to another drone.
    config : AllocatorConfig, optional
        Allocator of the new epoch (default: auction + local search).
    """
    visited_set = set(visited)
    released_set = set(released)
    remaining = tuple(w for w in instance.waypoints if w.waypoint_id not in visited_set)
    remaining_ids = {w.waypoint_id for w in remaining}
    members = {d.drone_id for d in instance.drones}
    previous_routes = previous.as_dict()
    locked: dict[int, tuple[int, ...]] = {}
    for drone_id in sorted(members):
        route = [w for w in previous_routes.get(drone_id, ()) if w in remaining_ids]
        if not rebid:
            if route:
                locked[drone_id] = tuple(route)
            continue
        if current_targets is None:
            target = next((w for w in route if w not in released_set), None)
        else:
            target = current_targets.get(drone_id)
        if target is not None and target in route and target not in released_set:
            locked[drone_id] = (target,)
    new_instance = Instance(
        drones=instance.drones,
        waypoints=remaining,
        obstacles=instance.obstacles,
        return_to_base=instance.return_to_base,
        obstacle_margin_m=instance.obstacle_margin_m,
    )
    if not rebid and locked:
        new_instance = _recharge_for_kept_tasks(new_instance, locked)
    return EpochInputs(epoch, new_instance, config or AllocatorConfig(), tuple(sorted(locked.items())))


def _recharge_for_kept_tasks(instance: Instance, locked: Mapping[int, tuple[int, ...]]) -> Instance:
    """Without rebidding, plan a member whose charge cannot fly its kept tasks with a recharged battery.

    Such a drone is returning for battery or charging on its pad: it keeps its tasks and flies them after
    recharging. Planned with its reported charge, :func:`~onboard.allocation.routing.compile_problem` would cut the kept
    prefix as battery-infeasible and auction the cut tasks to another drone while this one still flies
    them (both targeted the same waypoint).
    """
    problem = compile_problem(instance, locked)
    short = {
        drone_id
        for drone_id, prefix in zip(problem.drone_ids, problem.locked, strict=True)
        if len(prefix) < len(locked.get(drone_id, ()))
    }
    if not short:
        return instance
    drones = tuple(
        replace(d, battery=d.battery.recharged()) if d.drone_id in short and d.battery is not None else d
        for d in instance.drones
    )
    return replace(instance, drones=drones)


# ----------------------------------------------------------------------------------------------------
# The per-drone protocol object
# ----------------------------------------------------------------------------------------------------


class AllocationNode:
    """One drone's replica of the epoch's auction (h11-style: messages in, outputs out, no I/O).

    Usage: ``outputs = node.start()``; for every received message ``outputs = node.handle(msg)``;
    perform each :class:`Publish`; re-publish :meth:`state_message` periodically (loss recovery).
    The node ends with :class:`AllocationDone` and then :class:`HashesAgreed` (or :class:`HashMismatch`).

    Messages of another epoch are ignored (returned outputs: none); epoch changes are decided by the
    membership layer, which then builds a new node from the new :class:`EpochInputs`. Liveness needs
    every *active* member's bid each round (a drone that passed is no longer waited for): if a member
    goes silent mid-epoch, the membership layer must start a new epoch without it
    (:func:`reallocation_inputs`). Every merge that teaches the node something yields a
    :class:`Publish`; an adapter may coalesce them (only the latest state matters).
    """

    def __init__(self, inputs: EpochInputs, drone_id: int) -> None:
        self.inputs = inputs
        self.drone_id = drone_id
        self.problem = inputs.compile()
        if drone_id not in self.problem.drone_ids:
            raise LocalProtocolError(f"drone {drone_id} is not a member of epoch {inputs.epoch}")
        self._digest = inputs_digest(inputs)
        self._me = self.problem.drone_index(drone_id)
        self._rule = bid_rule(inputs.config)
        self._bidder = self._rule.bidder(self.problem, self._me)
        self._state = RoundState(self.problem)
        self._bids: dict[tuple[int, int], Bid] = {}  # (round, drone id) -> bid, for rounds not yet closed
        self._closed: dict[int, RoundAward] = {}
        self._peer_awards: dict[int, RoundAward] = {}  # received awards for rounds we have not closed
        self._hashes: dict[int, str] = {}
        self._result: AllocationResult | None = None
        self._verdict_sent = False
        self._started = False

    # -- public API ----------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Whether this drone has its final assignment."""
        return self._result is not None

    @property
    def result(self) -> AllocationResult:
        """The final result (LocalProtocolError before :attr:`done`)."""
        if self._result is None:
            raise LocalProtocolError("allocation not finished")
        return self._result

    @property
    def round_index(self) -> int:
        """Index of the first round this drone has not closed."""
        return self._state.round_index

    def start(self) -> list[NodeOutput]:
        """Compute the first own bid; returns the first :class:`Publish` (and possibly more outputs)."""
        self._started = True
        return self._progress(changed=True)

    def merge(self, message: StateMessage) -> bool:
        """Merge a peer's facts (idempotent, commutative). Returns whether anything new was learnt.

        Raises
        ------
        RemoteProtocolError
            Different epoch inputs, a non-member sender, or facts contradicting known ones.
        """
        if message.epoch != self.inputs.epoch:
            return False
        if message.inputs_digest != self._digest:
            raise RemoteProtocolError(
                f"drone {message.sender_id}: epoch {message.epoch} inputs differ "
                f"({message.inputs_digest} != {self._digest})"
            )
        members = set(self.problem.drone_ids)
        if message.sender_id not in members:
            raise RemoteProtocolError(f"sender {message.sender_id} is not a member of epoch {message.epoch}")
        changed = False
        for award in message.closed:
            known = self._closed.get(award.round_index) or self._peer_awards.get(award.round_index)
            if known is not None:
                if known != award:
                    raise RemoteProtocolError(f"round {award.round_index}: conflicting awards {known} vs {award}")
                continue
            if award.round_index >= self._state.round_index:
                self._peer_awards[award.round_index] = award
                changed = True
        for bid in message.bids:
            if bid.drone_id not in members:
                raise RemoteProtocolError(f"bid from non-member {bid.drone_id}")
            if bid.round_index < self._state.round_index:
                continue  # already closed here; the award summarises it
            key = (bid.round_index, bid.drone_id)
            known_bid = self._bids.get(key)
            if known_bid is not None:
                if known_bid != bid:
                    raise RemoteProtocolError(f"drone {bid.drone_id}: two different bids for round {bid.round_index}")
                continue
            self._bids[key] = bid
            changed = True
        for drone_id, digest in message.hashes:
            if drone_id not in members:
                raise RemoteProtocolError(f"hash from non-member {drone_id}")
            known_hash = self._hashes.get(drone_id)
            if known_hash is not None:
                if known_hash != digest:
                    raise RemoteProtocolError(f"drone {drone_id}: two different assignment hashes")
                continue
            self._hashes[drone_id] = digest
            changed = True
        return changed

    def handle(self, message: StateMessage) -> list[NodeOutput]:
        """Merge ``message`` and advance as far as the known facts allow."""
        if not self._started:
            raise LocalProtocolError("call start() before handle()")
        return self._progress(self.merge(message))

    def state_message(self) -> StateMessage:
        """This drone's whole current state, to (re-)publish."""
        r = self._state.round_index
        return StateMessage(
            epoch=self.inputs.epoch,
            inputs_digest=self._digest,
            sender_id=self.drone_id,
            closed=tuple(self._closed[k] for k in sorted(self._closed)),
            bids=tuple(self._bids[k] for k in sorted(self._bids) if k[0] >= r),
            hashes=tuple(sorted(self._hashes.items())),
        )

    # -- internals -----------------------------------------------------------------------------------

    def _progress(self, changed: bool) -> list[NodeOutput]:
        outputs: list[NodeOutput] = []
        state, problem = self._state, self.problem
        while not state.done:
            r = state.round_index
            active = state.active()
            if self._me in active and (r, self.drone_id) not in self._bids:
                self._bids[(r, self.drone_id)] = Bid(r, self.drone_id, self._bidder.bid(state))
                changed = True
            have = {i: self._bids.get((r, problem.drone_ids[i])) for i in active}
            peer = self._peer_awards.pop(r, None)
            if all(b is not None for b in have.values()):
                closed = _close_round(self._rule, state, {i: b.items for i, b in have.items() if b is not None})
                if peer is not None and peer != closed:
                    raise RemoteProtocolError(f"round {r}: a peer's award differs from the outcome of the bids")
            elif peer is not None:
                closed = peer  # adopt the neighbour's closed round (same result as closing it ourselves)
            else:
                break
            _advance(self._rule, state, closed)
            self._closed[r] = closed
            for key in [k for k in self._bids if k[0] <= r]:
                del self._bids[key]
            changed = True
        if state.done and self._result is None:
            self._result = evaluate_assignment(problem, _finish(problem, self.inputs.config, state))
            self._hashes[self.drone_id] = self._result.assignment_hash
            changed = True
            outputs.append(AllocationDone(self._result))
        if changed:
            outputs.insert(0, Publish(self))
        if self._result is not None and not self._verdict_sent and set(self._hashes) >= set(problem.drone_ids):
            self._verdict_sent = True
            if len(set(self._hashes.values())) == 1:
                outputs.append(HashesAgreed(self._result.assignment_hash))
            else:
                outputs.append(HashMismatch(tuple(sorted(self._hashes.items()))))
        return outputs
