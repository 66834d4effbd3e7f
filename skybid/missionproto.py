"""Mission storage and the server side of the MAVLink mission protocol, with no I/O.

Shared by the simulated vehicle (`simvehicle.mavlink.mission`) and the ground bridge's fleet system
(`bridge.fleet`): both serve uploads and downloads with this state machine; `encode_output` turns its outputs
into pymavlink messages and `item_from_message` reads MISSION_ITEM / MISSION_ITEM_INT.

Theory of operation
-------------------
Upload: a client sends MISSION_COUNT; we request items one by one (MISSION_REQUEST_INT, or the legacy
MISSION_REQUEST when the client spoke legacy MISSION_ITEM), re-requesting after ``RETRY_S`` and giving up
after ``ABORT_S`` ("Operation timeout"); the last item is acknowledged and the new mission replaces the old.
Out-of-order items are ignored and the wanted one re-requested. Download: MISSION_REQUEST_LIST -> COUNT,
then each requested item. CLEAR_ALL empties the store. Missions of type 1 (fence) and 2 (rally) are stored
separately; only type 0 is flown.

All times are the caller's seconds, passed in (vehicle time in the simulator, wall time in the bridge).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

RETRY_S = 0.25
ABORT_S = 5.0


class MissionResult(enum.IntEnum):
    """MAV_MISSION_RESULT."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM5_X = 10  # latitude
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


MAX_ITEMS = 1000


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT, as received (x, y are 1e7 degrees in global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


@dataclass(frozen=True, slots=True)
class RequestItem:
    seq: int
    mission_type: int
    legacy: bool
    target: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Ack:
    result: MissionResult
    mission_type: int
    target: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Count:
    count: int
    mission_type: int
    target: tuple[int, int]


@dataclass(frozen=True, slots=True)
class SendItem:
    item: MissionItem
    legacy: bool
    target: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Replaced:
    """The flown mission (type 0) changed."""

    mission_type: int


Output = RequestItem | Ack | Count | SendItem | Replaced


@dataclass(slots=True)
class _Upload:
    partner: tuple[int, int]
    mission_type: int
    count: int
    legacy: bool
    items: list[MissionItem] = field(default_factory=list)
    started_s: float = 0.0
    last_request_s: float = 0.0
    last_heard_s: float = 0.0  # last message of the upload from the client


class MissionServer:
    """Mission store of one vehicle plus the transfer state machine."""

    def __init__(self, validate: Callable[[list[MissionItem]], MissionResult | None] | None = None,
                 legacy_requests: bool = False) -> None:
        self.missions: dict[int, list[MissionItem]] = {0: [], 1: [], 2: []}
        self._upload: _Upload | None = None
        #: Checks a complete upload; a result other than None rejects it (the stored mission stays).
        self._validate = validate
        #: Request items with legacy MISSION_REQUEST whatever the client sends (ArduCopter 4.7 does).
        self._legacy_requests = legacy_requests

    @property
    def items(self) -> list[MissionItem]:
        return self.missions[0]

    def on_count(self, partner: tuple[int, int], count: int, mission_type: int, now: float,
                 legacy: bool = False) -> list[Output]:
        if mission_type not in self.missions:
            return [Ack(MissionResult.UNSUPPORTED, mission_type, partner)]
        if count > MAX_ITEMS:
            return [Ack(MissionResult.NO_SPACE, mission_type, partner)]
        if count == 0:
            self._upload = None
            self.missions[mission_type] = []
            return [Ack(MissionResult.ACCEPTED, mission_type, partner), Replaced(mission_type)]
        legacy = legacy or self._legacy_requests
        self._upload = _Upload(partner, mission_type, count, legacy, started_s=now, last_request_s=now,
                               last_heard_s=now)
        return [RequestItem(0, mission_type, legacy, partner)]

    def on_item(self, partner: tuple[int, int], item: MissionItem, now: float, legacy: bool) -> list[Output]:
        up = self._upload
        if up is None or partner != up.partner or item.mission_type != up.mission_type:
            # An item nobody asked for: an upload we gave up on, or a stray retry.
            return [Ack(MissionResult.OPERATION_CANCELLED if up is None else MissionResult.DENIED,
                        item.mission_type, partner)]
        up.legacy = up.legacy or legacy
        up.last_heard_s = now
        wanted = len(up.items)
        if item.seq != wanted:
            up.last_request_s = now
            return [RequestItem(wanted, up.mission_type, up.legacy, partner)]
        up.items.append(item)
        up.last_request_s = now
        if len(up.items) < up.count:
            return [RequestItem(len(up.items), up.mission_type, up.legacy, partner)]
        self._upload = None
        if up.mission_type == 0 and self._validate is not None:
            rejected = self._validate(up.items)
            if rejected is not None:
                return [Ack(rejected, up.mission_type, partner)]
        self.missions[up.mission_type] = up.items
        return [Ack(MissionResult.ACCEPTED, up.mission_type, partner), Replaced(up.mission_type)]

    def on_request_list(self, partner: tuple[int, int], mission_type: int) -> list[Output]:
        if mission_type not in self.missions:
            return [Ack(MissionResult.UNSUPPORTED, mission_type, partner)]
        return [Count(len(self.missions[mission_type]), mission_type, partner)]

    def on_request(self, partner: tuple[int, int], seq: int, mission_type: int, legacy: bool) -> list[Output]:
        items = self.missions.get(mission_type)
        if items is None:
            return [Ack(MissionResult.UNSUPPORTED, mission_type, partner)]
        if not 0 <= seq < len(items):
            return [Ack(MissionResult.INVALID_SEQUENCE, mission_type, partner)]
        return [SendItem(items[seq], legacy, partner)]

    def on_clear(self, partner: tuple[int, int], mission_type: int) -> list[Output]:
        types = list(self.missions) if mission_type == 255 else [mission_type]
        if any(t not in self.missions for t in types):
            return [Ack(MissionResult.UNSUPPORTED, mission_type, partner)]
        for t in types:
            self.missions[t] = []
        self._upload = None
        return [Ack(MissionResult.ACCEPTED, mission_type, partner), *(Replaced(t) for t in types)]

    def tick(self, now: float) -> list[Output]:
        """Retry or abort a stalled upload."""
        up = self._upload
        if up is None:
            return []
        # Our own re-requests do not count as progress: abort once the client has been silent for ABORT_S
        # (PX4's "Operation timeout").
        if now - up.last_heard_s >= ABORT_S:
            self._upload = None
            return [Ack(MissionResult.OPERATION_CANCELLED, up.mission_type, up.partner)]
        if now - up.last_request_s >= RETRY_S:
            up.last_request_s = now
            return [RequestItem(len(up.items), up.mission_type, up.legacy, up.partner)]
        return []


#: Frames whose x/y are latitude/longitude (1e7 degrees in MISSION_ITEM_INT, degrees in MISSION_ITEM).
GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})


