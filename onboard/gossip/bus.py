"""The skybid bus: the front door of the versioned msgpack wire schema of every bus message (and its keys).

This module IS the schema's public surface: callers use ``from onboard.gossip import bus`` and ``bus.X``. It
assembles the parts, each owning one family: :mod:`~onboard.gossip.bus_keys` (zenoh key layout, gossip and
``@mav``), :mod:`~onboard.gossip.bus_wire` (envelope and strict field readers),
:mod:`~onboard.gossip.bus_records` (epoch records), :mod:`~onboard.gossip.bus_states` (gossip states),
:mod:`~onboard.gossip.bus_progress` (progress, tasks, snapshots) and :mod:`~onboard.gossip.bus_poses`
(poses). Here live the dispatch (:func:`encode`, :func:`decode`, :func:`decode_sample`) and the re-exports;
the parts never import this module.

Theory of operation
-------------------
* **Keys.** ``skybid/<mission>/<node>/<topic>``, built and parsed only by :mod:`~onboard.gossip.bus_keys`
  (re-exported here: :func:`key`, :func:`key_pattern`, :func:`parse_key`, the MAVLink keys).
* **Payloads.** A msgpack array ``[SCHEMA_VERSION, kind, *fields]`` (:class:`Kind`); nested values are
  positional arrays too (compact: a 10×100 gossip message is mostly integers). Floats travel as IEEE
  float64, so epoch inputs survive the round trip bit for bit and :func:`onboard.allocation.auction.inputs_digest`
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
``pose``       :class:`Pose`           a drone's position and velocity at 20 Hz (for the barriers)
``alive``      (no payload)            liveliness token of a drone
=============  ======================  ==============================================================
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import msgpack

from onboard.allocation.instance import InstanceError
from onboard.gossip.bus_keys import (
    GROUND,
    KEY_PREFIX,
    MavTopic,
    NodeId,
    Topic,
    key,
    key_pattern,
    mav_key,
    mav_pattern,
    mission_pattern,
    parse_key,
    parse_mav_key,
    validate_mission_id,
)
from onboard.gossip.bus_poses import Pose, _dec_pose, _enc_pose
from onboard.gossip.bus_progress import (
    Progress,
    Snapshot,
    TaskAnnounce,
    _dec_progress,
    _dec_snapshot,
    _dec_tasks,
    _enc_progress,
    _enc_snapshot,
    _enc_tasks,
)
from onboard.gossip.bus_records import EpochReason, EpochRecord, RequestMark, _dec_record, _enc_record, record_digest
from onboard.gossip.bus_states import GossipState, _dec_state, _enc_state, state_without_seq
from onboard.gossip.bus_wire import MAX_PAYLOAD_BYTES, SCHEMA_VERSION, BusProtocolError, Kind, _fail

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


def topic_of(message: BusMessage) -> Topic:
    """The topic a message travels on."""
    return _TOPIC_OF[type(message)]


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


# Decoded samples by (mission, key, payload): decoding is a pure function of them and the messages are frozen, so
# the drones of one process (``skybid run --in-process``, where every subscriber receives the same payload)
# decode each sample once instead of once per receiver. Across processes every payload is new: one miss each.
_DECODED: dict[tuple[str, str, bytes], tuple[NodeId, BusMessage]] = {}
_DECODED_MAX = 1024  # entries; and at most _DECODED_MAX_BYTES of payloads (epoch states of 20 drones are large)
_DECODED_MAX_BYTES = 16 * 1024 * 1024
_decoded_bytes = 0


def decode_sample(mission: str, key_expr: str, payload: bytes) -> tuple[NodeId, BusMessage]:
    """Decode a received sample: key checked against the mission, topic against the message kind, and
    the key's node against the sender named in the payload.

    Raises
    ------
    BusProtocolError
        Foreign or malformed key, invalid payload, or key and payload disagreeing.
    """
    global _decoded_bytes
    memo_key = (mission, key_expr, bytes(payload))
    hit = _DECODED.get(memo_key)
    if hit is not None:
        return hit
    decoded = _decode_sample(mission, key_expr, payload)
    if len(_DECODED) >= _DECODED_MAX or _decoded_bytes + len(payload) > _DECODED_MAX_BYTES:
        _DECODED.clear()
        _decoded_bytes = 0
    _DECODED[memo_key] = decoded
    _decoded_bytes += len(payload)
    return decoded


def _decode_sample(mission: str, key_expr: str, payload: bytes) -> tuple[NodeId, BusMessage]:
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
