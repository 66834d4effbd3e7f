"""Membership and epochs of the gossip core: the mission, which record wins, what this drone knows of the
mission's drones, and, from that, who should be a member and the record it proposes next (no I/O).

Theory of operation
-------------------
* **Which record wins.** The highest epoch; within an epoch the lowest
  :func:`~onboard.gossip.bus.record_digest` (:func:`better_record`).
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
  :func:`~onboard.allocation.auction.reallocation_inputs` over the unvisited waypoints: every unvisited waypoint is
  re-auctioned among the new members from their last reported positions (``rebid``), each keeping its
  current target; the previous assignment is the finished result of ``e`` (none if ``e`` was not
  finished). Concurrent proposals with the same view are identical (same digest); different views are
  ordered by digest, and a drone whose concern the winner does not address proposes again.

:class:`FleetView` holds the knowledge these rules read (liveliness, every drone's latest
:class:`~onboard.gossip.bus.Progress`, visited waypoints, the ground's tasks); the
:class:`~onboard.gossip.consensus.GossipNode` decides when to apply them and adopts the proposal.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace

from onboard.allocation.assignment import Assignment
from onboard.allocation.epoch import AllocatorConfig, EpochInputs, reallocation_inputs
from onboard.allocation.instance import Drone, Instance, Waypoint
from onboard.gossip.bus import (
    EpochReason,
    EpochRecord,
    Progress,
    TaskAnnounce,
    record_digest,
    validate_mission_id,
)
from onboard.gossip.events import Leave, Rejoin, ReleaseTasks, ReportProgress

__all__ = ["FleetView", "Mission", "better_record"]

_MAX_DRONE_ID = (1 << 31) - 1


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
        Re-allocation mode of :func:`onboard.allocation.auction.reallocation_inputs` (True: re-auction every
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


def better_record(a: EpochRecord, b: EpochRecord, a_digest: str | None = None, b_digest: str | None = None) -> bool:
    """Whether record ``a`` beats ``b``: higher epoch, then lower :func:`~onboard.gossip.bus.record_digest`."""
    if a.epoch != b.epoch:
        return a.epoch > b.epoch
    return (a_digest or record_digest(a)) < (b_digest or record_digest(b))


class FleetView:
    """What this drone knows of the mission's drones, and the membership and proposal rules that read it.

    Parameters
    ----------
    mission : Mission
        The shared mission; ``drone_id`` is one of its drones.
    drone_id : int
        This drone.
    incarnation : int
        Orders this process's own :class:`~onboard.gossip.bus.Progress` after a previous run's.
    """

    def __init__(self, mission: Mission, drone_id: int, incarnation: int = 0) -> None:
        self.mission = mission
        self.drone_id = drone_id
        self.mission_ids = frozenset(mission.drone_ids)
        self.alive: set[int] = set()
        self.down_at: dict[int, float] = {}  # when a drone's token last disappeared
        self.progress: dict[int, Progress] = {}
        me = mission.instance.drone(drone_id)
        charge = None if me.battery is None else me.battery.charge_ah
        self.own = Progress(drone_id, incarnation, 0, me.pos_enu_m, charge)
        self.visited: set[int] = set()
        self.tasks: TaskAnnounce | None = None
        self.known_wids: set[int] = {w.waypoint_id for w in mission.instance.waypoints}

    # -- knowledge -----------------------------------------------------------------------------------

    def latest(self, drone_id: int) -> Progress | None:
        return self.own if drone_id == self.drone_id else self.progress.get(drone_id)

    def all_progress(self) -> Iterable[Progress]:
        yield self.own
        yield from self.progress.values()

    def take_progress(self, p: Progress) -> bool:
        """Keep a peer's report if it is newer than the one known; whether it was."""
        known = self.progress.get(p.drone_id)
        if known is not None and known.version >= p.version:
            return False
        self.progress[p.drone_id] = p
        self.visited.update(p.visited)
        return True

    def take_tasks(self, t: TaskAnnounce) -> bool:
        """Keep the ground's announcement if it is newer; whether it was."""
        if self.tasks is not None and self.tasks.seq >= t.seq:
            return False
        self.tasks = t
        return True

    def apply(self, cmd: ReportProgress | ReleaseTasks | Leave | Rejoin) -> None:
        """An own command: the next own progress report (releases, leave and rejoin bump the request)."""
        own = self.own
        if isinstance(cmd, ReportProgress):
            self.visited.update(cmd.visited)
            self.own = replace(
                own,
                seq=own.seq + 1,
                pos_enu_m=cmd.pos_enu_m,
                charge_ah=cmd.charge_ah,
                visited=tuple(sorted(set(own.visited) | set(cmd.visited))),
                target=cmd.target,
            )
        elif isinstance(cmd, ReleaseTasks):
            released = tuple(sorted(set(own.released) | set(cmd.waypoint_ids)))
            self.own = replace(own, seq=own.seq + 1, released=released, request=own.request + 1)
        elif isinstance(cmd, Leave):
            self.own = replace(own, seq=own.seq + 1, leaving=True, request=own.request + 1)
        else:
            self.own = replace(
                own,
                seq=own.seq + 1,
                leaving=False,
                pos_enu_m=cmd.pos_enu_m,
                charge_ah=cmd.charge_ah,
                request=own.request + 1,
                target=None,
            )

    # -- proposals -----------------------------------------------------------------------------------

    def desired_members(self, record: EpochRecord, epoch_at: float, now: float, join_timeout_s: float) -> set[int]:
        """Who should be a member of the epoch after ``record`` (entered at ``epoch_at``), from this view."""
        members = set(record.members)
        grace = now < epoch_at + join_timeout_s
        out: set[int] = set()
        for d in self.mission_ids:
            if d == self.drone_id:
                if not self.own.leaving:
                    out.add(d)
                continue
            p = self.progress.get(d)
            mark = record.request_of(d)
            if p is not None and mark[1] > 0 and (p.incarnation, p.request) < mark:
                p = None  # the record knows a newer request of d than we do: our view of d is stale
            if p is not None and p.leaving:
                continue
            if d in self.alive:
                # A member stays; a non-member joins only when it asked (a request newer than the record's):
                # seeing it alive is not enough, our view may be older than the record that removed it.
                if d in members or (p is not None and p.request > 0 and (p.incarnation, p.request) > mark):
                    out.add(d)
            elif d in members and grace and self.down_at.get(d, -1.0) < epoch_at:
                # Not alive in our view, but not seen leaving during this epoch either: the record's
                # proposer saw it (or it is still starting); give our liveliness view time to catch up.
                out.add(d)
        return out

    def proposal_reason(self, record: EpochRecord, desired: set[int]) -> EpochReason | None:
        """Why ``record`` is out of date for the ``desired`` members (None: it is not)."""
        if desired != set(record.members):
            return EpochReason.MEMBERSHIP
        if any(
            p.drone_id in desired and p.request > 0 and (p.incarnation, p.request) > record.request_of(p.drone_id)
            for p in self.all_progress()
        ):
            return EpochReason.REQUEST
        if self.tasks is not None and self.tasks.seq > record.tasks_seq:
            return EpochReason.TASKS
        return None

    def build_record(
        self, record: EpochRecord, previous: Assignment, desired: set[int], reason: EpochReason
    ) -> EpochRecord:
        """The record of the epoch after ``record`` for ``desired``; ``previous``: ``record``'s finished
        assignment (empty if it did not finish)."""
        prev = record.inputs
        prev_drones = {d.drone_id: d for d in prev.instance.drones}
        drones: list[Drone] = []
        for d in sorted(desired):
            drone = prev_drones.get(d) or self.mission.instance.drone(d)
            p = self.latest(d)
            if p is not None:
                drone = replace(drone, pos_enu_m=p.pos_enu_m)
                if p.charge_ah is not None and drone.battery is not None:
                    charge = min(max(p.charge_ah, 0.0), drone.battery.capacity_ah)
                    drone = replace(drone, battery=replace(drone.battery, charge_ah=charge))
            drones.append(drone)
        waypoints: list[Waypoint] = list(prev.instance.waypoints)
        ids = {w.waypoint_id for w in waypoints}
        tasks_seq = record.tasks_seq
        if self.tasks is not None and self.tasks.seq > tasks_seq:
            tasks_seq = self.tasks.seq
            for w in self.tasks.waypoints:
                if (
                    w.waypoint_id not in ids
                    and w.waypoint_id not in self.known_wids
                    and w.waypoint_id not in self.visited
                ):
                    waypoints.append(w)
                    ids.add(w.waypoint_id)
        released: set[int] = set()
        released_by: dict[int, set[int]] = {}
        for p in self.all_progress():
            released.update(p.released)
            released_by.setdefault(p.drone_id, set()).update(p.released)
        prev_routes = previous.as_dict()
        targets: dict[int, int] = {}
        for d in desired:
            # A release binds the drone that made it only: a waypoint drone 1 gave up and drone 2 has since
            # taken (and is flying to) stays drone 2's locked target, or a rejoining drone could take it over.
            own_released = released_by.get(d, set())
            p = self.latest(d)
            if p is not None and p.seq > 0:  # the app reports progress: trust its current target
                if p.target is not None and p.target not in own_released:
                    targets[d] = p.target
                continue
            first = next((w for w in prev_routes.get(d, ()) if w not in self.visited and w not in own_released),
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
            visited=self.visited & ids,
            released=released - set(targets.values()),  # targets are already filtered by their own releases
            current_targets=targets,
            rebid=self.mission.rebid,
            config=self.mission.config,
        )
        requests = tuple(sorted((p.drone_id, p.incarnation, p.request) for p in self.all_progress() if p.request > 0))
        return EpochRecord(inputs, reason, self.drone_id, tasks_seq, requests)
