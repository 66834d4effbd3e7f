"""The invariants of a run's result.json (pure): fields that describe the same thing must agree.

`inconsistencies` returns one sentence per broken invariant (none for a consistent result). The tests run
it on every shipped scenario's result, so a new field that contradicts another is caught where it is made.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

_SLACK_S = 0.011  # one 10 ms tick of rounding between fields computed from different logs


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) else None


def inconsistencies(result: Mapping[str, Any]) -> list[str]:
    out: list[str] = []
    sim_s, wall_s, rtf = _num(result.get("sim_time_s")), _num(result.get("wall_time_s")), _num(
        result.get("real_time_factor"))
    if sim_s is not None and wall_s and rtf is not None and abs(rtf - sim_s / wall_s) > 0.01 * rtf + 0.01:
        out.append(f"real_time_factor {rtf} is not sim_time_s / wall_time_s = {sim_s / wall_s:.2f}")
    if result.get("collisions") != len(result.get("collision_events", [])):
        out.append("collisions does not count collision_events")
    if result.get("completed") and not result.get("mission_completed"):
        out.append("completed without mission_completed")
    if "waypoints" in result:
        out += _waypoint_run(result)
    return out


def _waypoint_run(result: Mapping[str, Any]) -> list[str]:
    out: list[str] = []
    waypoints: Sequence[Mapping[str, Any]] = result["waypoints"]
    drones: Sequence[Mapping[str, Any]] = result.get("drones", [])
    visited_by_drone = {d["id"]: list(d.get("visited", [])) for d in drones}
    times = []
    for w in waypoints:
        by, at = w.get("visited_by"), _num(w.get("visited_at_s"))
        if (by is None) != (at is None):
            out.append(f"waypoint {w['id']}: visited_by and visited_at_s disagree")
        if by is not None:
            if by not in w.get("visitors", []):
                out.append(f"waypoint {w['id']}: visited_by {by} is not among its visitors")
            if w["id"] not in visited_by_drone.get(by, []):
                out.append(f"waypoint {w['id']}: drone {by} visited it but does not list it")
        if at is not None:
            times.append(at)
            if at < -_SLACK_S:
                out.append(f"waypoint {w['id']}: visited before the first take-off")
    all_visited = bool(waypoints) and all(w.get("visited_by") is not None for w in waypoints)
    if result.get("mission_completed") and not all_visited:
        out.append("mission_completed with waypoints not visited")
    completion = _num(result.get("completion_time_s"))
    if all_visited and times and (completion is None or abs(completion - max(times)) > _SLACK_S):
        out.append(f"completion_time_s {completion} is not the last visit {max(times)}")
    landed = _num(result.get("all_landed_s"))
    if completion is not None and landed is not None and landed + _SLACK_S < completion:
        out.append(f"all_landed_s {landed} is before completion_time_s {completion}")
    depleted = sum(1 for d in drones if d.get("depleted"))
    if result.get("depleted") != depleted:
        out.append(f"depleted {result.get('depleted')} does not count the {depleted} depleted drones")
    for d in drones:
        out += _drone(d, landed)
    return out


def _drone(d: Mapping[str, Any], all_landed_s: float | None) -> list[str]:
    out: list[str] = []
    who = f"drone {d['id']}"
    returns: Sequence[Mapping[str, Any]] = d.get("returns", [])
    battery = [r for r in returns if r.get("reason") == "battery"]
    if d.get("returns_to_base") != len(battery):
        out.append(f"{who}: returns_to_base {d.get('returns_to_base')} but {len(battery)} battery returns")
    if list(d.get("soc_at_returns", [])) != [r.get("soc") for r in battery]:
        out.append(f"{who}: soc_at_returns {d.get('soc_at_returns')} is not the charge at its battery returns")
    at = [_num(r.get("at_s")) for r in returns]
    if any(a is None for a in at) or at != sorted(at):  # type: ignore[type-var]
        out.append(f"{who}: returns are not in time order")
    elif at and all_landed_s is not None and (at[-1] or 0.0) > all_landed_s + _SLACK_S:
        out.append(f"{who}: a return after every drone had landed")
    lo, final = _num(d.get("min_soc")), _num(d.get("final_soc"))
    if lo is not None and final is not None and final + 1e-4 < lo:
        out.append(f"{who}: final_soc {final} below min_soc {lo}")
    for r in returns:
        soc = _num(r.get("soc"))
        if soc is None or not 0.0 <= soc <= 1.0 + 1e-6:
            out.append(f"{who}: charge {r.get('soc')} at a return is not a fraction")
    if len(set(d.get("visited", []))) != len(d.get("visited", [])):
        out.append(f"{who}: lists a waypoint twice")
    return out
