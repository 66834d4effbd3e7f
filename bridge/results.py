"""What a run leaves behind, turned into ``result.json`` and plots (adapter: reads the run folder, writes plots).

`collect` reads the world's trace and events, every drone's events and summary (``onboard.json``) and, for
real autopilots, their telemetry, and derives the run's figures: completion, visits, returns, separation,
clearance, collisions, consensus (the invariants they keep are checked by `bridge.resultcheck`).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge import metrics
from skybid.scenario import ControllerKind, MissionKind, Scenario

if TYPE_CHECKING:
    from bridge.autopilots.launch import AutopilotSetup


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def _bridge_fault_result(kill_at_s: float, out: Path) -> dict[str, Any]:
    """What became of the bridge crash: when it died (vehicle time), and whether a new bridge came up and
    learnt the fleet from the drones' snapshots (its fleet events marked "(history)")."""
    def text(name: str) -> str:
        path = out / name
        return path.read_text(errors="replace") if path.exists() else ""

    killed = [line for line in text("bridge.log").splitlines() if "event=fault_kill" in line]
    fields = dict(part.split("=", 1) for part in killed[0].split() if "=" in part) if killed else {}
    second = text("bridge-2.log")
    return {"kill_at_s": kill_at_s, "killed_at_s": float(fields["t"]) if "t" in fields else None,
            "restarted": (out / "bridge-2.log").exists(), "resynced": "(history)" in second}


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, 4)


def collect(scenario: Scenario, out: Path, controller: ControllerKind, codes: dict[int, int],
            wall_s: float, autopilot: AutopilotSetup | None = None) -> dict[str, Any]:
    sim_events = _read_jsonl(out / "sim_events.jsonl")
    collisions = [e for e in sim_events if e.get("event") == "collision"]
    depleted = [e for e in sim_events if e.get("event") == "depleted"]
    trace = _read_csv(out / "trace.csv")
    measured = None
    if autopilot is not None:  # no simulator: contacts, depletions and separation from the autopilots' telemetry
        from bridge.autopilots.launch import telemetry_result

        measured = telemetry_result(autopilot, scenario, out, trace)
        collisions, depleted = measured.collisions, measured.depleted
    # Vehicle time of the last thing any drone did (the world free-runs a little while it is being stopped).
    drone_events = [e for d in scenario.drones for e in _read_jsonl(out / f"drone{d.drone_id}" / "events.jsonl")]
    sim_s = max((float(e["t_s"]) for e in drone_events if e.get("t_s") is not None), default=0.0)
    obstacles = [(o.center_enu_m, o.radius_m) for o in scenario.obstacles]
    result: dict[str, Any] = {
        "scenario": scenario.name, "seed": scenario.seed, "controller": controller.value,
        "rebid": scenario.mission.rebid,
        "exit_codes": {str(k): v for k, v in codes.items()},
        "collisions": len(collisions), "collision_events": collisions, "depleted": len(depleted),
        "wall_time_s": round(wall_s, 3), "sim_time_s": round(sim_s, 3),
        "real_time_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
        "out_dir": str(out),
    }
    mavlink = [e for e in sim_events if e.get("event") == "mavlink"]
    if mavlink:
        result["mavlink"] = mavlink[-1].get("vehicles", {})  # the vehicles' codec counters (rejected by cause)
    # Drones a [faults] failure takes out are not expected to finish; a motors_off vehicle's fall is expected.
    failed = {f.drone_id: f for f in scenario.faults.failures}
    if scenario.faults.active:
        link = [e for e in sim_events if e.get("event") == "link_faults"]
        result["faults"] = {"failures": [{"drone": f.drone_id, "at_s": f.at_s, "kind": f.kind.value}
                                         for f in failed.values()],
                            "link": link[-1].get("vehicles", {}) if link else {}}
        expected = [c for c in collisions if c.get("sysid") in failed
                    and float(c.get("t_s", 0.0)) >= failed[c["sysid"]].at_s]  # e.g. a motors_off vehicle's fall
        collisions = [c for c in collisions if c not in expected]
        result["faults"]["expected_collisions"] = expected
        if scenario.faults.bridge is not None:
            result["faults"]["bridge"] = _bridge_fault_result(scenario.faults.bridge.kill_at_s, out)
        result["collisions"], result["collision_events"] = len(collisions), collisions
    if scenario.mission.kind is MissionKind.CIRCLE:
        result.update(_circle_result(scenario, out, obstacles))
    else:
        result.update(_waypoint_result(scenario, out, obstacles, trace, drone_events, set(failed)))
    if measured is not None:
        result["min_separation_m"] = _finite(measured.min_separation_m)
        result["autopilot"] = measured.summary
    result["completed"] = bool(all(c == 0 for d, c in codes.items() if d not in failed)
                               and result.get("mission_completed", False) and not collisions and not depleted)
    return result


