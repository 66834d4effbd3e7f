"""Decentralized task allocation: the replicated auction, run per drone (:class:`AllocationNode`) or in one process
(:func:`centralised_replay`), both over the same rounds (pure).

Theory of operation
-------------------
The allocation of an epoch is a pure function of the epoch's shared inputs
(:class:`~onboard.allocation.epoch.EpochInputs`). It is computed as a replicated *sequential auction*
(allocation.md §5), assembled here from its parts:

* :mod:`~onboard.allocation.epoch` — the allocator config, the epoch inputs and their digest, re-allocation;
* :mod:`~onboard.allocation.messages` — bids, round awards, the gossiped state message, the protocol errors;
* :mod:`~onboard.allocation.rounds` — the replicated round state; closing and applying a round;
* :mod:`~onboard.allocation.auction_rule`, :mod:`~onboard.allocation.chaos_bid` — the two bid rules
  (:class:`~onboard.allocation.epoch.AllocatorKind`), selected by :func:`bid_rule`;
* :mod:`~onboard.allocation.result` — the end of the auction (local search, leftover insertion), metrics;
* :mod:`~onboard.allocation.assignment` — the assignment value and its hash.

:func:`centralised_replay` runs exactly the same rounds in one process; :class:`AllocationNode` is the
h11-style per-drone object (``handle(message) -> outputs``; no I/O, clock or randomness). The node ends
with :class:`AllocationDone`, then :class:`HashesAgreed` when every member's
:func:`~onboard.allocation.assignment.assignment_hash` matches (or :class:`HashMismatch`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from onboard.allocation.auction_rule import AuctionRule
from onboard.allocation.chaos_bid import ChaosBidRule
from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs, inputs_digest
from onboard.allocation.instance import Instance, instance_from_dict, instance_from_json
from onboard.allocation.messages import Bid, LocalProtocolError, RemoteProtocolError, RoundAward, StateMessage
from onboard.allocation.result import AllocationOutput, AllocationResult, allocation_output, evaluate_assignment, finish
from onboard.allocation.rounds import BidRule, RoundState, advance, close_round

if TYPE_CHECKING:
    from onboard.allocation.assignment import Assignment
    from onboard.allocation.routing import Problem

# The local search after the last round is a pure function of the epoch's inputs (their digest) and the closed
# rounds, identical on every drone. Drones that share a process (``skybid run --in-process``) share its result
# instead of each running the same search (a second of CPU at 20x200); one drone per process misses every time.
_FINISHED: dict[tuple[str, tuple[tuple[int, ...], ...], frozenset[int]], Assignment] = {}
_FINISHED_MAX = 32
_finish_guard: contextlib.AbstractContextManager[Any] = contextlib.nullcontext()


def share_finish_guard(guard: contextlib.AbstractContextManager[Any]) -> None:
    """Drones of one process on several threads (their gossip workers) finish the same epoch at the same
    moment: with a lock here the first runs the search and the others wait for its result."""
    global _finish_guard
    _finish_guard = guard


def _finish_shared(digest: str, problem: Problem, config: AllocatorConfig, state: RoundState) -> Assignment:
    key = (digest, tuple(tuple(r) for r in state.routes), frozenset(state.open))
    with _finish_guard:
        hit = _FINISHED.get(key)
        if hit is None:
            hit = finish(problem, config, state)
            while len(_FINISHED) >= _FINISHED_MAX:
                _FINISHED.pop(next(iter(_FINISHED)))
            _FINISHED[key] = hit
    return hit

__all__ = [
    "AllocationDone",
    "AllocationNode",
    "HashMismatch",
    "HashesAgreed",
    "NodeOutput",
    "Publish",
    "allocate",
    "allocate_json",
    "bid_rule",
    "centralised_replay",
]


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


# ----------------------------------------------------------------------------------------------------
# Bid rule selection and the centralised replay
# ----------------------------------------------------------------------------------------------------


def bid_rule(config: AllocatorConfig) -> BidRule:
    """The :class:`BidRule` selected by ``config``."""
    if config.kind is AllocatorKind.AUCTION:
        return AuctionRule()
    return ChaosBidRule(config.horizon, config.j_from_route_end)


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
        advance(rule, state, close_round(rule, state, bids))
    return evaluate_assignment(problem, finish(problem, inputs.config, state))


def allocate(instance: Instance, config: AllocatorConfig | None = None) -> AllocationResult:
    """Allocate ``instance`` (epoch 0, nothing locked) with ``config`` (default: auction + local search)."""
    return centralised_replay(EpochInputs(0, instance, config or AllocatorConfig()))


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
# The per-drone protocol object
# ----------------------------------------------------------------------------------------------------


class AllocationNode:
    """One drone's replica of the epoch's auction (h11-style: messages in, outputs out, no I/O).

    Usage: ``outputs = node.start()``; for every received message ``outputs = node.handle(msg)``;
    perform each :class:`Publish`; re-publish :meth:`state_message` periodically (loss recovery).
    The node ends with :class:`AllocationDone` and then :class:`HashesAgreed` (or :class:`HashMismatch`).

    Messages of another epoch are ignored (returned outputs: none); epoch changes are decided by the
    membership layer, which then builds a new node from the new
    :class:`~onboard.allocation.epoch.EpochInputs`. Liveness needs every *active* member's bid each round (a
    drone that passed is no longer waited for): if a member goes silent mid-epoch, the membership layer must
    start a new epoch without it (:func:`~onboard.allocation.epoch.reallocation_inputs`). Every merge that
    teaches the node something yields a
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
                closed = close_round(self._rule, state, {i: b.items for i, b in have.items() if b is not None})
                if peer is not None and peer != closed:
                    raise RemoteProtocolError(f"round {r}: a peer's award differs from the outcome of the bids")
            elif peer is not None:
                closed = peer  # adopt the neighbour's closed round (same result as closing it ourselves)
            else:
                break
            advance(self._rule, state, closed)
            self._closed[r] = closed
            for key in [k for k in self._bids if k[0] <= r]:
                del self._bids[key]
            changed = True
        if state.done and self._result is None:
            assignment = _finish_shared(self._digest, problem, self.inputs.config, state)
            self._result = evaluate_assignment(problem, assignment)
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
