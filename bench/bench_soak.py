"""Soak: many seeded random missions, each a whole ``skybid run`` in lockstep (issue #7, part 5).

Mission ``k`` of a soak with base seed ``S`` is generated from seed ``S + k`` alone: 2-5 drones on a row of pads
(``separation_m`` + 2 m apart), 5-20 generated waypoints, 0-3 random spheres away from the pads, and batteries
sized so that the longest per-drone route of the (battery-free) plan does not fit one charge while every
waypoint stays reachable there and back (so drones must return, recharge and re-bid). Each mission is written
as a scenario file and run with ``skybid run FILE --speed max --quiet`` (real processes), one after another.

Every finished mission appends one JSON line to ``--out/soak.jsonl`` at once (partial results survive a stop;
``--resume`` skips seeds already in the file). Reported per mission: completed, collisions, depletions, every
waypoint visited exactly once, battery returns, flown makespan (first take-off to last landing) and, when at most
``--exact-max`` waypoints, the exact min-max optimum of the same mission without a battery limit
(``onboard/allocation/optimal.py``; a lower bound, since recharging only adds time). A failure keeps its run folder and
prints how to reproduce it::

    python bench/bench_soak.py --missions 200 --seed 1000 --out runs/soak      # the soak
    python bench/bench_soak.py --missions 1 --seed 1042 --out runs/soak-1042   # mission 1042 again
    python bench/bench_soak.py --report runs/soak/soak.jsonl                   # summary of what finished
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from onboard.allocation.auction import allocate
from onboard.allocation.instance import Instance
from onboard.allocation.optimal import solve_min_makespan
from onboard.allocation.routing import compile_problem
from onboard.mission.plan import gossip_mission
from skybid.scenario import Scenario
from skybid.scenario_files import load_scenario

SEPARATION_M = 1.5
PAD_GAP_M = SEPARATION_M + 2.0  # > separation_m + 1 m (the schema's minimum)
PAD_Y_M = -28.0  # the pads' row, south of the waypoints
AREA_X_M = (-30.0, 30.0)  # waypoints (and spheres) in a wide, shallow box north of the pads: routes are long
AREA_Y_M = (-20.0, 10.0)  # while every waypoint stays close to some pad
SPEED_M_S = 4.0
EXACT_MAX_WAYPOINTS = 12  # 3^12 sub-mask pairs per drone: well under a second


@dataclasses.dataclass(frozen=True, slots=True)
class Generated:
    seed: int
    toml: str
    drones: int
    waypoints: int
    spheres: int
    capacity_ah: float
    initial_soc: float
    forced_return: bool  # the longest planned route does not fit one charge


def _toml_vec(v: tuple[float, ...] | list[float]) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"


def _scenario_text(seed: int, n: int, m: int, spheres: list[tuple[tuple[float, float, float], float]],
                   capacity_ah: float | None, soc: float = 1.0) -> str:
    lines = [f'name = "soak-{seed}"', f'description = "soak mission {seed}: {n} drones, {m} waypoints"',
             f"seed = {seed}", "", "[world]", "obstacles = ["]
    lines += [f"  {{ center = {_toml_vec(c)}, radius_m = {r:.3f} }}," for c, r in spheres]
    lines += ["]", ""]
    x0 = -PAD_GAP_M * (n - 1) / 2.0
    for k in range(n):
        lines += ["[[drones]]", f"id = {k + 1}", f"base = {_toml_vec((x0 + PAD_GAP_M * k, PAD_Y_M, 0.0))}",
                  "mass_kg = 1.0"]
        if capacity_ah is not None:
            lines += [f"battery_capacity_ah = {capacity_ah:.5f}", "battery_reserve_frac = 0.1", "charge_time_s = 10.0",
                      f"initial_soc = {soc:.4f}"]
    lines += ["", "[mission]", 'kind = "waypoints"', f"cruise_speed_m_s = {SPEED_M_S}", "takeoff_alt_m = 10.0",
              "visit_radius_m = 1.0", f"separation_m = {SEPARATION_M}", "return_to_base = true",
              "recharge_time_s = 10.0", "time_limit_s = 900.0",
              f"random_waypoints = {{ count = {m}, x_m = [{AREA_X_M[0]}, {AREA_X_M[1]}], "
              f"y_m = [{AREA_Y_M[0]}, {AREA_Y_M[1]}], z_m = [8.0, 12.0], min_spacing_m = 3.0 }}"]
    return "\n".join(lines) + "\n"


def _load_text(text: str, path: Path) -> Scenario:
    path.write_text(text)
    return load_scenario(path)


def _plan_makespan_and_longest_route(inst: Instance) -> tuple[float | None, float]:
    """Exact optimum (s) when small enough, and the longest per-drone route (s) of a battery-free plan."""
    problem = compile_problem(inst)
    if len(inst.waypoints) <= EXACT_MAX_WAYPOINTS:
        opt = solve_min_makespan(problem)
        return opt.makespan_s, opt.makespan_s
    return None, float(allocate(inst).makespan_s)  # the allocator every drone runs


def generate(seed: int, work: Path) -> tuple[Generated, Scenario, float | None]:
    """Mission ``seed``: its scenario text (validated) and the battery-free exact optimum (s) if small."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 6))
    m = int(rng.integers(5, 21))
    spheres: list[tuple[tuple[float, float, float], float]] = []
    for _ in range(int(rng.integers(0, 4))):
        c = (float(rng.uniform(AREA_X_M[0] + 3, AREA_X_M[1] - 3)), float(rng.uniform(AREA_Y_M[0] + 3, AREA_Y_M[1] - 3)),
             float(rng.uniform(8.0, 12.0)))
        spheres.append((c, float(rng.uniform(0.5, 2.5))))
    path = work / f"soak-{seed}.toml"
    free = _load_text(_scenario_text(seed, n, m, spheres, None), path)  # default 2 Ah: no return needed
    inst = gossip_mission(free, "soak").instance
    unlimited = dataclasses.replace(inst, drones=tuple(dataclasses.replace(d, battery=None) for d in inst.drones))
    optimum_s, longest_s = _plan_makespan_and_longest_route(unlimited)
    # One charge's flight time at the planner's cruise current (1.15 x hover, as the scenario check): it covers
    # 60 % of the longest planned route, but always 1.3x the farthest waypoint and back with the vertical legs
    # (2 x 10 m at 1 m/s) and the landing.
    current_a = 1.15 * free.battery_model.hover_current_a(free.drones[0].mass_kg)
    vertical_s = 2.0 * free.mission.takeoff_alt_m / 1.0 + 5.0
    farthest_rt_s = max(min(2.0 * math.dist(d.pos_enu_m, w.pos_enu_m) for d in inst.drones)
                        for w in inst.waypoints) / SPEED_M_S
    charge_s = max(0.6 * longest_s, 1.3 * farthest_rt_s) + vertical_s
    capacity_ah = current_a * charge_s / 3600.0 / 0.9  # 10 % reserve
    # Short missions would fit one full charge: they start part-charged instead, with half the longest route
    # in the first sortie (but 1.5x every drone's nearest waypoint and back) plus the 20 s of vertical flight
    # the scenario check assumes (the planner itself budgets 15 s of landing).
    nearest_rt_s = max(min(2.0 * math.dist(d.pos_enu_m, w.pos_enu_m) for w in inst.waypoints)
                       for d in inst.drones) / SPEED_M_S
    first_s = max(0.5 * longest_s, 1.5 * nearest_rt_s) + 20.0
    soc = min(1.0, 0.1 + current_a * first_s / 3600.0 / capacity_ah)
    scenario = _load_text(_scenario_text(seed, n, m, spheres, capacity_ah, soc), path)
    forced = min(first_s - 20.0, charge_s - vertical_s) < longest_s
    return Generated(seed, path.read_text(), n, m, len(spheres), capacity_ah, soc, forced), scenario, optimum_s


