"""The fleet as one MAVLink system (core, no I/O): the ground bridge's own sysid/compid, mission protocol and
fleet-wide commands.

Theory of operation
-------------------
* **Identity.** HEARTBEAT at 1 Hz from ``sysid`` (default 251, outside the 1..250 drone ids) / compid 1,
  ``MAV_TYPE_GENERIC`` and ``MAV_AUTOPILOT_GENERIC``, so QGroundControl and MAVSDK list it as a system a
  mission can be planned for; AUTOPILOT_VERSION (on REQUEST_MESSAGE 148 or command 520) advertises
  MISSION_INT, which MAVSDK requires for mission transfers.
* **Missions** are served by the shared `skybid.missionproto.MissionServer` (upload with retries, download,
  clear). An uploaded mission is *staged*: its NAV_WAYPOINT items become waypoints in the scenario's ENU frame
  (global frames through the geodetic origin; LOCAL_NED and LOCAL_ENU in metres); other items are kept for
  download but not flown. ``MAV_CMD_MISSION_START`` announces the staged waypoints to the fleet as a
  cumulative `onboard.gossip.bus.TaskAnnounce` (seq + 1): the drones start a new epoch and bid for them. Ground
  waypoint ids start at ``first_task_id`` and never repeat, even across bridge restarts (`adopt_tasks`).
  Uploads add waypoints; an announced waypoint cannot be withdrawn (the drones' records are immutable).
* **Fleet commands** addressed to this system (RTL 20, LAND 21) are re-issued by the bridge to every drone
  (`CommandAll`) with its own ids, signed with that vehicle's key when the bridge holds one (`sign_for`): these
  are the fleet system's own commands. A ground station's frame is never rewritten or re-signed.
* **Modes.** The fleet reports one of four modes in its HEARTBEAT, numbered as ArduCopter numbers them so
  that MAVProxy and Mission Planner name them (``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_GENERIC``,
  custom mode enabled): ``AUTO`` (3) the fleet bids for and flies its tasks (the default); ``LOITER`` (5) every
  task is visited and the drones wait at their bases for more; ``RTL`` (6) and ``LAND`` (9) after a fleet RTL
  or LAND. DO_SET_MODE (176) and SET_MODE to the fleet take these: ``AUTO`` starts a staged mission as
  MISSION_START does, ``RTL``/``LAND`` are the fleet commands; any other mode is DENIED.
* **MAVLink FTP.** The fleet serves no files: every FILE_TRANSFER_PROTOCOL request gets its NAK at once
  (FileNotFound for a path, InvalidSession for a read or write, FileProtected for a create, UnknownCommand
  otherwise; reset and terminate are ACKed), so MAVProxy and QGroundControl fall back to the plain parameter
  and mission protocols instead of waiting for a time-out. It has no parameters: PARAM_REQUEST_LIST gets
  nothing, as from a system without any.
* Anything else addressed to us gets a COMMAND_ACK UNSUPPORTED at once (MAVSDK/QGC then stop asking).

All times are the adapter's monotonic seconds, passed in.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

from onboard.allocation.instance import Waypoint
from onboard.gossip.bus import TaskAnnounce
from skybid.frames import GeoOrigin
from skybid.mavcodec import MavCodec, MAVLinkMessage, SigningConfig
from skybid.mavenums import MavResult, Severity
from skybid.missionproto import GLOBAL_FRAMES, MissionItem, MissionServer, Replaced, encode_output, item_from_message

DEFAULT_SYSID = 251
DEFAULT_COMPID = 1
FIRST_TASK_ID = 1001
HEARTBEAT_PERIOD_S = 1.0
STATUSTEXT_LEN = 50

CMD_NAV_WAYPOINT = 16
CMD_NAV_RTL = 20
CMD_NAV_LAND = 21
CMD_MISSION_START = 300
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_AUTOPILOT_VERSION = 148
FLEET_COMMANDS = frozenset({CMD_NAV_RTL, CMD_NAV_LAND})

_MAV_TYPE_QUADROTOR = 2
_MAV_AUTOPILOT_GENERIC = 0
_MAV_STATE_ACTIVE = 4
_MODE_FLAG_CUSTOM = 1
_MODE_FLAG_AUTO = 4
CMD_DO_SET_MODE = 176


class FleetMode(enum.IntEnum):
    """The fleet's modes, as custom modes in ArduCopter's numbering (MAVProxy names them)."""

    AUTO = 3
    LOITER = 5
    RTL = 6
    LAND = 9


# MAVLink FTP (https://mavlink.io/en/services/ftp.html): opcodes and error codes the NAKs use.
FTP_ACK = 128
FTP_NAK = 129
_FTP_TERMINATE, _FTP_RESET = 1, 2
_FTP_PATH_OPS = frozenset({3, 4, 8, 10, 13, 14, 16})  # list, open read-only, remove, rmdir, rename, crc, list+time
_FTP_SESSION_OPS = frozenset({5, 7, 12, 15})  # read, write, truncate, burst read
_FTP_CREATE_OPS = frozenset({6, 9, 11})  # create file, mkdir, open write-only
FTP_ERR_INVALID_SESSION = 4
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_PROTECTED = 9
FTP_ERR_FILE_NOT_FOUND = 10


def ftp_reply(request: bytes) -> bytes | None:
    """The FTP payload that answers ``request`` (the 251-byte payload of a FILE_TRANSFER_PROTOCOL) on a
    system that serves no files; None for a payload too short to be a request, or for a reply (ACK/NAK)."""
    if len(request) < 12:
        return None
    seq = int.from_bytes(request[0:2], "little")
    session, opcode = request[2], request[3]
    if opcode in (FTP_ACK, FTP_NAK):
        return None
    if opcode in (_FTP_TERMINATE, _FTP_RESET):
        reply_op, data = FTP_ACK, b""
    elif opcode in _FTP_PATH_OPS:
        reply_op, data = FTP_NAK, bytes([FTP_ERR_FILE_NOT_FOUND])
    elif opcode in _FTP_SESSION_OPS:
        reply_op, data = FTP_NAK, bytes([FTP_ERR_INVALID_SESSION])
    elif opcode in _FTP_CREATE_OPS:
        reply_op, data = FTP_NAK, bytes([FTP_ERR_FILE_PROTECTED])
    else:
        reply_op, data = FTP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND])
    header = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes([session, reply_op, len(data), opcode, 0, 0])
    return (header + bytes(4) + data).ljust(251, b"\0")
_CAP_MISSION_INT = 4
_CAP_COMMAND_INT = 8
_CAP_MAVLINK2 = 8192
_FRAME_LOCAL_NED = 1
_FRAME_LOCAL_ENU = 4
_GLOBAL_RELATIVE = frozenset({3, 6})  # altitude above home (= the world origin's ground)
_MIN_ALT_M = 0.5


@dataclass(frozen=True, slots=True)
class Frame:
    """A frame of ours for every ground station."""

    data: bytes


@dataclass(frozen=True, slots=True)
class Announce:
    """Publish these tasks to the fleet."""

    tasks: TaskAnnounce


@dataclass(frozen=True, slots=True)
class CommandAll:
    """Send this COMMAND_LONG to every drone."""

    command: int
    params: tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class Staged:
    """An upload was accepted: ``waypoints`` will be flown on MISSION_START; ``ignored`` items are not."""

    waypoints: tuple[Waypoint, ...]
    ignored: int


FleetOutput = Frame | Announce | CommandAll | Staged


def waypoint_position(item: MissionItem, origin: GeoOrigin) -> tuple[float, float, float] | None:
    """ENU position (m) of a NAV_WAYPOINT item, None for a frame we cannot place."""
    if item.frame in GLOBAL_FRAMES:
        lat, lon = item.x * 1e-7, item.y * 1e-7
        alt = origin.alt_amsl_m + item.z if item.frame in _GLOBAL_RELATIVE else item.z
        return origin.to_enu(lat, lon, alt)
    if item.frame == _FRAME_LOCAL_NED:  # MISSION_ITEM_INT local frames: x, y in metres * 1e4
        return item.y * 1e-4, item.x * 1e-4, -item.z
    if item.frame == _FRAME_LOCAL_ENU:
        return item.x * 1e-4, item.y * 1e-4, item.z
    return None


class FleetSystem:
    """The bridge's own MAVLink system (see the module docstring)."""

    def __init__(self, origin: GeoOrigin = GeoOrigin(), sysid: int = DEFAULT_SYSID, compid: int = DEFAULT_COMPID,
                 first_task_id: int = FIRST_TASK_ID) -> None:
        if not 1 <= sysid <= 255 or not 1 <= compid <= 255:
            raise ValueError(f"sysid and compid must be 1..255, got {sysid}/{compid}")
        self.sysid = sysid
        self.compid = compid
        self.origin = origin
        self.codec = MavCodec(sysid, compid)
        self.missions = MissionServer()
        self.staged: tuple[Waypoint, ...] = ()
        self.staged_announced = True
        self.announced: TaskAnnounce | None = None
        self.next_task_id = first_task_id
        self._next_heartbeat_s = -math.inf
        self._signed: dict[int, MavCodec] = {}  # drone id -> a codec signing with that vehicle's key
        self.mode = FleetMode.AUTO
        self.idle = False  # every task visited (the bridge's fleet watch says): LOITER while in AUTO

    # -- state from the fleet ----------------------------------------------------------------------------
    def adopt_tasks(self, tasks: TaskAnnounce) -> None:
        """Continue after ``tasks`` (seen on the bus or in a drone's snapshot): a restarted bridge resumes."""
        if self.announced is None or tasks.seq > self.announced.seq:
            self.announced = tasks
        self.note_waypoint_ids(w.waypoint_id for w in tasks.waypoints)

    def note_waypoint_ids(self, ids: Any) -> None:
        """Waypoint ids in use (scenario, records): ground ids are always above them."""
        for wid in ids:
            if wid >= self.next_task_id:
                self.next_task_id = wid + 1

    # -- output ------------------------------------------------------------------------------------------
    def _frame(self, msg: MAVLinkMessage) -> Frame:
        return Frame(self.codec.encode(msg))

    def status_text(self, text: str, severity: Severity = Severity.INFO) -> Frame:
        """A STATUSTEXT from the fleet system (cut to 50 characters: one chunk)."""
        data = text.encode("utf-8", "replace")[:STATUSTEXT_LEN]
        return self._frame(self.codec.mav.statustext_encode(int(severity), data, 0, 0))

    def sign_for(self, drone_id: int, signing: SigningConfig) -> None:
        """Sign the fleet's own commands to ``drone_id`` (a vehicle that requires signed commands)."""
        self._signed[drone_id] = MavCodec(self.sysid, self.compid, signing)

    def command_for(self, drone_id: int, command: int, params: tuple[float, ...]) -> bytes:
        """A COMMAND_LONG from the fleet system to a drone's autopilot (signed if `sign_for` gave a key)."""
        codec = self._signed.get(drone_id, self.codec)
        return codec.encode(codec.mav.command_long_encode(drone_id, 1, command, 0, *params))

    def tick(self, now: float) -> list[FleetOutput]:
        out: list[FleetOutput] = []
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_PERIOD_S
            out.append(self._frame(self.codec.mav.heartbeat_encode(
                _MAV_TYPE_QUADROTOR, _MAV_AUTOPILOT_GENERIC, _MODE_FLAG_CUSTOM | _MODE_FLAG_AUTO,
                int(self.shown_mode), _MAV_STATE_ACTIVE)))
        out += self._mission_out(self.missions.tick(now))
        return out

    @property
    def shown_mode(self) -> FleetMode:
        """The mode the HEARTBEAT reports: LOITER while the fleet in AUTO has nothing left to fly."""
        return FleetMode.LOITER if self.mode is FleetMode.AUTO and self.idle else self.mode

    # -- input -------------------------------------------------------------------------------------------
    def handle(self, msg: MAVLinkMessage, now: float) -> list[FleetOutput]:
        """A message addressed to this system. Bad values are dropped (never raise)."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        kind = msg.get_type()
        try:
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                return self._command(msg, src)
            if kind == "MISSION_COUNT":
                return self._mission_out(self.missions.on_count(src, msg.count, msg.mission_type, now))
            if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
                return self._mission_out(self.missions.on_item(src, item_from_message(msg), now,
                                                               legacy=kind == "MISSION_ITEM"))
            if kind == "MISSION_REQUEST_LIST":
                return self._mission_out(self.missions.on_request_list(src, msg.mission_type))
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                return self._mission_out(self.missions.on_request(src, msg.seq, msg.mission_type,
                                                                  legacy=kind == "MISSION_REQUEST"))
            if kind == "MISSION_CLEAR_ALL":
                return self._mission_out(self.missions.on_clear(src, msg.mission_type))
            if kind == "SET_MODE":
                return self._set_mode(int(msg.custom_mode), src, ack=False)
            if kind == "FILE_TRANSFER_PROTOCOL":
                payload = ftp_reply(bytes(msg.payload))
                if payload is None:
                    return []
                return [self._frame(self.codec.mav.file_transfer_protocol_encode(0, src[0], src[1], payload))]
        except (ValueError, TypeError, OverflowError):
            return []
        return []

    def _ack(self, command: int, result: MavResult, src: tuple[int, int]) -> Frame:
        return self._frame(self.codec.mav.command_ack_encode(command, int(result), 0, 0, src[0], src[1]))

    def _command(self, msg: MAVLinkMessage, src: tuple[int, int]) -> list[FleetOutput]:
        c = int(msg.command)
        if c == CMD_MISSION_START:
            return self._start(src)
        if c == CMD_DO_SET_MODE:
            return self._set_mode(int(msg.param2), src, ack=True)
        if c in FLEET_COMMANDS:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, 0.0, 0.0, 0.0)
            if msg.get_type() == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self.mode = FleetMode.RTL if c == CMD_NAV_RTL else FleetMode.LAND
            return [CommandAll(c, params), self._ack(c, MavResult.ACCEPTED, src)]
        if c == CMD_REQUEST_AUTOPILOT_CAPABILITIES or (c == CMD_REQUEST_MESSAGE and
                                                       int(msg.param1) == MSG_AUTOPILOT_VERSION):
            return [self._ack(c, MavResult.ACCEPTED, src), self._autopilot_version()]
        return [self._ack(c, MavResult.UNSUPPORTED, src)]

    def _set_mode(self, custom_mode: int, src: tuple[int, int], ack: bool) -> list[FleetOutput]:
        """A mode change of the fleet (DO_SET_MODE, or SET_MODE which has no ACK)."""
        out: list[FleetOutput]
        if custom_mode == FleetMode.AUTO:
            out = [o for o in self._start(src) if not isinstance(o, Frame)]  # MISSION_START without its ACK
            self.mode = FleetMode.AUTO
        elif custom_mode in (FleetMode.RTL, FleetMode.LAND):
            command = CMD_NAV_RTL if custom_mode == FleetMode.RTL else CMD_NAV_LAND
            self.mode = FleetMode(custom_mode)
            out = [CommandAll(command, (0.0,) * 7)]
        else:
            return [self._ack(CMD_DO_SET_MODE, MavResult.DENIED, src)] if ack else []
        return [*out, self._ack(CMD_DO_SET_MODE, MavResult.ACCEPTED, src)] if ack else out

    def _autopilot_version(self) -> Frame:
        caps = _CAP_MISSION_INT | _CAP_COMMAND_INT | _CAP_MAVLINK2
        return self._frame(self.codec.mav.autopilot_version_encode(caps, 0x010000FF, 0, 0, 0, bytes(8), bytes(8),
                                                                   bytes(8), 0, 0, 0))

    def _start(self, src: tuple[int, int]) -> list[FleetOutput]:
        if self.staged_announced:  # a retry of a start we already did, or nothing new to fly
            ok = self.announced is not None
            return [self._ack(CMD_MISSION_START, MavResult.ACCEPTED if ok else MavResult.DENIED, src)]
        waypoints: list[Waypoint] = []
        for w in self.staged:
            waypoints.append(Waypoint(self.next_task_id, w.pos_enu_m))
            self.next_task_id += 1
        previous = self.announced.waypoints if self.announced is not None else ()
        self.announced = TaskAnnounce((self.announced.seq if self.announced else 0) + 1, (*previous, *waypoints))
        self.staged_announced = True
        self.mode = FleetMode.AUTO
        self.idle = False
        return [Announce(self.announced), self._ack(CMD_MISSION_START, MavResult.ACCEPTED, src)]

    def _mission_out(self, outputs: list[Any]) -> list[FleetOutput]:
        out: list[FleetOutput] = []
        for o in outputs:
            if isinstance(o, Replaced):
                if o.mission_type == 0:
                    out.append(self._stage())
                continue
            msg = encode_output(self.codec.mav, o)
            if msg is not None:
                out.append(self._frame(msg))
        return out

    def _stage(self) -> Staged:
        waypoints: list[Waypoint] = []
        ignored = 0
        for item in self.missions.items:
            pos = waypoint_position(item, self.origin) if item.command == CMD_NAV_WAYPOINT else None
            if pos is None or not all(math.isfinite(v) for v in pos) or pos[2] < _MIN_ALT_M:
                ignored += 1
                continue
            waypoints.append(Waypoint(0, pos))  # ids are given when the mission starts
        self.staged = tuple(waypoints)
        self.staged_announced = not waypoints
        return Staged(self.staged, ignored)
