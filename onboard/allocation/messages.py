"""The facts drones exchange within an epoch (pure values): bids, round awards, the state message that carries
them, and the two protocol errors.

A :class:`StateMessage` carries the sender's whole state for the epoch: every round award it has closed,
every bid it knows for rounds it has not closed (its own and relayed ones), and the final assignment hashes
it knows. Merging is a union of immutable facts, so loss (with periodic re-publish), duplication,
reordering and relaying are harmless. Conflicting facts raise :class:`RemoteProtocolError`. The wire
encoding of these values is :mod:`onboard.gossip.bus`'s.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Award",
    "Bid",
    "BidItem",
    "LocalProtocolError",
    "RemoteProtocolError",
    "RoundAward",
    "StateMessage",
]


class LocalProtocolError(RuntimeError):
    """This drone's own use of the protocol object is wrong (e.g. asking for a result too early)."""


class RemoteProtocolError(ValueError):
    """A peer's message contradicts known facts or the epoch inputs."""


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
        :func:`~onboard.allocation.epoch.inputs_digest` of the sender's epoch inputs; a mismatch is a remote
        protocol error.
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
