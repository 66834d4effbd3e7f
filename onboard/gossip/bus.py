"""The skybid bus: zenoh key layout and the versioned msgpack wire schema of every bus message.

Theory of operation
-------------------
* **Keys.** Every key is ``skybid/<mission>/<node>/<topic>`` and only this module builds or parses them
  (:func:`key`, :func:`key_pattern`, :func:`parse_key`). ``<node>`` is a drone id in canonical decimal
  (the MAVLink sysid) or :data:`GROUND` for the ground bridge; ``<topic>`` is a :class:`Topic`.
  A message's sender is the node of the key it was published on, and the payload must agree.
* **Payloads.** A msgpack array ``[SCHEMA_VERSION, kind, *fields]`` (:class:`Kind`); nested values are
  positional arrays too (compact: a 10×100 gossip message is mostly integers). Floats travel as IEEE
  float64, so epoch inputs survive the round trip bit for bit and :func:`onboard.allocation.epoch.inputs_digest`
  is the same on every drone. Digests are 32 lowercase hex characters.
* **Strict decoding.** :func:`decode` checks the version, the kind, every field's type, range and
  array length, and the structural invariants of each message (rounds contiguous, bids sorted and
  unique, ...). Anything else raises :class:`BusProtocolError` with one message naming the offending
  path (``state.closed[2].awards[0].cost_us: expected an integer >= 0, got -5``); the adapter counts and
  drops such payloads. Semantic checks that need the epoch (waypoint ids, membership) are the gossip
  layer's and :class:`onboard.allocation.auction.AllocationNode`'s.
* **Versioning.** A decoder accepts exactly :data:`SCHEMA_VERSION`; a newer or older version is a clean
  :class:`BusProtocolError` ("unsupported schema version"), never a misparse. Incompatible changes bump
  the version; docs/zenoh.md lists them.

Messages (topic → type):

=============  ======================  ==============================================================
``state``      :class:`GossipState`    a drone's allocation state for one epoch (AllocationNode facts)
``epoch``      :class:`EpochRecord`    the full inputs of an epoch, as proposed or adopted
``progress``   :class:`Progress`       a drone's mission progress (visited, position, requests)
``tasks``      :class:`TaskAnnounce`   new waypoints from the ground bridge (node ``ground``)
``snapshot``   :class:`Snapshot`       queryable reply: everything a late joiner needs
``alive``      (no payload)            liveliness token of a drone
=============  ======================  ==============================================================

**MAVLink through the mesh** (:class:`MavTopic`, keys from :func:`mav_key`): ``skybid/<mission>/<drone>/@mav/up``
carries the drone's vehicle's MAVLink frames exactly as received (signed frames stay signed), several
concatenated per sample; ``skybid/<mission>/ground/@mav/down/<drone>`` carries frames a ground station sends to
that vehicle. Each key lies under the node that publishes it, as for gossip. ``@mav`` is a zenoh *verbatim*
chunk: no wildcard matches it, so the drones' ``skybid/<mission>/**`` gossip subscriber never receives MAVLink
traffic; only subscribers that name ``@mav`` do (the bridge, ``skybid status``, a drone's own ``down`` key).
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import NoReturn

import msgpack

from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs, inputs_digest
from onboard.allocation.instance import Battery, Drone, Instance, InstanceError, Obstacle, Point3, Waypoint
from onboard.allocation.messages import Award, Bid, BidItem, RemoteProtocolError, RoundAward, StateMessage

__all__ = [
    "GROUND",
    "KEY_PREFIX",
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_VERSION",
    "BusMessage",
    "BusProtocolError",
    "EpochReason",
    "EpochRecord",
    "GossipState",
    "Kind",
    "MavTopic",
    "NodeId",
    "Pose",
    "Progress",
    "RequestMark",
    "Snapshot",
    "TaskAnnounce",
    "Topic",
    "decode",
    "decode_sample",
    "encode",
    "key",
    "key_pattern",
    "mav_key",
    "mav_pattern",
    "mission_pattern",
    "parse_key",
    "parse_mav_key",
    "record_digest",
    "state_without_seq",
    "validate_mission_id",
]

SCHEMA_VERSION = 2
"""Wire schema version carried as the first element of every payload."""

KEY_PREFIX = "skybid"
GROUND = "ground"
"""Node name of the ground bridge in keys."""

MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
"""Payloads larger than this are rejected before unpacking."""

_MAX_LIST = 1 << 20
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1
_U31_MAX = (1 << 31) - 1
_FLOAT_INT_MAX = 1 << 53
_DIGEST_RE = re.compile(r"[0-9a-f]{32}")
_MISSION_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_DRONE_SEGMENT_RE = re.compile(r"0|[1-9][0-9]{0,9}")

NodeId = int | str
"""A drone id (int) or :data:`GROUND`."""


class BusProtocolError(RemoteProtocolError):
    """A payload or key that is not a valid skybid bus message (malformed, foreign or inconsistent)."""


class Topic(enum.Enum):
    """Last key segment."""

    STATE = "state"
    EPOCH = "epoch"
    PROGRESS = "progress"
    TASKS = "tasks"
    SNAPSHOT = "snapshot"
    ALIVE = "alive"
    POSE = "pose"


class Kind(enum.IntEnum):
    """Second element of every payload."""

    STATE = 1
    EPOCH = 2
    PROGRESS = 3
    TASKS = 4
    SNAPSHOT = 5
    POSE = 6


class EpochReason(enum.Enum):
    """Why an epoch was started (informational; part of the record digest)."""

    START = "start"
    MEMBERSHIP = "membership"
    REQUEST = "request"
    TASKS = "tasks"


# ----------------------------------------------------------------------------------------------------
# Messages
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GossipState:
    """A drone's gossip for one epoch: its :class:`~onboard.allocation.messages.StateMessage`, possibly trimmed.

    Attributes
    ----------
    state : StateMessage
        The facts. ``state.closed`` holds the sender's closed rounds ``closed_from .. round_index − 1``
        (all of them when ``closed_from`` is 0); older rounds are left out when every peer is known to
        have closed them already.
    round_index : int
        The sender's first round not closed.
    closed_from : int
        First round included in ``state.closed``.
    seq : int
        The sender's publish counter (receivers estimate loss from the gaps; restarts begin again at 1).
    """

    state: StateMessage
    round_index: int
    closed_from: int = 0
    seq: int = 0

    @property
    def sender_id(self) -> int:
        return self.state.sender_id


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


@dataclass(frozen=True, slots=True)
class Pose:
    """A drone's position and velocity at a vehicle time (20 Hz): what other drones' barriers need.

    ``avoiding`` is True while the drone's own barrier filter flies it, so it takes half of every
    separation; False under its autopilot (take-off, landing), on the ground, or yielded to an operator:
    the others must then keep the whole separation themselves.
    """

    drone_id: int
    time_boot_ms: int
    pos_enu_m: Point3
    vel_enu_m_s: Point3
    avoiding: bool = False


BusMessage = GossipState | EpochRecord | Progress | TaskAnnounce | Snapshot | Pose

_TOPIC_OF: dict[type, Topic] = {
    GossipState: Topic.STATE,
    EpochRecord: Topic.EPOCH,
    Progress: Topic.PROGRESS,
    TaskAnnounce: Topic.TASKS,
    Snapshot: Topic.SNAPSHOT,
    Pose: Topic.POSE,
}
_KIND_OF: dict[type, Kind] = {
    GossipState: Kind.STATE,
    EpochRecord: Kind.EPOCH,
    Progress: Kind.PROGRESS,
    TaskAnnounce: Kind.TASKS,
    Snapshot: Kind.SNAPSHOT,
    Pose: Kind.POSE,
}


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


# ----------------------------------------------------------------------------------------------------
# Keys
# ----------------------------------------------------------------------------------------------------


def validate_mission_id(mission: str) -> str:
    """Return ``mission`` if it is a valid key segment (1–64 of ``A-Z a-z 0-9 _ . -``), else ValueError."""
    if not isinstance(mission, str) or not _MISSION_RE.fullmatch(mission) or mission in {".", ".."}:
        raise ValueError(f"mission id must be 1-64 characters of A-Z a-z 0-9 _ . -, got {mission!r}")
    return mission


def _node_segment(node: NodeId) -> str:
    if node == GROUND:
        return GROUND
    if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node <= _U31_MAX:
        raise ValueError(f"node must be a drone id 0..{_U31_MAX} or {GROUND!r}, got {node!r}")
    return str(node)


def key(mission: str, node: NodeId, topic: Topic) -> str:
    """The key ``skybid/<mission>/<node>/<topic>``."""
    return f"{KEY_PREFIX}/{validate_mission_id(mission)}/{_node_segment(node)}/{topic.value}"


def key_pattern(mission: str, topic: Topic) -> str:
    """Key expression matching ``topic`` of every node: ``skybid/<mission>/*/<topic>``."""
    return f"{KEY_PREFIX}/{validate_mission_id(mission)}/*/{topic.value}"


