"""The autopilot's parameter table: the real autopilot's whole table (`simvehicle.autopilot.paramdata`: names,
index order, wire types and values as the real SITL booted), with each flavour's wire encoding of integers
(PX4 byte-wise inside the float, ArduPilot a plain cast) and its rules for writes.

The values are live: the autopilot reads takeoff and RTL altitudes, failsafe timeouts, speeds and battery
thresholds from here on every use, so a PARAM_SET changes behaviour immediately. Where skybid boots with a
value other than the real one, `SKYBID_BOOT` says which and why.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from simvehicle.autopilot.paramdata import load_table
from skybid.flavors import Flavor


class ParamType(enum.IntEnum):
    """MAV_PARAM_TYPE (the ones the real tables use)."""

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


class ParamErrorCode(enum.IntEnum):
    """MAV_PARAM_ERROR (development dialect), what PX4 puts in PARAM_ERROR."""

    DOES_NOT_EXIST = 1
    TYPE_MISMATCH = 7


_INT_RANGES = {
    ParamType.UINT8: (0, 255), ParamType.INT8: (-128, 127), ParamType.UINT16: (0, 65535),
    ParamType.INT16: (-32768, 32767), ParamType.UINT32: (0, 2**32 - 1), ParamType.INT32: (-(2**31), 2**31 - 1),
}

#: Values skybid boots with where the real SITL booted with another one, and why.
SKYBID_BOOT: dict[Flavor, dict[str, tuple[float, str]]] = {
    Flavor.PX4: {},
    Flavor.ARDUPILOT: {
        "FRAME_TYPE": (1, "the SITL runs --model + (FRAME_TYPE 0); skybid's quadrotor is an X frame"),
        "BATT_FS_CRT_ACT": (1, "a pack configured for a mission lands at critical; the SITL's 0 flies on empty"),
    },
}
#: The parameter that holds the vehicle's MAVLink system id (ArduCopter 4.7 renamed SYSID_THISMAV).
SYSID_PARAM = {Flavor.PX4: "MAV_SYS_ID", Flavor.ARDUPILOT: "MAV_SYSID"}


class ParamError(ValueError):
    """A parameter that does not exist or a value it cannot take."""

    def __init__(self, message: str, code: ParamErrorCode = ParamErrorCode.DOES_NOT_EXIST) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True, slots=True)
class ParamValue:
    """What PARAM_VALUE carries."""

    name: str
    wire_value: float
    param_type: ParamType
    count: int
    index: int


class ParamTable:
    """Live parameter values of one vehicle, over the real autopilot's table."""

    def __init__(self, flavor: Flavor, sysid: int, overrides: dict[str, float] | None = None) -> None:
        self.flavor = flavor
        real = load_table("px4" if flavor is Flavor.PX4 else "ardupilot")
        self._names = [p.name for p in real]
        self._index = {name: i for i, name in enumerate(self._names)}
        self._types = {p.name: ParamType(int(p.wire_type)) for p in real}
        self._booted = {p.name: p.value for p in real}
        self._values = dict(self._booted)
        for name, (value, _why) in SKYBID_BOOT[flavor].items():
            self._values[name] = float(value)
        self._values[SYSID_PARAM[flavor]] = float(sysid)
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: str) -> bool:
        return name in self._values

    def get(self, name: str) -> float:
        """The value skybid flies with: a NaN that PX4 stores (and serves back) reads as the booted value."""
        v = self._values[name]
        return v if not math.isnan(v) else self._booted[name]

    def type_of(self, name: str) -> ParamType:
        return self._types[name]

    def set(self, name: str, value: float, allow_nan: bool = False) -> None:
        """Set a value in engineering units (ints as whole numbers); ``allow_nan`` for PX4's float writes."""
        if name not in self._types:
            raise ParamError(f"unknown parameter {name!r}")
        ptype = self._types[name]
        if not math.isfinite(value) and not (allow_nan and math.isnan(value) and not ptype.is_int):
            raise ParamError(f"{name}: value {value!r} is not finite")
        if ptype.is_int:
            lo, hi = _INT_RANGES[ptype]
            if value != int(value) or not lo <= value <= hi:
                raise ParamError(f"{name}: {value!r} is not a {ptype.name} value")
        self._values[name] = float(value)

    def index_of(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def param_value(self, name: str) -> ParamValue:
        ptype = self._types[name]
        value = self._values[name]
        if ptype.is_int and self.flavor is Flavor.PX4:
            wire = float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        else:
            wire = value
        return ParamValue(name, wire, ptype, len(self._names), self._index[name])

    def decode_wire(self, name: str, wire_value: float, wire_type: int) -> float:
        """Value in engineering units of a PARAM_SET, as this flavour reads it.

        PX4 reads integers byte-wise whatever integer type the sender claims, and refuses a write whose type
        class differs from the parameter's (REAL32 to an integer or the reverse: PARAM_ERROR TYPE_MISMATCH).
        ArduPilot matches by name and casts whatever the claimed type.
        """
        if name not in self._types:
            raise ParamError(f"unknown parameter {name!r}")
        ptype = self._types[name]
        if self.flavor is Flavor.PX4 and ptype.is_int != (wire_type != ParamType.REAL32):
            raise ParamError(f"{name}: type {wire_type} is not {ptype.name}", ParamErrorCode.TYPE_MISMATCH)
        if not ptype.is_int:
            return float(wire_value)
        if self.flavor is Flavor.PX4:
            return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
        if not math.isfinite(wire_value):
            raise ParamError(f"{name}: value {wire_value!r} is not finite")
        # AP_Param::set_float: 0.01 away from zero, then the C cast truncates (1.5 -> 1, 0.999 -> 1, -1.5 -> -1).
        # (A value off the type's range stays refused by `set`, as skybid did before the MAVProxy suite.)
        return float(math.trunc(wire_value + (0.01 if wire_value >= 0 else -0.01)))
