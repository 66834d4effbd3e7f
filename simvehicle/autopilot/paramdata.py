"""The real autopilots' full parameter tables, as frozen records (issue #16, deliverable 2).

The tables are data recorded from the real SITL builds by ``python -m tests.fidelity.record_params``:
``data/px4_params.json.gz`` (PX4 SIH: what it serves over PARAM_REQUEST_LIST, joined with the build's
parameter metadata) and ``data/arducopter_params.json.gz`` (ArduCopter SITL with copter.parm: what it serves,
with ranges/units from ArduPilot's @Param documentation). Each record has the real wire type (PARAM_VALUE
param_type), the value as the real autopilot booted, and the documented default, range, units and flags where
known. ``parse_table`` is pure (bytes in, table out); ``load_table`` reads the packaged file once.
"""

from __future__ import annotations

import enum
import functools
import gzip
import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

__all__ = ["TABLE_FILES", "ParamDataError", "ParamRecord", "ParamTable", "WireType", "load_table", "parse_table"]

#: skybid flavour → packaged data file
TABLE_FILES: Mapping[str, str] = {"px4": "px4_params.json.gz", "ardupilot": "arducopter_params.json.gz"}


class ParamDataError(ValueError):
    """A parameter data file that is not a valid table."""


class WireType(enum.IntEnum):
    """MAV_PARAM_TYPE: the param_type a real autopilot puts in PARAM_VALUE."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    UINT64 = 7
    INT64 = 8
    REAL32 = 9
    REAL64 = 10

    @property
    def is_integer(self) -> bool:
        return self not in (WireType.REAL32, WireType.REAL64)

    @property
    def int_bounds(self) -> tuple[int, int] | None:
        """The representable range of an integer type (None for floats)."""
        return _INT_BOUNDS.get(self)


_INT_BOUNDS = {WireType.UINT8: (0, 2**8 - 1), WireType.INT8: (-(2**7), 2**7 - 1),
               WireType.UINT16: (0, 2**16 - 1), WireType.INT16: (-(2**15), 2**15 - 1),
               WireType.UINT32: (0, 2**32 - 1), WireType.INT32: (-(2**31), 2**31 - 1),
               WireType.UINT64: (0, 2**64 - 1), WireType.INT64: (-(2**63), 2**63 - 1)}


@dataclass(frozen=True, slots=True)
class ParamRecord:
    name: str
    index: int  # position in the real autopilot's PARAM_REQUEST_LIST answer
    wire_type: WireType
    value: float  # as the real autopilot booted (integral for integer types)
    default: float | None = None  # documented default (PX4 metadata); None where undocumented
    min: float | None = None
    max: float | None = None
    units: str | None = None
    desc: str = ""
    values: tuple[int, ...] = ()  # documented enumeration, empty when the value is free
    read_only: bool = False
    reboot_required: bool = False
    volatile: bool = False

    def in_range(self, value: float) -> bool:
        """Within the documented min/max and, for integer types, integral and representable."""
        if not math.isfinite(value):
            return False
        bounds = self.wire_type.int_bounds
        if bounds is not None and (value != int(value) or not bounds[0] <= value <= bounds[1]):
            return False
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


@dataclass(frozen=True, slots=True)
class ParamTable:
    autopilot: str  # "PX4" | "ArduCopter"
    version: str
    encoding: str  # integer encoding in PARAM_VALUE: "bytewise" (PX4) or "c_cast" (ArduPilot)
    params: tuple[ParamRecord, ...]
    _by_name: Mapping[str, ParamRecord] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name = {p.name: p for p in self.params}
        if len(by_name) != len(self.params):
            raise ParamDataError(f"{self.autopilot}: duplicate parameter names")
        object.__setattr__(self, "_by_name", by_name)

    def __len__(self) -> int:
        return len(self.params)

    def __iter__(self) -> Iterator[ParamRecord]:
        return iter(self.params)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def get(self, name: str) -> ParamRecord | None:
        return self._by_name.get(name)

    def __getitem__(self, name: str) -> ParamRecord:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"{self.autopilot} has no parameter {name!r}") from None


def _opt_float(entry: Mapping[str, Any], key: str) -> float | None:
    v = entry.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ParamDataError(f"{entry.get('name')}: {key} is not a number: {v!r}")
    return float(v)


def _record(entry: Any) -> ParamRecord:
    if not isinstance(entry, dict):
        raise ParamDataError(f"parameter entry is not an object: {entry!r}")
    name, index, wire = entry.get("name"), entry.get("index"), entry.get("wire_type")
    if not isinstance(name, str) or not 0 < len(name) <= 16:
        raise ParamDataError(f"bad parameter name {name!r} (1-16 characters)")
    if not isinstance(index, int) or isinstance(index, bool) or index < 0:
        raise ParamDataError(f"{name}: bad index {index!r}")
    try:
        wire_type = WireType(int(wire)) if isinstance(wire, int) else WireType(-1)
    except ValueError:
        raise ParamDataError(f"{name}: unknown wire type {wire!r}") from None
    value = _opt_float(entry, "value")
    if value is None:
        raise ParamDataError(f"{name}: no value")
    values = entry.get("values", [])
    if not isinstance(values, list) or not all(isinstance(v, int) for v in values):
        raise ParamDataError(f"{name}: values must be a list of integers")
    units = entry.get("units")
    return ParamRecord(name=name, index=index, wire_type=wire_type, value=value,
                       default=_opt_float(entry, "default"), min=_opt_float(entry, "min"),
                       max=_opt_float(entry, "max"), units=str(units) if units else None,
                       desc=str(entry.get("desc", "")), values=tuple(values),
                       read_only=bool(entry.get("read_only", False)),
                       reboot_required=bool(entry.get("reboot_required", False)),
                       volatile=bool(entry.get("volatile", False)))


def parse_table(raw: bytes) -> ParamTable:
    """A table from the bytes of a data file (gzip-compressed or plain JSON)."""
    try:
        text = gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw
        doc = json.loads(text)
    except (OSError, EOFError, ValueError) as e:
        raise ParamDataError(f"not a parameter table: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("params"), list):
        raise ParamDataError("not a parameter table: no 'params' list")
    encoding = doc.get("encoding")
    if encoding not in ("bytewise", "c_cast"):
        raise ParamDataError(f"unknown integer encoding {encoding!r}")
    params = tuple(sorted((_record(e) for e in doc["params"]), key=lambda p: p.index))
    if [p.index for p in params] != list(range(len(params))):
        raise ParamDataError("parameter indices are not 0..n-1")
    return ParamTable(autopilot=str(doc.get("autopilot", "")), version=str(doc.get("version", "")),
                      encoding=encoding, params=params)


@functools.cache
def load_table(flavor: str) -> ParamTable:
    """The packaged table of a skybid flavour ("px4" or "ardupilot"), read once."""
    try:
        filename = TABLE_FILES[flavor]
    except KeyError:
        raise ValueError(f"no parameter table for flavour {flavor!r} (have {sorted(TABLE_FILES)})") from None
    return parse_table(resources.files("simvehicle").joinpath("data", filename).read_bytes())
