"""A blocking raw-pymavlink client for the fidelity recorders and comparisons (no MAVSDK, no retries unless a
step asks for them): one connection, a 1 Hz GCS heartbeat while waiting, and "wait for the first message that
matches" with the wall time it took."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("MAVLINK_DIALECT", "all")

from pymavlink import mavutil  # after the environment above: it selects MAVLink 2 and the dialect

GCS_SYSID, GCS_COMPID = 245, 190  # what MAVSDK's GROUND_STATION configuration uses


class UnknownMessage:
    """A MAVLink 2 frame whose id pymavlink's dialect lacks: its id and source, from the header."""

    def __init__(self, frame: bytes) -> None:
        self.frame = frame
        ok = len(frame) >= 10 and frame[0] == 0xFD
        self._src = (frame[5], frame[6]) if ok else (0, 0)
        self._id = int.from_bytes(frame[7:10], "little") if ok else -1

    def get_type(self) -> str:
        return f"UNKNOWN_{self._id}"

    def get_msgId(self) -> int:  # noqa: N802  (pymavlink's message interface)
        return self._id

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._src[0]

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._src[1]


class MavClient:
    def __init__(self, url: str, target_system: int = 1, target_component: int = 1) -> None:
        self.conn: Any = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                                    dialect="all", autoreconnect=False)
        self.conn.mav.robust_parsing = True
        self.mav: Any = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        self._next_hb = 0.0
        self.unknown_ids: set[int] = set()
        self.heartbeat()

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(6, 8, 0, 0, 0)  # GCS, INVALID autopilot
        self._next_hb = time.monotonic() + 1.0

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    def recv_one(self, timeout_s: float) -> Any | None:
        """The next decoded message, or None when ``timeout_s`` passes (heartbeats keep going meanwhile)."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            if now >= self._next_hb:
                self.heartbeat()
            left = min(deadline, self._next_hb) - now
            if left <= 0 and now >= deadline:
                return None
            msg = self.conn.recv_match(blocking=True, timeout=max(0.01, min(left, 0.2)))
            if msg is None:
                if time.monotonic() >= deadline:
                    return None
                continue
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            if kind.startswith("UNKNOWN_"):  # not in pymavlink's dialect (e.g. PROTOCOL_VERSION): kept by id
                msg = UnknownMessage(bytes(msg.data))
                self.unknown_ids.add(msg.get_msgId())
            if msg.get_srcSystem() != self.target_system:
                continue
            return msg

    def wait(self, pred: Callable[[Any], bool], timeout_s: float) -> tuple[Any | None, float]:
        """The first message for which ``pred`` holds, and the wall seconds it took (None, timeout) if none."""
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv_one(left)
            if msg is not None and pred(msg):
                return msg, time.monotonic() - t0
        return None, timeout_s

    def collect(self, pred: Callable[[Any], bool], duration_s: float) -> list[tuple[Any, float]]:
        """Every matching message during ``duration_s``, with its wall offset."""
        t0 = time.monotonic()
        out: list[tuple[Any, float]] = []
        while (left := t0 + duration_s - time.monotonic()) > 0:
            msg = self.recv_one(left)
            if msg is not None and pred(msg):
                out.append((msg, time.monotonic() - t0))
        return out

    def drain(self, duration_s: float = 0.05) -> None:
        self.collect(lambda m: False, duration_s)
