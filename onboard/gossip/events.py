"""The vocabulary of the gossip core: the events :meth:`GossipNode.handle <onboard.gossip.consensus.GossipNode.handle>`
takes, the outputs it returns, and its counters (values only, no logic).

Events are decoded bus messages, liveliness changes (:class:`MemberUp`, :class:`MemberDown`), the onboard
app's commands (:class:`ReportProgress`, :class:`ReleaseTasks`, :class:`Leave`, :class:`Rejoin`) and the
adapter's :class:`StateRepeat`. Outputs are :class:`Publish` markers (coalesced by the adapter) and
notifications (:class:`EpochStarted`, :class:`Agreed`, :class:`Disagreed`, :class:`Rejected`).
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.allocation.instance import Point3
from onboard.allocation.result import AllocationResult
from onboard.gossip.bus import BusMessage, EpochRecord, Topic

__all__ = [
    "Agreed",
    "Agreement",
    "Disagreed",
    "EpochStarted",
    "GossipEvent",
    "GossipOutput",
    "GossipStats",
    "Leave",
    "MemberDown",
    "MemberUp",
    "Publish",
    "Rejected",
    "Rejoin",
    "ReleaseTasks",
    "ReportProgress",
    "StateRepeat",
]


@dataclass(frozen=True, slots=True)
class MemberUp:
    """Liveliness: drone ``drone_id``'s token appeared."""

    drone_id: int


@dataclass(frozen=True, slots=True)
class MemberDown:
    """Liveliness: drone ``drone_id``'s token disappeared (process ended, crashed or lease expired)."""

    drone_id: int


@dataclass(frozen=True, slots=True)
class ReportProgress:
    """Own progress from the onboard app (no new epoch by itself; used by the next proposal)."""

    pos_enu_m: Point3
    charge_ah: float | None = None
    visited: tuple[int, ...] = ()
    target: int | None = None


@dataclass(frozen=True, slots=True)
class ReleaseTasks:
    """Give up waypoints (never kept as current target) and ask for a re-auction."""

    waypoint_ids: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Leave:
    """Leave the allocation (e.g. return to recharge): a new epoch re-auctions this drone's tasks."""


@dataclass(frozen=True, slots=True)
class Rejoin:
    """Come back (e.g. recharged at base): a new epoch includes this drone again."""

    pos_enu_m: Point3
    charge_ah: float | None = None


@dataclass(frozen=True, slots=True)
class StateRepeat:
    """Input: drone ``sender`` re-published, as number ``seq``, the state it last sent (the adapter recognised
    the repeat without decoding it). Only the publish counter is news: it feeds the loss estimate."""

    sender: int
    seq: int


GossipEvent = BusMessage | MemberUp | MemberDown | ReportProgress | ReleaseTasks | Leave | Rejoin | StateRepeat


@dataclass(frozen=True, slots=True)
class Publish:
    """Output: publish the latest message of ``topic`` (coalesce: only the latest matters).

    ``state``: :meth:`~onboard.gossip.consensus.GossipNode.gossip_message` (``full`` asks for every closed
    round); ``epoch``: :attr:`~onboard.gossip.consensus.GossipNode.record`; ``progress``:
    :meth:`~onboard.gossip.consensus.GossipNode.progress_message`.
    """

    topic: Topic
    full: bool = False


@dataclass(frozen=True, slots=True)
class EpochStarted:
    """Output: a new epoch was adopted (``member``: whether this drone takes part)."""

    record: EpochRecord
    member: bool


@dataclass(frozen=True, slots=True)
class Agreement:
    """The assignment this drone flies for an epoch.

    ``fallback`` means the agreement timeout fired before every member's hash was seen; ``missing``
    lists those members.
    """

    record: EpochRecord
    result: AllocationResult
    fallback: bool = False
    missing: tuple[int, ...] = ()

    @property
    def epoch(self) -> int:
        return self.record.epoch


@dataclass(frozen=True, slots=True)
class Agreed:
    """Output: fly ``agreement``.

    Emitted once per epoch; again to confirm a fallback, and again when a better record with the same
    inputs (same assignment) replaces the one agreed on: the latest ``Agreed`` names the adopted record.
    """

    agreement: Agreement


@dataclass(frozen=True, slots=True)
class Disagreed:
    """Output: members reported different assignment hashes (a determinism failure: do not fly)."""

    epoch: int
    hashes: tuple[tuple[int, str], ...]


@dataclass(frozen=True, slots=True)
class Rejected:
    """Output: a peer's message contradicted known facts or the mission and was dropped."""

    reason: str


GossipOutput = Publish | EpochStarted | Agreed | Disagreed | Rejected


@dataclass(slots=True)
class GossipStats:
    """Counters of one node (read by the adapter and benchmarks)."""

    epochs: int = 0
    proposals: int = 0
    states_merged: int = 0
    records_received: int = 0
    snapshots_merged: int = 0
    rejected: int = 0
    fallbacks: int = 0