def item_from_message(msg: Any) -> MissionItem:
    """A MISSION_ITEM_INT or legacy MISSION_ITEM (degrees converted to 1e7 in global frames) as an item."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        if msg.frame in GLOBAL_FRAMES:
            x, y = round(x * 1e7), round(y * 1e7)
        else:
            x, y = round(x), round(y)
    return MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                       msg.param3, msg.param4, int(x), int(y), msg.z, msg.mission_type)


def encode_output(mav: Any, out: Output) -> Any | None:
    """The pymavlink message for a protocol output (``mav``: a pymavlink ``MAVLink``); None for `Replaced`."""
    if isinstance(out, RequestItem):
        enc = mav.mission_request_encode if out.legacy else mav.mission_request_int_encode
        return enc(out.target[0], out.target[1], out.seq, out.mission_type)
    if isinstance(out, Ack):
        return mav.mission_ack_encode(out.target[0], out.target[1], int(out.result), out.mission_type)
    if isinstance(out, Count):
        return mav.mission_count_encode(out.target[0], out.target[1], out.count, out.mission_type)
    if isinstance(out, SendItem):
        it = out.item
        if out.legacy:
            global_frame = it.frame in GLOBAL_FRAMES
            x = it.x * 1e-7 if global_frame else float(it.x)
            y = it.y * 1e-7 if global_frame else float(it.y)
            return mav.mission_item_encode(out.target[0], out.target[1], it.seq, it.frame, it.command, it.current,
                                           it.autocontinue, it.param1, it.param2, it.param3, it.param4, x, y, it.z,
                                           it.mission_type)
        return mav.mission_item_int_encode(out.target[0], out.target[1], it.seq, it.frame, it.command, it.current,
                                           it.autocontinue, it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                                           it.z, it.mission_type)
    return None