def run_mission(seed: int, work: Path, keep: Path) -> dict[str, Any]:
    gen, _, optimum_s = generate(seed, work)
    out = work / f"run-{seed}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "bridge.cli", "run", str(work / f"soak-{seed}.toml"), "--out", str(out),
           "--speed", "max", "--quiet"]
    wall0, load0 = time.monotonic(), os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall_s = time.monotonic() - wall0
    row: dict[str, Any] = {"seed": seed, "drones": gen.drones, "waypoints": gen.waypoints, "spheres": gen.spheres,
                           "capacity_ah": round(gen.capacity_ah, 5), "initial_soc": round(gen.initial_soc, 4),
                           "forced_return": gen.forced_return,
                           "wall_s": round(wall_s, 2), "load_1min": round(load0, 1),
                           "exit": proc.returncode, "optimum_s": None if optimum_s is None else round(optimum_s, 3)}
    result_file = out / "result.json"
    if not result_file.exists():
        row.update(completed=False, error=(proc.stdout + proc.stderr)[-2000:])
    else:
        doc = json.loads(result_file.read_text())
        visits = [len(w.get("visitors", [])) for w in doc.get("waypoints", [])]
        events = [json.loads(line) for p in sorted(out.glob("drone*/events.jsonl"))
                  for line in p.read_text().splitlines() if line.startswith("{")]
        reasons: dict[str, int] = {}
        for e in events:
            if e.get("event") == "return":
                reasons[str(e.get("reason", "?"))] = reasons.get(str(e.get("reason", "?")), 0) + 1
        # Timing trouble (a starved process): the world stopped waiting for an answer, a link went silent.
        sim_events = [line for line in (out / "sim_events.jsonl").read_text().splitlines()
                      if "lockstep_timeout" in line] if (out / "sim_events.jsonl").exists() else []
        timing = {"lockstep_timeouts": len(sim_events),
                  "link_losses": sum(1 for e in events if e.get("event") == "link_lost"),
                  "takeovers": sum(1 for e in events if e.get("event") == "takeover")}
        row.update(
            completed=bool(doc.get("completed")), collisions=int(doc.get("collisions", 0)),
            depleted=int(doc.get("depleted", 0)), visited_once=bool(visits) and all(v == 1 for v in visits),
            unvisited=[w["id"] for w in doc.get("waypoints", []) if w.get("visited_by") is None],
            visited_twice=[w["id"] for w in doc.get("waypoints", []) if len(w.get("visitors", [])) > 1],
            agreed=bool(doc.get("assignment_agreed")), epochs=doc.get("consensus", {}).get("epochs"),
            returns=sum(int(d.get("returns_to_base", 0)) for d in doc.get("drones", [])), return_events=reasons,
            min_soc=min((d["min_soc"] for d in doc.get("drones", []) if d.get("min_soc") is not None), default=None),
            makespan_s=doc.get("all_landed_s"), completion_s=doc.get("completion_time_s"),
            min_separation_m=doc.get("min_separation_m"), sim_s=doc.get("sim_time_s"),
            rtf=doc.get("real_time_factor"), exit_codes=doc.get("exit_codes"),
            collision_events=doc.get("collision_events", [])[:5], **timing)
    ok = row.get("completed") and row.get("visited_once") and not row.get("collisions") and not row.get("depleted")
    if ok:
        shutil.rmtree(out, ignore_errors=True)
    else:
        keep.mkdir(parents=True, exist_ok=True)
        shutil.copy(work / f"soak-{seed}.toml", keep / f"soak-{seed}.toml")
        if out.exists():
            shutil.rmtree(keep / f"run-{seed}", ignore_errors=True)
            shutil.move(str(out), keep / f"run-{seed}")
        row["kept"] = str(keep / f"run-{seed}")
        row["reproduce"] = f"skybid run {keep / f'soak-{seed}.toml'} --speed max"
    return row