def _waypoint_result(scenario: Scenario, out: Path, obstacles: list[tuple[metrics.Vec3, float]],
                     trace: list[dict[str, str]], drone_events: list[dict[str, Any]],
                     failed: Collection[int] = ()) -> dict[str, Any]:
    onboard = {}
    for d in scenario.drones:
        path = out / f"drone{d.drone_id}" / "onboard.json"
        onboard[d.drone_id] = json.loads(path.read_text()) if path.exists() else {}
        if not onboard[d.drone_id]:  # killed before it could write its summary: its visits are in its events
            where = {w.waypoint_id: list(w.pos_enu_m) for w in scenario.mission.waypoints}
            onboard[d.drone_id] = {"visits": [
                {"id": e["waypoint"], "t_s": e["t_s"], "position": where.get(e["waypoint"], [0.0, 0.0, 0.0])}
                for e in drone_events if e.get("drone") == d.drone_id and e.get("event") == "visited"]}
    starts = [e["t_s"] for e in drone_events if e.get("event") == "takeoff_done" and e.get("t_s") is not None]
    t0 = min(starts) if starts else 0.0
    visits: dict[int, tuple[int, float]] = {}
    for drone_id, doc in onboard.items():
        for v in doc.get("visits", []):
            if v["id"] not in visits or v["t_s"] < visits[v["id"]][1]:
                visits[v["id"]] = (drone_id, v["t_s"])
    waypoints: list[dict[str, Any]] = [{"id": w.waypoint_id, "position": list(w.pos_enu_m),
                  "visited_by": visits[w.waypoint_id][0] if w.waypoint_id in visits else None,
                  "visited_at_s": round(visits[w.waypoint_id][1] - t0, 3) if w.waypoint_id in visits else None,
                  # drones that flew through it (more than one: visited twice, e.g. across a partition)
                  "visitors": sorted(k for k, doc in onboard.items()
                                     if any(v["id"] == w.waypoint_id for v in doc.get("visits", [])))}
                 for w in scenario.mission.waypoints]
    # Waypoints a ground station added through the bridge (ids from 1001): where the drone that visited it was.
    scenario_ids = {w.waypoint_id for w in scenario.mission.waypoints}
    for wid in sorted(set(visits) - scenario_ids):
        by, at = visits[wid]
        where = next(v["position"] for v in onboard[by].get("visits", []) if v["id"] == wid)
        waypoints.append({"id": wid, "position": where, "visited_by": by, "visited_at_s": round(at - t0, 3),
                          "visitors": sorted(k for k, doc in onboard.items()
                                             if any(v["id"] == wid for v in doc.get("visits", []))),
                          "source": "ground"})
    all_visited = all(w["visited_by"] is not None for w in waypoints)
    landed = _last_landings(drone_events, failed)
    finished = {e["drone"] for e in drone_events if e.get("event") == "finished"}
    # Ground truth from the simulator's trace.
    by_drone: dict[int, list[dict[str, str]]] = {}
    for row in trace:
        by_drone.setdefault(int(row["sysid"]), []).append(row)
    pos = {k: [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in rows] for k, rows in by_drone.items()}
    airborne = {k: [r["on_ground"] == "0" for r in rows] for k, rows in by_drone.items()}
    min_sep = None
    ids = sorted(pos)
    for a_i, a in enumerate(ids):
        for b in ids[a_i + 1:]:
            for pa, pb, fa, fb in zip(pos[a], pos[b], airborne[a], airborne[b], strict=False):
                if fa or fb:
                    gap = math.dist(pa, pb)
                    min_sep = gap if min_sep is None else min(min_sep, gap)
    clear = metrics.clearance([p for k in ids for p in pos[k]], obstacles)
    drones = []
    for d in scenario.drones:
        doc = onboard.get(d.drone_id, {})
        socs = [float(r["soc_frac"]) for r in by_drone.get(d.drone_id, [])]
        returns = [{"at_s": round(r["t_s"] - t0, 3), "soc": round(r["charge_ah"] / d.battery_capacity_ah, 4),
                    "reason": r["reason"]} for r in doc.get("returns", [])]
        battery = [r for r in returns if r["reason"] == "battery"]
        drones.append({
            "id": d.drone_id, "visited": doc.get("visited", []),
            # Returns to recharge (the paper's count) and the charge at each; `returns` lists every flight home
            # (route done too) with its time from the first take-off, as visited_at_s.
            "returns_to_base": len(battery), "soc_at_returns": [r["soc"] for r in battery], "returns": returns,
            "min_soc": round(min(socs), 4) if socs else None, "final_soc": round(socs[-1], 4) if socs else None,
            "depleted": any(r["depleted"] == "1" for r in by_drone.get(d.drone_id, [])),
        })
    # A drone a [faults] failure killed wrote no summary: the others' agreement is what is asked of them.
    consensus = [doc.get("consensus", {}) for k, doc in onboard.items() if k not in failed]
    disagreed = disagreeing_epochs(drone_events)
    last_visit = max((v[1] for v in visits.values()), default=None)
    _waypoint_plots(scenario, out, pos, by_drone, obstacles, onboard, t0, drone_events)
    return {
        "mission_completed": all_visited and finished >= {d.drone_id for d in scenario.drones} - set(failed),
        "completion_time_s": round(last_visit - t0, 3) if all_visited and last_visit is not None else None,
        "all_landed_s": round(max(landed) - t0, 3) if landed else None,
        "min_obstacle_clearance_m": _finite(clear), "min_separation_m": _finite(min_sep),
        "assignment_agreed": (all(c.get("epochs", 0) >= 1 for c in consensus) and bool(consensus)
                              and not disagreed),
        "waypoints": waypoints, "drones": drones,
        "consensus": {"epochs": max((c.get("epochs", 0) for c in consensus), default=0),
                      "messages": sum(c.get("published", 0) for c in consensus),
                      "malformed": sum(c.get("malformed", 0) for c in consensus),
                      "refused_links": sum(c.get("refused_links", 0) for c in consensus),
                      "disagreed_epochs": disagreed},
    }


