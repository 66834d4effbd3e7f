"""Epochs, membership and assignment agreement around :class:`~onboard.allocation.auction.AllocationNode` (no I/O).

Theory of operation
-------------------
A :class:`GossipNode` is one drone's replica of the mission's allocation. It is h11-style: the adapter
feeds it events with ``handle(event, now)`` and ``tick(now)`` and performs the outputs; it never sends,
sleeps or reads a clock (``now`` is the adapter's monotonic wall clock in seconds: message loss is a
wall-clock affair even when the vehicle runs lockstep).

* **Epoch records.** An epoch is defined by an :class:`~onboard.gossip.bus.EpochRecord` holding its complete
  :class:`~onboard.allocation.epoch.EpochInputs` (members with their start states, open waypoints, locked
  prefixes, allocator), so every drone that holds the record allocates exactly the same problem. Epoch 0
  is the mission itself and is built locally by every drone from the same :class:`Mission`.
* **Which record wins.** The highest epoch; within an epoch the lowest
  :func:`~onboard.gossip.bus.record_digest`. Records are gossiped on the ``epoch`` topic when adopted, when a
  peer is seen on a worse record, and every ``record_resend_s``; a drone adopts any better record it sees
  (and its buffered gossip for it). All drones therefore end on the same record, whatever the order.
  Records with the same inputs (concurrent proposals of one view differ only in the proposer) share one
  auction replica: the hashes can agree before the records do, so an agreement is re-announced
  (:class:`Agreed` again) on every better record adopted later.
* **When a new epoch starts** (allocation.md §5.4). A drone proposes epoch ``e + 1`` when its view of the
  current epoch ``e`` is out of date:

  - *membership*: a member's liveliness token disappeared during the epoch (or the member was not seen
    alive within ``join_timeout_s`` of the epoch's start: a record may be newer than our liveliness view,
    so a member we have not seen yet gets that long), a member reports ``leaving``, or a mission drone
    that is alive but not a member *asks* to join: a drone that finds itself outside the adopted epoch
    (late start, restart, taken for dead, back from recharging) bumps its request counter. Seeing a
    non-member alive is not enough: the observer's liveliness view may be older than the record that
    removed it;
  - *request*: a drone's request counter (bumped by :class:`ReleaseTasks`, :class:`Leave`,
    :class:`Rejoin`) is newer than the one the record incorporated;
  - *tasks*: the ground bridge announced waypoints (:class:`~onboard.gossip.bus.TaskAnnounce`) newer than the
    record's ``tasks_seq``.

  Only members of ``e`` propose (a non-member only when no member is alive), with
  :func:`~onboard.allocation.epoch.reallocation_inputs` over the unvisited waypoints: every unvisited waypoint is
  re-auctioned among the new members from their last reported positions (``rebid``), each keeping its
  current target; the previous assignment is the finished result of ``e`` (none if ``e`` was not
  finished). Concurrent proposals with the same view are identical (same digest); different views are
  ordered by digest, and a drone whose concern the winner does not address proposes again.
* **Inside an epoch** the :class:`~onboard.allocation.auction.AllocationNode` runs the replicated auction. Its
  ``Publish`` outputs become :class:`Publish` (``state``) markers: the adapter coalesces them and sends
  :meth:`GossipNode.gossip_message` (the latest state) once per batch. That message leaves out closed
  rounds every member has reported closing (``closed_from``); the periodic full re-publish
  (``resend_busy_s`` until agreed, then ``resend_idle_s``) carries everything and recovers any loss.
* **Agreement.** Every member publishes its assignment hash inside its state. A drone *flies* (emits
  :class:`Agreed`) when every member of the epoch reported the same hash (members are the live drones:
  a dead one starts a new epoch). **Timeout fallback:** if this drone has its own result but has not seen
  every member's hash ``agree_timeout_s`` after finishing, and no hash it has seen differs from its own,
  it emits ``Agreed(fallback=True)`` with the missing members: the assignment is a deterministic function
  of the record's inputs, so it is what the others computed; the hash check only guards against
  determinism bugs. A differing hash (:class:`Disagreed`) is never overridden: the drone does not fly it.
* **Lockstep hook.** :attr:`GossipNode.deciding` is true while this drone is a member whose current epoch
  is not agreed; the adapter's ``wait_agreed(timeout_s)`` awaits :class:`Agreed` so that a drone can hold
  its answer to the current vehicle tick until the epoch agrees (bounded by the timeout).
* **Late joiners** query every drone's snapshot (:class:`~onboard.gossip.bus.Snapshot`: record, full state,
  progress, tasks) and feed the replies as events; adopting the record and merging the state replays every
  closed round at once. A snapshot from a better record than ours also simply wins.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace

from onboard.allocation.assignment import Assignment
from onboard.allocation.auction import AllocationDone, AllocationNode, HashesAgreed, HashMismatch, NodeOutput
from onboard.allocation.auction import Publish as NodePublish
from onboard.allocation.epoch import AllocatorConfig, EpochInputs, inputs_digest, reallocation_inputs
from onboard.allocation.instance import Drone, Instance, Point3, Waypoint
from onboard.allocation.messages import LocalProtocolError, RemoteProtocolError
from onboard.allocation.result import AllocationResult
from onboard.gossip.bus import (
    BusMessage,
    EpochReason,
    EpochRecord,
    GossipState,
    Pose,
    Progress,
    Snapshot,
    TaskAnnounce,
    Topic,
    record_digest,
    validate_mission_id,
)

__all__ = [
    "Agreed",
    "Agreement",
    "Disagreed",
    "EpochStarted",
    "GossipConfig",
    "GossipEvent",
    "GossipNode",
    "GossipOutput",
    "GossipStats",
    "Leave",
    "MemberDown",
    "MemberUp",
    "Mission",
    "Publish",
    "Rejected",
    "Rejoin",
    "ReleaseTasks",
    "ReportProgress",
    "StateRepeat",
    "better_record",
]

_MAX_DRONE_ID = (1 << 31) - 1
_SEQ_WINDOW = 64
RESEND_BACKOFF_DOUBLINGS = 4  # re-publish intervals back off to at most 16x resend_busy_s / resend_lossy_s


# ----------------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Mission:
    """What every drone of a mission shares from the start.

    Attributes
    ----------
    mission_id : str
        Key segment of the mission (see :func:`onboard.gossip.bus.validate_mission_id`).
    instance : Instance
        Epoch 0: every mission drone (a joiner must be listed here: its base, speed and battery come from
        it) and the initial waypoints.
    config : AllocatorConfig
        The allocator of every epoch.
    rebid : bool
        Re-allocation mode of :func:`onboard.allocation.epoch.reallocation_inputs` (True: re-auction every
        unvisited waypoint, each member keeping only its current target).
    """

    mission_id: str
    instance: Instance
    config: AllocatorConfig = field(default_factory=AllocatorConfig)
    rebid: bool = True

    def __post_init__(self) -> None:
        validate_mission_id(self.mission_id)
        for d in self.instance.drones:
            if not 0 <= d.drone_id <= _MAX_DRONE_ID:
                raise ValueError(f"drone id {d.drone_id} cannot be used on the bus (0..{_MAX_DRONE_ID})")

    @property
    def drone_ids(self) -> tuple[int, ...]:
        return tuple(sorted(d.drone_id for d in self.instance.drones))

    def start_record(self) -> EpochRecord:
        """Epoch 0: the mission instance, nothing locked."""
        return EpochRecord(EpochInputs(0, self.instance, self.config), EpochReason.START, 0, 0, ())


@dataclass(frozen=True, slots=True)
class GossipConfig:
    """Timers of the gossip layer (seconds of the adapter's wall clock).

    Attributes
    ----------
    relay_delay_s : float
        When losses are observed (:attr:`GossipNode.loss_estimate` ≥ ``relay_loss``), a state that only
        learnt peers' facts (no own round closed, no own bid or hash) is re-published this long later,
        unless an own publish carried the facts first. Without losses nothing is relayed: in a lossless
        round every drone publishes exactly once (its award and next bid).
    relay_loss : float
        Estimated message loss (from gaps in peers' publish counters) above which relays are sent.
    resend_busy_s : float
        While this drone's epoch is not agreed, re-publish the state when nothing was published for this
        long (loss recovery of last resort; never fires while the auction progresses). Doubles with every
        such re-publish until the drone's own auction moves again, up to 16× (``RESEND_BACKOFF_DOUBLINGS``).
    resend_lossy_s : float
        The same while losses are observed (the only recovery between two drones, which have nobody to
        relay for them).
    resend_idle_s : float
        Full-state and progress re-publish period once agreed (late and lossy peers still converge).
    record_resend_s : float
        Epoch record re-publish period.
    record_min_interval_s : float
        Least time between two record publishes triggered by peers seen on other records.
    join_timeout_s : float
        A member not alive in this drone's view this long after the epoch started (and not seen leaving
        during it, which drops it at once) is treated as lost (new epoch without it).
    agree_timeout_s : float
        Timeout fallback: fly the own result this long after finishing if not every hash was seen.
    max_pending : int
        Gossip states kept for records not known yet.
    """

    relay_delay_s: float = 0.005
    relay_loss: float = 0.02
    resend_busy_s: float = 0.05
    resend_lossy_s: float = 0.015
    resend_idle_s: float = 0.5
    record_resend_s: float = 1.0
    record_min_interval_s: float = 0.02
    join_timeout_s: float = 10.0
    agree_timeout_s: float = 5.0
    max_pending: int = 256

    def __post_init__(self) -> None:
        for name in (
            "relay_delay_s",
            "resend_busy_s",
            "resend_lossy_s",
            "resend_idle_s",
            "record_resend_s",
            "join_timeout_s",
            "agree_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.record_min_interval_s < 0 or self.max_pending < 1:
            raise ValueError("record_min_interval_s must be >= 0 and max_pending >= 1")


# ----------------------------------------------------------------------------------------------------
# Events and outputs
# ----------------------------------------------------------------------------------------------------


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

    ``state``: :meth:`GossipNode.gossip_message` (``full`` asks for every closed round); ``epoch``:
    :attr:`GossipNode.record`; ``progress``: :meth:`GossipNode.progress_message`.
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


def better_record(a: EpochRecord, b: EpochRecord, a_digest: str | None = None, b_digest: str | None = None) -> bool:
    """Whether record ``a`` beats ``b``: higher epoch, then lower :func:`~onboard.gossip.bus.record_digest`."""
    if a.epoch != b.epoch:
        return a.epoch > b.epoch
    return (a_digest or record_digest(a)) < (b_digest or record_digest(b))


# ----------------------------------------------------------------------------------------------------
# The node
# ----------------------------------------------------------------------------------------------------


class GossipNode:
    """One drone's epoch/consensus state machine (see the module notes).

    Usage: build it, feed pre-start knowledge (liveliness, snapshots) with :meth:`handle`, call
    :meth:`start` once, then :meth:`handle` every decoded message and liveliness change and
    :meth:`tick` at :meth:`next_deadline`; perform every :class:`Publish` (coalesced).

    Parameters
    ----------
    mission : Mission
        Shared mission definition; ``drone_id`` must be one of its drones.
    drone_id : int
        This drone.
    config : GossipConfig
        Timers.
    incarnation : int
        Orders this process's :class:`~onboard.gossip.bus.Progress` after a previous run of the same drone
        (the adapter passes e.g. its start time in ns).
    """

    def __init__(
        self, mission: Mission, drone_id: int, config: GossipConfig | None = None, *, incarnation: int = 0
    ) -> None:
        if drone_id not in mission.drone_ids:
            raise LocalProtocolError(f"drone {drone_id} is not a drone of mission {mission.mission_id!r}")
        self.mission = mission
        self.drone_id = drone_id
        self.config = config or GossipConfig()
        self.stats = GossipStats()
        self._mission_ids = frozenset(mission.drone_ids)
        self._record = mission.start_record()
        self._record_digest = record_digest(self._record)
        self._inputs_digest = inputs_digest(self._record.inputs)
        self._members = self._record.members
        self._other_members = frozenset(self._members) - {drone_id}  # next_deadline() runs often: a set test
        self._node: AllocationNode | None = None
        self._node_digest: str | None = None
        self._started = False
        self._started_at = 0.0
        self._alive: set[int] = set()
        self._down_at: dict[int, float] = {}  # when a drone's token last disappeared
        self._epoch_at = 0.0  # when the current epoch was entered
        self._progress: dict[int, Progress] = {}
        me = mission.instance.drone(drone_id)
        charge = None if me.battery is None else me.battery.charge_ah
        self._own = Progress(drone_id, incarnation, 0, me.pos_enu_m, charge)
        self._visited: set[int] = set()
        self._tasks: TaskAnnounce | None = None
        self._known_wids: set[int] = {w.waypoint_id for w in mission.instance.waypoints}
        self._pending: dict[tuple[int, str], dict[int, GossipState]] = {}
        self._peer_round: dict[int, tuple[str, int]] = {}
        self._peer_complete: set[int] = set()  # peers whose last state held every member's hash
        self._now = 0.0
        self._agreement: Agreement | None = None
        self._verdict = False
        self._disagreed = False
        self._done_at: float | None = None
        self._next_resend = 0.0
        self._stalled_resends = 0  # timer re-publishes since this drone's auction last moved (backoff)
        self._next_progress = 0.0
        self._next_record = 0.0
        self._last_record_pub = -1e18
        self._record_wanted = False
        self._relay_due: float | None = None
        self._pub_seq = 0
        self._peer_seq: dict[int, set[int]] = {}  # recent publish counters seen per peer
        self._rx = 0.0  # decayed counts of received and missed peer states (loss estimate)
        self._lost = 0.0

    # -- read-only views -----------------------------------------------------------------------------

    @property
    def record(self) -> EpochRecord:
        """The adopted epoch record."""
        return self._record

    @property
    def epoch(self) -> int:
        return self._record.epoch

    @property
    def members(self) -> tuple[int, ...]:
        return self._members

    @property
    def is_member(self) -> bool:
        return self.drone_id in self._members

    @property
    def allocation(self) -> AllocationNode | None:
        """The auction replica of the current epoch (None when not a member or not started)."""
        return self._node

    @property
    def agreement(self) -> Agreement | None:
        """The agreement of the current epoch, once reached."""
        return self._agreement

    @property
    def settled(self) -> bool:
        """Nothing to decide: the current epoch is agreed, or this drone is not a member."""
        return self._agreement is not None or not self.is_member

    @property
    def deciding(self) -> bool:
        """Lockstep hook: a member whose current epoch is not agreed yet (hold the tick's answer)."""
        return self._started and not self.settled

    @property
    def loss_estimate(self) -> float:
        """Fraction of peers' state messages missed recently (from gaps in their publish counters)."""
        total = self._rx + self._lost
        return self._lost / total if total >= 4 else 0.0

    @property
    def visited(self) -> frozenset[int]:
        """Every waypoint any drone of the mission has reported visited."""
        return frozenset(self._visited)

    @property
    def alive(self) -> frozenset[int]:
        """Drones whose liveliness token is present (this drone included once started)."""
        return frozenset(self._alive | ({self.drone_id} if self._started else set()))

    # -- messages to publish -------------------------------------------------------------------------

    def gossip_message(self, full: bool = False, *, publish: bool = True) -> GossipState | None:
        """The latest state to publish (None without an auction replica).

        Closed rounds every member has reported closing are left out unless ``full``. ``publish``: the
        message is about to be published on the ``state`` topic (advances the publish counter and
        postpones the periodic re-publish); False for snapshots.
        """
        node = self._node
        if node is None:
            return None
        if publish:
            self._pub_seq += 1
            self._next_resend = self._now + self._resend_interval()
        msg = node.state_message()
        r = node.round_index
        closed_from = 0
        if not full:
            closed_from = r
            for m in self._members:
                if m == self.drone_id:
                    continue
                seen = self._peer_round.get(m)
                closed_from = min(closed_from, seen[1] if seen is not None and seen[0] == self._node_digest else 0)
        if closed_from:
            msg = replace(msg, closed=msg.closed[closed_from:])
        return GossipState(msg, r, closed_from, self._pub_seq)

    def progress_message(self) -> Progress:
        """This drone's latest :class:`~onboard.gossip.bus.Progress`."""
        return self._own

    def snapshot(self) -> Snapshot:
        """Everything a late joiner needs (the queryable's reply)."""
        others = tuple(self._progress[d] for d in sorted(self._progress))
        state = self.gossip_message(full=True, publish=False)
        return Snapshot(self.drone_id, self._record, state, (self._own, *others), self._tasks)

    # -- driving -------------------------------------------------------------------------------------

    def start(self, now: float) -> list[GossipOutput]:
        """Start taking part: enter the best record known, bid, publish."""
        if self._started:
            raise LocalProtocolError("start() called twice")
        self._started = True
        self._started_at = now
        self._now = now
        out = self._enter(now)
        out.append(Publish(Topic.PROGRESS))
        self._next_progress = now + self.config.resend_idle_s
        self._next_record = now + self.config.record_resend_s
        out += self._maybe_propose(now)
        return out

    def handle(self, event: GossipEvent, now: float) -> list[GossipOutput]:
        """Process one event (a decoded peer message, a liveliness change or an own command)."""
        self._now = max(self._now, now)
        if isinstance(event, GossipState):
            return self._on_state(event, now)
        if isinstance(event, EpochRecord):
            self.stats.records_received += 1
            return self._on_record(event, now)
        if isinstance(event, Progress):
            return self._on_progress(event, now)
        if isinstance(event, TaskAnnounce):
            return self._on_tasks(event, now)
        if isinstance(event, Snapshot):
            return self._on_snapshot(event, now)
        if isinstance(event, Pose):
            return []  # poses feed other drones' barriers, not the allocation
        if isinstance(event, StateRepeat):
            if event.sender != self.drone_id and event.sender in self._mission_ids:
                self._count_seq(event.sender, event.seq)
            return []
        if isinstance(event, MemberUp):
            return self._on_up(event.drone_id, now)
        if isinstance(event, MemberDown):
            self._alive.discard(event.drone_id)
            self._down_at[event.drone_id] = now
            return self._maybe_propose(now)
        return self._on_command(event, now)

    def tick(self, now: float) -> list[GossipOutput]:
        """Timers: periodic re-publish, join deadline, agreement timeout."""
        out: list[GossipOutput] = []
        if not self._started:
            return out
        cfg = self.config
        self._now = now
        if now >= self._next_resend:
            quiet = self._quiet()
            if not quiet:
                self._stalled_resends += 1
            if self._node is not None:
                out.append(self._publish_state(full=quiet))
            self._next_resend = now + self._resend_interval()
        elif self._relay_due is not None and now >= self._relay_due and self._node is not None:
            out.append(self._publish_state())
        if now >= self._next_progress:
            out.append(Publish(Topic.PROGRESS))
            self._next_progress = now + cfg.resend_idle_s
        if now >= self._next_record or (
            self._record_wanted and now >= self._last_record_pub + cfg.record_min_interval_s
        ):
            out += self._publish_record(now)
        out += self._check_fallback(now)
        out += self._maybe_propose(now)
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`tick` has work next (None before :meth:`start`)."""
        if not self._started:
            return None
        times = [self._next_resend, self._next_progress, self._next_record]
        if self._relay_due is not None:
            times.append(self._relay_due)
        if self._record_wanted:
            times.append(self._last_record_pub + self.config.record_min_interval_s)
        if self._fallback_pending():
            assert self._done_at is not None
            times.append(self._done_at + self.config.agree_timeout_s)
        join_deadline = self._epoch_at + self.config.join_timeout_s
        if join_deadline > self._now and not self._alive.issuperset(self._other_members):
            times.append(join_deadline)
        return min(times)

    # -- event handlers ------------------------------------------------------------------------------

    def _on_state(self, gs: GossipState, now: float) -> list[GossipOutput]:
        s = gs.state
        sender = s.sender_id
        if sender == self.drone_id:
            return []
        if sender not in self._mission_ids:
            return self._reject(f"state from drone {sender}, which is not in the mission")
        self._count_seq(sender, gs.seq)
        current = self._record
        if not self._started:
            if s.epoch >= current.epoch:
                self._buffer(gs)  # replayed by start() if it is for the record we start with
            return []
        node = self._node
        if node is not None and s.epoch == node.inputs.epoch and s.inputs_digest == self._node_digest:
            self._peer_round[sender] = (s.inputs_digest, gs.round_index)
            before = (node.round_index, node.done)
            try:
                outputs = node.handle(s)
            except RemoteProtocolError as exc:
                return self._reject(f"state from drone {sender}: {exc}")
            self.stats.states_merged += 1
            if len(s.hashes) == len(self._members):
                self._peer_complete.add(sender)
            else:
                self._peer_complete.discard(sender)
            own_change = (node.round_index, node.done) != before
            return self._map(outputs, now, relay=not own_change)
        if s.epoch == current.epoch and s.inputs_digest == self._inputs_digest:
            return []  # our epoch, but we are not a member: nothing to merge
        if s.epoch < current.epoch:
            return self._want_record(now)  # the sender is behind: show it our record
        self._buffer(gs)
        if s.epoch == current.epoch:
            return self._want_record(now)  # same epoch, other inputs: exchange records, one of us switches
        return []

    def _on_record(self, record: EpochRecord, now: float) -> list[GossipOutput]:
        digest = record_digest(record)
        if digest == self._record_digest:
            return []
        if not better_record(record, self._record, digest, self._record_digest):
            return self._want_record(now)
        return self._adopt(record, digest, now)

    def _on_progress(self, p: Progress, now: float) -> list[GossipOutput]:
        if p.drone_id == self.drone_id:
            return []
        if p.drone_id not in self._mission_ids:
            return self._reject(f"progress from drone {p.drone_id}, which is not in the mission")
        known = self._progress.get(p.drone_id)
        if known is not None and known.version >= p.version:
            return []
        self._progress[p.drone_id] = p
        self._visited.update(p.visited)
        return self._maybe_propose(now)

    def _on_tasks(self, t: TaskAnnounce, now: float) -> list[GossipOutput]:
        if self._tasks is not None and self._tasks.seq >= t.seq:
            return []
        self._tasks = t
        return self._maybe_propose(now)

    def _on_snapshot(self, snap: Snapshot, now: float) -> list[GossipOutput]:
        if snap.sender_id == self.drone_id:
            return []
        self.stats.snapshots_merged += 1
        out = self._on_record(snap.record, now)
        for p in snap.progress:
            out += self._on_progress(p, now)
        if snap.tasks is not None:
            out += self._on_tasks(snap.tasks, now)
        if snap.state is not None:
            out += self._on_state(snap.state, now)
        return out

    def _on_up(self, drone_id: int, now: float) -> list[GossipOutput]:
        if drone_id == self.drone_id or drone_id not in self._mission_ids:
            return []
        self._alive.add(drone_id)
        if not self._started:
            return []
        # A newcomer declared its subscribers before its token: give it everything now (zenoh.md 3.2 #8).
        out: list[GossipOutput] = [Publish(Topic.PROGRESS)]
        out += self._publish_record(now)
        if self._node is not None:
            out.append(self._publish_state(full=True))
        return out + self._maybe_propose(now)

    def _on_command(self, cmd: ReportProgress | ReleaseTasks | Leave | Rejoin, now: float) -> list[GossipOutput]:
        own = self._own
        if isinstance(cmd, ReportProgress):
            self._visited.update(cmd.visited)
            self._own = replace(
                own,
                seq=own.seq + 1,
                pos_enu_m=cmd.pos_enu_m,
                charge_ah=cmd.charge_ah,
                visited=tuple(sorted(set(own.visited) | set(cmd.visited))),
                target=cmd.target,
            )
            return [Publish(Topic.PROGRESS)] if self._started else []
        if isinstance(cmd, ReleaseTasks):
            released = tuple(sorted(set(own.released) | set(cmd.waypoint_ids)))
            self._own = replace(own, seq=own.seq + 1, released=released, request=own.request + 1)
        elif isinstance(cmd, Leave):
            self._own = replace(own, seq=own.seq + 1, leaving=True, request=own.request + 1)
        else:
            self._own = replace(
                own,
                seq=own.seq + 1,
                leaving=False,
                pos_enu_m=cmd.pos_enu_m,
                charge_ah=cmd.charge_ah,
                request=own.request + 1,
                target=None,
            )
        if not self._started:
            return []
        return [Publish(Topic.PROGRESS), *self._maybe_propose(now)]

    # -- epochs --------------------------------------------------------------------------------------

    def _adopt(self, record: EpochRecord, digest: str, now: float) -> list[GossipOutput]:
        """Switch to a better record (validated first)."""
        members = record.members
        if not set(members) <= self._mission_ids:
            return self._reject(f"epoch {record.epoch} record has members outside the mission: {members}")
        new_digest = inputs_digest(record.inputs)
        node: AllocationNode | None = self._node if new_digest == self._node_digest else None
        if node is None:
            try:
                if self.drone_id in members:
                    node = AllocationNode(record.inputs, self.drone_id)
                else:
                    record.inputs.compile()
            except (ValueError, KeyError) as exc:
                return self._reject(f"epoch {record.epoch} record is not a valid problem: {exc}")
        self._record = record
        self._record_digest = digest
        self._inputs_digest = new_digest
        self._members = members
        self._other_members = frozenset(members) - {self.drone_id}
        self._known_wids.update(w.waypoint_id for w in record.inputs.instance.waypoints)
        for key in [k for k in self._pending if k[0] < record.epoch]:
            del self._pending[key]
        if not self._started:
            return []
        if node is not None and node is self._node:
            # Same inputs (e.g. concurrent proposals of one view, differing only in the proposer): keep the
            # replica. An agreement reached on the superseded record is re-announced on the adopted one, so
            # that every member ends flying the same record, not merely the same hash (issue #4).
            out = self._publish_record(now, force=True)
            if self._agreement is not None:
                self._agreement = replace(self._agreement, record=record)
                out.append(Agreed(self._agreement))
            return out
        self._node, self._node_digest = None, None
        out = self._enter(now, node)
        return out + self._maybe_propose(now)

    def _enter(self, now: float, node: AllocationNode | None = None) -> list[GossipOutput]:
        """Start the current record's replica (built if not given) and replay buffered gossip for it."""
        record = self._record
        digest = self._inputs_digest
        if node is None and self.drone_id in record.members:
            node = AllocationNode(record.inputs, self.drone_id)
        self._node, self._node_digest = node, (digest if node is not None else None)
        self._peer_round = {}
        self._peer_complete = set()
        self._relay_due = None
        self._agreement, self._verdict, self._disagreed, self._done_at = None, False, False, None
        self._epoch_at = now
        self.stats.epochs += 1
        self._stalled_resends = 0
        self._next_resend = now + self.config.resend_busy_s
        out: list[GossipOutput] = [EpochStarted(record, node is not None)]
        out += self._publish_record(now, force=True)
        if node is not None:
            out += self._map(node.start(), now)
        for gs in self._pending.pop((record.epoch, digest), {}).values():
            out += self._on_state(gs, now)
        return out

    def _desired_members(self, now: float) -> set[int]:
        """Who should be a member, from this drone's view (see the module notes)."""
        record = self._record
        members = set(self._members)
        grace = now < self._epoch_at + self.config.join_timeout_s
        out: set[int] = set()
        for d in self._mission_ids:
            if d == self.drone_id:
                if not self._own.leaving:
                    out.add(d)
                continue
            p = self._progress.get(d)
            mark = record.request_of(d)
            if p is not None and mark[1] > 0 and (p.incarnation, p.request) < mark:
                p = None  # the record knows a newer request of d than we do: our view of d is stale
            if p is not None and p.leaving:
                continue
            if d in self._alive:
                # A member stays; a non-member joins only when it asked (a request newer than the record's):
                # seeing it alive is not enough, our view may be older than the record that removed it.
                if d in members or (p is not None and p.request > 0 and (p.incarnation, p.request) > mark):
                    out.add(d)
            elif d in members and grace and self._down_at.get(d, -1.0) < self._epoch_at:
                # Not alive in our view, but not seen leaving during this epoch either: the record's
                # proposer saw it (or it is still starting); give our liveliness view time to catch up.
                out.add(d)
        return out

    def _latest(self, drone_id: int) -> Progress | None:
        return self._own if drone_id == self.drone_id else self._progress.get(drone_id)

    def _all_progress(self) -> Iterable[Progress]:
        yield self._own
        yield from self._progress.values()

    def _maybe_propose(self, now: float) -> list[GossipOutput]:
        if not self._started:
            return []
        record = self._record
        members = set(self._members)
        out: list[GossipOutput] = []
        own = self._own
        pending = own.request > 0 and (own.incarnation, own.request) > record.request_of(self.drone_id)
        if self.drone_id not in members and not own.leaving and not pending:
            # Alive, willing, but not in the epoch (late start, restart, or taken for dead): ask to join.
            self._own = replace(own, seq=own.seq + 1, request=own.request + 1)
            out.append(Publish(Topic.PROGRESS))
        if self.drone_id not in members and any(m in self._alive for m in members):
            return out  # members propose; a non-member only when no member is left
        desired = self._desired_members(now)
        if not desired:
            return out
        reason: EpochReason | None = None
        if desired != members:
            reason = EpochReason.MEMBERSHIP
        elif any(
            p.drone_id in desired and p.request > 0 and (p.incarnation, p.request) > record.request_of(p.drone_id)
            for p in self._all_progress()
        ):
            reason = EpochReason.REQUEST
        elif self._tasks is not None and self._tasks.seq > record.tasks_seq:
            reason = EpochReason.TASKS
        if reason is None:
            return out
        proposal = self._build_record(desired, reason)
        self.stats.proposals += 1
        return out + self._adopt(proposal, record_digest(proposal), now)

    def _build_record(self, desired: set[int], reason: EpochReason) -> EpochRecord:
        record = self._record
        prev = record.inputs
        prev_drones = {d.drone_id: d for d in prev.instance.drones}
        drones: list[Drone] = []
        for d in sorted(desired):
            drone = prev_drones.get(d) or self.mission.instance.drone(d)
            p = self._latest(d)
            if p is not None:
                drone = replace(drone, pos_enu_m=p.pos_enu_m)
                if p.charge_ah is not None and drone.battery is not None:
                    charge = min(max(p.charge_ah, 0.0), drone.battery.capacity_ah)
                    drone = replace(drone, battery=replace(drone.battery, charge_ah=charge))
            drones.append(drone)
        waypoints: list[Waypoint] = list(prev.instance.waypoints)
        ids = {w.waypoint_id for w in waypoints}
        tasks_seq = record.tasks_seq
        if self._tasks is not None and self._tasks.seq > tasks_seq:
            tasks_seq = self._tasks.seq
            for w in self._tasks.waypoints:
                if (
                    w.waypoint_id not in ids
                    and w.waypoint_id not in self._known_wids
                    and w.waypoint_id not in self._visited
                ):
                    waypoints.append(w)
                    ids.add(w.waypoint_id)
        released: set[int] = set()
        released_by: dict[int, set[int]] = {}
        for p in self._all_progress():
            released.update(p.released)
            released_by.setdefault(p.drone_id, set()).update(p.released)
        node = self._node
        previous = node.result.assignment if node is not None and node.done else Assignment(())
        prev_routes = previous.as_dict()
        targets: dict[int, int] = {}
        for d in desired:
            # A release binds the drone that made it only: a waypoint drone 1 gave up and drone 2 has since
            # taken (and is flying to) stays drone 2's locked target, or a rejoining drone could take it over.
            own_released = released_by.get(d, set())
            p = self._latest(d)
            if p is not None and p.seq > 0:  # the app reports progress: trust its current target
                if p.target is not None and p.target not in own_released:
                    targets[d] = p.target
                continue
            first = next((w for w in prev_routes.get(d, ()) if w not in self._visited and w not in own_released),
                         None)
            if first is not None:
                targets[d] = first
        instance = Instance(
            tuple(drones),
            tuple(sorted(waypoints, key=lambda w: w.waypoint_id)),
            prev.instance.obstacles,
            prev.instance.return_to_base,
            prev.instance.obstacle_margin_m,
        )
        inputs = reallocation_inputs(
            instance,
            previous,
            epoch=record.epoch + 1,
            visited=self._visited & ids,
            released=released - set(targets.values()),  # targets are already filtered by their own releases
            current_targets=targets,
            rebid=self.mission.rebid,
            config=self.mission.config,
        )
        requests = tuple(sorted((p.drone_id, p.incarnation, p.request) for p in self._all_progress() if p.request > 0))
        return EpochRecord(inputs, reason, self.drone_id, tasks_seq, requests)

    # -- agreement -----------------------------------------------------------------------------------

    def _map(self, outputs: list[NodeOutput], now: float, *, relay: bool = False) -> list[GossipOutput]:
        out: list[GossipOutput] = []
        for o in outputs:
            if isinstance(o, NodePublish):
                if relay:  # only peers' facts learnt: relay later unless an own publish carries them first
                    if self._relay_due is None and self.loss_estimate >= self.config.relay_loss:
                        self._relay_due = now + self.config.relay_delay_s
                else:
                    self._stalled_resends = 0  # our own auction moved: peers need it now, back to the base rate
                    out.append(self._publish_state())
            elif isinstance(o, AllocationDone):
                self._done_at = now
            elif isinstance(o, HashesAgreed):
                self._verdict = True
                if self._agreement is None or self._agreement.fallback:
                    assert self._node is not None
                    self._agreement = Agreement(self._record, self._node.result)
                    out.append(Agreed(self._agreement))
            elif isinstance(o, HashMismatch):
                self._verdict = True
                self._disagreed = True
                out.append(Disagreed(self._record.epoch, o.hashes))
        return out

    def _resend_interval(self) -> float:
        # Exponential backoff while the auction waits: a round waits for the slowest member's bid, and on a
        # starved machine (20 drones on 2 cores: rounds of ~1 s) fixed 50 ms re-publishes of unchanged
        # states flooded every peer with duplicates to decode, slowing the round they were waiting for.
        cfg = self.config
        if self._quiet():
            return cfg.resend_idle_s
        base = cfg.resend_lossy_s if self.loss_estimate >= cfg.relay_loss else cfg.resend_busy_s
        return base * (2.0 ** min(self._stalled_resends, RESEND_BACKOFF_DOUBLINGS))

    def _quiet(self) -> bool:
        """Agreed, and every peer's last state showed it agreed too (or not a member): re-publish slowly."""
        if self._node is None:
            return True
        if self._agreement is None:
            return False
        return all(m in self._peer_complete for m in self._members if m != self.drone_id)

    def _fallback_pending(self) -> bool:
        return self._node is not None and self._done_at is not None and self._agreement is None and not self._verdict

    def _check_fallback(self, now: float) -> list[GossipOutput]:
        if not self._fallback_pending():
            return []
        assert self._node is not None and self._done_at is not None
        if now < self._done_at + self.config.agree_timeout_s:
            return []
        result = self._node.result
        hashes = dict(self._node.state_message().hashes)
        if any(h != result.assignment_hash for h in hashes.values()):
            self._verdict = self._disagreed = True
            return [Disagreed(self._record.epoch, tuple(sorted(hashes.items())))]
        missing = tuple(m for m in self._members if m not in hashes)
        self._agreement = Agreement(self._record, result, fallback=True, missing=missing)
        self.stats.fallbacks += 1
        return [Agreed(self._agreement)]

    # -- helpers -------------------------------------------------------------------------------------

    def _publish_state(self, *, full: bool = False) -> Publish:
        self._relay_due = None
        return Publish(Topic.STATE, full)

    def _publish_record(self, now: float, *, force: bool = False) -> list[GossipOutput]:
        if not force and now < self._last_record_pub + self.config.record_min_interval_s:
            self._record_wanted = True
            return []
        self._record_wanted = False
        self._last_record_pub = now
        self._next_record = now + self.config.record_resend_s
        return [Publish(Topic.EPOCH)]

    def _want_record(self, now: float) -> list[GossipOutput]:
        return self._publish_record(now) if self._started else []

    def _buffer(self, gs: GossipState) -> None:
        key = (gs.state.epoch, gs.state.inputs_digest)
        bucket = self._pending.setdefault(key, {})
        bucket[gs.state.sender_id] = gs
        while sum(len(b) for b in self._pending.values()) > self.config.max_pending:
            oldest = min(self._pending)
            del self._pending[oldest]

    def _count_seq(self, sender: int, seq: int) -> None:
        """Loss estimate from gaps in a peer's publish counter (late arrivals and duplicates handled)."""
        window = self._peer_seq.get(sender)
        if window is None:
            self._peer_seq[sender] = {seq}
            self._rx += 1
            return
        last = max(window)
        if seq > last:
            self._lost += seq - last - 1
            self._rx += 1
            window.add(seq)
            if len(window) > _SEQ_WINDOW:
                window.difference_update([x for x in window if x <= seq - _SEQ_WINDOW])
        elif seq in window:
            return  # duplicate
        elif last - seq < _SEQ_WINDOW:
            self._lost = max(0.0, self._lost - 1)  # a late arrival counted as lost before
            self._rx += 1
            window.add(seq)
        elif last - seq > 1000:  # the sender restarted
            self._peer_seq[sender] = {seq}
        if self._rx + self._lost > 400:  # decay: the estimate follows the recent past
            self._rx *= 0.5
            self._lost *= 0.5

    def _reject(self, reason: str) -> list[GossipOutput]:
        self.stats.rejected += 1
        return [Rejected(reason)]
