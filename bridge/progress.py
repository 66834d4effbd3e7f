"""The live progress line of ``skybid run`` (adapter: prints): one status line whenever something changes, from
the drones' event lines; their 1 Hz ``status`` lines keep each drone's state and charge current."""

from __future__ import annotations

import contextlib
from typing import ClassVar

from skybid.scenario import Scenario


class Progress:
    """Live progress of a run from the drones' event lines: one status line whenever something changes."""

    _PHASES: ClassVar[dict[str, str]] = {
        "ready": "ready", "takeoff_done": "flying", "return": "returning", "landed": "landed",
        "charging": "charging", "rejoin": "ready", "finished": "finished", "failed": "FAILED",
        "fault_kill": "KILLED", "takeover": "yielded", "idle": "idle", "new_tasks": "ready"}
    _STATUS: ClassVar[dict[str, str]] = {  # onboard.mission.phases.Phase values
        "preflight": "ready", "flying": "flying", "returning": "returning", "landing": "landing",
        "charging": "charging", "finished": "idle"}

    def __init__(self, scenario: Scenario) -> None:
        self.total = len(scenario.mission.waypoints)
        self.visited: set[int] = set()
        self.phase = {d.drone_id: "starting" for d in scenario.drones}
        self.soc: dict[int, str] = {}
        self.t_s = 0.0

    def __call__(self, line: str) -> None:
        fields = dict(part.split("=", 1) for part in line.split() if "=" in part)
        try:
            drone = int(fields.get("drone", "0"))
            self.t_s = max(self.t_s, float(fields.get("t", self.t_s)))
        except ValueError:
            print(line, flush=True)
            return
        event = fields.get("event", "")
        if event == "status":  # the drone's phase and charge, once a second of vehicle time: no line of its own
            self.phase[drone] = self._STATUS.get(fields.get("phase", ""), self.phase.get(drone, "?"))
        if event == "visited":
            self.visited.add(int(fields.get("waypoint", "-1")))
        if "soc" in fields:
            with contextlib.suppress(ValueError):  # a malformed charge is no charge: the line is still shown
                self.soc[drone] = f"{float(fields['soc']) * 100:.0f}%"
        if event in self._PHASES and drone in self.phase:
            self.phase[drone] = self._PHASES[event]
        if event in ("visited", "return", "released", "landed", "charging", "rejoin", "finished", "failed",
                     "takeoff_done", "assignment", "fault_kill", "failsafe_resume", "resumed", "takeover", "idle",
                     "new_tasks"):
            drones = "  ".join(f"drone {d}: {p}{' ' + self.soc[d] if d in self.soc else ''}"
                               for d, p in sorted(self.phase.items()))
            waypoints = f"visited {len(self.visited)}/{self.total}  " if self.total else ""
            print(f"[t={self.t_s:7.2f} s] {waypoints}{drones}   <- {line.split('event=', 1)[-1]}", flush=True)