def mission_pattern(mission: str) -> str:
    """Key expression matching everything of a mission: ``skybid/<mission>/**``."""
    return f"{KEY_PREFIX}/{validate_mission_id(mission)}/**"


class MavTopic(enum.Enum):
    """Raw MAVLink between a drone's vehicle and the ground (see the module docstring for the keys)."""

    UP = "up"  # vehicle -> ground: frames as received from the autopilot, under the drone's node
    DOWN = "down"  # ground -> vehicle: frames to forward to the autopilot, under the ground node


_MAV_CHUNK = "@mav"


def mav_key(mission: str, drone_id: int, topic: MavTopic) -> str:
    """``skybid/<mission>/<drone>/@mav/up`` or ``skybid/<mission>/ground/@mav/down/<drone>``."""
    if isinstance(drone_id, bool) or not isinstance(drone_id, int) or drone_id == 0:
        raise ValueError("MAVLink topics belong to a drone (sysid 1..), not to the broadcast id or the ground")
    m, node = validate_mission_id(mission), _node_segment(drone_id)
    if topic is MavTopic.UP:
        return f"{KEY_PREFIX}/{m}/{node}/{_MAV_CHUNK}/{topic.value}"
    return f"{KEY_PREFIX}/{m}/{GROUND}/{_MAV_CHUNK}/{topic.value}/{node}"


