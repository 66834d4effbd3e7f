"""The autopilot's parameter table: names, types and defaults like PX4's and ArduPilot's, with each flavour's
wire encoding of integers (PX4 byte-wise inside the float, ArduPilot a plain cast).

The values are live: the autopilot reads takeoff and RTL altitudes, failsafe timeouts, speeds and battery
thresholds from here on every use, so a PARAM_SET changes behaviour immediately.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from skybid.flavors import Flavor


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9

    @property
    def is_int(self) -> bool:
        return self is not ParamType.REAL32


_INT_RANGES = {
    ParamType.UINT8: (0, 255), ParamType.INT8: (-128, 127), ParamType.UINT16: (0, 65535),
    ParamType.INT16: (-32768, 32767), ParamType.UINT32: (0, 2**32 - 1), ParamType.INT32: (-(2**31), 2**31 - 1),
}

F, I32, I16, I8 = ParamType.REAL32, ParamType.INT32, ParamType.INT16, ParamType.INT8

# name: (type, default). Order is the index order served to PARAM_REQUEST_LIST.
_PX4: dict[str, tuple[ParamType, float]] = {
    "MIS_TAKEOFF_ALT": (F, 2.5), "RTL_RETURN_ALT": (F, 30.0), "RTL_DESCEND_ALT": (F, 10.0),
    "COM_OF_LOSS_T": (F, 1.0), "COM_DISARM_PRFLT": (F, 10.0), "COM_DISARM_LAND": (F, 2.0),
    "COM_DL_LOSS_T": (I32, 10), "NAV_DLL_ACT": (I32, 0), "NAV_RCL_ACT": (I32, 0), "COM_OBL_RC_ACT": (I32, 0),
    "COM_LOW_BAT_ACT": (I32, 2), "COM_ARM_WO_GPS": (I32, 1), "COM_RC_IN_MODE": (I32, 4),
    "MPC_XY_VEL_MAX": (F, 12.0), "MPC_XY_CRUISE": (F, 5.0), "MPC_Z_VEL_MAX_UP": (F, 3.0),
    "MPC_Z_VEL_MAX_DN": (F, 1.5), "MPC_TKO_SPEED": (F, 1.5), "MPC_LAND_SPEED": (F, 0.7), "NAV_ACC_RAD": (F, 2.0),
    "BAT1_CAPACITY": (F, 2000.0), "BAT_LOW_THR": (F, 0.15), "BAT_CRIT_THR": (F, 0.07),
    "BAT_EMERGEN_THR": (F, 0.05), "BAT1_N_CELLS": (I32, 4),
    "SYS_AUTOSTART": (I32, 10040), "SYS_AUTOCONFIG": (I32, 0), "MAV_SYS_ID": (I32, 1),
    "CAL_ACC0_ID": (I32, 1310988), "CAL_GYRO0_ID": (I32, 1310988), "CAL_MAG0_ID": (I32, 197388),
    "SENS_BOARD_ROT": (I32, 0),
}
_ARDUPILOT: dict[str, tuple[ParamType, float]] = {
    "SYSID_THISMAV": (I16, 1), "FRAME_CLASS": (I8, 1), "FRAME_TYPE": (I8, 1), "ARMING_CHECK": (I32, 1),
    "WPNAV_SPEED": (F, 500.0), "WPNAV_SPEED_UP": (F, 250.0), "WPNAV_SPEED_DN": (F, 150.0),
    "WPNAV_RADIUS": (F, 200.0), "PILOT_TKOFF_ALT": (F, 0.0), "GUID_TIMEOUT": (F, 3.0),
    "RTL_ALT": (I32, 1500), "RTL_ALT_FINAL": (I32, 0), "LAND_SPEED": (I16, 50), "DISARM_DELAY": (I8, 10),
    "FS_GCS_ENABLE": (I8, 0), "FS_GCS_TIMEOUT": (F, 5.0), "BATT_MONITOR": (I8, 4),
    "BATT_CAPACITY": (I32, 2000), "BATT_LOW_MAH": (F, 300.0), "BATT_CRT_MAH": (F, 140.0),
    "BATT_FS_LOW_ACT": (I8, 0), "BATT_FS_CRT_ACT": (I8, 1), "WP_YAW_BEHAVIOR": (I8, 2),
}


class ParamError(ValueError):
    """A parameter that does not exist or a value it cannot take."""


@dataclass(frozen=True, slots=True)
class ParamValue:
    """What PARAM_VALUE carries."""

    name: str
    wire_value: float
    param_type: ParamType
    count: int
    index: int


class ParamTable:
    """Live parameter values of one vehicle."""

    def __init__(self, flavor: Flavor, sysid: int, overrides: dict[str, float] | None = None) -> None:
        self.flavor = flavor
        spec = _PX4 if flavor is Flavor.PX4 else _ARDUPILOT
        self._types = {name: t for name, (t, _) in spec.items()}
        self._values = {name: float(v) for name, (_, v) in spec.items()}
        self._names = list(spec)
        self._values["MAV_SYS_ID" if flavor is Flavor.PX4 else "SYSID_THISMAV"] = float(sysid)
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def get(self, name: str) -> float:
        return self._values[name]

    def set(self, name: str, value: float) -> None:
        """Set a value in engineering units (ints as whole numbers)."""
        if name not in self._types:
            raise ParamError(f"unknown parameter {name!r}")
        ptype = self._types[name]
        if not math.isfinite(value):
            raise ParamError(f"{name}: value {value!r} is not finite")
        if ptype.is_int:
            lo, hi = _INT_RANGES[ptype]
            if value != int(value) or not lo <= value <= hi:
                raise ParamError(f"{name}: {value!r} is not a {ptype.name} value")
        self._values[name] = float(value)

    def index_of(self, name: str) -> int:
        return self._names.index(name)

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def param_value(self, name: str) -> ParamValue:
        ptype = self._types[name]
        value = self._values[name]
        if ptype.is_int and self.flavor is Flavor.PX4:
            wire = float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        else:
            wire = value
        return ParamValue(name, wire, ptype, len(self._names), self._names.index(name))

    def decode_wire(self, name: str, wire_value: float, wire_type: int) -> float:
        """Value in engineering units of a PARAM_SET, as this flavour reads it.

        PX4 ints arrive byte-wise whatever the sender claims, except that a REAL32-typed set of an integer
        parameter (MAVProxy does this) is read as a number. ArduPilot matches by name and casts.
        """
        if name not in self._types:
            raise ParamError(f"unknown parameter {name!r}")
        ptype = self._types[name]
        if not ptype.is_int:
            return float(wire_value)
        if self.flavor is Flavor.PX4 and wire_type != ParamType.REAL32:
            return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
        if not math.isfinite(wire_value):
            raise ParamError(f"{name}: value {wire_value!r} is not finite")
        return float(round(wire_value))
