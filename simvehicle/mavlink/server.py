"""The MAVLink 2 face of one simulated vehicle, with no I/O: bytes in, bytes out, vehicle time passed in.

Theory of operation
-------------------
A vehicle serves any number of *channels* (a UDP port with its peers, or one TCP connection), each with its
own codec (sequence numbers, signing) and its own message intervals, as PX4's and ArduPilot's MAVLink
instances have. ``receive(channel, data, now)`` parses frames and turns each message into calls on the
`Autopilot`; replies (COMMAND_ACK, PARAM_VALUE, mission protocol) go back on the channel they came from.
``tick(now)`` emits the periodic streams that are due on every channel and the autopilot's events
(STATUSTEXT, MISSION_ITEM_REACHED, MISSION_CURRENT) on all channels. ``take_output(channel)`` hands the
adapter the bytes to send.

For lockstep the server remembers the vehicle time of the last LOCAL_POSITION_NED it published
(``position_published_ms``) and the newest ``time_boot_ms`` of any setpoint it received (``answered_ms``).
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

from simvehicle.autopilot import (
    AttitudeTarget,
    Autopilot,
    CurrentItemChanged,
    ItemReached,
    LandedState,
    MavResult,
    Setpoint,
    Severity,
    StatusText,
)
from simvehicle.faults import LinkFaultInjector
from simvehicle.mission import MissionServer, Replaced
from simvehicle.mission import Output as MissionOutput
from simvehicle.parameters import ParamError
from simvehicle.world import SimVehicle, Telemetry
from skybid import flavors, frames
from skybid.flavors import Flavor, FlightMode
from skybid.frames import GeoOrigin
from skybid.mavcodec import MavCodec, MAVLinkMessage, SigningConfig, raw_frame
from skybid.missionproto import encode_output, item_from_message

log = logging.getLogger(__name__)

# Message ids used below (MAVLink common).
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, PING = 0, 1, 2, 4
GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 24, 30, 31, 32, 33
MISSION_CURRENT, VFR_HUD, POSITION_TARGET_LOCAL_NED, TIMESYNC = 42, 74, 85, 111
BATTERY_STATUS, AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 147, 148, 242, 245
EKF_STATUS_REPORT = 193  # ArduPilot dialect
POSITION_MSGS = frozenset({LOCAL_POSITION_NED, GLOBAL_POSITION_INT})

MAV_TYPE_QUADROTOR, MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 2, 6, 18
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY, MAV_STATE_POWEROFF = 3, 4, 5, 6, 7

# SYS_STATUS sensor bits.
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000 | 0x2000000  # gyro accel mag baro gps ahrs battery
_GEOFENCE = 0x100000
_PREARM = 0x10000000

# Default stream rates (Hz). PX4 streams unasked; ArduPilot only sends HEARTBEAT until asked.
_PX4_STREAMS_HZ: dict[int, float] = {
    HEARTBEAT: 1, SYS_STATUS: 2, EXTENDED_SYS_STATE: 1, BATTERY_STATUS: 1, SYSTEM_TIME: 1, MISSION_CURRENT: 1,
    GPS_RAW_INT: 2, GLOBAL_POSITION_INT: 10, LOCAL_POSITION_NED: 10, ATTITUDE: 10, ATTITUDE_QUATERNION: 10,
    VFR_HUD: 4, POSITION_TARGET_LOCAL_NED: 2, HOME_POSITION: 0.5,
}
_ARDUPILOT_STREAMS_HZ: dict[int, float] = {HEARTBEAT: 1}

# ArduPilot's REQUEST_DATA_STREAM groups (MAV_DATA_STREAM) -> the messages we produce in each.
_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    2: (SYS_STATUS, GPS_RAW_INT, MISSION_CURRENT),  # EXTENDED_STATUS
    6: (GLOBAL_POSITION_INT,),  # POSITION (LOCAL_POSITION_NED is not in it on the real ArduPilot)
    10: (ATTITUDE,),  # EXTRA1
    11: (VFR_HUD,),  # EXTRA2
    12: (SYSTEM_TIME, BATTERY_STATUS, EXTENDED_SYS_STATE, EKF_STATUS_REPORT),  # EXTRA3
}
_STREAM_GROUPS[0] = tuple(m for group in _STREAM_GROUPS.values() for m in group)

# COMMAND ids.
CMD_NAV_WAYPOINT, CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 16, 20, 21, 22
CMD_DO_SET_MODE, CMD_DO_CHANGE_SPEED, CMD_DO_SET_HOME, CMD_DO_FLIGHTTERMINATION = 176, 178, 179, 185
CMD_DO_REPOSITION, CMD_DO_SET_MISSION_CURRENT = 192, 224
CMD_MISSION_START, CMD_ARM_DISARM, CMD_GET_HOME_POSITION = 300, 400, 410
CMD_GET_MESSAGE_INTERVAL, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 510, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
PX4_FORCE_MAGIC, ARDUPILOT_FORCE_MAGIC = 21196, 2989

_BOOT_TEXT_ARDUPILOT = b"Init Gyro***\n"
_MAX_HOME_ALT_OFFSET_M = 100_000.0



@dataclass(slots=True, eq=False)
class Channel:
    """One MAVLink instance of the vehicle: codec, stream intervals and pending output."""

    codec: MavCodec
    intervals_s: dict[int, float]
    next_due_s: dict[int, float] = field(default_factory=dict)
    out: bytearray = field(default_factory=bytearray)
    frames_not_for_us: int = 0


@dataclass(frozen=True, slots=True)
class _Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    source: tuple[int, int]
    frame: int = 0
    is_int: bool = False


class VehicleServer:
    """MAVLink endpoint logic of one vehicle (sysid = vehicle id, compid 1)."""

    def __init__(self, vehicle: SimVehicle, origin: GeoOrigin, signing: SigningConfig | None = None,
                 epoch_unix_s: float = 1.7e9) -> None:
        self.vehicle = vehicle
        self.flavor = vehicle.spec.flavor
        self.sysid = vehicle.sysid
        self.origin = origin
        self.signing = signing
        self.epoch_unix_s = epoch_unix_s
        self.mission = MissionServer()
        self.channels: dict[int, Channel] = {}
        self._next_channel = 0
        self.answered_ms = -1
        self.client_said_goodbye = False  # set by a companion's POWEROFF heartbeat, cleared by its next setpoint
        self.position_published_ms = -1
        self._statustext_id = 0
        self._home_announced = False
        self._mission_channel: Channel | None = None
        #: Called with (vehicle time, frame bytes) for every frame received and every frame sent on the first
        #: channel (a tlog records each message once; other channels carry the same messages).
        self.recorder: Callable[[float, bytes], None] | None = None
        self._record_channel: Channel | None = None
        self._now = 0.0
        self.received_by_type: dict[str, int] = {}
        #: Injected link faults (``skybid sim --inject-faults``): loss, latency and outages on every channel.
        self.link_fault: LinkFaultInjector | None = None
        self._position_left_ms = -1

    @property
    def autopilot(self) -> Autopilot:
        return self.vehicle.autopilot

    # -- channels ------------------------------------------------------------------------------------
    def open_channel(self, link_id: int = 0) -> int:
        cid = self._next_channel
        self._next_channel += 1
        signing = self.signing
        if signing is not None:
            signing = SigningConfig(signing.key, link_id=link_id, initial_timestamp=signing.initial_timestamp,
                                    accept_unsigned=signing.accept_unsigned, sign_outgoing=signing.sign_outgoing)
        codec = MavCodec(self.sysid, 1, signing)
        defaults = _PX4_STREAMS_HZ if self.flavor is Flavor.PX4 else _ARDUPILOT_STREAMS_HZ
        self.channels[cid] = Channel(codec, {m: 1.0 / hz for m, hz in defaults.items()})
        if self._record_channel is None:
            self._record_channel = self.channels[cid]
        return cid

    def close_channel(self, cid: int) -> None:
        self.channels.pop(cid, None)

    def greeting(self, now: float) -> bytes:
        """Bytes for a newly seen client: ArduPilot prints boot text before its EKF is ready."""
        if self.flavor is Flavor.ARDUPILOT and not self.autopilot.prearm_ok(now):
            return _BOOT_TEXT_ARDUPILOT
        return b""

    def take_output(self, cid: int) -> bytes:
        ch = self.channels.get(cid)
        if ch is None or not ch.out:
            return b""
        data = bytes(ch.out)
        ch.out.clear()
        return data

    def _send(self, ch: Channel, msg: MAVLinkMessage) -> None:
        frame = ch.codec.encode(msg)
        if self.recorder is not None and ch is self._record_channel:
            self.recorder(self._now, frame)
        if self.link_fault is not None:
            mid = msg.get_msgId()
            if self.link_fault.outbound(ch, mid, self._now, frame) is None:
                return  # lost, or delayed (sent by tick() when due)
            if mid == LOCAL_POSITION_NED:
                self._position_left_ms = int(round(self._now * 1000))
        ch.out += frame

    def _broadcast(self, msg: MAVLinkMessage) -> None:
        for ch in self.channels.values():
            self._send(ch, msg)

    # -- receiving -----------------------------------------------------------------------------------
    def receive(self, cid: int, data: bytes, now: float, datagram: bool = True) -> None:
        ch = self.channels[cid]
        msgs = ch.codec.receive_datagram(data) if datagram else ch.codec.receive_data(data)
        self._now = now
        for msg in msgs:
            if self.recorder is not None:
                self.recorder(now, raw_frame(msg))
            if self.link_fault is not None and self._lost_in(msg, now):
                continue
            try:
                self._handle(ch, msg, now)
            except (ValueError, TypeError, OverflowError, KeyError, IndexError):
                # A well-framed message with values we cannot use: count it, never crash the world.
                ch.frames_not_for_us += 1

    def _lost_in(self, msg: MAVLinkMessage, now: float) -> bool:
        assert self.link_fault is not None
        stamp = getattr(msg, "time_boot_ms", None)
        if not self.link_fault.inbound(msg.get_msgId(), stamp if isinstance(stamp, int) else None, now):
            return False
        if msg.get_type() in _SETPOINTS and isinstance(stamp, int):
            self.answered_ms = max(self.answered_ms, stamp)  # answered; the radio lost it: do not stall lockstep
        return True

    def _for_us(self, msg: MAVLinkMessage) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, 1)

    def _handle(self, ch: Channel, msg: MAVLinkMessage, now: float) -> None:
        mid = msg.get_msgId()
        name = msg.get_type()
        self.received_by_type[name] = self.received_by_type.get(name, 0) + 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mid == HEARTBEAT:
            if msg.type == MAV_TYPE_GCS:
                self.autopilot.gcs_heartbeat(now)
            elif msg.type == MAV_TYPE_ONBOARD_CONTROLLER and msg.system_status == MAV_STATE_POWEROFF:
                self.client_said_goodbye = True  # a companion shutting down: lockstep stops waiting for it
            return
        if not self._for_us(msg):
            ch.frames_not_for_us += 1
            return
        handler = _HANDLERS.get(name)
        if handler is not None:
            handler(self, ch, msg, src, now)

    # commands ---------------------------------------------------------------------------------------
    def _on_command_long(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        cmd = _Command(m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7), src)
        self._ack(ch, cmd, self._safe_command(ch, cmd, now))

    def _on_command_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        cmd = _Command(m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z), src,
                       frame=m.frame, is_int=True)
        self._ack(ch, cmd, self._safe_command(ch, cmd, now))

    def _safe_command(self, ch: Channel, cmd: _Command, now: float) -> MavResult | None:
        try:
            return self._command(ch, cmd, now)
        except (ValueError, OverflowError, ParamError, struct.error):
            # A parameter we cannot use: NaN where a number is needed, or one that does not fit the field of
            # the reply (struct.error is not a ValueError).
            return MavResult.DENIED

    def _ack(self, ch: Channel, cmd: _Command, result: MavResult | None) -> None:
        if result is None:
            return
        self._send(ch, ch.codec.mav.command_ack_encode(cmd.command, int(result), 0, 0, cmd.source[0], cmd.source[1]))

    def _command(self, ch: Channel, cmd: _Command, now: float) -> MavResult | None:
        ap = self.autopilot
        p = cmd.params
        c = cmd.command
        if c == CMD_ARM_DISARM:
            force = _int(p[1]) in (PX4_FORCE_MAGIC, ARDUPILOT_FORCE_MAGIC)
            return ap.arm(now, force) if p[0] >= 0.5 else ap.disarm(now, force)
        if c == CMD_NAV_TAKEOFF:
            return ap.takeoff(now, p[6])
        if c == CMD_NAV_LAND:
            return ap.land(now)
        if c == CMD_NAV_RTL:
            return ap.return_to_launch(now)
        if c == CMD_DO_SET_MODE:
            return self._do_set_mode(now, p)
        if c == CMD_DO_REPOSITION:
            return self._do_reposition(now, cmd)
        if c == CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) else 0
            return ap.mission_start(now, first)
        if c == CMD_DO_SET_MISSION_CURRENT:
            ok = ap.set_current_item(int(p[0]))
            if ok:
                self._broadcast(self._mission_current_msg(ch))
            return MavResult.ACCEPTED if ok else MavResult.DENIED
        if c == CMD_DO_CHANGE_SPEED:
            if math.isfinite(p[1]) and p[1] > 0:
                key = "MPC_XY_CRUISE" if self.flavor is Flavor.PX4 else "WPNAV_SPEED"
                ap.params.set(key, p[1] if self.flavor is Flavor.PX4 else p[1] * 100)
            return MavResult.ACCEPTED
        if c == CMD_DO_SET_HOME:
            return self._do_set_home(p, cmd.is_int)
        if c == CMD_DO_FLIGHTTERMINATION:
            if p[0] >= 0.5:
                self.vehicle.motors_killed = True
                ap.disarm(now, force=True)
                ap.events.append(StatusText(Severity.EMERGENCY, "Flight termination active"))
            return MavResult.ACCEPTED
        if c == CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(ch, int(p[0]), p[1], now)
        if c == CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            if not 0 <= mid <= 0xFFFF:  # MESSAGE_INTERVAL.message_id is a uint16
                return MavResult.DENIED
            interval = ch.intervals_s.get(mid)
            us = -1 if interval is None else int(interval * 1e6)
            self._send(ch, ch.codec.mav.message_interval_encode(mid, us))
            return MavResult.ACCEPTED
        if c == CMD_REQUEST_MESSAGE:
            return self._request_message(ch, int(p[0]), now, cmd.source)
        if c == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(ch, cmd, MavResult.ACCEPTED)
            self._send(ch, self._autopilot_version_msg(ch))
            return None
        if c == CMD_GET_HOME_POSITION:
            self._ack(ch, cmd, MavResult.ACCEPTED)
            self._send(ch, self._home_msg(ch, now))
            return None
        return MavResult.UNSUPPORTED

    def _do_set_mode(self, now: float, p: tuple[float, ...]) -> MavResult:
        ap = self.autopilot
        if not math.isfinite(p[1]):
            return MavResult.DENIED
        if self.flavor is Flavor.PX4:
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            mode = flavors.decode_px4_command(int(p[1]), sub)
        else:
            mode = flavors.decode_mode(Flavor.ARDUPILOT, int(p[1]))
        if mode is None:
            return MavResult.DENIED
        if mode is FlightMode.BRAKE and self.flavor is Flavor.ARDUPILOT and not ap.in_air:
            return MavResult.DENIED
        return ap.set_mode(now, mode)

    def _do_reposition(self, now: float, cmd: _Command) -> MavResult:
        p = cmd.params
        lat = p[4] * 1e-7 if cmd.is_int else p[4]
        lon = p[5] * 1e-7 if cmd.is_int else p[5]
        tel = self._tel()
        if not (math.isfinite(lat) and math.isfinite(lon)):
            east, north = tel.pos_enu_m[0], tel.pos_enu_m[1]
        else:
            east, north, _ = self.origin.to_enu(lat, lon, 0.0)
        if not math.isfinite(p[6]):
            up = tel.pos_enu_m[2]
        elif cmd.frame in (3, 6):
            up = self.autopilot.home_enu_m[2] + p[6]
        else:
            up = p[6] - self.origin.alt_amsl_m
        return self.autopilot.reposition(now, (east, north, up))

    def _do_set_home(self, p: tuple[float, ...], is_int: bool) -> MavResult:
        ap = self.autopilot
        if p[0] >= 0.5:
            ap.home_enu_m = self._tel().pos_enu_m
        else:
            lat = p[4] * 1e-7 if is_int else p[4]
            lon = p[5] * 1e-7 if is_int else p[5]
            if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(p[6])):
                return MavResult.DENIED
            # A home that is no place on Earth (or whose altitude difference overflows the int32 millimetres of
            # GLOBAL_POSITION_INT.relative_alt) would make every later telemetry tick raise.
            if abs(lat) > 90.0 or abs(lon) > 180.0 or abs(p[6] - self.origin.alt_amsl_m) > _MAX_HOME_ALT_OFFSET_M:
                return MavResult.DENIED
            ap.home_enu_m = self.origin.to_enu(lat, lon, p[6])
        self._home_announced = False
        return MavResult.ACCEPTED

    def _set_interval(self, ch: Channel, mid: int, interval_us: float, now: float) -> MavResult:
        if mid not in _BUILDERS or (mid == EKF_STATUS_REPORT and self.flavor is Flavor.PX4):
            log.info("vehicle %d: SET_MESSAGE_INTERVAL for message %d, which it does not produce", self.sysid, mid)
            return MavResult.DENIED
        if not math.isfinite(interval_us) or interval_us < -1:
            return MavResult.DENIED
        if interval_us == -1:
            ch.intervals_s.pop(mid, None)
        elif interval_us == 0:
            defaults = _PX4_STREAMS_HZ if self.flavor is Flavor.PX4 else _ARDUPILOT_STREAMS_HZ
            if mid in defaults:
                ch.intervals_s[mid] = 1.0 / defaults[mid]
            else:
                ch.intervals_s.pop(mid, None)
        else:
            ch.intervals_s[mid] = max(interval_us * 1e-6, 0.0)
            ch.next_due_s[mid] = now
        return MavResult.ACCEPTED

    def _request_message(self, ch: Channel, mid: int, now: float, source: tuple[int, int]) -> MavResult | None:
        if mid == AUTOPILOT_VERSION:
            msg = self._autopilot_version_msg(ch)
        elif mid == HOME_POSITION:
            msg = self._home_msg(ch, now)
        elif mid in _BUILDERS:
            if mid == LOCAL_POSITION_NED and not self.autopilot.position_valid(now):
                return MavResult.TEMPORARILY_REJECTED
            msg = _BUILDERS[mid](self, ch, now)
        else:
            return MavResult.UNSUPPORTED
        # ACK first (to the sender, like every ACK), then the message, as PX4 does.
        self._send(ch, ch.codec.mav.command_ack_encode(CMD_REQUEST_MESSAGE, 0, 0, 0, source[0], source[1]))
        self._send(ch, msg)
        return None

    # setpoints --------------------------------------------------------------------------------------
    def _on_set_position_target_local_ned(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int],
                                          now: float) -> None:
        mask = m.type_mask
        frame = m.coordinate_frame
        tel = self._tel()
        yaw_ned_now = math.pi / 2 - tel.yaw_rad
        if frame not in (1, 7, 8, 9):
            ch.frames_not_for_us += 1
            return
        if self.flavor is Flavor.PX4 and frame in (7, 9):
            ch.frames_not_for_us += 1
            return

        def rot(v: tuple[float, float, float]) -> tuple[float, float, float]:
            if frame not in (8, 9):
                return v
            c, s = math.cos(yaw_ned_now), math.sin(yaw_ned_now)
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])

        pos = None if mask & 0b111 else rot((m.x, m.y, m.z))
        if pos is not None and frame == 8 and self.flavor is Flavor.PX4:
            pos = None  # PX4 BODY_NED: velocity and acceleration only, the position is ignored
        if pos is not None and frame in (7, 8, 9):
            # ArduPilot: LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED positions are relative to the vehicle.
            here = frames.enu_to_ned(tel.pos_enu_m)
            pos = (here[0] + pos[0], here[1] + pos[1], here[2] + pos[2])
        vel = None if mask & 0b111000 else rot((m.vx, m.vy, m.vz))
        acc = None if mask & 0b111000000 else rot((m.afx, m.afy, m.afz))
        if acc is not None and mask & 0x200 and self.flavor is Flavor.PX4:
            return  # PX4 rejects force setpoints
        # ArduPilot reads a BODY_OFFSET_NED yaw relative to the current heading.
        yaw_offset = yaw_ned_now if frame == 9 else 0.0
        self._apply_setpoint(m, mask, pos, vel, acc, now, yaw_offset)

    def _on_set_position_target_global_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int],
                                           now: float) -> None:
        mask = m.type_mask
        if m.coordinate_frame not in (0, 3, 5, 6, 10, 11):
            ch.frames_not_for_us += 1
            return
        pos = None
        if not mask & 0b111:
            e, n, _ = self.origin.to_enu(m.lat_int * 1e-7, m.lon_int * 1e-7, 0.0)
            if m.coordinate_frame in (0, 5):
                up = m.alt - self.origin.alt_amsl_m
            else:
                up = self.autopilot.home_enu_m[2] + m.alt
            pos = frames.enu_to_ned((e, n, up))
        vel = None if mask & 0b111000 else (m.vx, m.vy, m.vz)
        acc = None if mask & 0b111000000 else (m.afx, m.afy, m.afz)
        self._apply_setpoint(m, mask, pos, vel, acc, now)

    def _apply_setpoint(self, m: MAVLinkMessage, mask: int, pos_ned: tuple[float, float, float] | None,
                        vel_ned: tuple[float, float, float] | None, acc_ned: tuple[float, float, float] | None,
                        now: float, yaw_offset_ned: float = 0.0) -> None:
        values = [*(pos_ned or ()), *(vel_ned or ()), *(acc_ned or ())]
        if not all(math.isfinite(v) for v in values):
            return
        yaw = (None if mask & 0x400 or not math.isfinite(m.yaw)
               else frames.wrap_pi(math.pi / 2 - (m.yaw + yaw_offset_ned)))
        yaw_rate = None if mask & 0x800 or not math.isfinite(m.yaw_rate) else -m.yaw_rate
        sp = Setpoint(
            pos_enu_m=frames.ned_to_enu(pos_ned) if pos_ned else None,
            vel_enu_m_s=frames.ned_to_enu(vel_ned) if vel_ned else None,
            acc_enu_m_s2=frames.ned_to_enu(acc_ned) if acc_ned else None,
            yaw_rad=yaw, yaw_rate_rad_s=yaw_rate, type_mask=mask, time_boot_ms=m.time_boot_ms,
        )
        self.autopilot.setpoint(now, sp)
        self.answered_ms = max(self.answered_ms, m.time_boot_ms)

    def _on_set_attitude_target(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.type_mask & 0x80:  # attitude ignored: body-rate control is not simulated
            ch.frames_not_for_us += 1
            return
        q = tuple(float(x) for x in m.q)
        norm = math.sqrt(sum(x * x for x in q))
        if not math.isfinite(norm) or norm < 1e-6 or not math.isfinite(m.thrust):
            return
        roll, pitch, yaw = frames.euler_from_quat((q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm))
        r, p, y = frames.euler_ned_to_enu(roll, pitch, yaw)
        self.autopilot.attitude_target(now, AttitudeTarget(r, p, y, m.thrust, m.time_boot_ms))
        self.answered_ms = max(self.answered_ms, m.time_boot_ms)

    # modes (legacy) ---------------------------------------------------------------------------------
    def _on_set_mode(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.target_system != self.sysid:
            return
        mode = flavors.decode_mode(self.flavor, m.custom_mode)
        result = MavResult.DENIED if mode is None else self.autopilot.set_mode(now, mode)
        self._send(ch, ch.codec.mav.command_ack_encode(11, int(result), 0, 0, src[0], src[1]))

    # parameters -------------------------------------------------------------------------------------
    def _param_msg(self, ch: Channel, name: str) -> MAVLinkMessage:
        pv = self.vehicle.params.param_value(name)
        return ch.codec.mav.param_value_encode(name.encode(), pv.wire_value, int(pv.param_type), pv.count, pv.index)

    def _on_param_request_read(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        if m.param_index >= 0:
            name = params.name_at(m.param_index)
        else:
            name = _param_id(m.param_id)
        if name is not None and name in params:
            self._send(ch, self._param_msg(ch, name))
        # Unknown names get no answer, as on PX4; the client times out.

    def _on_param_request_list(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        for i in range(len(params)):
            name = params.name_at(i)
            assert name is not None
            self._send(ch, self._param_msg(ch, name))

    def _on_param_set(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        name = _param_id(m.param_id)
        if name not in params:
            return
        try:
            params.set(name, params.decode_wire(name, m.param_value, m.param_type))
        except ParamError as err:
            self.autopilot.events.append(StatusText(Severity.WARNING, str(err)[:50]))
        self._broadcast_param(name)

    def _broadcast_param(self, name: str) -> None:
        for ch in self.channels.values():
            self._send(ch, self._param_msg(ch, name))

    # missions ---------------------------------------------------------------------------------------
    def _on_mission_count(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_channel = ch
        self._mission_out(ch, self.mission.on_count(src, m.count, m.mission_type, now))

    def _on_mission_item_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_item(src, item_from_message(m), now, legacy=False))

    def _on_mission_item(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_item(src, item_from_message(m), now, legacy=True))

    def _on_mission_request_list(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_request_list(src, m.mission_type))

    def _on_mission_request_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_request(src, m.seq, m.mission_type, legacy=False))

    def _on_mission_request(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_request(src, m.seq, m.mission_type, legacy=True))

    def _on_mission_clear_all(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_clear(src, m.mission_type))

    def _on_mission_set_current(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if self.autopilot.set_current_item(m.seq):
            self._broadcast(self._mission_current_msg(ch))

    def _mission_out(self, ch: Channel, outputs: list[MissionOutput]) -> None:
        for out in outputs:
            msg = encode_output(ch.codec.mav, out)
            if msg is not None:
                self._send(ch, msg)
            elif isinstance(out, Replaced) and out.mission_type == 0:
                self.autopilot.replace_mission(list(self.mission.items))

    # misc -------------------------------------------------------------------------------------------
    def _on_request_data_stream(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        group = _STREAM_GROUPS.get(m.req_stream_id, ())
        for mid in group:
            if m.start_stop and m.req_message_rate > 0:
                ch.intervals_s[mid] = 1.0 / m.req_message_rate
                ch.next_due_s[mid] = now
            else:
                ch.intervals_s.pop(mid, None)

    def _on_timesync(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.tc1 == 0:
            self._send(ch, ch.codec.mav.timesync_encode(int(now * 1e9), m.ts1))

    def _on_ping(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self._send(ch, ch.codec.mav.ping_encode(m.time_usec, m.seq, src[0], src[1]))

    # -- periodic output -----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Emit due streams and pending events on every channel (call once per world tick)."""
        self._now = now
        ap = self.autopilot
        ch_up = self._mission_channel
        if ch_up is not None and ch_up in self.channels.values():
            self._mission_out(ch_up, self.mission.tick(now))
        while ap.events:
            ev = ap.events.popleft()
            for ch in self.channels.values():
                if isinstance(ev, StatusText):
                    self._send(ch, ch.codec.mav.statustext_encode(int(ev.severity), ev.text.encode()[:50],
                                                                  0, 0))
                elif isinstance(ev, ItemReached):
                    self._send(ch, ch.codec.mav.mission_item_reached_encode(ev.seq))
                elif isinstance(ev, CurrentItemChanged):
                    self._send(ch, self._mission_current_msg(ch))
        if self.flavor is Flavor.ARDUPILOT and not self._home_announced and ap.prearm_ok(now):
            # The EKF origin is set: ArduPilot sends HOME_POSITION unasked.
            self._home_announced = True
            for ch in self.channels.values():
                self._send(ch, self._home_msg(ch, now))
        position_valid = ap.position_valid(now)
        published = False
        for ch in self.channels.values():
            for mid, interval in ch.intervals_s.items():
                due = ch.next_due_s.get(mid, 0.0)
                if now + 1e-9 < due:
                    continue
                ch.next_due_s[mid] = max(due + interval, now) if interval > 0 else now
                if mid in POSITION_MSGS:
                    if not position_valid:
                        continue
                    # Lockstep is keyed on LOCAL_POSITION_NED alone: it is what a controller answers.
                    published = published or mid == LOCAL_POSITION_NED
                self._send(ch, _BUILDERS[mid](self, ch, now))
        if self.link_fault is not None:
            # Lockstep waits only for a position sample that really left: a lost one is never answered.
            published = published and self._position_left_ms == int(round(now * 1000))
            for d in self.link_fault.release(now):
                cast(Channel, d.channel).out += d.frame
                if d.msgid == LOCAL_POSITION_NED:
                    self.position_published_ms = max(self.position_published_ms, d.sent_ms)
        if published:
            self.position_published_ms = int(round(now * 1000))

    def keepalive(self, now: float) -> None:
        """A HEARTBEAT on every channel while the clock is held (lockstep): an autopilot is never silent for
        seconds of wall time, and a companion's link-loss timer counts wall time too."""
        for ch in self.channels.values():
            self._send(ch, self._heartbeat_msg(ch, now))

    # -- message builders ----------------------------------------------------------------------------
    def _tel(self) -> Telemetry:
        tel = self.vehicle.telemetry
        assert tel is not None
        return tel

    def _heartbeat_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        if tel.depleted:
            status = MAV_STATE_EMERGENCY
        elif ap.armed:
            status = MAV_STATE_ACTIVE
        else:
            status = MAV_STATE_STANDBY
        return ch.codec.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, self.flavor.mav_autopilot,
                                             flavors.base_mode(self.flavor, ap.mode, ap.armed),
                                             flavors.encode_mode(self.flavor, ap.mode), status, 3)

    def _sys_status_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        health = _SENSORS | _GEOFENCE
        if ap.prearm_ok(now) and not tel.depleted:
            health |= _PREARM
        present = _SENSORS | _GEOFENCE | _PREARM
        return ch.codec.mav.sys_status_encode(present, present, health, 200, self._voltage_mv(),
                                              int(tel.current_a * 100), int(round(ap.soc_frac() * 100)),
                                              0, 0, 0, 0, 0, 0)

    def _voltage_mv(self) -> int:
        # 4S LiPo, 16.8 V full to 14.0 V empty, linear in charge (no sag: the paper's battery model).
        return int(14000 + 2800 * self._tel().soc_frac)

    def _battery_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        tel = self._tel()
        cell = self._voltage_mv() // 4
        voltages = [cell] * 4 + [65535] * 6
        return ch.codec.mav.battery_status_encode(0, 0, 1, 32767, voltages, int(tel.current_a * 100),
                                                  int(tel.charge_used_ah * 1000), -1,
                                                  int(round(ap.soc_frac() * 100)))

    def _local_position_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        x, y, z = frames.enu_to_ned(tel.pos_enu_m)
        vx, vy, vz = frames.enu_to_ned(tel.vel_enu_m_s)
        return ch.codec.mav.local_position_ned_encode(int(round(now * 1000)), x, y, z, vx, vy, vz)

    def _global_position_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        lat, lon, alt = self.origin.to_geodetic(tel.pos_enu_m)
        vn, ve, vd = frames.enu_to_ned(tel.vel_enu_m_s)
        rel = tel.pos_enu_m[2] - self.autopilot.home_enu_m[2]
        hdg = int(round(math.degrees(frames.wrap_pi(math.pi / 2 - tel.yaw_rad)) * 100)) % 36000
        return ch.codec.mav.global_position_int_encode(
            int(round(now * 1000)), frames.deg_to_e7(lat), frames.deg_to_e7(lon), frames.m_to_mm(alt),
            frames.m_to_mm(rel), frames.m_s_to_cm_s(vn), frames.m_s_to_cm_s(ve), frames.m_s_to_cm_s(vd), hdg)

    def _gps_raw_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        lat, lon, alt = self.origin.to_geodetic(tel.pos_enu_m)
        speed = math.hypot(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])
        cog = int(round(math.degrees(math.atan2(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])) * 100)) % 36000
        return ch.codec.mav.gps_raw_int_encode(int(now * 1e6), 3, frames.deg_to_e7(lat), frames.deg_to_e7(lon),
                                               frames.m_to_mm(alt), 80, 120, frames.m_s_to_cm_s(speed), cog, 14)

    def _attitude_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        r, p, y = frames.euler_enu_to_ned(tel.roll_rad, tel.pitch_rad, tel.yaw_rad)
        wx, wy, wz = frames.rates_flu_to_frd(tel.rates_flu_rad_s)
        return ch.codec.mav.attitude_encode(int(round(now * 1000)), r, p, y, wx, wy, wz)

    def _attitude_quaternion_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        r, p, y = frames.euler_enu_to_ned(tel.roll_rad, tel.pitch_rad, tel.yaw_rad)
        q = frames.quat_from_euler(r, p, y)
        wx, wy, wz = frames.rates_flu_to_frd(tel.rates_flu_rad_s)
        return ch.codec.mav.attitude_quaternion_encode(int(round(now * 1000)), q[0], q[1], q[2], q[3], wx, wy, wz)

    def _home_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        home = self.autopilot.home_enu_m
        lat, lon, alt = self.origin.to_geodetic(home)
        x, y, z = frames.enu_to_ned(home)
        return ch.codec.mav.home_position_encode(frames.deg_to_e7(lat), frames.deg_to_e7(lon), frames.m_to_mm(alt),
                                                 x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(now * 1e6))

    def _ekf_status_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        # EKF_STATUS_REPORT flags: attitude, velocities and positions once the EKF uses GPS.
        flags = 0x33F if self.autopilot.prearm_ok(now) else 0x401  # else attitude + UNINITIALIZED
        return ch.codec.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0)

    def _extended_sys_state_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        return ch.codec.mav.extended_sys_state_encode(0, int(self.autopilot.landed_state))

    def _system_time_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        return ch.codec.mav.system_time_encode(int((self.epoch_unix_s + now) * 1e6), int(round(now * 1000)))

    def _vfr_hud_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        tel = self._tel()
        speed = math.hypot(tel.vel_enu_m_s[0], tel.vel_enu_m_s[1])
        heading = int(round(math.degrees(frames.wrap_pi(math.pi / 2 - tel.yaw_rad)))) % 360
        max_thrust = self.vehicle.spec.quad.max_thrust_n
        throttle = int(round(100 * tel.thrust_n / max_thrust)) if max_thrust > 0 else 0
        _, _, alt = self.origin.to_geodetic(tel.pos_enu_m)
        return ch.codec.mav.vfr_hud_encode(speed, speed, heading, throttle, alt, tel.vel_enu_m_s[2])

    def _mission_current_msg(self, ch: Channel, now: float = 0.0) -> MAVLinkMessage:
        ap = self.autopilot
        total = len(ap.mission_items)
        return ch.codec.mav.mission_current_encode(min(ap.mission_current, max(total - 1, 0)), total)

    def _position_target_msg(self, ch: Channel, now: float) -> MAVLinkMessage:
        ap = self.autopilot
        t = ap.target
        mask = 0
        pos = vel = acc = (0.0, 0.0, 0.0)
        if t.pos_enu_m is None:
            mask |= 0b111
        else:
            pos = frames.enu_to_ned(t.pos_enu_m)
        if t.vel_enu_m_s is None:
            mask |= 0b111000
        else:
            vel = frames.enu_to_ned(t.vel_enu_m_s)
        if t.acc_enu_m_s2 is None:
            mask |= 0b111000000
        else:
            acc = frames.enu_to_ned(t.acc_enu_m_s2)
        mask |= 0x800
        yaw = frames.wrap_pi(math.pi / 2 - ap.target_yaw_rad)
        return ch.codec.mav.position_target_local_ned_encode(int(round(now * 1000)), 1, mask, *pos, *vel, *acc,
                                                             yaw, 0.0)

    def _autopilot_version_msg(self, ch: Channel) -> MAVLinkMessage:
        ident = flavors.identity(self.flavor)
        uid = 0x534B594200000000 | self.sysid  # "SKYB" + sysid
        return ch.codec.mav.autopilot_version_encode(ident.capabilities, ident.flight_sw_version, 0, 0, 0,
                                                     [0] * 8, [0] * 8, [0] * 8, 0x3185, 0x5342, uid)

    def landed(self) -> bool:
        return self.autopilot.landed_state is LandedState.ON_GROUND


