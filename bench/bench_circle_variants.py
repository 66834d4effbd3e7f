"""Seed sweep of the S1/S2 circle variants (bridge/circle_variants.py), lockstep on skybid's own vehicles.

Each seed is one `skybid run` (bridge.launcher.run) of a generated scenario file; prints one line per run and
a summary of the issue-17 targets met. Usage: ``python -m bench.bench_circle_variants --seeds 12 [--s1|--s2]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

from bridge.circle_variants import CircleVariant, misses, s1_figures, scenario_toml, variant
from bridge.control_targets import read_certificates
from bridge.launcher import RunRequest, run
from skybid.scenario import ControllerKind


async def run_variant(v: CircleVariant, out_dir: Path, flavor: str | None = None
                      ) -> tuple[dict[str, object], list[float], list[float]]:
    """Run one variant; return the result and the certificate log's (t, |e|) series."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{v.name}.toml"
    path.write_text(scenario_toml(v))
    result = await run(RunRequest(str(path), ControllerKind.CLBF, out_dir=out_dir / "run", quiet=True,
                                  flavor=flavor))
    cert = read_certificates(out_dir / "run" / "drone1" / "certificates.csv")
    return result, list(cert.times_s), list(cert.errors_m)


async def sweep(seeds: range, kinds: list[bool], flavor: str | None, out: Path) -> int:
    failed = total = 0
    for seed in seeds:
        for obs in kinds:
            v = variant(seed, obs)
            result, t, e = await run_variant(v, out / v.name, flavor)
            first, peak, rms = s1_figures(t, e)
            miss = misses(v, result, t, e)
            total += 1
            failed += bool(miss)
            geo = (f"R {v.radius_m:.2f} T {v.period_s:5.2f} alt {v.center_enu_m[2]:5.2f} "
                   f"off {v.start_offset_m:4.2f}")
            if obs:
                geo += f" sphere {v.obstacle_radius_m:.2f} δ {v.margin_m:.2f}"
            s2 = ""
            if obs:
                s2 = f" clr {result.get('min_obstacle_clearance_m')} back {result.get('avoidance_duration_s')}"
            s1 = f"first<2cm {first}" + ("" if obs else f" max>8s {peak * 100:.2f} cm rms {rms * 1000:.2f} mm")
            print(f"{v.name:22s} {geo}: {s1}"
                  f"{s2} {'OK' if not miss else 'MISS ' + '; '.join(miss)}", flush=True)
    print(json.dumps({"runs": total, "missed": failed}))
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--s1", action="store_true", help="only S1 variants")
    ap.add_argument("--s2", action="store_true", help="only S2 variants")
    ap.add_argument("--flavor", choices=["px4", "ardupilot"], default=None)
    ap.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temporary directory)")
    args = ap.parse_args(argv)
    kinds = [False] if args.s1 else [True] if args.s2 else [False, True]
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.out is not None:
        return asyncio.run(sweep(seeds, kinds, args.flavor, args.out))
    with tempfile.TemporaryDirectory() as tmp:
        return asyncio.run(sweep(seeds, kinds, args.flavor, Path(tmp)))


if __name__ == "__main__":
    sys.exit(main())
