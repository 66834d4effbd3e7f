"""Throughput of ``skybid batch``: the same seeds of a scenario at -j 1 and -j 2 (issue #18, part 3).

Runs ``skybid batch SCENARIO --seeds A..B -j N`` for each N (real processes, lockstep) and prints, per N, the
wall time, missions per hour and the runs' median real-time factor, with the machine and its load (the figure
depends on what else the machine is doing)::

    python bench/bench_batch.py --scenario paper-multi --seeds 1..6 --jobs 1 2 --out runs/bench-batch
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper-multi")
    ap.add_argument("--seeds", default="1..6")
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", type=Path, default=Path("runs/bench-batch"))
    args = ap.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} {platform.node()} {platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}", flush=True)
    for jobs in args.jobs:
        out = args.out / f"j{jobs}"
        load0 = os.getloadavg()[0]
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "bridge.cli", "batch", args.scenario, "--seeds", args.seeds,
                               "-j", str(jobs), "--out", str(out)], capture_output=True, text=True)
        wall_s = time.monotonic() - t0
        rows = json.loads((out / "batch.json").read_text())["rows"]
        rtf = [float(r["real_time_factor"]) for r in rows if r.get("real_time_factor")]
        ok = sum(1 for r in rows if r["status"] == "ok")
        print(f"-j {jobs}: {len(rows)} runs ({ok} ok) in {wall_s:.1f} s wall = {len(rows) / wall_s * 3600:.0f} "
              f"missions/hour; run RTF median {statistics.median(rtf) if rtf else 0:.2f}; "
              f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}; exit {proc.returncode}", flush=True)
        if proc.returncode not in (0, 1):
            print(proc.stdout[-2000:], proc.stderr[-2000:])


if __name__ == "__main__":
    main()
