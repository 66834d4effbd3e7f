"""What field security (`skybid fleet provision`, `--fleet`, `skybid run --secure`) costs: mTLS on every zenoh
link with the fleet's access control, against plain TCP, interleaved run by run.

1. Agreement: one allocation process per drone (``python -m onboard.cli.allocate``), as `bench_gossip.py`, but
   every drone on a config of its own (listening on its own port, dialling every drone before it, as
   `skybid run` does): plain ``tcp/`` vs the keystore's mTLS config. Time from ``go`` to the last drone's
   agreement; checked against `centralised_replay`.
2. Bridge latency: `bench_bridge.py`'s bare zenoh hop between two processes and its one-vehicle path (vehicle
   socket → onboard link + tap → zenoh → `skybid bridge` → ground socket), plain vs ``--fleet``.

MAVLink 2 signing's cost is `bench_signing.py`'s (docs/benchmarks.md): it is on in both columns here.

    python bench/bench_security.py [--seeds 3] [--repeat 3] [--duration 6]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_bridge

from bridge.launcher import distinct_free_tcp_ports
from bridge.provision import provision
from onboard.allocation.auction import AllocatorConfig, AllocatorKind, EpochInputs, centralised_replay
from onboard.allocation.instance import instance_document, random_instance
from onboard.cli.allocate_fleet import FleetError, launch_fleet
from onboard.gossip.zenoh_config import loopback_config
from onboard.gossip.zenoh_tls import secure_loopback_config
from skybid.keystore import Fleet, drone_cn


async def agree_once(n: int, m: int, seed: int, fleet: Fleet | None, folder: Path, timeout_s: float) -> dict[str, Any]:
    inst = random_instance(np.random.default_rng(seed), n, m)
    path = folder / f"i{n}x{m}s{seed}.json"
    path.write_text(json.dumps(instance_document(inst)))
    expected = centralised_replay(EpochInputs(0, inst, AllocatorConfig.for_kind(AllocatorKind.AUCTION)))
    ids = list(range(1, n + 1))
    ports = distinct_free_tcp_ports(n)
    async with launch_fleet(path, [], extra_args=["--wait-go"]) as f:
        for k, d in enumerate(ids):
            cfg = (secure_loopback_config(fleet, drone_cn(d), listen_port=ports[k], connect=ports[:k]) if fleet
                   else loopback_config(listen_port=ports[k], connect=ports[:k]))
            cfg_file = folder / f"z{d}.json5"
            cfg_file.write_text(json.dumps(cfg))
            await f.spawn(d, "--zenoh", str(cfg_file))
        t0 = time.time()
        await f.wait_event(ids, "mesh", timeout_s)
        startup = time.time() - t0
        for d in ids:
            f.send(d, "go")
        agreed = await f.wait_agreed(ids, timeout_s, epoch=0)
        await f.stop_all()
    t_go = min(e["t_go"] for e in agreed.values())
    return {"agree_ms": 1e3 * (max(e["t"] for e in agreed.values()) - t_go), "startup_s": startup,
            "correct": {e["hash"] for e in agreed.values()} == {expected.assignment_hash}}


def _median(xs: list[float]) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}–{max(xs):.2f})"


async def main_async(args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory(prefix="skybid-bench-security-") as tmp:
        folder = Path(tmp)
        fleet = provision(folder / "fleet", list(range(1, 11)), ["bench"])
        rows: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for n, m in args.cases:
            for seed in range(args.seeds):
                for mode in ("tcp", "mtls"):
                    try:
                        r = await agree_once(n, m, seed, fleet if mode == "mtls" else None, folder, 120.0)
                    except FleetError as err:  # e.g. a 10-drone fleet on a starved machine: reported, not fatal
                        print(f"  agreement {n}x{m} seed {seed} {mode}: FAILED {str(err)[:200]}", file=sys.stderr)
                        continue
                    print(f"  agreement {n}x{m} seed {seed} {mode}: {r}", file=sys.stderr, flush=True)
                    rows.setdefault((f"{n}x{m}", mode), []).append(r)
        print("| agreement, N×M (auction, lossless) | mode | go → last agreed, median (min–max) ms | start-up + mesh s "
              "| = centralised |")
        print("|---|---|---|---|---|")
        for (case, mode), rs in rows.items():
            print(f"| {case} | {mode} | {_median([r['agree_ms'] for r in rs])} | "
                  f"{statistics.median(r['startup_s'] for r in rs):.2f} | {sum(r['correct'] for r in rs)}/{len(rs)} |")
        lat: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for _ in range(args.repeat):
            for mode in ("tcp", "mtls"):
                if mode == "mtls":
                    os.environ["SKYBID_BENCH_FLEET"] = str(fleet.root)
                else:
                    os.environ.pop("SKYBID_BENCH_FLEET", None)
                floor = await bench_bridge._zenoh_floor(50.0, args.duration)
                path = await bench_bridge._run_case(1, 50.0, args.duration, tap=True, bridge=True)
                print(f"  latency {mode}: floor {floor} path {path}", file=sys.stderr, flush=True)
                lat.setdefault(("bare zenoh hop, 2 processes", mode), []).append(floor)
                lat.setdefault(("1 vehicle: link + tap → zenoh → bridge → UDP", mode), []).append(path)
        os.environ.pop("SKYBID_BENCH_FLEET", None)
        print()
        print("| latency, 50 frames/s | mode | median of medians (min–max) ms | p90 ms | lost |")
        print("|---|---|---|---|---|")
        for (case, mode), rs in lat.items():
            print(f"| {case} | {mode} | {_median([r['median_ms'] for r in rs])} | "
                  f"{statistics.median(r['p90_ms'] for r in rs):.2f} | {sum(r['lost'] for r in rs)} |")
    print(f"\n# bench_security {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, load {os.getloadavg()[0]:.1f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3, help="instances per agreement case (default 3)")
    p.add_argument("--repeat", type=int, default=3, help="latency runs per mode (default 3)")
    p.add_argument("--duration", type=float, default=6.0, help="seconds per latency run (default 6)")
    p.add_argument("--cases", type=lambda t: [tuple(int(v) for v in c.split("x")) for c in t.split(",")],
                   default=[(3, 10), (10, 100)], help="agreement cases N x M (default 3x10,10x100)")
    asyncio.run(main_async(p.parse_args()))


if __name__ == "__main__":
    main()