def _int(value: float, default: int = 0) -> int:
    """A command parameter as an integer; unset parameters arrive as NaN (PX4) or 0 (ArduPilot)."""
    return int(value) if math.isfinite(value) else default


def _param_id(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.rstrip("\x00")


_BUILDERS = {
    HEARTBEAT: VehicleServer._heartbeat_msg,
    SYS_STATUS: VehicleServer._sys_status_msg,
    SYSTEM_TIME: VehicleServer._system_time_msg,
    GPS_RAW_INT: VehicleServer._gps_raw_msg,
    ATTITUDE: VehicleServer._attitude_msg,
    ATTITUDE_QUATERNION: VehicleServer._attitude_quaternion_msg,
    LOCAL_POSITION_NED: VehicleServer._local_position_msg,
    GLOBAL_POSITION_INT: VehicleServer._global_position_msg,
    MISSION_CURRENT: VehicleServer._mission_current_msg,
    VFR_HUD: VehicleServer._vfr_hud_msg,
    POSITION_TARGET_LOCAL_NED: VehicleServer._position_target_msg,
    BATTERY_STATUS: VehicleServer._battery_msg,
    HOME_POSITION: VehicleServer._home_msg,
    EXTENDED_SYS_STATE: VehicleServer._extended_sys_state_msg,
    EKF_STATUS_REPORT: VehicleServer._ekf_status_msg,
}

_HANDLERS = {
    "COMMAND_LONG": VehicleServer._on_command_long,
    "COMMAND_INT": VehicleServer._on_command_int,
    "SET_POSITION_TARGET_LOCAL_NED": VehicleServer._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": VehicleServer._on_set_position_target_global_int,
    "SET_ATTITUDE_TARGET": VehicleServer._on_set_attitude_target,
    "SET_MODE": VehicleServer._on_set_mode,
    "PARAM_REQUEST_READ": VehicleServer._on_param_request_read,
    "PARAM_REQUEST_LIST": VehicleServer._on_param_request_list,
    "PARAM_SET": VehicleServer._on_param_set,
    "MISSION_COUNT": VehicleServer._on_mission_count,
    "MISSION_ITEM_INT": VehicleServer._on_mission_item_int,
    "MISSION_ITEM": VehicleServer._on_mission_item,
    "MISSION_REQUEST_LIST": VehicleServer._on_mission_request_list,
    "MISSION_REQUEST_INT": VehicleServer._on_mission_request_int,
    "MISSION_REQUEST": VehicleServer._on_mission_request,
    "MISSION_CLEAR_ALL": VehicleServer._on_mission_clear_all,
    "MISSION_SET_CURRENT": VehicleServer._on_mission_set_current,
    "REQUEST_DATA_STREAM": VehicleServer._on_request_data_stream,
    "TIMESYNC": VehicleServer._on_timesync,
    "PING": VehicleServer._on_ping,
}

# Answers to position samples: a lost one still counts as answered for the lockstep clock.
_SETPOINTS = frozenset({"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"})
