"""Recording a run to files (adapter): one ``.tlog`` per vehicle, a JSON-lines event log and a ground-truth
trace CSV, all stamped with simulation time.

``.tlog`` is the format MAVProxy and pymavlink's ``mavlogdump.py`` read: each frame preceded by its time as a
big-endian uint64 of microseconds since the Unix epoch; here that is the run's start epoch plus vehicle time.
"""

from __future__ import annotations

import csv
import json
import struct
from pathlib import Path
from typing import IO, Any

from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import Collision, World

TRACE_COLUMNS = ("t_s", "sysid", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad",
                 "yaw_rad", "soc_frac", "current_a", "armed", "mode", "on_ground", "depleted")


class RunRecorder:
    def __init__(self, world: World, servers: list[VehicleServer], epoch_unix_s: float, *,
                 tlog_dir: Path | None = None, events_path: Path | None = None, trace_path: Path | None = None,
                 trace_hz: float = 20.0) -> None:
        self.world = world
        self.epoch_us = int(epoch_unix_s * 1e6)
        self._files: list[IO[Any]] = []
        if tlog_dir is not None:
            tlog_dir.mkdir(parents=True, exist_ok=True)
            for s in servers:
                f = open(tlog_dir / f"vehicle{s.sysid}.tlog", "wb")  # noqa: SIM115 - closed in close()
                self._files.append(f)
                s.recorder = self._tlog_writer(f)
        self._events: IO[str] | None = None
        if events_path is not None:
            self._events = open(events_path, "w")  # noqa: SIM115
            self._files.append(self._events)
        self._trace: Any = None
        if trace_path is not None:
            trace_file = open(trace_path, "w", newline="")  # noqa: SIM115
            self._files.append(trace_file)
            self._trace = csv.writer(trace_file)
            self._trace.writerow(TRACE_COLUMNS)
        self._trace_every = max(1, round(1.0 / (trace_hz * world.config.tick_s)))
        self._depletions_seen = 0

    def _tlog_writer(self, f: IO[bytes]):  # type: ignore[no-untyped-def]
        header = struct.Struct(">Q")
        epoch_us = self.epoch_us

        def write(t_s: float, frame: bytes) -> None:
            f.write(header.pack(epoch_us + int(t_s * 1e6)) + frame)

        return write

    def event(self, name: str, /, **fields: Any) -> None:
        if self._events is not None:
            self._events.write(json.dumps({"t_s": round(self.world.t_s, 3), "event": name, **fields}) + "\n")

    def after_tick(self, collisions: list[Collision]) -> None:
        world = self.world
        for c in collisions:
            self.event("collision", kind=c.kind.value, sysid=c.sysid, other=c.other, value=round(c.value, 4))
        while self._depletions_seen < len(world.depletions):
            _, sysid = world.depletions[self._depletions_seen]
            self._depletions_seen += 1
            self.event("depleted", sysid=sysid)
        if self._trace is not None and world.tick_count % self._trace_every == 0:
            rows = []
            for v in world.vehicles:
                tel = v.telemetry
                assert tel is not None
                ap = v.autopilot
                rows.append((round(tel.t_s, 3), v.sysid, *(round(x, 4) for x in tel.pos_enu_m),
                             *(round(x, 4) for x in tel.vel_enu_m_s), round(tel.roll_rad, 4),
                             round(tel.pitch_rad, 4), round(tel.yaw_rad, 4), round(tel.soc_frac, 5),
                             round(tel.current_a, 3), int(ap.armed), ap.mode.value, int(tel.on_ground),
                             int(tel.depleted)))
            self._trace.writerows(rows)

    def close(self) -> None:
        for f in self._files:
            f.close()
        self._files.clear()