def mav_pattern(mission: str, topic: MavTopic) -> str:
    """Key expression matching ``topic`` of every drone."""
    m = validate_mission_id(mission)
    if topic is MavTopic.UP:
        return f"{KEY_PREFIX}/{m}/*/{_MAV_CHUNK}/{topic.value}"
    return f"{KEY_PREFIX}/{m}/{GROUND}/{_MAV_CHUNK}/{topic.value}/*"


def parse_mav_key(key_expr: str, mission: str) -> tuple[int, MavTopic]:
    """Split a received MAVLink key into ``(drone_id, topic)``; BusProtocolError if it is not one."""
    parts = key_expr.split("/")
    if len(parts) == 5 and parts[0] == KEY_PREFIX and parts[3] == _MAV_CHUNK and parts[4] == MavTopic.UP.value:
        topic, segment = MavTopic.UP, parts[2]
    elif (len(parts) == 6 and parts[0] == KEY_PREFIX and parts[2] == GROUND and parts[3] == _MAV_CHUNK
          and parts[4] == MavTopic.DOWN.value):
        topic, segment = MavTopic.DOWN, parts[5]
    else:
        raise BusProtocolError(f"key {key_expr!r}: expected {KEY_PREFIX}/<mission>/<drone>/{_MAV_CHUNK}/up or "
                               f"{KEY_PREFIX}/<mission>/{GROUND}/{_MAV_CHUNK}/down/<drone>")
    if parts[1] != mission:
        raise BusProtocolError(f"key {key_expr!r}: foreign mission {parts[1]!r} (this is {mission!r})")
    if not _DRONE_SEGMENT_RE.fullmatch(segment) or not 0 < int(segment) <= _U31_MAX:
        raise BusProtocolError(f"key {key_expr!r}: node must be a drone id")
    return int(segment), topic


