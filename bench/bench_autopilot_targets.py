"""Issue 17's figures on the real autopilots (docs/results.md, "On the real autopilots").

For each autopilot: S1 (`circle`) flown by the CLBF, by the autopilot's own hold at the start (its noise
floor) and by its own feed-forward tracking; S2 (`circle-obstacle`); Table 3 (`paper-multi` with clbf,
pid-bf and grid); `paper-battery` with and without re-bidding. Same scenario files, same onboard code as on
skybid's vehicles. Usage (SITL binaries as for ``skybid run --autopilot``)::

    python -m bench.bench_autopilot_targets [--autopilot arducopter|px4] [--only s1,s2,table3,battery]
                                            [--out DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from bridge.circle_variants import S1_CONVERGE_S
from bridge.control_targets import back_on_track_s, noise_floor, read_certificates, targets_for, window_figures
from bridge.launcher import RunRequest, run
from bridge.metrics import first_time_below
from skybid.scenario import ControllerKind
from skybid.scenario_files import load_scenario

#: One drone: answers nearly every sample; fleets: what the launcher picks for two drones on 2 cores.
SPEEDUP_ONE = {"arducopter": 2.0, "px4": 1.0}
SPEEDUP_FLEET = {"arducopter": 3.0, "px4": 2.0}


async def _run(kind: str, scenario: str, out: Path, speedup: float, **kw: Any) -> dict[str, Any]:
    return await run(RunRequest(scenario, out_dir=out, quiet=True, autopilot=kind, speedup=speedup, **kw))


def _s1_row(out: Path, below_m: float = 0.02) -> dict[str, Any]:
    c = read_certificates(out / "drone1" / "certificates.csv")
    rms, peak = window_figures(c.times_s, c.errors_m)
    return {"first_below_s": first_time_below(c.times_s, c.errors_m, below_m), "rms_after_8s_m": round(rms, 4),
            "max_after_8s_m": round(peak, 4)}


async def bench(kind: str, parts: set[str], out: Path) -> dict[str, Any]:
    doc: dict[str, Any] = {"autopilot": kind}
    one, fleet = SPEEDUP_ONE[kind], SPEEDUP_FLEET[kind]
    floor = None
    if "s1" in parts or "s2" in parts:
        await _run(kind, "circle", out / "hold", one, own_control="hold")
        floor = noise_floor(read_certificates(out / "hold" / "drone1" / "certificates.csv"))
        doc["noise_floor"] = {"rms_m": round(floor.rms_m, 4), "peak_m": round(floor.peak_m, 4)}
    targets = targets_for(floor)
    doc["targets"] = {"s1_below_m": targets.s1_below_m, "s1_rms_m": targets.s1_rms_m,
                      "s2_recovered_m": targets.s2_recovered_m, "s2_deviation_m": targets.s2_deviation_m}
    if "s1" in parts:
        r = await _run(kind, "circle", out / "s1", one)
        doc["s1"] = {**_s1_row(out / "s1", targets.s1_below_m), "completed": r["completed"],
                     "missed_frac": r.get("autopilot", {}).get("control", {}).get("total", {}).get("missed_frac")}
        await _run(kind, "circle", out / "track", one, own_control="track")
        doc["own_tracking"] = _s1_row(out / "track", targets.s1_below_m)
    if "s2" in parts:
        r = await _run(kind, "circle-obstacle", out / "s2", one)
        c = read_certificates(out / "s2" / "drone1" / "certificates.csv")
        sc = load_scenario("circle-obstacle")
        obstacles = [(o.center_enu_m, o.radius_m) for o in sc.obstacles]
        back = back_on_track_s(c.times_s, c.errors_m, c.refs_enu_m, obstacles, targets)
        doc["s2"] = {"clearance_m": r.get("min_obstacle_clearance_m"), "back_on_track_s": back,
                     "collisions": r["collisions"], "completed": r["completed"],
                     "first_below_s": first_time_below(c.times_s, c.errors_m, targets.s1_below_m)}
    if "table3" in parts:
        doc["table3"] = {}
        for law in ControllerKind:
            r = await _run(kind, "paper-multi", out / f"t3-{law.value}", fleet, controller=law)
            doc["table3"][law.value] = {k: r.get(k) for k in ("completion_time_s", "completed", "collisions",
                                                               "min_separation_m", "min_obstacle_clearance_m")}
    if "battery" in parts:
        doc["battery"] = {}
        for rebid in (True, False):
            r = await _run(kind, "paper-battery", out / f"battery-{'rebid' if rebid else 'norebid'}", fleet,
                           rebid=rebid)
            doc["battery"]["rebid" if rebid else "no-rebid"] = {
                k: r.get(k) for k in ("completion_time_s", "completed", "depleted", "collisions")}
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=["arducopter", "px4"], action="append", default=None)
    ap.add_argument("--only", default="s1,s2,table3,battery")
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary directory)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    parts = set(args.only.split(","))
    kinds = args.autopilot or ["arducopter", "px4"]
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        docs = [asyncio.run(bench(k, parts, root / k)) for k in kinds]
    text = json.dumps(docs, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    print(f"S1 window: after {S1_CONVERGE_S} s of mission time", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
