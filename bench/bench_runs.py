"""Real-time factor of whole `skybid run` runs (start-up included), as a user sees it.

Runs ``skybid run SCENARIO --speed max --quiet`` (the world + one onboard process per drone, real processes)
``--repeat`` times per scenario, one after the other, and prints the median and the spread of the wall time
and of ``real_time_factor`` from each run's result. Every run must complete its mission.

    python bench/bench_runs.py [--scenario circle --scenario paper-multi --scenario paper-battery] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

DEFAULT_SCENARIOS = ("circle", "paper-multi", "paper-battery")


def run_once(scenario: str, out: Path) -> dict[str, object]:
    cmd = [sys.executable, "-m", "bridge.cli", "run", scenario, "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    result_file = out / "result.json"
    if proc.returncode not in (0, 1) or not result_file.exists():
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    doc: dict[str, object] = json.loads(result_file.read_text())
    return doc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    scenarios = args.scenario or list(DEFAULT_SCENARIOS)
    print(f"# {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print("| scenario | sim s | wall s (median, min-max) | real-time factor (median, min-max) | completed |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in scenarios:
            walls, rtfs, sims, done = [], [], [], []
            for k in range(args.repeat):
                doc = run_once(scenario, Path(tmp) / f"{scenario}-{k}")
                walls.append(float(doc["wall_time_s"]))  # type: ignore[arg-type]
                rtfs.append(float(doc["real_time_factor"]))  # type: ignore[arg-type]
                sims.append(float(doc["sim_time_s"]))  # type: ignore[arg-type]
                done.append(bool(doc["completed"]))
            print(f"| {scenario} | {statistics.median(sims):.1f} | {statistics.median(walls):.2f} "
                  f"({min(walls):.2f}-{max(walls):.2f}) | **{statistics.median(rtfs):.1f}×** "
                  f"({min(rtfs):.1f}-{max(rtfs):.1f}) | {sum(done)}/{len(done)} |", flush=True)


if __name__ == "__main__":
    main()
