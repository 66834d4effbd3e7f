"""What the ground sees of the fleet (core, no I/O): per-drone state from gossip and MAVLink, and fleet events.

`FleetWatch` is fed bus messages (progress, poses, epoch records, gossip states, tasks, snapshots),
liveliness changes and the drones' own HEARTBEATs; it keeps a `DroneView` per drone (what ``skybid status``
prints) and returns `FleetEvent`s for the bridge's STATUSTEXTs and the recorder: a drone joined or left, a new
epoch (a re-bid after a release, a leave or new tasks), an epoch's assignment agreed (every member reported
the same assignment hash), a waypoint visited, a drone returning to recharge, the mission complete (every
waypoint the fleet knows visited). Every event is reported once, however often the gossip repeats it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from onboard.gossip.bus import BusMessage, EpochReason, EpochRecord, GossipState, Pose, Progress, Snapshot, TaskAnnounce
from skybid.flavors import Flavor, FlightMode, decode_mode, mode_name
from skybid.mavenums import Severity


@dataclass(frozen=True, slots=True)
class FleetEvent:
    """Something the fleet did, in words (``text`` fits one STATUSTEXT)."""

    kind: str
    text: str
    severity: Severity = Severity.INFO
    drone_id: int | None = None
    fields: tuple[tuple[str, object], ...] = ()


@dataclass(slots=True)
class DroneView:
    drone_id: int
    alive: bool = False
    flavor: Flavor | None = None
    armed: bool = False
    mode: FlightMode | None = None
    custom_mode: int = 0
    last_heartbeat_s: float | None = None
    last_frame_s: float | None = None
    frames: int = 0
    pos_enu_m: tuple[float, float, float] | None = None
    charge_ah: float | None = None
    target: int | None = None
    visited: tuple[int, ...] = ()
    leaving: bool = False
    progress_version: tuple[int, int] = (-1, -1)

    def mode_text(self) -> str:
        if self.mode is None or self.flavor is None:
            return "-" if self.last_heartbeat_s is None else f"custom {self.custom_mode:#x}"
        return mode_name(self.flavor, self.mode)


@dataclass(slots=True)
class FleetWatch:
    drones: dict[int, DroneView] = field(default_factory=dict)
    record: EpochRecord | None = None
    tasks: TaskAnnounce | None = None
    visited: set[int] = field(default_factory=set)
    _agreed_epochs: set[int] = field(default_factory=set)
    _hashes: dict[int, dict[int, str]] = field(default_factory=dict)  # epoch -> drone -> hash
    _complete_for: frozenset[int] = frozenset()
    vehicle_time_s: float | None = None  # the latest vehicle time any drone's pose carried (the fleet's clock)

    def drone(self, drone_id: int) -> DroneView:
        view = self.drones.get(drone_id)
        if view is None:
            view = self.drones[drone_id] = DroneView(drone_id)
        return view

    @property
    def waypoint_ids(self) -> frozenset[int]:
        ids: set[int] = set()
        if self.record is not None:
            ids.update(w.waypoint_id for w in self.record.inputs.instance.waypoints)
        if self.tasks is not None:
            ids.update(w.waypoint_id for w in self.tasks.waypoints)
        return frozenset(ids)

    # -- inputs ------------------------------------------------------------------------------------------
    def alive(self, drone_id: int, up: bool) -> list[FleetEvent]:
        view = self.drone(drone_id)
        if view.alive == up:
            return []
        view.alive = up
        what = "joined" if up else "left the mesh"
        return [FleetEvent("joined" if up else "left", f"drone {drone_id} {what}",
                           Severity.INFO if up else Severity.WARNING, drone_id)]

    def heartbeat(self, drone_id: int, autopilot: int, base_mode: int, custom_mode: int, now_s: float) -> None:
        view = self.drone(drone_id)
        view.flavor = Flavor.from_autopilot(autopilot) or view.flavor
        view.armed = bool(base_mode & 128)
        view.custom_mode = custom_mode
        view.mode = decode_mode(view.flavor, custom_mode) if view.flavor is not None else None
        view.last_heartbeat_s = now_s

    def frames(self, drone_id: int, count: int, now_s: float) -> None:
        view = self.drone(drone_id)
        view.frames += count
        view.last_frame_s = now_s

    def message(self, msg: BusMessage) -> list[FleetEvent]:
        if isinstance(msg, Progress):
            return self._progress(msg)
        if isinstance(msg, Pose):
            self.drone(msg.drone_id).pos_enu_m = msg.pos_enu_m
            t_s = msg.time_boot_ms / 1000.0
            if self.vehicle_time_s is None or t_s > self.vehicle_time_s:
                self.vehicle_time_s = t_s
            return []
        if isinstance(msg, EpochRecord):
            return self._record(msg)
        if isinstance(msg, GossipState):
            return self._state(msg)
        if isinstance(msg, TaskAnnounce):
            if self.tasks is None or msg.seq > self.tasks.seq:
                self.tasks = msg
            return []
        if isinstance(msg, Snapshot):
            out = self._record(msg.record)
            for p in msg.progress:
                out += self._progress(p)
            if msg.tasks is not None:
                out += self.message(msg.tasks)
            if msg.state is not None:
                out += self._state(msg.state)
            return out
        return []

    def _progress(self, p: Progress) -> list[FleetEvent]:
        view = self.drone(p.drone_id)
        if p.version <= view.progress_version:
            return []
        view.progress_version = p.version
        view.pos_enu_m = p.pos_enu_m
        view.charge_ah = p.charge_ah
        view.target = p.target
        out: list[FleetEvent] = []
        for w in p.visited:
            if w not in self.visited:
                self.visited.add(w)
                out.append(FleetEvent("visited", f"drone {p.drone_id} visited waypoint {w}", drone_id=p.drone_id,
                                      fields=(("waypoint", w),)))
        view.visited = p.visited
        if p.leaving and not view.leaving:
            out.append(FleetEvent("return", f"drone {p.drone_id} returns to recharge", Severity.NOTICE,
                                  p.drone_id))
        if not p.leaving and view.leaving:
            out.append(FleetEvent("rejoin", f"drone {p.drone_id} rejoins the bidding", drone_id=p.drone_id))
        view.leaving = p.leaving
        return out + self._check_complete()

    def _record(self, r: EpochRecord) -> list[FleetEvent]:
        if self.record is not None and r.epoch <= self.record.epoch:
            return []
        self.record = r
        members = ",".join(str(m) for m in r.members)
        kind = "rebid" if r.reason in (EpochReason.REQUEST, EpochReason.MEMBERSHIP, EpochReason.TASKS) else "epoch"
        text = f"epoch {r.epoch} ({r.reason.value}): drones {members} bid"
        out = [FleetEvent(kind, text, fields=(("epoch", r.epoch), ("reason", r.reason.value)))]
        out += self._check_agreed(r.epoch)
        return out + self._check_complete()

    def _state(self, g: GossipState) -> list[FleetEvent]:
        s = g.state
        own = dict(s.hashes).get(s.sender_id)
        if own is None:
            return []
        self._hashes.setdefault(s.epoch, {})[s.sender_id] = own
        return self._check_agreed(s.epoch)

    def _check_agreed(self, epoch: int) -> list[FleetEvent]:
        r = self.record
        if r is None or r.epoch != epoch or epoch in self._agreed_epochs:
            return []
        hashes = self._hashes.get(epoch, {})
        if not r.members or any(m not in hashes for m in r.members) or len({hashes[m] for m in r.members}) != 1:
            return []
        self._agreed_epochs.add(epoch)
        digest = hashes[r.members[0]]
        return [FleetEvent("agreed", f"epoch {epoch} assignment agreed ({digest[:8]})",
                           fields=(("epoch", epoch), ("hash", digest)))]

    def _check_complete(self) -> list[FleetEvent]:
        ids = self.waypoint_ids
        if not ids or not ids <= self.visited or ids == self._complete_for:
            return []
        self._complete_for = ids
        return [FleetEvent("complete", f"mission complete: {len(ids)} waypoints visited", Severity.NOTICE,
                           fields=(("waypoints", len(ids)),))]
