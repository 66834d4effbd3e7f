"""Zenoh key layout of the bus: every key is built and parsed here (gossip topics and raw MAVLink).

* **Gossip keys.** Every key is ``skybid/<mission>/<node>/<topic>`` and only this module builds or parses them
  (:func:`key`, :func:`key_pattern`, :func:`parse_key`). ``<node>`` is a drone id in canonical decimal
  (the MAVLink sysid) or :data:`GROUND` for the ground bridge; ``<topic>`` is a :class:`Topic`.
  A message's sender is the node of the key it was published on, and the payload must agree
  (:func:`onboard.gossip.bus.decode_sample`).
* **MAVLink through the mesh** (:class:`MavTopic`, keys from :func:`mav_key`): ``skybid/<mission>/<drone>/@mav/up``
  carries the drone's vehicle's MAVLink frames exactly as received (signed frames stay signed), several
  concatenated per sample; ``skybid/<mission>/ground/@mav/down/<drone>`` carries frames a ground station sends to
  that vehicle. Each key lies under the node that publishes it, as for gossip. ``@mav`` is a zenoh *verbatim*
  chunk: no wildcard matches it, so the drones' ``skybid/<mission>/**`` gossip subscriber never receives MAVLink
  traffic; only subscribers that name ``@mav`` do (the bridge, ``skybid status``, a drone's own ``down`` key).
"""

from __future__ import annotations

import enum
import re

from onboard.gossip.bus_wire import _U31_MAX, BusProtocolError

KEY_PREFIX = "skybid"
GROUND = "ground"
"""Node name of the ground bridge in keys."""

_MISSION_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_DRONE_SEGMENT_RE = re.compile(r"0|[1-9][0-9]{0,9}")

NodeId = int | str
"""A drone id (int) or :data:`GROUND`."""


class Topic(enum.Enum):
    """Last key segment."""

    STATE = "state"
    EPOCH = "epoch"
    PROGRESS = "progress"
    TASKS = "tasks"
    SNAPSHOT = "snapshot"
    ALIVE = "alive"
    POSE = "pose"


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