def _fmt(xs: list[float]) -> str:
    return f"median {statistics.median(xs):.2f}, min {min(xs):.2f}, max {max(xs):.2f}" if xs else "-"


def report(rows: list[dict[str, Any]]) -> str:
    n = len(rows)
    done = sum(1 for r in rows if r.get("completed"))
    once = sum(1 for r in rows if r.get("visited_once"))
    coll = sum(int(r.get("collisions") or 0) for r in rows)
    depl = sum(int(r.get("depleted") or 0) for r in rows)
    with_returns = sum(1 for r in rows if (r.get("returns") or 0) > 0)
    # A drone's sortie ends with a return (route done or battery); more returns than drones = recharges.
    extra = [sum((r.get("return_events") or {}).values()) - int(r["drones"]) for r in rows if r.get("return_events")]
    recharged = sum(1 for x in extra if x > 0)
    ratios = [r["makespan_s"] / r["optimum_s"] for r in rows
              if r.get("completed") and r.get("optimum_s") and r.get("makespan_s")]
    lines = [f"missions {n}: completed {done}, every waypoint visited exactly once {once}, collisions {coll}, "
             f"depletions {depl}, with battery returns {with_returns} ({sum(int(r.get('returns') or 0) for r in rows)}"
             f" returns), with drones flying again after a recharge {recharged} ({sum(x for x in extra if x > 0)}"
             " extra sorties)",
             f"wall s per mission: {_fmt([float(r['wall_s']) for r in rows])}; "
             f"RTF: {_fmt([float(r['rtf']) for r in rows if r.get('rtf')])}",
             f"flown makespan / exact battery-free optimum ({len(ratios)} missions with <= {EXACT_MAX_WAYPOINTS} "
             f"waypoints): {_fmt(ratios)}"]
    for r in rows:
        if not (r.get("completed") and r.get("visited_once")) or r.get("collisions") or r.get("depleted"):
            lines.append(f"FAILED seed {r['seed']}: " + json.dumps({k: r.get(k) for k in (
                "completed", "collisions", "depleted", "unvisited", "visited_twice", "exit_codes", "returns",
                "min_soc", "lockstep_timeouts", "link_losses", "takeovers", "load_1min", "reproduce", "error")}))
    return "\n".join(lines)


