"""Epoch records on the bus: the self-contained definition of an epoch, its digest, and its wire form.

An :class:`EpochRecord` carries the complete :class:`~onboard.allocation.auction.EpochInputs` (members with
their start states, open waypoints, obstacles, allocator, locked prefixes) plus why and by whom it was
proposed. Floats travel as IEEE float64, so the inputs survive the round trip bit for bit and
:func:`onboard.allocation.auction.inputs_digest` is the same on every drone; :func:`record_digest` orders
the records of one epoch (the lowest wins).
"""

from __future__ import annotations

import enum
import hashlib
import json
from dataclasses import dataclass
from itertools import pairwise

from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs, inputs_digest
from onboard.allocation.instance import Battery, Drone, Instance, InstanceError, Obstacle, Waypoint
from onboard.gossip.bus_wire import (
    _U31_MAX,
    BusProtocolError,
    _bool,
    _drone_id,
    _fail,
    _float,
    _int,
    _list,
    _nat,
    _p,
    _point,
    _str,
)


class EpochReason(enum.Enum):
    """Why an epoch was started (informational; part of the record digest)."""

    START = "start"
    MEMBERSHIP = "membership"
    REQUEST = "request"
    TASKS = "tasks"


RequestMark = tuple[int, int, int]
"""``(drone_id, incarnation, request)``: a drone's request counter as incorporated by a record."""


@dataclass(frozen=True, slots=True)
class EpochRecord:
    """The complete, self-contained definition of an epoch (what drones agree to allocate).

    Attributes
    ----------
    inputs : EpochInputs
        The allocation inputs; ``inputs.epoch`` is the epoch number.
    reason : EpochReason
        Why it was started.
    proposer : int
        Drone id of the proposer (0 for the mission start).
    tasks_seq : int
        Highest ground :class:`TaskAnnounce` sequence number incorporated (0: none).
    requests : tuple of RequestMark
        Per drone, the latest request (release, leave, rejoin) incorporated, sorted by drone id.
    """

    inputs: EpochInputs
    reason: EpochReason = EpochReason.START
    proposer: int = 0
    tasks_seq: int = 0
    requests: tuple[RequestMark, ...] = ()

    @property
    def epoch(self) -> int:
        return self.inputs.epoch

    @property
    def members(self) -> tuple[int, ...]:
        """Member drone ids, sorted."""
        return tuple(sorted(d.drone_id for d in self.inputs.instance.drones))

    def request_of(self, drone_id: int) -> tuple[int, int]:
        """``(incarnation, request)`` incorporated for ``drone_id`` (``(-1, 0)`` if none)."""
        for d, inc, req in self.requests:
            if d == drone_id:
                return inc, req
        return -1, 0


def record_digest(record: EpochRecord) -> str:
    """Deterministic digest of a whole record (ties between records of one epoch: the lowest wins)."""
    meta = [record.reason.value, record.proposer, record.tasks_seq, [list(m) for m in record.requests]]
    payload = (
        b"skybid/epoch-record/v1\n"
        + inputs_digest(record.inputs).encode()
        + b"\n"
        + json.dumps(meta, separators=(",", ":")).encode()
    )
    return hashlib.blake2b(payload, digest_size=16).hexdigest()


def _enc_battery(b: Battery | None) -> list[float] | None:
    if b is None:
        return None
    return [b.capacity_ah, b.charge_ah, b.reserve_ah, b.draw_ah_per_m, b.draw_ah_per_s, b.landing_ah]


def _enc_inputs(inputs: EpochInputs) -> list[object]:
    inst = inputs.instance
    c = inputs.config
    return [
        inputs.epoch,
        [
            [d.drone_id, _p(d.pos_enu_m), _p(d.base_enu_m), float(d.speed_m_s), _enc_battery(d.battery)]
            for d in inst.drones
        ],
        [[w.waypoint_id, *_p(w.pos_enu_m)] for w in inst.waypoints],
        [[*_p(o.center_enu_m), float(o.radius_m)] for o in inst.obstacles],
        inst.return_to_base,
        float(inst.obstacle_margin_m),
        [c.kind.value, c.local_search, c.horizon, c.j_from_route_end, c.max_moves],
        [[d, list(w)] for d, w in inputs.locked],
    ]


def _enc_record(r: EpochRecord) -> list[object]:
    return [_enc_inputs(r.inputs), r.reason.value, r.proposer, r.tasks_seq, [list(m) for m in r.requests]]


def _dec_battery(value: object, where: str) -> Battery | None:
    if value is None:
        return None
    f = [_float(v, f"{where}[{k}]") for k, v in enumerate(_list(value, where, 6))]
    return Battery(f[0], f[1], f[2], f[3], f[4], f[5])