def parse_key(key_expr: str, mission: str) -> tuple[NodeId, Topic]:
    """Split a received key into ``(node, topic)``; BusProtocolError for a foreign or malformed key."""
    parts = key_expr.split("/")
    if len(parts) != 4 or parts[0] != KEY_PREFIX:
        raise BusProtocolError(f"key {key_expr!r}: expected {KEY_PREFIX}/<mission>/<node>/<topic>")
    if parts[1] != mission:
        raise BusProtocolError(f"key {key_expr!r}: foreign mission {parts[1]!r} (this is {mission!r})")
    node: NodeId
    if parts[2] == GROUND:
        node = GROUND
    elif _DRONE_SEGMENT_RE.fullmatch(parts[2]) and int(parts[2]) <= _U31_MAX:
        node = int(parts[2])
    else:
        raise BusProtocolError(f"key {key_expr!r}: node must be a drone id or {GROUND!r}")
    try:
        topic = Topic(parts[3])
    except ValueError:
        raise BusProtocolError(f"key {key_expr!r}: unknown topic {parts[3]!r}") from None
    return node, topic


# ----------------------------------------------------------------------------------------------------
# Encoding
# ----------------------------------------------------------------------------------------------------


def _p(point: Point3) -> list[float]:
    return [float(point[0]), float(point[1]), float(point[2])]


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


def _enc_state(g: GossipState) -> list[object]:
    s = g.state
    return [
        s.epoch,
        s.inputs_digest,
        s.sender_id,
        g.seq,
        g.round_index,
        g.closed_from,
        [
            [a.round_index, [[x.waypoint_id, x.drone_id, x.cost_us, x.position] for x in a.awards], list(a.passes)]
            for a in s.closed
        ],
        [[b.round_index, b.drone_id, [[i.waypoint_id, i.cost_us, i.position] for i in b.items]] for b in s.bids],
        [[d, h] for d, h in s.hashes],
    ]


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


def _enc_pose(p: Pose) -> list[object]:
    return [p.drone_id, p.time_boot_ms, _p(p.pos_enu_m), _p(p.vel_enu_m_s), p.avoiding]


def encode(message: BusMessage) -> bytes:
    """The wire payload of ``message`` (msgpack ``[SCHEMA_VERSION, kind, *fields]``)."""
    body: list[object]
    if isinstance(message, GossipState):
        body = _enc_state(message)
    elif isinstance(message, EpochRecord):
        body = _enc_record(message)
    elif isinstance(message, Progress):
        body = _enc_progress(message)
    elif isinstance(message, TaskAnnounce):
        body = _enc_tasks(message)
    elif isinstance(message, Snapshot):
        body = _enc_snapshot(message)
    elif isinstance(message, Pose):
        body = _enc_pose(message)
    else:  # pragma: no cover - guarded by the type
        raise TypeError(f"not a bus message: {type(message).__name__}")
    out: bytes = msgpack.packb([SCHEMA_VERSION, int(_KIND_OF[type(message)]), *body], use_bin_type=True)
    return out


_STATE_FIELDS = 9  # the body of a state message (_enc_state / _dec_state)
_STATE_SEQ_INDEX = 5  # [version, kind, epoch, inputs_digest, sender, seq, ...]


