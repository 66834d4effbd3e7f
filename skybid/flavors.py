"""Autopilot flavours on the wire: identities, mode encodings and capabilities of PX4 and ArduPilot Copter.

Both the simulated vehicle (which produces these numbers) and the onboard module and bridge (which decode
them and command modes) use this table, so the encoding is written once.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Flavor(enum.Enum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"

    @property
    def mav_autopilot(self) -> int:
        """HEARTBEAT.autopilot (MAV_AUTOPILOT_PX4 12, MAV_AUTOPILOT_ARDUPILOTMEGA 3)."""
        return 12 if self is Flavor.PX4 else 3

    @classmethod
    def from_autopilot(cls, mav_autopilot: int) -> Flavor | None:
        return {12: cls.PX4, 3: cls.ARDUPILOT}.get(mav_autopilot)


class FlightMode(enum.Enum):
    """What the autopilot is doing, in words common to both flavours."""

    MANUAL = "manual"
    STABILIZED = "stabilized"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    READY = "ready"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    BRAKE = "brake"
    MISSION = "mission"
    RTL = "rtl"
    LAND = "land"
    OFFBOARD = "offboard"  # PX4 OFFBOARD, ArduPilot GUIDED: the companion computer is in control


# PX4: custom_mode = main << 16 | sub << 24 (px4_custom_mode.h).
_PX4_MODES: dict[FlightMode, tuple[int, int]] = {
    FlightMode.MANUAL: (1, 0),
    FlightMode.ALTCTL: (2, 0),
    FlightMode.POSCTL: (3, 0),
    FlightMode.READY: (4, 1),
    FlightMode.TAKEOFF: (4, 2),
    FlightMode.HOLD: (4, 3),
    FlightMode.MISSION: (4, 4),
    FlightMode.RTL: (4, 5),
    FlightMode.LAND: (4, 6),
    FlightMode.OFFBOARD: (6, 0),
    FlightMode.STABILIZED: (7, 0),
}
_PX4_NAMES: dict[FlightMode, str] = {
    FlightMode.MANUAL: "MANUAL", FlightMode.ALTCTL: "ALTCTL", FlightMode.POSCTL: "POSCTL",
    FlightMode.READY: "AUTO.READY", FlightMode.TAKEOFF: "AUTO.TAKEOFF", FlightMode.HOLD: "AUTO.LOITER",
    FlightMode.MISSION: "AUTO.MISSION", FlightMode.RTL: "AUTO.RTL", FlightMode.LAND: "AUTO.LAND",
    FlightMode.OFFBOARD: "OFFBOARD", FlightMode.STABILIZED: "STABILIZED",
}

# ArduPilot Copter mode numbers (custom_mode); several have no common equivalent and are not listed.
_AP_MODES: dict[FlightMode, int] = {
    FlightMode.STABILIZED: 0,  # STABILIZE
    FlightMode.MANUAL: 1,  # ACRO
    FlightMode.ALTCTL: 2,  # ALT_HOLD
    FlightMode.MISSION: 3,  # AUTO
    FlightMode.OFFBOARD: 4,  # GUIDED
    FlightMode.HOLD: 5,  # LOITER
    FlightMode.RTL: 6,
    FlightMode.LAND: 9,
    FlightMode.POSCTL: 16,  # POSHOLD
    FlightMode.BRAKE: 17,
}
_AP_NAMES: dict[FlightMode, str] = {
    FlightMode.STABILIZED: "STABILIZE", FlightMode.MANUAL: "ACRO", FlightMode.ALTCTL: "ALT_HOLD",
    FlightMode.MISSION: "AUTO", FlightMode.OFFBOARD: "GUIDED", FlightMode.HOLD: "LOITER",
    FlightMode.RTL: "RTL", FlightMode.LAND: "LAND", FlightMode.POSCTL: "POSHOLD", FlightMode.BRAKE: "BRAKE",
}

# MAV_MODE_FLAG bits of HEARTBEAT.base_mode.
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128


def encode_mode(flavor: Flavor, mode: FlightMode) -> int:
    """FlightMode -> HEARTBEAT.custom_mode. Raises KeyError for a mode the flavour does not have."""
    if flavor is Flavor.PX4:
        if mode is FlightMode.BRAKE:
            mode = FlightMode.HOLD
        main, sub = _PX4_MODES[mode]
        return (main << 16) | (sub << 24)
    if mode in (FlightMode.TAKEOFF, FlightMode.READY):
        mode = FlightMode.OFFBOARD if mode is FlightMode.TAKEOFF else FlightMode.HOLD
    return _AP_MODES[mode]


def decode_mode(flavor: Flavor, custom_mode: int) -> FlightMode | None:
    """HEARTBEAT.custom_mode -> FlightMode, or None when it is not one we know."""
    if flavor is Flavor.PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        for mode, (m, s) in _PX4_MODES.items():
            if m == main and (s == sub or m != 4):
                return mode
        return None
    for mode, number in _AP_MODES.items():
        if number == custom_mode:
            return mode
    return None


def decode_px4_command(main: int, sub: int) -> FlightMode | None:
    """DO_SET_MODE param2/param3 as PX4 reads them (main mode, AUTO sub mode)."""
    return decode_mode(Flavor.PX4, (main << 16) | (sub << 24))


def mode_name(flavor: Flavor, mode: FlightMode) -> str:
    names = _PX4_NAMES if flavor is Flavor.PX4 else _AP_NAMES
    return names.get(mode, mode.name)


def mode_from_name(flavor: Flavor, name: str) -> FlightMode | None:
    names = _PX4_NAMES if flavor is Flavor.PX4 else _AP_NAMES
    for mode, n in names.items():
        if n == name.upper():
            return mode
    return None


def base_mode(flavor: Flavor, mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT.base_mode as each autopilot fills it."""
    flags = MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_STABILIZE_ENABLED
    if flavor is Flavor.PX4:
        if mode in (FlightMode.READY, FlightMode.TAKEOFF, FlightMode.HOLD, FlightMode.MISSION,
                    FlightMode.RTL, FlightMode.LAND):
            flags |= MODE_FLAG_AUTO_ENABLED | MODE_FLAG_GUIDED_ENABLED
        elif mode in (FlightMode.OFFBOARD, FlightMode.POSCTL):
            flags |= MODE_FLAG_GUIDED_ENABLED
        else:
            flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
    else:
        flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode in (FlightMode.OFFBOARD, FlightMode.MISSION, FlightMode.HOLD, FlightMode.RTL,
                    FlightMode.LAND, FlightMode.BRAKE, FlightMode.POSCTL):
            flags |= MODE_FLAG_GUIDED_ENABLED
        if mode is FlightMode.MISSION:
            flags |= MODE_FLAG_AUTO_ENABLED
    if armed:
        flags |= MODE_FLAG_SAFETY_ARMED
    return flags


