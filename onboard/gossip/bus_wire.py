"""Shared encoding helpers of the bus schema: the payload envelope and the strict field readers.

Every payload is a msgpack array ``[SCHEMA_VERSION, kind, *fields]`` (:class:`Kind`). Each message family
(`bus_records`, `bus_states`, `bus_progress`, `bus_poses`) encodes its fields with :func:`_p` and decodes
them with the readers here: each checks one field's type, range or length and raises
:class:`BusProtocolError` naming the offending path (``state.closed[2].awards[0].cost_us: expected an integer
>= 0, got -5``). The readers are package-private: only the ``bus_*`` modules use them.
"""

from __future__ import annotations

import enum
import math
import re
from itertools import pairwise
from typing import NoReturn

from onboard.allocation.instance import Point3
from onboard.allocation.messages import RemoteProtocolError

SCHEMA_VERSION = 2
"""Wire schema version carried as the first element of every payload."""

MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
"""Payloads larger than this are rejected before unpacking."""

_MAX_LIST = 1 << 20
_I64_MIN, _I64_MAX = -(1 << 63), (1 << 63) - 1
_U31_MAX = (1 << 31) - 1
_FLOAT_INT_MAX = 1 << 53
_DIGEST_RE = re.compile(r"[0-9a-f]{32}")


class BusProtocolError(RemoteProtocolError):
    """A payload or key that is not a valid skybid bus message (malformed, foreign or inconsistent)."""


class Kind(enum.IntEnum):
    """Second element of every payload."""

    STATE = 1
    EPOCH = 2
    PROGRESS = 3
    TASKS = 4
    SNAPSHOT = 5
    POSE = 6


def _p(point: Point3) -> list[float]:
    return [float(point[0]), float(point[1]), float(point[2])]


def _describe(value: object) -> str:
    if isinstance(value, bytes):
        text = f"bytes[{len(value)}]"
    elif isinstance(value, list):
        text = f"a list of {len(value)}"
    elif isinstance(value, dict):
        text = "a map"
    else:
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _fail(where: str, expected: str, value: object) -> NoReturn:
    raise BusProtocolError(f"{where}: expected {expected}, got {_describe(value)}")


def _list(value: object, where: str, length: int | None = None, max_len: int = _MAX_LIST) -> list[object]:
    if not isinstance(value, list):
        _fail(where, "a list" if length is None else f"a list of {length}", value)
    if length is not None and len(value) != length:
        _fail(where, f"a list of {length}", value)
    if len(value) > max_len:
        _fail(where, f"at most {max_len} items", value)
    return value


def _int(value: object, where: str, lo: int = _I64_MIN, hi: int = _I64_MAX) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(where, "an integer", value)
    if not lo <= value <= hi:
        if lo == 0 and hi == _I64_MAX:
            _fail(where, "an integer >= 0", value)
        _fail(where, f"an integer in {lo}..{hi}", value)
    return value


def _nat(value: object, where: str) -> int:
    return _int(value, where, 0, _I64_MAX)


def _drone_id(value: object, where: str) -> int:
    return _int(value, where, 0, _U31_MAX)


def _float(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        _fail(where, "a number", value)
    if isinstance(value, int) and abs(value) > _FLOAT_INT_MAX:
        _fail(where, "a number of at most 2**53 in magnitude", value)
    number = float(value)
    if not math.isfinite(number):
        _fail(where, "a finite number", value)
    return number


def _bool(value: object, where: str) -> bool:
    if not isinstance(value, bool):
        _fail(where, "true or false", value)
    return value


def _str(value: object, where: str, max_len: int = 256) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        _fail(where, f"a string of at most {max_len} characters", value)
    return value


def _digest(value: object, where: str) -> str:
    if not isinstance(value, str) or not _DIGEST_RE.fullmatch(value):
        _fail(where, "32 lowercase hex characters", value)
    return value


def _point(value: object, where: str) -> Point3:
    x, y, z = _list(value, where, 3)
    return (_float(x, f"{where}[0]"), _float(y, f"{where}[1]"), _float(z, f"{where}[2]"))


def _ids(value: object, where: str) -> tuple[int, ...]:
    """A strictly increasing list of int64 ids."""
    out = tuple(_int(v, f"{where}[{k}]") for k, v in enumerate(_list(value, where)))
    if any(a >= b for a, b in pairwise(out)):
        raise BusProtocolError(f"{where}: ids must be strictly increasing")
    return out