def state_without_seq(payload: bytes) -> tuple[int, bytes] | None:
    """``(seq, the payload with its seq cut out)`` for a payload shaped like a state message, else None.

    Re-publishes of one state differ only in the publish counter ``seq``: a receiver that keeps the rest of
    the last state it decoded from a sender recognises a repeat by one bytes comparison instead of decoding it
    again (a full 200-round state costs milliseconds, and every drone re-publishes its state every second).
    Only the header is unpacked here; anything odd returns None and the caller decodes as usual.
    """
    try:
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(payload) + 1)
        unpacker.feed(payload)
        if unpacker.read_array_header() != 2 + _STATE_FIELDS:
            return None
        if unpacker.unpack() != SCHEMA_VERSION or unpacker.unpack() != Kind.STATE.value:
            return None
        for _ in range(_STATE_SEQ_INDEX - 2):
            unpacker.skip()
        seq_at = unpacker.tell()
        seq = unpacker.unpack()
        rest_at = unpacker.tell()
    except (ValueError, TypeError, msgpack.UnpackException):
        return None
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        return None
    return seq, payload[:seq_at] + payload[rest_at:]


def topic_of(message: BusMessage) -> Topic:
    """The topic a message travels on."""
    return _TOPIC_OF[type(message)]


# ----------------------------------------------------------------------------------------------------
# Decoding (strict)
# ----------------------------------------------------------------------------------------------------


def _describe(value: object) -> str:
    if isinstance(value, bytes):
        text = f"bytes[{len(value)}]"
    elif isinstance(value, list):
        text = f"a list of {len(value)}"
    elif isinstance(value, dict):
        text = "a map"
    else:
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _fail(where: str, expected: str, value: object) -> NoReturn:
    raise BusProtocolError(f"{where}: expected {expected}, got {_describe(value)}")


def _list(value: object, where: str, length: int | None = None, max_len: int = _MAX_LIST) -> list[object]:
    if not isinstance(value, list):
        _fail(where, "a list" if length is None else f"a list of {length}", value)
    if length is not None and len(value) != length:
        _fail(where, f"a list of {length}", value)
    if len(value) > max_len:
        _fail(where, f"at most {max_len} items", value)
    return value


def _int(value: object, where: str, lo: int = _I64_MIN, hi: int = _I64_MAX) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(where, "an integer", value)
    if not lo <= value <= hi:
        if lo == 0 and hi == _I64_MAX:
            _fail(where, "an integer >= 0", value)
        _fail(where, f"an integer in {lo}..{hi}", value)
    return value


def _nat(value: object, where: str) -> int:
    return _int(value, where, 0, _I64_MAX)


def _drone_id(value: object, where: str) -> int:
    return _int(value, where, 0, _U31_MAX)


