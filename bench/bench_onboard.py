"""CPU the onboard process spends per control tick, on a real lockstep run of `circle-obstacle`.

Starts `python -m simvehicle --speed max` and `python -m onboard` for drone 1 as real processes, waits for the
onboard process alone, then reads its CPU time (user + sys, from the kernel) and its number of control steps.
Start-up (imports, connect) is measured separately with the same interpreter and subtracted.

    python bench/bench_onboard.py [--scenario circle-obstacle] [--controller clbf]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="circle-obstacle")
    ap.add_argument("--controller", default="clbf")
    args = ap.parse_args()
    before = child_cpu_s()
    subprocess.run([sys.executable, "-c", "import onboard.cli.daemon, onboard.mission.circle, onboard.vehicle.link"],
                   check=True)
    startup_cpu = child_cpu_s() - before
    with tempfile.TemporaryDirectory() as tmp:
        ports = Path(tmp) / "ports.json"
        sim = subprocess.Popen([sys.executable, "-m", "simvehicle", "--scenario", args.scenario, "--port", "0",
                                "--ports-file", str(ports), "--speed", "max", "--wait-for-clients",
                                "--log-level", "WARNING"])
        try:
            while not ports.exists():
                time.sleep(0.02)
            url = json.loads(ports.read_text())["vehicles"][0]["mavsdk_url"]
            before = child_cpu_s()
            wall0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "onboard", "--scenario", args.scenario, "--id", "1", "--vehicle",
                            url, "--out", tmp, "--controller", args.controller], check=True,
                           stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - wall0
            cpu = child_cpu_s() - before
        finally:
            sim.terminate()
            sim.wait()
        steps = json.loads((Path(tmp) / "onboard.json").read_text())["steps"]
        events = [json.loads(line) for line in (Path(tmp) / "events.jsonl").read_text().splitlines()]
        times = [e["t_s"] for e in events if e.get("t_s") is not None]
        flight_s = max(times) - min(times)
    ticks = round(flight_s * 100)  # every 100 Hz position sample is answered, mission or not
    print(f"machine: {platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"scenario {args.scenario}, controller {args.controller}: {flight_s:.1f} s of flight = {ticks} ticks "
          f"answered, {steps} of them CLBF steps")
    print(f"onboard CPU total {cpu:.2f} s, start-up {startup_cpu:.2f} s, wall {wall:.2f} s")
    print(f"onboard CPU per control tick (start-up excluded): {(cpu - startup_cpu) / ticks * 1e6:.0f} us")


if __name__ == "__main__":
    main()
