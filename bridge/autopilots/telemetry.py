"""Results of a run on real autopilots, measured from their telemetry (pure: rows in, numbers out).

The autopilots know no obstacles and no other drones, and each runs its own clock: separation is measured
between samples of two drones taken at the same wall-clock moment (``wall_s`` of the launcher's ground links,
nearest neighbours within ``max_skew_s``), collisions are contacts in that frame (drone-drone closer than the
sum of their collision radii, a drone inside an obstacle's sphere grown by its radius), and a depleted battery
is a reported 0 % while armed. Positions are the autopilots' own estimates (GLOBAL_POSITION_INT), not ground
truth: PX4's EKF2 fuses a noisy simulated GPS (0.5 m), ArduCopter's a clean one.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from skybid.scenario import Scenario

Vec3 = tuple[float, float, float]
DEFAULT_SKEW_S = 0.1  # wall seconds between a drone's telemetry rows that are interpolated (20 Hz at 1x: 50 ms)


@dataclass(frozen=True, slots=True)
class Row:
    t_s: float  # the drone's own vehicle time
    wall_s: float
    sysid: int
    pos_enu_m: Vec3
    airborne: bool
    soc_frac: float | None
    armed: bool


def rows_from_csv(records: Sequence[Mapping[str, str]]) -> list[Row]:
    """Rows of ``trace.csv`` as written by `bridge.autopilots.ground` (bad rows are skipped)."""
    out = []
    for r in records:
        try:
            out.append(Row(float(r["t_s"]), float(r["wall_s"]), int(r["sysid"]),
                           (float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), r["on_ground"] == "0",
                           float(r["soc_frac"]) if r.get("soc_frac") else None, r.get("armed") == "1"))
        except (KeyError, ValueError):
            continue
    return out


def min_separation(rows: Sequence[Row], max_skew_s: float = DEFAULT_SKEW_S) -> float | None:
    """Smallest distance between two drones, either of them airborne, at one wall-clock moment."""
    by = _by_drone(rows)
    best: float | None = None
    ids = sorted(by)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            for ra, rb in _pairs(by[a], by[b], max_skew_s):
                if ra.airborne or rb.airborne:
                    gap = math.dist(ra.pos_enu_m, rb.pos_enu_m)
                    best = gap if best is None else min(best, gap)
    return best


def collisions(scenario: Scenario, rows: Sequence[Row], max_skew_s: float = DEFAULT_SKEW_S) -> list[dict[str, Any]]:
    """Contacts (module docstring), the first of each kind per drone or pair; radii from the scenario (a point
    mass, radius 0, touches nothing but an obstacle's sphere)."""
    radius = {d.drone_id: d.collision_radius_m or 0.0 for d in scenario.drones}
    by = _by_drone(rows)
    events: list[dict[str, Any]] = []
    for k, series in by.items():
        for o_i, o in enumerate(scenario.obstacles):
            hit = next((r for r in series if r.airborne
                        and math.dist(r.pos_enu_m, o.center_enu_m) < o.radius_m + radius.get(k, 0.0)), None)
            if hit is not None:
                events.append({"event": "collision", "kind": "obstacle", "sysid": k, "obstacle": o_i,
                               "t_s": hit.t_s, "wall_s": hit.wall_s, "pos_enu_m": list(hit.pos_enu_m)})
    ids = sorted(by)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            reach = radius.get(a, 0.0) + radius.get(b, 0.0)
            if reach <= 0:
                continue
            for ra, rb in _pairs(by[a], by[b], max_skew_s):
                if (ra.airborne or rb.airborne) and math.dist(ra.pos_enu_m, rb.pos_enu_m) < reach:
                    events.append({"event": "collision", "kind": "drones", "sysid": a, "other": b, "t_s": ra.t_s,
                                   "wall_s": ra.wall_s, "distance_m": round(math.dist(ra.pos_enu_m, rb.pos_enu_m), 3)})
                    break
    return events


def depletions(rows: Sequence[Row]) -> list[dict[str, Any]]:
    """The first reported empty battery (0 %) while armed, per drone."""
    seen: dict[int, dict[str, Any]] = {}
    for r in rows:
        if r.armed and r.soc_frac is not None and r.soc_frac <= 0.0 and r.sysid not in seen:
            seen[r.sysid] = {"event": "depleted", "sysid": r.sysid, "t_s": r.t_s, "wall_s": r.wall_s}
    return list(seen.values())


def control_timing(onboard_docs: Mapping[int, Mapping[str, Any]]) -> dict[str, Any]:
    """The onboard processes' control timing (``onboard.json`` "control"), per drone and summed: the autopilot
    never waits, so a late or missed answer is a setpoint the vehicle flew without."""
    per = {str(k): dict(doc["control"]) for k, doc in onboard_docs.items() if isinstance(doc.get("control"), dict)}
    total: dict[str, float | int | None] = {key: sum(int(c.get(key, 0)) for c in per.values())
             for key in ("samples", "answers", "late_answers", "missed_samples")}
    total["max_answer_lag_s"] = max((float(c.get("max_answer_lag_s", 0.0)) for c in per.values()), default=0.0)
    answered, late, missed = (int(total[k] or 0) for k in ("answers", "late_answers", "missed_samples"))
    total["late_frac"] = round(late / answered, 5) if answered else None
    total["missed_frac"] = round(missed / (answered + missed), 5) if answered + missed else None
    return {"total": total, "drones": per}


def vehicle_time_span_s(rows: Sequence[Row]) -> dict[int, float]:
    """Vehicle seconds each drone's telemetry covers (ready to stop)."""
    return {k: series[-1].t_s - series[0].t_s for k, series in _by_drone(rows).items() if len(series) > 1}


def _by_drone(rows: Sequence[Row]) -> dict[int, list[Row]]:
    by: dict[int, list[Row]] = {}
    for r in rows:
        by.setdefault(r.sysid, []).append(r)
    for series in by.values():
        series.sort(key=lambda r: r.wall_s)
    return by


def _pairs(a: Sequence[Row], b: Sequence[Row], max_skew_s: float) -> list[tuple[Row, Row]]:
    """Each row of ``a`` with ``b`` at the same wall time: interpolated between the two rows of ``b`` around it
    when they are at most ``max_skew_s`` apart (at a speed-up of 10 a drone covers 30 m per wall second), the
    nearest row when it is within ``max_skew_s``, else none."""
    walls = [r.wall_s for r in b]
    out = []
    for ra in a:
        i = bisect.bisect_left(walls, ra.wall_s)
        if 0 < i < len(b) and walls[i] - walls[i - 1] <= max_skew_s:
            r0, r1 = b[i - 1], b[i]
            span = r1.wall_s - r0.wall_s
            f = (ra.wall_s - r0.wall_s) / span if span > 0 else 0.0
            pos = tuple(p0 + f * (p1 - p0) for p0, p1 in zip(r0.pos_enu_m, r1.pos_enu_m, strict=True))
            out.append((ra, Row(r0.t_s + f * (r1.t_s - r0.t_s), ra.wall_s, r0.sysid, (pos[0], pos[1], pos[2]),
                                r0.airborne or r1.airborne, r1.soc_frac, r1.armed)))
            continue
        near = [j for j in (i - 1, i) if 0 <= j < len(b)]
        if not near:
            continue
        j = min(near, key=lambda j: abs(walls[j] - ra.wall_s))
        if abs(walls[j] - ra.wall_s) <= max_skew_s:
            out.append((ra, b[j]))
    return out