# MAV_PROTOCOL_CAPABILITY bits.
CAP_MISSION_FLOAT = 1
CAP_PARAM_FLOAT = 2
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_PARAM_ENCODE_BYTEWISE = 16
CAP_FTP = 32  # not served by skybid
CAP_SET_ATTITUDE_TARGET = 64
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
CAP_SET_POSITION_TARGET_GLOBAL_INT = 256
CAP_TERRAIN = 512  # not served by skybid
CAP_FLIGHT_TERMINATION = 2048
CAP_COMPASS_CALIBRATION = 4096  # not served by skybid
CAP_MAVLINK2 = 8192
CAP_MISSION_FENCE = 16384
CAP_MISSION_RALLY = 32768
CAP_PARAM_ENCODE_C_CAST = 0x20000


@dataclass(frozen=True, slots=True)
class FlavorIdentity:
    """What AUTOPILOT_VERSION says about the firmware."""

    capabilities: int
    flight_sw_version: int


def identity(flavor: Flavor) -> FlavorIdentity:
    """As the real PX4 1.17 (0xe8ff) and ArduCopter 4.7 (0xfbef) report, less what skybid does not serve and so
    never claims (a client would wait on it): MAVLink FTP, and ArduPilot's TERRAIN and COMPASS_CALIBRATION.
    PX4 claims no SET_POSITION_TARGET_GLOBAL_INT, ArduPilot 4.7 no PARAM_ENCODE_C_CAST bit (clients know its
    encoding by the autopilot type)."""
    common = (CAP_MISSION_FLOAT | CAP_PARAM_FLOAT | CAP_MISSION_INT | CAP_COMMAND_INT
              | CAP_SET_ATTITUDE_TARGET | CAP_SET_POSITION_TARGET_LOCAL_NED | CAP_FLIGHT_TERMINATION
              | CAP_MAVLINK2 | CAP_MISSION_FENCE | CAP_MISSION_RALLY)
    if flavor is Flavor.PX4:
        return FlavorIdentity(common | CAP_PARAM_ENCODE_BYTEWISE, 0x01110000)  # 1.17.0 dev
    return FlavorIdentity(common | CAP_SET_POSITION_TARGET_GLOBAL_INT,
                          0x04070000)  # 4.7.0 dev
