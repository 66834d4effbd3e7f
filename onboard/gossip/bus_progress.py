"""Mission progress on the bus: drones' progress reports, the ground's added tasks, and the late joiner's
snapshot that bundles them with a record and a full state.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.allocation.instance import InstanceError, Point3, Waypoint
from onboard.gossip.bus_records import EpochRecord, _dec_record, _dec_waypoint, _enc_record
from onboard.gossip.bus_states import GossipState, _dec_state, _enc_state
from onboard.gossip.bus_wire import (
    _I64_MAX,
    BusProtocolError,
    _bool,
    _drone_id,
    _float,
    _ids,
    _int,
    _list,
    _nat,
    _p,
    _point,
)


@dataclass(frozen=True, slots=True)
class Progress:
    """A drone's mission progress and requests (latest wins by ``(incarnation, seq)``).

    Attributes
    ----------
    drone_id : int
        The reporting drone.
    incarnation : int
        Distinguishes restarts of the same drone's process (larger = newer; e.g. start time in ns).
    seq : int
        Report counter within the incarnation.
    pos_enu_m : Point3
        Current position, ENU metres.
    charge_ah : float or None
        Battery charge now, Ah (None: unknown / not reported).
    visited : tuple of int
        Waypoints this drone has visited (sorted; immutable facts).
    released : tuple of int
        Waypoints this drone gives up (sorted).
    leaving : bool
        The drone is out of the allocation (e.g. returning to recharge).
    request : int
        Counter bumped on every release, leave or rejoin (a new epoch is wanted until a record
        incorporates it).
    target : int or None
        The waypoint it is flying to now.
    """

    drone_id: int
    incarnation: int = 0
    seq: int = 0
    pos_enu_m: Point3 = (0.0, 0.0, 0.0)
    charge_ah: float | None = None
    visited: tuple[int, ...] = ()
    released: tuple[int, ...] = ()
    leaving: bool = False
    request: int = 0
    target: int | None = None

    @property
    def version(self) -> tuple[int, int]:
        return self.incarnation, self.seq


@dataclass(frozen=True, slots=True)
class TaskAnnounce:
    """Ground bridge → drones: the mission's added waypoints, cumulative (seq 1, 2, ...; latest wins)."""

    seq: int
    waypoints: tuple[Waypoint, ...]


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Queryable reply: the sender's adopted record, full gossip state, known progress and tasks."""

    sender_id: int
    record: EpochRecord
    state: GossipState | None = None
    progress: tuple[Progress, ...] = ()
    tasks: TaskAnnounce | None = None


def _enc_progress(p: Progress) -> list[object]:
    return [
        p.drone_id,
        p.incarnation,
        p.seq,
        _p(p.pos_enu_m),
        p.charge_ah,
        list(p.visited),
        list(p.released),
        p.leaving,
        p.request,
        p.target,
    ]


def _enc_tasks(t: TaskAnnounce) -> list[object]:
    return [t.seq, [[w.waypoint_id, *_p(w.pos_enu_m)] for w in t.waypoints]]


def _enc_snapshot(s: Snapshot) -> list[object]:
    return [
        s.sender_id,
        _enc_record(s.record),
        None if s.state is None else _enc_state(s.state),
        [_enc_progress(p) for p in s.progress],
        None if s.tasks is None else _enc_tasks(s.tasks),
    ]


def _dec_progress(value: object, where: str) -> Progress:
    did, inc, seq, pos, charge, visited, released, leaving, request, target = _list(value, where, 10)
    return Progress(
        drone_id=_drone_id(did, f"{where}.drone_id"),
        incarnation=_int(inc, f"{where}.incarnation"),
        seq=_nat(seq, f"{where}.seq"),
        pos_enu_m=_point(pos, f"{where}.position"),
        charge_ah=None if charge is None else _float(charge, f"{where}.charge_ah"),
        visited=_ids(visited, f"{where}.visited"),
        released=_ids(released, f"{where}.released"),
        leaving=_bool(leaving, f"{where}.leaving"),
        request=_nat(request, f"{where}.request"),
        target=None if target is None else _int(target, f"{where}.target"),
    )


def _dec_tasks(value: object, where: str) -> TaskAnnounce:
    seq, wps = _list(value, where, 2)
    try:
        waypoints = tuple(
            _dec_waypoint(w, f"{where}.waypoints[{k}]") for k, w in enumerate(_list(wps, f"{where}.waypoints"))
        )
    except InstanceError as exc:
        raise BusProtocolError(f"{where}.waypoints: {exc}") from None
    if len({w.waypoint_id for w in waypoints}) != len(waypoints):
        raise BusProtocolError(f"{where}.waypoints: duplicate waypoint id")
    return TaskAnnounce(_int(seq, f"{where}.seq", 1, _I64_MAX), waypoints)


def _dec_snapshot(value: object, where: str) -> Snapshot:
    sender, record_v, state_v, progress_v, tasks_v = _list(value, where, 5)
    sender_id = _drone_id(sender, f"{where}.sender")
    state = None if state_v is None else _dec_state(state_v, f"{where}.state")
    if state is not None and state.sender_id != sender_id:
        raise BusProtocolError(f"{where}.state: sender {state.sender_id} differs from the snapshot's {sender_id}")
    progress = tuple(
        _dec_progress(p, f"{where}.progress[{k}]") for k, p in enumerate(_list(progress_v, f"{where}.progress"))
    )
    return Snapshot(
        sender_id,
        _dec_record(record_v, f"{where}.record"),
        state,
        progress,
        None if tasks_v is None else _dec_tasks(tasks_v, f"{where}.tasks"),
    )