def _last_landings(drone_events: Sequence[Mapping[str, Any]], failed: Collection[int] = ()) -> list[float]:
    """Each drone's last landing, unless it took off again after it (a run stopped with a drone in the air
    has not "all landed"): an empty list then. Drones a [faults] failure took out are not waited for."""
    last: dict[int, tuple[str, float]] = {}
    for e in drone_events:
        if e.get("drone") in failed:
            continue
        if e.get("event") in ("takeoff_done", "landed") and e.get("t_s") is not None:
            last[int(e["drone"])] = (str(e["event"]), float(e["t_s"]))
    if any(kind != "landed" for kind, _ in last.values()):
        return []
    return [t for _, t in last.values()]


def disagreeing_epochs(drone_events: Sequence[Mapping[str, Any]]) -> list[int]:
    """Epochs for which the drones' logged assignment hashes differ (each drone logs the assignment it flies
    for every epoch it adopts): an agreement is only an agreement if everyone flies the same one."""
    hashes: dict[int, set[str]] = {}
    for e in drone_events:
        if e.get("event") == "assignment" and isinstance(e.get("epoch"), int) and isinstance(e.get("hash"), str):
            hashes.setdefault(e["epoch"], set()).add(e["hash"])
    return sorted(epoch for epoch, seen in hashes.items() if len(seen) > 1)


def _waypoint_plots(scenario: Scenario, out: Path, pos: Mapping[int, Sequence[metrics.Vec3]],
                    by_drone: dict[int, list[dict[str, str]]], obstacles: list[tuple[metrics.Vec3, float]],
                    onboard: dict[int, dict[str, Any]], t0: float, drone_events: list[dict[str, Any]]) -> None:
    wps = [w.pos_enu_m for w in scenario.mission.waypoints]
    returns: dict[str, list[metrics.Vec3]] = {}
    for k, doc in onboard.items():
        battery_returns = [r for r in doc.get("returns", []) if r["reason"] == "battery"]
        if battery_returns and "return_positions" in doc:
            returns[f"return drone {k}"] = [tuple(p) for p in doc["return_positions"]]
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.trajectory_plots(out, {f"drone {k}": p for k, p in pos.items()}, obstacles, waypoints=wps,
                           marks=returns, title=scenario.name)
    soc_series = {f"drone {k}": ([float(r["t_s"]) - t0 for r in rows], [float(r["soc_frac"]) for r in rows])
                  for k, rows in by_drone.items()}
    moments = [(r["t_s"] - t0, f"drone {k} returns ({r['reason']})") for k, doc in onboard.items()
               for r in doc.get("returns", [])]
    plots.time_plot(out / "charge.png", soc_series, "state of charge", f"{scenario.name}: charge", vlines=moments)
    _assignment_and_objective_plots(scenario, out, by_drone, obstacles, onboard, t0, drone_events)
    if obstacles:
        dist = {f"drone {k}": ([float(r["t_s"]) - t0 for r in rows],
                               [min(math.dist((float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), c) - rad
                                    for c, rad in obstacles) for r in rows]) for k, rows in by_drone.items()}
        plots.time_plot(out / "obstacle_distance.png", dist, "distance to obstacle surface [m]",
                        f"{scenario.name}: distance to obstacles")


