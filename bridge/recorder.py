"""The fleet recorder (adapter): one ``.tlog`` with every vehicle's and ground station's frames on one time
base, plus a JSON-lines log of the fleet's events.

The ``.tlog`` is pymavlink's format (what MAVProxy and QGroundControl write and ``mavlogdump.py`` reads): for
each frame an 8-byte big-endian timestamp in microseconds since the Unix epoch, then the frame exactly as
it travelled (signatures included). Frames are stamped when the bridge received them, so traffic of all
vehicles, targeted and broadcast, and of every ground station interleaves on the bridge's clock (stamps
never decrease). Fleet
events are in the log twice: as the fleet system's STATUSTEXT frames, and in ``<tlog>.events.jsonl``
(``{"t": unix_s, "kind": ..., "text": ..., "drone": ..., ...}``) for tools that do not read MAVLink.
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import IO, Any

from bridge.fleetwatch import FleetEvent

_STAMP = struct.Struct(">Q")
FLUSH_PERIOD_S = 0.5


class Recorder:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.events_path = path.with_name(path.name + ".events.jsonl")
        self._tlog: IO[bytes] = open(path, "ab")  # noqa: SIM115 - closed in close()
        self._events: IO[str] = open(self.events_path, "a")  # noqa: SIM115
        self._last_flush = time.monotonic()
        self.frames = 0
        self._last_us = 0

    def frame(self, unix_s: float, frame: bytes) -> None:
        # Stamps come from two threads (zenoh's for vehicles, the loop's for ground stations): never let the
        # file go back in time by the few microseconds between them.
        stamp_us = max(int(unix_s * 1e6), self._last_us)
        self._last_us = stamp_us
        self._tlog.write(_STAMP.pack(stamp_us) + frame)
        self.frames += 1
        self._maybe_flush()

    def event(self, unix_s: float, ev: FleetEvent) -> None:
        doc: dict[str, Any] = {"t": round(unix_s, 6), "kind": ev.kind, "text": ev.text}
        if ev.drone_id is not None:
            doc["drone"] = ev.drone_id
        doc.update(dict(ev.fields))
        self._events.write(json.dumps(doc) + "\n")
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_PERIOD_S:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        self._tlog.flush()
        self._events.flush()

    def close(self) -> None:
        self.flush()
        self._tlog.close()
        self._events.close()