def _read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1000, help="mission k uses seed SEED + k")
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--resume", action="store_true", help="skip seeds already in OUT/soak.jsonl")
    ap.add_argument("--generate-only", action="store_true", help="validate the scenarios and print them; no runs")
    ap.add_argument("--report", type=Path, default=None, help="summarise a soak.jsonl and exit")
    args = ap.parse_args()
    if args.report is not None:
        print(report(_read_rows(args.report)))
        return
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.out / "work"
    work.mkdir(exist_ok=True)
    jsonl = args.out / "soak.jsonl"
    done = {int(r["seed"]) for r in _read_rows(jsonl)} if args.resume else set()
    if not args.resume:
        jsonl.unlink(missing_ok=True)
    print(f"# {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.1f}", flush=True)
    for k in range(args.missions):
        seed = args.seed + k
        if seed in done:
            continue
        if args.generate_only:
            gen, _, opt = generate(seed, work)
            print(f"seed {seed}: {gen.drones} drones, {gen.waypoints} waypoints, {gen.spheres} spheres, "
                  f"{gen.capacity_ah:.4f} Ah, soc {gen.initial_soc:.2f}, forced return {gen.forced_return}, "
                  f"optimum {opt}", flush=True)
            continue
        row = run_mission(seed, work, args.out / "failed")
        with open(jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        status = "ok" if row.get("completed") and row.get("visited_once") else "FAILED"
        print(f"seed {seed}: {status} {row['drones']}x{row['waypoints']} wall {row['wall_s']} s "
              f"(load {row['load_1min']}, lockstep timeouts {row.get('lockstep_timeouts')}), "
              f"makespan {row.get('makespan_s')} s (optimum {row.get('optimum_s')}), returns {row.get('returns')}, "
              f"collisions {row.get('collisions')}, depleted {row.get('depleted')}", flush=True)
    if not args.generate_only:
        print(report(_read_rows(jsonl)))


if __name__ == "__main__":
    main()