def _float(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(where, "a number", value)
    if isinstance(value, int) and abs(value) > _FLOAT_INT_MAX:
        _fail(where, "a number of at most 2**53 in magnitude", value)
    number = float(value)
    if not math.isfinite(number):
        _fail(where, "a finite number", value)
    return number


def _bool(value: object, where: str) -> bool:
    if not isinstance(value, bool):
        _fail(where, "true or false", value)
    return value


def _str(value: object, where: str, max_len: int = 256) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        _fail(where, f"a string of at most {max_len} characters", value)
    return value


def _digest(value: object, where: str) -> str:
    if not isinstance(value, str) or not _DIGEST_RE.fullmatch(value):
        _fail(where, "32 lowercase hex characters", value)
    return value


def _point(value: object, where: str) -> Point3:
    x, y, z = _list(value, where, 3)
    return (_float(x, f"{where}[0]"), _float(y, f"{where}[1]"), _float(z, f"{where}[2]"))


def _ids(value: object, where: str) -> tuple[int, ...]:
    """A strictly increasing list of int64 ids."""
    out = tuple(_int(v, f"{where}[{k}]") for k, v in enumerate(_list(value, where)))
    if any(a >= b for a, b in pairwise(out)):
        raise BusProtocolError(f"{where}: ids must be strictly increasing")
    return out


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


def _dec_state(value: object, where: str) -> GossipState:
    fields = _list(value, where, _STATE_FIELDS)
    epoch, digest, sender, seq, round_index, closed_from, closed_v, bids_v, hashes_v = fields
    r_end = _int(round_index, f"{where}.round_index", 0, _U31_MAX)
    r0 = _int(closed_from, f"{where}.closed_from", 0, _U31_MAX)
    if r0 > r_end:
        raise BusProtocolError(f"{where}.closed_from: {r0} is after round_index {r_end}")
    closed_list = _list(closed_v, f"{where}.closed")
    if len(closed_list) != r_end - r0:
        raise BusProtocolError(f"{where}.closed: expected rounds {r0}..{r_end - 1}, got {len(closed_list)} rounds")
    closed = []
    for k, c in enumerate(closed_list):
        w = f"{where}.closed[{k}]"
        r, awards_v, passes_v = _list(c, w, 3)
        ri = _int(r, f"{w}.round", 0, _U31_MAX)
        if ri != r0 + k:
            raise BusProtocolError(f"{w}.round: expected {r0 + k}, got {ri}")
        awards = []
        for j, a in enumerate(_list(awards_v, f"{w}.awards")):
            wa = f"{w}.awards[{j}]"
            wid, did, cost, pos = _list(a, wa, 4)
            awards.append(
                Award(
                    _int(wid, f"{wa}.waypoint_id"),
                    _drone_id(did, f"{wa}.drone_id"),
                    _nat(cost, f"{wa}.cost_us"),
                    _int(pos, f"{wa}.position", 0, _U31_MAX),
                )
            )
        passes = _ids(passes_v, f"{w}.passes")
        closed.append(RoundAward(ri, tuple(awards), passes))
    bids = []
    for k, b in enumerate(_list(bids_v, f"{where}.bids")):
        w = f"{where}.bids[{k}]"
        r, did, items_v = _list(b, w, 3)
        items = []
        for j, it in enumerate(_list(items_v, f"{w}.items")):
            wi = f"{w}.items[{j}]"
            wid, cost, pos = _list(it, wi, 3)
            items.append(
                BidItem(
                    _int(wid, f"{wi}.waypoint_id"),
                    _nat(cost, f"{wi}.cost_us"),
                    _int(pos, f"{wi}.position", 0, _U31_MAX),
                )
            )
        bid = Bid(_int(r, f"{w}.round", 0, _U31_MAX), _drone_id(did, f"{w}.drone_id"), tuple(items))
        if bid.round_index < r_end:
            raise BusProtocolError(f"{w}.round: bid for round {bid.round_index}, which the sender has closed")
        bids.append(bid)
    keys = [(b.round_index, b.drone_id) for b in bids]
    if any(a >= b for a, b in pairwise(keys)):
        raise BusProtocolError(f"{where}.bids: (round, drone) must be strictly increasing")
    hashes = []
    for k, h in enumerate(_list(hashes_v, f"{where}.hashes")):
        w = f"{where}.hashes[{k}]"
        did, hx = _list(h, w, 2)
        hashes.append((_drone_id(did, f"{w}[0]"), _digest(hx, f"{w}[1]")))
    if any(a[0] >= b[0] for a, b in pairwise(hashes)):
        raise BusProtocolError(f"{where}.hashes: drone ids must be strictly increasing")
    state = StateMessage(
        epoch=_int(epoch, f"{where}.epoch", 0, _U31_MAX),
        inputs_digest=_digest(digest, f"{where}.inputs_digest"),
        sender_id=_drone_id(sender, f"{where}.sender"),
        closed=tuple(closed),
        bids=tuple(bids),
        hashes=tuple(hashes),
    )
    return GossipState(state, r_end, r0, _nat(seq, f"{where}.seq"))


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


def _dec_pose(value: object, where: str) -> Pose:
    drone_id, t_ms, pos, vel, avoiding = _list(value, where, 5)
    return Pose(_drone_id(drone_id, f"{where}.drone_id"), _int(t_ms, f"{where}.time_boot_ms", 0, _I64_MAX),
                _point(pos, f"{where}.pos_enu_m"), _point(vel, f"{where}.vel_enu_m_s"),
                _bool(avoiding, f"{where}.avoiding"))


_DECODERS: dict[Kind, tuple[str, Callable[[object, str], BusMessage]]] = {
    Kind.STATE: ("state", _dec_state),
    Kind.EPOCH: ("epoch", _dec_record),
    Kind.PROGRESS: ("progress", _dec_progress),
    Kind.TASKS: ("tasks", _dec_tasks),
    Kind.SNAPSHOT: ("snapshot", _dec_snapshot),
    Kind.POSE: ("pose", _dec_pose),
}


def decode(payload: bytes) -> BusMessage:
    """Decode and validate one payload.

    Raises
    ------
    BusProtocolError
        Not msgpack, trailing bytes, wrong version or kind, or any field invalid (message names the path).
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise BusProtocolError(f"payload: expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise BusProtocolError(f"payload: {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        doc = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except msgpack.ExtraData:
        raise BusProtocolError("payload: trailing bytes after the message") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:  # includes UnicodeDecodeError
        raise BusProtocolError(f"payload: not msgpack ({type(exc).__name__}: {exc})"[:200]) from None
    if not isinstance(doc, list) or len(doc) < 2:
        _fail("payload", "a list [version, kind, ...]", doc)
    version, kind = doc[0], doc[1]
    if isinstance(version, bool) or not isinstance(version, int):
        _fail("payload.version", "an integer", version)
    if version != SCHEMA_VERSION:
        raise BusProtocolError(f"payload: unsupported schema version {version} (this build speaks {SCHEMA_VERSION})")
    if isinstance(kind, bool) or not isinstance(kind, int) or kind not in Kind._value2member_map_:
        _fail("payload.kind", "one of " + ", ".join(f"{k.value} ({k.name.lower()})" for k in Kind), kind)
    name, decoder = _DECODERS[Kind(kind)]
    try:
        message = decoder(doc[2:], name)
    except InstanceError as exc:  # value checks of Drone/Waypoint/Battery/Obstacle
        raise BusProtocolError(f"{name}: {exc}") from None
    return message


def _sender_of(message: BusMessage) -> NodeId | None:
    if isinstance(message, GossipState):
        return message.sender_id
    if isinstance(message, Progress):
        return message.drone_id
    if isinstance(message, Snapshot):
        return message.sender_id
    if isinstance(message, TaskAnnounce):
        return GROUND
    if isinstance(message, Pose):
        return message.drone_id
    return None  # records are relayed: any drone may publish any record


def decode_sample(mission: str, key_expr: str, payload: bytes) -> tuple[NodeId, BusMessage]:
    """Decode a received sample: key checked against the mission, topic against the message kind, and
    the key's node against the sender named in the payload.

    Raises
    ------
    BusProtocolError
        Foreign or malformed key, invalid payload, or key and payload disagreeing.
    """
    node, topic = parse_key(key_expr, mission)
    if topic is Topic.ALIVE:
        raise BusProtocolError(f"key {key_expr!r}: {topic.value} carries no payload")
    message = decode(payload)
    if _TOPIC_OF[type(message)] is not topic:
        raise BusProtocolError(
            f"key {key_expr!r}: a {_TOPIC_OF[type(message)].value} message on the {topic.value} topic"
        )
    sender = _sender_of(message)
    if sender is not None and sender != node:
        raise BusProtocolError(f"key {key_expr!r}: payload sender {sender!r} differs from the key's node {node!r}")
    if topic is not Topic.TASKS and node == GROUND:
        raise BusProtocolError(f"key {key_expr!r}: the ground node only publishes {Topic.TASKS.value}")
    return node, message


def encode_list(messages: Sequence[BusMessage]) -> list[bytes]:
    """Encode several messages (convenience for tests and benchmarks)."""
    return [encode(m) for m in messages]
