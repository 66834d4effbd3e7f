"""Gossip over real zenoh on loopback: rounds, messages and wall time until every drone agrees.

One process per drone (``python -m onboard.cli.allocate --drone ...``), peer mode around a seed session,
multicast off. Each drone process starts, opens its session and waits; once every drone sees every other
drone's liveliness token, all are sent ``go`` and the clock starts. "Agreement" is the moment the last
drone has every member's identical assignment hash (``HashesAgreed``); it is checked against
``centralised_replay`` of the same instance. Loss is injected on receipt (i.i.d. per message and
directed link, seeded). Process start-up and mesh formation are reported separately.

    .venv/bin/python bench/bench_gossip.py [--seeds 3] [--quick]

Targets (allocation.md §6, issue): 2×8 ≤ 50 ms and 10×100 ≤ 2 s lossless.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.allocation.auction import centralised_replay
from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs
from onboard.allocation.instance import Instance, instance_document, random_instance
from onboard.cli.allocate_fleet import launch_fleet


@dataclass(frozen=True)
class Run:
    n: int
    m: int
    loss: float
    seed: int
    rule: str
    startup_s: float
    agree_s: float
    rounds: int
    published_per_drone: float
    received_per_drone: float
    bytes_per_drone: float
    correct: bool
    go_skew_s: float  # spread of the moments the drones received "go" (included in agree_s)


def _instance_file(inst: Instance, folder: Path, name: str) -> Path:
    path = folder / name
    path.write_text(json.dumps(instance_document(inst)))
    return path


async def run_once(n: int, m: int, loss: float, seed: int, rule: str, folder: Path, timeout_s: float) -> Run:
    inst = random_instance(np.random.default_rng(seed), n, m)
    path = _instance_file(inst, folder, f"i{n}x{m}s{seed}.json")
    expected = centralised_replay(EpochInputs(0, inst, AllocatorConfig.for_kind(AllocatorKind(rule)))).assignment_hash
    ids = list(range(1, n + 1))
    extra = ["--wait-go", "--loss", str(loss), "--seed", str(seed)]
    t0 = time.time()
    async with launch_fleet(path, ids, rule=rule, extra_args=extra) as fleet:
        await fleet.wait_event(ids, "mesh", timeout_s)
        startup = time.time() - t0
        for d in ids:
            fleet.send(d, "go")
        agreed = await fleet.wait_agreed(ids, timeout_s, epoch=0)
        stats = await fleet.stop_all()
    t_go = min(e["t_go"] for e in agreed.values())
    skew = max(e["t_go"] for e in agreed.values()) - t_go
    t_done = max(e["t"] for e in agreed.values())
    # Messages until agreement: counters reported with each drone's agreement.
    pub = statistics.fmean(e["stats"]["published"] for e in agreed.values())
    rec = statistics.fmean(e["stats"]["received"] for e in agreed.values())
    byt = statistics.fmean(e["stats"]["bytes_out"] for e in agreed.values())
    del stats
    hashes = {e["hash"] for e in agreed.values()}
    return Run(
        n,
        m,
        loss,
        seed,
        rule,
        startup,
        t_done - t_go,
        int(next(iter(agreed.values()))["rounds"]),
        pub,
        rec,
        byt,
        hashes == {expected},
        skew,
    )


async def main_async(
    seeds: int, cases: Sequence[tuple[int, int]], losses: Sequence[float], rules: Sequence[str], timeout_s: float
) -> list[Run]:
    runs: list[Run] = []
    with tempfile.TemporaryDirectory(prefix="skybid-bench-gossip-") as tmp:
        for rule in rules:
            for n, m in cases:
                for loss in losses:
                    for seed in range(seeds):
                        r = await run_once(n, m, loss, seed, rule, Path(tmp), timeout_s)
                        print(
                            f"  {rule} {n}x{m} loss={loss:.1f} seed={seed}: agree {1e3 * r.agree_s:.1f} ms, "
                            f"{r.rounds} rounds, {r.published_per_drone:.0f} published/drone, "
                            f"start-up {r.startup_s:.2f} s, go skew {1e3 * r.go_skew_s:.1f} ms, correct={r.correct}",
                            file=sys.stderr,
                            flush=True,
                        )
                        runs.append(r)
    return runs


def report(runs: list[Run]) -> None:
    print(
        "| rule | N×M | loss | agreement wall time, median (max) | rounds | published / drone | received / drone "
        "| bytes sent / drone | start-up + mesh | = centralised replay |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    keys = sorted({(r.rule, r.n, r.m, r.loss) for r in runs}, key=lambda k: (k[0], k[1] * 1000 + k[2], k[3]))
    for rule, n, m, loss in keys:
        rs = [r for r in runs if (r.rule, r.n, r.m, r.loss) == (rule, n, m, loss)]
        agree = [1e3 * r.agree_s for r in rs]
        print(
            f"| {rule} | {n}×{m} | {100 * loss:.0f} % | {statistics.median(agree):.1f} ms ({max(agree):.1f}) | "
            f"{statistics.fmean(r.rounds for r in rs):.0f} | "
            f"{statistics.fmean(r.published_per_drone for r in rs):.0f} | "
            f"{statistics.fmean(r.received_per_drone for r in rs):.0f} | "
            f"{statistics.fmean(r.bytes_per_drone for r in rs) / 1024:.1f} KiB | "
            f"{statistics.fmean(r.startup_s for r in rs):.2f} s | {sum(r.correct for r in rs)}/{len(rs)} |"
        )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3, help="instances per row (default 3)")
    parser.add_argument("--quick", action="store_true", help="only 2×8 and 10×100 at 0 %% loss, one seed")
    parser.add_argument("--rules", default="auction", help="comma-separated: auction,chaos-bid (default auction)")
    parser.add_argument("--timeout", type=float, default=120.0, help="per run, seconds")
    args = parser.parse_args(argv)
    rules = [r.strip() for r in args.rules.split(",") if r.strip()]
    if args.quick:
        cases, losses, seeds = [(2, 8), (10, 100)], [0.0], 1
    else:
        cases, losses, seeds = [(2, 8), (3, 10), (10, 100)], [0.0, 0.2, 0.5], args.seeds
    t0 = time.perf_counter()
    runs = asyncio.run(main_async(seeds, cases, losses, rules, args.timeout))
    report(runs)
    print(f"\n_{len(runs)} runs, benchmark wall time {time.perf_counter() - t0:.0f} s._")
    return 0 if all(r.correct for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
