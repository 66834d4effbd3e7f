"""The gossip state machine: epochs, merge of peers' states and assignment agreement around
:class:`~onboard.allocation.auction.AllocationNode` (no I/O).

Theory of operation
-------------------
A :class:`GossipNode` is one drone's replica of the mission's allocation. It is h11-style: the adapter
feeds it events with ``handle(event, now)`` and ``tick(now)`` and performs the outputs; it never sends,
sleeps or reads a clock (``now`` is the adapter's monotonic wall clock in seconds: message loss is a
wall-clock affair even when the vehicle runs lockstep).

* **Epoch records.** An epoch is defined by an :class:`~onboard.gossip.bus.EpochRecord` holding its complete
  :class:`~onboard.allocation.auction.EpochInputs` (members with their start states, open waypoints, locked
  prefixes, allocator), so every drone that holds the record allocates exactly the same problem. Epoch 0
  is the mission itself and is built locally by every drone from the same :class:`Mission`.
* **Which record wins.** The highest epoch; within an epoch the lowest
  :func:`~onboard.gossip.bus.record_digest`. Records are gossiped on the ``epoch`` topic when adopted, when a
  peer is seen on a worse record, and every ``record_resend_s``; a drone adopts any better record it sees
  (and its buffered gossip for it). All drones therefore end on the same record, whatever the order.
  Records with the same inputs (concurrent proposals of one view differ only in the proposer) share one
  auction replica: the hashes can agree before the records do, so an agreement is re-announced
  (:class:`Agreed` again) on every better record adopted later.
* **When a new epoch starts** (allocation.md §5.4): a member proposes epoch ``e + 1`` when its view of
  epoch ``e`` is out of date (membership, a drone's request, the ground's tasks). The rules and the proposal
  live in :mod:`onboard.gossip.membership`, the timers and back-off in :mod:`onboard.gossip.timers`, the
  events and outputs in :mod:`onboard.gossip.events`.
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

from dataclasses import replace

from onboard.allocation.assignment import Assignment
from onboard.allocation.auction import AllocationDone, AllocationNode, HashesAgreed, HashMismatch, NodeOutput
from onboard.allocation.auction import Publish as NodePublish
from onboard.allocation.epoch import inputs_digest
from onboard.allocation.messages import LocalProtocolError, RemoteProtocolError
from onboard.gossip.bus import (
    EpochRecord,
    GossipState,
    Pose,
    Progress,
    Snapshot,
    TaskAnnounce,
    Topic,
    record_digest,
)
from onboard.gossip.events import (
    Agreed,
    Agreement,
    Disagreed,
    EpochStarted,
    GossipEvent,
    GossipOutput,
    GossipStats,
    Leave,
    MemberDown,
    MemberUp,
    Publish,
    Rejected,
    Rejoin,
    ReleaseTasks,
    ReportProgress,
    StateRepeat,
)
from onboard.gossip.membership import FleetView, Mission, better_record
from onboard.gossip.timers import GossipConfig, LossEstimate, RecordSchedule, backoff_s

__all__ = ["GossipNode"]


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
        self._fleet = FleetView(mission, drone_id, incarnation)  # liveliness, progress, tasks: membership
        self._record = mission.start_record()
        self._record_digest = record_digest(self._record)
        self._inputs_digest = inputs_digest(self._record.inputs)
        self._members = self._record.members
        self._other_members = frozenset(self._members) - {drone_id}  # next_deadline() runs often: a set test
        self._node: AllocationNode | None = None
        self._node_digest: str | None = None
        self._started = False
        self._started_at = 0.0
        self._epoch_at = 0.0  # when the current epoch was entered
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
        self._records = RecordSchedule(self.config)
        self._relay_due: float | None = None
        self._pub_seq = 0
        self._loss = LossEstimate()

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
        return self._loss.fraction

    @property
    def visited(self) -> frozenset[int]:
        """Every waypoint any drone of the mission has reported visited."""
        return frozenset(self._fleet.visited)

    @property
    def alive(self) -> frozenset[int]:
        """Drones whose liveliness token is present (this drone included once started)."""
        return frozenset(self._fleet.alive | ({self.drone_id} if self._started else set()))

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
        return self._fleet.own

    def snapshot(self) -> Snapshot:
        """Everything a late joiner needs (the queryable's reply)."""
        others = tuple(self._fleet.progress[d] for d in sorted(self._fleet.progress))
        state = self.gossip_message(full=True, publish=False)
        return Snapshot(self.drone_id, self._record, state, (self._fleet.own, *others), self._fleet.tasks)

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
        self._records.next_s = now + self.config.record_resend_s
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
            if event.sender != self.drone_id and event.sender in self._fleet.mission_ids:
                self._loss.count(event.sender, event.seq)
            return []
        if isinstance(event, MemberUp):
            return self._on_up(event.drone_id, now)
        if isinstance(event, MemberDown):
            self._fleet.alive.discard(event.drone_id)
            self._fleet.down_at[event.drone_id] = now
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
        if self._records.due(now):
            out += self._publish_record(now)
        out += self._check_fallback(now)
        out += self._maybe_propose(now)
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`tick` has work next (None before :meth:`start`)."""
        if not self._started:
            return None
        times = [self._next_resend, self._next_progress, self._records.deadline()]
        if self._relay_due is not None:
            times.append(self._relay_due)
        if self._fallback_pending():
            assert self._done_at is not None
            times.append(self._done_at + self.config.agree_timeout_s)
        join_deadline = self._epoch_at + self.config.join_timeout_s
        if join_deadline > self._now and not self._fleet.alive.issuperset(self._other_members):
            times.append(join_deadline)
        return min(times)

    # -- event handlers ------------------------------------------------------------------------------

    def _on_state(self, gs: GossipState, now: float) -> list[GossipOutput]:
        s = gs.state
        sender = s.sender_id
        if sender == self.drone_id:
            return []
        if sender not in self._fleet.mission_ids:
            return self._reject(f"state from drone {sender}, which is not in the mission")
        self._loss.count(sender, gs.seq)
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
        if p.drone_id not in self._fleet.mission_ids:
            return self._reject(f"progress from drone {p.drone_id}, which is not in the mission")
        if not self._fleet.take_progress(p):
            return []
        return self._maybe_propose(now)

    def _on_tasks(self, t: TaskAnnounce, now: float) -> list[GossipOutput]:
        if not self._fleet.take_tasks(t):
            return []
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
        if drone_id == self.drone_id or drone_id not in self._fleet.mission_ids:
            return []
        self._fleet.alive.add(drone_id)
        if not self._started:
            return []
        # A newcomer declared its subscribers before its token: give it everything now (zenoh.md 3.2 #8).
        out: list[GossipOutput] = [Publish(Topic.PROGRESS)]
        out += self._publish_record(now)
        if self._node is not None:
            out.append(self._publish_state(full=True))
        return out + self._maybe_propose(now)

    def _on_command(self, cmd: ReportProgress | ReleaseTasks | Leave | Rejoin, now: float) -> list[GossipOutput]:
        self._fleet.apply(cmd)
        if not self._started:
            return []
        if isinstance(cmd, ReportProgress):
            return [Publish(Topic.PROGRESS)]
        return [Publish(Topic.PROGRESS), *self._maybe_propose(now)]

    # -- epochs --------------------------------------------------------------------------------------

    def _adopt(self, record: EpochRecord, digest: str, now: float) -> list[GossipOutput]:
        """Switch to a better record (validated first)."""
        members = record.members
        if not set(members) <= self._fleet.mission_ids:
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
        self._fleet.known_wids.update(w.waypoint_id for w in record.inputs.instance.waypoints)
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

    def _maybe_propose(self, now: float) -> list[GossipOutput]:
        if not self._started:
            return []
        record = self._record
        members = set(self._members)
        out: list[GossipOutput] = []
        own = self._fleet.own
        pending = own.request > 0 and (own.incarnation, own.request) > record.request_of(self.drone_id)
        if self.drone_id not in members and not own.leaving and not pending:
            # Alive, willing, but not in the epoch (late start, restart, or taken for dead): ask to join.
            self._fleet.own = replace(own, seq=own.seq + 1, request=own.request + 1)
            out.append(Publish(Topic.PROGRESS))
        if self.drone_id not in members and any(m in self._fleet.alive for m in members):
            return out  # members propose; a non-member only when no member is left
        desired = self._fleet.desired_members(record, self._epoch_at, now, self.config.join_timeout_s)
        if not desired:
            return out
        reason = self._fleet.proposal_reason(record, desired)
        if reason is None:
            return out
        node = self._node
        previous = node.result.assignment if node is not None and node.done else Assignment(())
        proposal = self._fleet.build_record(record, previous, desired, reason)
        self.stats.proposals += 1
        return out + self._adopt(proposal, record_digest(proposal), now)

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
        cfg = self.config
        if self._quiet():
            return cfg.resend_idle_s
        base = cfg.resend_lossy_s if self.loss_estimate >= cfg.relay_loss else cfg.resend_busy_s
        return backoff_s(base, self._stalled_resends)  # exponential while the auction waits (see backoff_s)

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
        return [Publish(Topic.EPOCH)] if self._records.publish(now, force=force) else []

    def _want_record(self, now: float) -> list[GossipOutput]:
        return self._publish_record(now) if self._started else []

    def _buffer(self, gs: GossipState) -> None:
        key = (gs.state.epoch, gs.state.inputs_digest)
        bucket = self._pending.setdefault(key, {})
        bucket[gs.state.sender_id] = gs
        while sum(len(b) for b in self._pending.values()) > self.config.max_pending:
            oldest = min(self._pending)
            del self._pending[oldest]

    def _reject(self, reason: str) -> list[GossipOutput]:
        self.stats.rejected += 1
        return [Rejected(reason)]
