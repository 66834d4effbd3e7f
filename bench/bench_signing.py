"""What MAVLink 2 signing (on by default in `skybid run`) costs.

1. Per frame: `skybid.mavcodec.MavCodec` encode + decode of the frames a lockstep tick exchanges
   (LOCAL_POSITION_NED and ATTITUDE out, SET_POSITION_TARGET_LOCAL_NED back), unsigned vs signed.
2. Whole runs: ``skybid run SCENARIO --quiet`` with and without ``--no-signing``, interleaved, ``--repeat``
   times each; median wall time, real-time factor and CPU seconds of all the run's processes (user + system,
   from ``getrusage(RUSAGE_CHILDREN)``: on a shared, loaded machine the CPU time is the steadier measure).

    python bench/bench_signing.py [--scenario paper-multi] [--repeat 3] [--frames 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from skybid.mavcodec import MavCodec, SigningConfig, signing_timestamp


def per_frame_us(signed: bool, frames: int) -> float:
    key = bytes(range(32))
    ts = signing_timestamp(time.time())
    sign = SigningConfig(key, initial_timestamp=ts) if signed else None
    vehicle, onboard = MavCodec(1, 1, sign), MavCodec(1, 191, sign)
    t0 = time.process_time()  # CPU time: steady on a shared, loaded machine
    for i in range(frames // 3):
        out = vehicle.encode(vehicle.mav.local_position_ned_encode(i * 10, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3))
        out += vehicle.encode(vehicle.mav.attitude_encode(i * 10, 0.01, 0.02, 0.03, 0.0, 0.0, 0.0))
        assert len(onboard.receive_datagram(out)) == 2
        back = onboard.encode(onboard.mav.set_position_target_local_ned_encode(
            i * 10, 1, 1, 1, 0xC3F, 0, 0, 0, 0, 0, 0, 0.1, 0.2, 0.3, 0, 0))
        assert len(vehicle.receive_datagram(back)) == 1
    return (time.process_time() - t0) / (3 * (frames // 3)) * 1e6


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(scenario: str, out: Path, signing: bool) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "bridge.cli", "run", scenario, "--out", str(out), "--quiet",
           *([] if signing else ["--no-signing"])]
    cpu0 = _children_cpu_s()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    cpu_s = _children_cpu_s() - cpu0
    result_file = out / "result.json"
    if proc.returncode != 0 or not result_file.exists():
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    doc: dict[str, Any] = json.loads(result_file.read_text())
    doc["cpu_s"] = cpu_s
    return doc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="paper-multi")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=20_000)
    args = ap.parse_args()
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}, {time.strftime('%Y-%m-%d %H:%M')}")
    plain, signed = per_frame_us(False, args.frames), per_frame_us(True, args.frames)
    print(f"per frame (encode + decode): unsigned {plain:.1f} us, signed {signed:.1f} us "
          f"(+{signed - plain:.1f} us, x{signed / plain:.2f})")
    walls: dict[bool, list[float]] = {True: [], False: []}
    rtfs: dict[bool, list[float]] = {True: [], False: []}
    cpus: dict[bool, list[float]] = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="bench-signing-") as tmp:
        for i in range(args.repeat):
            for signing in (False, True):
                doc = run_once(args.scenario, Path(tmp) / f"{i}-{signing}", signing)
                walls[signing].append(float(doc["wall_time_s"]))
                rtfs[signing].append(float(doc["real_time_factor"]))
                cpus[signing].append(float(doc["cpu_s"]))
    for signing in (False, True):
        w, r, c = walls[signing], rtfs[signing], cpus[signing]
        print(f"{args.scenario} {'signed  ' if signing else 'unsigned'}: wall median {statistics.median(w):.2f} s "
              f"(min {min(w):.2f}, max {max(w):.2f}), real-time factor median {statistics.median(r):.2f}, "
              f"CPU median {statistics.median(c):.2f} s (min {min(c):.2f}, max {max(c):.2f})")


if __name__ == "__main__":
    main()
