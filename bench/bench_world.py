"""Real-time factor of `skybid sim` in lockstep with an external 100 Hz controller, and real-time keeping.

Runs real processes: the world (`python -m simvehicle --speed max`) and `bench/lockstep_controller.py`
(one process answering every vehicle at 100 Hz with acceleration setpoints). Prints a markdown table.

    python bench/bench_world.py [--vehicles 1 2 10 20] [--sim-seconds 30]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def lockstep_rtf(n: int, sim_seconds: float, spin_us: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        ports = Path(tmp) / "ports.json"
        world = subprocess.Popen([sys.executable, "-m", "simvehicle", "--vehicles", str(n), "--port", "0",
                                  "--ports-file", str(ports), "--speed", "max", "--prearm-delay", "2",
                                  "--log-level", "WARNING", "--spin-us", str(spin_us)])
        try:
            while not ports.exists():
                time.sleep(0.02)
            out = subprocess.run([sys.executable, str(HERE / "lockstep_controller.py"), str(ports),
                                  "--sim-seconds", str(sim_seconds), "--spin-us", str(3 * spin_us)],
                                 capture_output=True, text=True, check=True,
                                 env={**os.environ, "PYTHONPATH": str(HERE.parent)})
            return dict(json.loads(out.stdout.strip().splitlines()[-1]))
        finally:
            world.terminate()
            world.wait()


def realtime_keeping(n: int, seconds: float) -> float:
    """Run N vehicles at 1x for `seconds` of wall time with no controller; return achieved sim/wall."""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log"
        t0 = time.perf_counter()
        with open(log, "w") as f:
            subprocess.run([sys.executable, "-m", "simvehicle", "--vehicles", str(n), "--port", "0", "--speed", "1",
                            "--duration", str(seconds)], stderr=f, check=True)
        wall = time.perf_counter() - t0
        # "stopped at t=X s after Y s wall (Zx real time)"
        match = re.search(r"\(([0-9.]+)x real time\)", log.read_text())
        assert match, log.read_text()
        return float(match.group(1)) if wall > 0 else 0.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 2, 10, 20])
    ap.add_argument("--sim-seconds", type=float, default=30.0)
    ap.add_argument("--realtime-vehicles", type=int, default=20)
    ap.add_argument("--realtime-seconds", type=float, default=20.0)
    args = ap.parse_args()
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print("\nReal-time factor in lockstep, one external controller process answering every vehicle at 100 Hz.")
    print("'sleep': both sides block in select between ticks; 'spin': both busy-poll briefly first.\n")
    print("| vehicles | sleep | spin |")
    print("|---|---|---|")
    for n in args.vehicles:
        slept = lockstep_rtf(n, args.sim_seconds, 0.0)
        spun = lockstep_rtf(n, args.sim_seconds, 300.0)
        print(f"| {n} | {slept['rtf']:.1f}x | {spun['rtf']:.1f}x |", flush=True)
    rt = realtime_keeping(args.realtime_vehicles, args.realtime_seconds)
    print(f"\nreal-time mode, {args.realtime_vehicles} vehicles, {args.realtime_seconds:.0f} s: {rt:.3f}x")


if __name__ == "__main__":
    main()
