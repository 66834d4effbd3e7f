"""COMMAND_LONG / COMMAND_INT and the legacy SET_MODE: each command decoded, handed to the autopilot (or to the
streams), and answered with one COMMAND_ACK to its sender, as PX4 and ArduPilot answer it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from simvehicle.autopilot.interface import MavResult, Severity, StatusText
from simvehicle.autopilot.parameters import ParamError
from simvehicle.mavlink.base import (
    AUTOPILOT_VERSION,
    AVAILABLE_MODES,
    EKF_STATUS_REPORT,
    HOME_POSITION,
    LOCAL_POSITION_NED,
    PROTOCOL_VERSION,
    Channel,
)
from simvehicle.mavlink.streams import BUILDERS, Streams
from skybid import flavors
from skybid.flavors import Flavor
from skybid.mavcodec import MAVLinkMessage, available_modes_message, protocol_version_message

# COMMAND ids.
CMD_NAV_WAYPOINT, CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 16, 20, 21, 22
CMD_DO_SET_MODE, CMD_DO_CHANGE_SPEED, CMD_DO_SET_HOME, CMD_DO_FLIGHTTERMINATION = 176, 178, 179, 185
CMD_DO_REPOSITION, CMD_DO_SET_MISSION_CURRENT = 192, 224
CMD_MISSION_START, CMD_ARM_DISARM, CMD_GET_HOME_POSITION = 300, 400, 410
CMD_GET_MESSAGE_INTERVAL, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 510, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
PX4_FORCE_MAGIC, ARDUPILOT_FORCE_MAGIC = 21196, 2989

_MAX_HOME_ALT_OFFSET_M = 100_000.0


@dataclass(frozen=True, slots=True)
class _Command:
    command: int
    params: tuple[float, float, float, float, float, float, float]
    source: tuple[int, int]
    frame: int = 0
    is_int: bool = False


class Commands(Streams):
    """Command handling of `VehicleServer`."""

    def _on_command_long(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        cmd = _Command(m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7), src)
        self._receipt_ack(ch, cmd)
        self._ack(ch, cmd, self._safe_command(ch, cmd, now))

    def _on_command_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        cmd = _Command(m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z), src,
                       frame=m.frame, is_int=True)
        self._receipt_ack(ch, cmd)
        self._ack(ch, cmd, self._safe_command(ch, cmd, now))

    def _receipt_ack(self, ch: Channel, cmd: _Command) -> None:
        if cmd.command in self.autopilot.ACKED_ON_RECEIPT:
            self._ack(ch, cmd, MavResult.ACCEPTED)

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
                ap.change_speed(p[1])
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
            return self._request_message(ch, cmd, int(p[0]), now)
        if c == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._reply_and_ack(ch, cmd, self._autopilot_version_msg(ch))
            return None
        if c == CMD_GET_HOME_POSITION:
            self._reply_and_ack(ch, cmd, self._home_msg(ch, now))
            return None
        return MavResult.UNSUPPORTED

    def _reply_and_ack(self, ch: Channel, cmd: _Command, msg: MAVLinkMessage) -> None:
        """An ACCEPTED command with a reply message, in the order the flavour sends them."""
        if cmd.command in self.autopilot.REPLY_BEFORE_ACK:
            self._send(ch, msg)
            self._ack(ch, cmd, MavResult.ACCEPTED)
        else:
            self._ack(ch, cmd, MavResult.ACCEPTED)
            self._send(ch, msg)

    def _do_set_mode(self, now: float, p: tuple[float, ...]) -> MavResult:
        if not math.isfinite(p[1]):
            return MavResult.DENIED
        return self.autopilot.do_set_mode(now, int(p[1]), p[2])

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

    def _request_message(self, ch: Channel, cmd: _Command, mid: int, now: float) -> MavResult | None:
        ap = self.autopilot
        if mid == AUTOPILOT_VERSION:
            msg = self._autopilot_version_msg(ch)
        elif mid == HOME_POSITION:
            msg = self._home_msg(ch, now)
        elif mid == AVAILABLE_MODES:
            return self._available_modes(ch, cmd)
        elif mid == PROTOCOL_VERSION:
            if ap.PROTOCOL_VERSION_RESULT is not MavResult.ACCEPTED:
                return ap.PROTOCOL_VERSION_RESULT
            msg = protocol_version_message(200, 100, 200)
        elif mid in BUILDERS and not (mid == EKF_STATUS_REPORT and self.flavor is Flavor.PX4):
            if mid == LOCAL_POSITION_NED and not ap.position_valid(now):
                return MavResult.TEMPORARILY_REJECTED
            msg = BUILDERS[mid](self, ch, now)
        else:
            return ap.UNKNOWN_MESSAGE_RESULT
        self._reply_and_ack(ch, cmd, msg)
        return None

    def _available_modes(self, ch: Channel, cmd: _Command) -> MavResult | None:
        """REQUEST_MESSAGE(AVAILABLE_MODES): param2 0 lists every mode, 1..N mode N, anything else is DENIED."""
        modes = self.autopilot.AVAILABLE_MODES
        index = _int(cmd.params[1])
        if not 0 <= index <= len(modes):
            return MavResult.DENIED
        chosen = range(len(modes)) if index == 0 else [index - 1]
        msgs = [available_modes_message(len(modes), i + 1, modes[i][1], flavors.encode_mode(self.flavor, modes[i][0]),
                                        modes[i][3], modes[i][2]) for i in chosen]
        if cmd.command in self.autopilot.REPLY_BEFORE_ACK:
            for msg in msgs:
                self._send(ch, msg)
            self._ack(ch, cmd, MavResult.ACCEPTED)
        else:
            self._ack(ch, cmd, MavResult.ACCEPTED)
            for msg in msgs:
                self._send(ch, msg)
        return None

    # modes (legacy) ---------------------------------------------------------------------------------
    def _on_set_mode(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.target_system != self.sysid:
            return
        mode = flavors.decode_mode(self.flavor, m.custom_mode)
        result = MavResult.DENIED if mode is None else self.autopilot.set_mode(now, mode)
        self._send(ch, ch.codec.mav.command_ack_encode(11, int(result), 0, 0, src[0], src[1]))


def _int(value: float, default: int = 0) -> int:
    """A command parameter as an integer; unset parameters arrive as NaN (PX4) or 0 (ArduPilot)."""
    return int(value) if math.isfinite(value) else default


HANDLERS = {
    "COMMAND_LONG": Commands._on_command_long,
    "COMMAND_INT": Commands._on_command_int,
    "SET_MODE": Commands._on_set_mode,
}