def _dec_waypoint(value: object, where: str) -> Waypoint:
    wid, x, y, z = _list(value, where, 4)
    return Waypoint(
        _int(wid, f"{where}[0]"), (_float(x, f"{where}[1]"), _float(y, f"{where}[2]"), _float(z, f"{where}[3]"))
    )


def _dec_config(value: object, where: str) -> AllocatorConfig:
    kind, local_search, horizon, from_end, max_moves = _list(value, where, 5)
    try:
        k = AllocatorKind(_str(kind, f"{where}[0]"))
    except ValueError:
        _fail(f"{where}[0]", "'auction' or 'chaos-bid'", kind)
    return AllocatorConfig(
        kind=k,
        local_search=_bool(local_search, f"{where}[1]"),
        horizon=_int(horizon, f"{where}[2]", 1, 1 << 16),
        j_from_route_end=_bool(from_end, f"{where}[3]"),
        max_moves=None if max_moves is None else _int(max_moves, f"{where}[4]", 0, _U31_MAX),
    )


def _dec_inputs(value: object, where: str) -> EpochInputs:
    epoch, drones_v, wps_v, obs_v, rtb, margin, config_v, locked_v = _list(value, where, 8)
    drones = []
    for k, d in enumerate(_list(drones_v, f"{where}.drones")):
        w = f"{where}.drones[{k}]"
        did, pos, base, speed, battery = _list(d, w, 5)
        drones.append(
            Drone(
                _drone_id(did, f"{w}.id"),
                _point(pos, f"{w}.position"),
                _point(base, f"{w}.base"),
                _float(speed, f"{w}.speed_m_s"),
                _dec_battery(battery, f"{w}.battery"),
            )
        )
    waypoints = tuple(
        _dec_waypoint(x, f"{where}.waypoints[{k}]") for k, x in enumerate(_list(wps_v, f"{where}.waypoints"))
    )
    obstacles = []
    for k, o in enumerate(_list(obs_v, f"{where}.obstacles")):
        w = f"{where}.obstacles[{k}]"
        x, y, z, r = _list(o, w, 4)
        obstacles.append(Obstacle((_float(x, w), _float(y, w), _float(z, w)), _float(r, f"{w}.radius")))
    locked = []
    for k, item in enumerate(_list(locked_v, f"{where}.locked")):
        w = f"{where}.locked[{k}]"
        did, wids = _list(item, w, 2)
        prefix = tuple(_int(x, f"{w}[1][{j}]") for j, x in enumerate(_list(wids, f"{w}[1]")))
        locked.append((_drone_id(did, f"{w}[0]"), prefix))
    if len({d for d, _ in locked}) != len(locked):
        raise BusProtocolError(f"{where}.locked: a drone appears twice")
    instance = Instance(
        tuple(drones),
        waypoints,
        tuple(obstacles),
        _bool(rtb, f"{where}.return_to_base"),
        _float(margin, f"{where}.obstacle_margin_m"),
    )
    return EpochInputs(
        _int(epoch, f"{where}.epoch", 0, _U31_MAX), instance, _dec_config(config_v, f"{where}.config"), tuple(locked)
    )


def _dec_record(value: object, where: str) -> EpochRecord:
    inputs_v, reason, proposer, tasks_seq, requests_v = _list(value, where, 5)
    try:
        reason_e = EpochReason(_str(reason, f"{where}.reason"))
    except ValueError:
        _fail(f"{where}.reason", "one of " + ", ".join(r.value for r in EpochReason), reason)
    requests = []
    for k, m in enumerate(_list(requests_v, f"{where}.requests")):
        w = f"{where}.requests[{k}]"
        d, inc, req = _list(m, w, 3)
        requests.append((_drone_id(d, f"{w}[0]"), _int(inc, f"{w}[1]"), _nat(req, f"{w}[2]")))
    if any(a[0] >= b[0] for a, b in pairwise(requests)):
        raise BusProtocolError(f"{where}.requests: drone ids must be strictly increasing")
    try:
        inputs = _dec_inputs(inputs_v, f"{where}.inputs")
    except InstanceError as exc:
        raise BusProtocolError(f"{where}.inputs: {exc}") from None
    except ValueError as exc:  # AllocatorConfig checks
        if isinstance(exc, BusProtocolError):
            raise
        raise BusProtocolError(f"{where}.inputs: {exc}") from None
    return EpochRecord(
        inputs,
        reason_e,
        _drone_id(proposer, f"{where}.proposer"),
        _nat(tasks_seq, f"{where}.tasks_seq"),
        tuple(requests),
    )
