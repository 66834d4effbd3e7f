"""What ``skybid run --autopilot`` adds to a run (`bridge.launcher`): the autopilot chosen up front (binary,
speed-up), the onboard processes' extra arguments, the run's time budget, and the results measured from
telemetry instead of a simulator's ground truth."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skybid.scenario import Scenario

from . import telemetry
from .plan import auto_speedup
from .sitl import AutopilotError, AutopilotKind, find_binary


@dataclass(frozen=True, slots=True)
class AutopilotSetup:
    kind: AutopilotKind
    binary: Path
    speedup: float
    speedup_auto: bool


def resolve(kind_name: str, binary: str | None, speedup: float | None, drones: int,
            environ: Mapping[str, str] | None = None) -> AutopilotSetup:
    """The autopilot, its binary and the speed-up (automatic unless given). Raises `AutopilotError`."""
    try:
        kind = AutopilotKind(kind_name)
    except ValueError:
        raise AutopilotError(f"unknown autopilot {kind_name!r} (px4 or arducopter)") from None
    if speedup is not None and not speedup > 0:
        raise AutopilotError(f"--speedup must be positive, got {speedup:g}")
    path = find_binary(kind, binary, environ)
    chosen = speedup if speedup is not None else auto_speedup(kind, drones, os.cpu_count() or 1)
    return AutopilotSetup(kind, path, float(chosen), speedup is None)


def onboard_args(setup: AutopilotSetup) -> list[str]:
    """Each onboard process flies in the scenario's frame: its vehicle's home (= its base) maps into it."""
    return ["--origin", "scenario"]


def budget_s(setup: AutopilotSetup, time_limit_s: float) -> float:
    """Wall seconds a run may take: the mission's limit at a fifth of the speed-up asked for (the autopilots
    reach less on shared cores), plus boot and shutdown."""
    return time_limit_s / max(1.0, 0.2 * setup.speedup) + 180.0


@dataclass(frozen=True, slots=True)
class TelemetryResult:
    collisions: list[dict[str, Any]]
    depleted: list[dict[str, Any]]
    min_separation_m: float | None
    summary: dict[str, Any]


def telemetry_result(setup: AutopilotSetup, scenario: Scenario, out: Path,
                     trace: Sequence[Mapping[str, str]]) -> TelemetryResult:
    rows = telemetry.rows_from_csv(trace)
    docs = {}
    for d in scenario.drones:
        path = out / f"drone{d.drone_id}" / "onboard.json"
        if path.exists():
            try:
                docs[d.drone_id] = json.loads(path.read_text())
            except json.JSONDecodeError:
                continue
    started: dict[str, Any] = {}
    if (out / "autopilots.json").exists():
        started = json.loads((out / "autopilots.json").read_text())
    link_lost = 0
    for d in scenario.drones:
        events = out / f"drone{d.drone_id}" / "events.jsonl"
        if events.exists():
            link_lost += sum('"link_lost"' in line for line in events.read_text().splitlines())
    control = telemetry.control_timing(docs)
    span = telemetry.vehicle_time_span_s(rows)
    for k, c in control["drones"].items():  # answers per second of the vehicle's time: the control rate flown
        c["answer_rate_hz"] = round(c.get("answers", 0) / span[int(k)], 2) if span.get(int(k)) else None
    summary = {"kind": setup.kind.value, "binary": str(setup.binary), "speedup": setup.speedup,
               "speedup_auto": setup.speedup_auto, "control": control,
               "link_lost_events": link_lost, "vehicles": started.get("vehicles", []),
               "positions": "autopilot estimates (GLOBAL_POSITION_INT), wall-time aligned"}
    return TelemetryResult(telemetry.collisions(scenario, rows), telemetry.depletions(rows),
                           telemetry.min_separation(rows), summary)