def _assignment_and_objective_plots(scenario: Scenario, out: Path, by_drone: dict[int, list[dict[str, str]]],
                                    obstacles: list[tuple[metrics.Vec3, float]], onboard: dict[int, dict[str, Any]],
                                    t0: float, drone_events: list[dict[str, Any]]) -> None:
    wp = {w.waypoint_id: w.pos_enu_m for w in scenario.mission.waypoints}
    for doc in onboard.values():  # waypoints a ground station added through the bridge: where they were visited
        for v in doc.get("visits", []):
            wp.setdefault(int(v["id"]), tuple(v["position"]))
    first_routes: dict[int, list[int]] = {}
    for e in drone_events:  # already read by collect(), in each drone's file order
        if e.get("event") == "assignment" and e.get("drone") not in first_routes:
            first_routes[int(e["drone"])] = [int(w) for w in e.get("route", [])]
    alt = scenario.mission.takeoff_alt_m
    starts = {f"drone {d.drone_id}": (d.base_enu_m[0], d.base_enu_m[1], d.base_enu_m[2] + alt) for d in scenario.drones}
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.assignment_plot(out / "assignment.png", starts,
                          {f"drone {k}": [wp[w] for w in r if w in wp] for k, r in first_routes.items()}, wp, obstacles,
                          f"{scenario.name}: agreed assignment (epoch 0) and expected routes")
    # Distance from each drone to the waypoint it is heading for (the next one it visits).
    series: dict[str, tuple[list[float], list[float]]] = {}
    for k, rows in by_drone.items():
        visits = sorted((v["t_s"], v["id"]) for v in onboard.get(k, {}).get("visits", []))
        ts, ds = [], []
        for r in rows:
            t = float(r["t_s"])
            nxt = next((w for tv, w in visits if tv >= t), None)
            if nxt is None or r["on_ground"] == "1":
                continue
            ts.append(t - t0)
            ds.append(math.dist((float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), wp[nxt]))
        series[f"drone {k}"] = (ts, ds)
    plots.time_plot(out / "objective_distance.png", series, "distance to next waypoint [m]",
                    f"{scenario.name}: distance to objectives", hlines=[(scenario.mission.visit_radius_m,
                                                                         "visit radius")])


def _circle_result(scenario: Scenario, out: Path, obstacles: list[tuple[metrics.Vec3, float]]) -> dict[str, Any]:
    drone = scenario.drones[0].drone_id
    rows = _read_csv(out / f"drone{drone}" / "certificates.csv")
    if not rows:
        return {"mission_completed": False}
    t = [float(r["t_s"]) for r in rows]
    err = [float(r["err_m"]) for r in rows]
    pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in rows]
    ref = [(float(r["ref_x_m"]), float(r["ref_y_m"]), float(r["ref_z_m"])) for r in rows]
    m = metrics.tracking_metrics(t, err, pos, ref, obstacles)
    circle = scenario.mission.circle
    assert circle is not None
    done = t[-1] >= circle.duration_s - 0.02
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.trajectory_plots(out, {f"drone {drone}": pos}, obstacles, reference=ref, title=scenario.name)
    plots.time_plot(out / "tracking_error.png", {"|e|": (t, err)}, "tracking error [m]",
                    f"{scenario.name}: tracking error", log_y=True,
                    hlines=[(0.02, "2 cm"), (0.05, "5 cm"), (0.10, "10 cm")])
    plots.time_plot(out / "lyapunov.png", {"V": (t, [max(float(r["V"]), 1e-9) for r in rows])}, "V",
                    f"{scenario.name}: Lyapunov function", log_y=True)
    if obstacles:
        dist = [min(math.dist(p, c) - rad for c, rad in obstacles) for p in pos]
        plots.time_plot(out / "obstacle_distance.png", {"distance to surface": (t, dist)}, "distance [m]",
                        f"{scenario.name}: distance to the obstacle surface",
                        hlines=[(scenario.mission.safety_margin_m, "margin δ"), (0.0, "surface")])
    return {
        "mission_completed": done,
        "convergence_time_s": _finite(m.convergence_time_s), "tracking_rmse_m": _finite(m.tracking_rmse_m),
        "min_obstacle_clearance_m": _finite(m.min_obstacle_clearance_m),
        "avoidance_duration_s": _finite(m.avoidance_duration_s), "avoidance_start_s": _finite(m.avoidance_start_s),
        "first_below_s": {k: _finite(v) for k, v in m.first_below_m.items()},
        "max_tracking_error_after_5s_m": _finite(max((e for tt, e in zip(t, err, strict=True) if tt > 5.0),
                                                     default=None)),
    }
