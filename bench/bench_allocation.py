"""Allocation benchmark: makespan vs the exact optimum, gossip rounds, and 10×100 CPU time per drone.

Plain script; prints markdown tables. Instance distributions follow allocation.md §4 (speed 1 m/s, waypoints
uniform in a 10 m square; "random": each drone starts at a uniform point which is also its base; "base":
all drones start at the origin), so the numbers compare with the prototype's.

    .venv/bin/python bench/bench_allocation.py [--seeds 100] [--large-seeds 5] [--gossip-seeds 50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from onboard.allocation.auction import AllocationNode, HashesAgreed, NodeOutput, allocate, centralised_replay
from onboard.allocation.epoch import AllocatorConfig, EpochInputs
from onboard.allocation.instance import Instance, random_instance
from onboard.allocation.messages import StateMessage
from onboard.allocation.optimal import solve_min_makespan
from onboard.allocation.routing import Problem, compile_problem

CONFIGS: dict[str, AllocatorConfig] = {
    "auction (SSI + local search, default)": AllocatorConfig.auction(),
    "auction, SSI alone (no local search)": AllocatorConfig.auction(local_search=False),
    "chaos-bid (paper's Algorithm 1)": AllocatorConfig.chaos_bid(),
    "chaos-bid, J from route end": AllocatorConfig.chaos_bid(j_from_route_end=True),
}


@dataclass(frozen=True)
class Case:
    label: str
    n_drones: int
    n_waypoints: int
    base_start: bool
    return_to_base: bool


SMALL_CASES = (
    Case("2×8, random starts, open", 2, 8, False, False),
    Case("3×10, random starts, open", 3, 10, False, False),
    Case("3×10, base start, open", 3, 10, True, False),
    Case("3×10, base start, return to base", 3, 10, True, True),
)


def _instance(case: Case, seed: int) -> Instance:
    rng = np.random.default_rng(seed)
    return random_instance(
        rng, case.n_drones, case.n_waypoints, base_start=case.base_start, return_to_base=case.return_to_base
    )


def _p90(values: Sequence[float]) -> float:
    return float(np.percentile(values, 90))


def bench_quality(seeds: int) -> None:
    print(f"## Makespan / exact optimum ({seeds} seeded instances per row)\n")
    print("| instance | rule | mean | p90 | worst | % optimal | mean CPU / instance |")
    print("|---|---|---|---|---|---|---|")
    for case in SMALL_CASES:
        optima: list[int] = []
        t_opt = 0.0
        instances = [_instance(case, seed) for seed in range(seeds)]
        for inst in instances:
            t0 = time.process_time()
            opt = solve_min_makespan(compile_problem(inst)).makespan_us
            t_opt += time.process_time() - t0
            assert opt is not None
            optima.append(opt)
        for name, config in CONFIGS.items():
            ratios: list[float] = []
            t_alloc = 0.0
            for inst, opt in zip(instances, optima, strict=True):
                t0 = time.process_time()
                result = allocate(inst, config)
                t_alloc += time.process_time() - t0
                ratios.append(result.makespan_us / opt)
            share = 100.0 * sum(r <= 1.0 + 1e-12 for r in ratios) / len(ratios)
            print(
                f"| {case.label} | {name} | {statistics.fmean(ratios):.3f} | {_p90(ratios):.3f} | "
                f"{max(ratios):.3f} | {share:.0f} % | {1e3 * t_alloc / seeds:.1f} ms |"
            )
        print(
            f"| {case.label} | exact optimum (Held–Karp + subset split) | 1 | 1 | 1 | 100 % | "
            f"{1e3 * t_opt / seeds:.1f} ms |"
        )
    print()


def _lower_bound_us(problem: Problem) -> float:
    """max(farthest waypoint reach, Σ cheapest incoming edge / N), in µs at each drone's speed (all 1 here)."""
    d = problem.dist_mm
    n, m = problem.n_drones, problem.n_waypoints
    speed = min(problem.speed_m_s)
    starts = list(range(m, m + n))
    wps = list(problem.open_waypoints)
    reach = max(
        min(int(d[s, w]) + (int(d[w, problem.base[i]]) if problem.return_to_base else 0) for i, s in enumerate(starts))
        for w in wps
    )
    incoming = sum(min(int(d[x, w]) for x in (*starts, *wps) if x != w) for w in wps)
    return max(reach, incoming / n) * 1000.0 / speed


def _run_ticks(
    inputs: EpochInputs, rng: np.random.Generator, p_loss: float
) -> tuple[int, int, int, dict[int, float], str]:
    """Synchronous gossip: each tick every drone broadcasts its state once; each link drops with p_loss.

    Returns (ticks until every drone has the final assignment, ticks until every drone saw all hashes
    agree, messages delivered, CPU seconds per drone, the agreed hash).
    """
    ids = sorted(d.drone_id for d in inputs.instance.drones)
    cpu = dict.fromkeys(ids, 0.0)
    nodes: dict[int, AllocationNode] = {}
    for i in ids:
        t0 = time.process_time()
        nodes[i] = AllocationNode(inputs, i)
        nodes[i].start()
        cpu[i] += time.process_time() - t0
    agreed: dict[int, str] = {}
    ticks = delivered = 0
    ticks_done = -1
    while len(agreed) < len(ids):
        ticks += 1
        if ticks > 100_000:
            raise RuntimeError("gossip did not converge")
        outbox: list[tuple[int, StateMessage]] = [(i, nodes[i].state_message()) for i in ids]
        for src, msg in outbox:
            for dst in ids:
                if dst == src or rng.random() < p_loss:
                    continue
                delivered += 1
                t0 = time.process_time()
                outs: list[NodeOutput] = nodes[dst].handle(msg)
                cpu[dst] += time.process_time() - t0
                for out in outs:  # Publish outputs are covered by the next tick's broadcast
                    if isinstance(out, HashesAgreed):
                        agreed[dst] = out.assignment_hash
        if ticks_done < 0 and all(n.done for n in nodes.values()):
            ticks_done = ticks
    hashes = set(agreed.values())
    assert len(hashes) == 1
    return ticks_done, ticks, delivered, cpu, hashes.pop()


def bench_gossip(seeds: int, large_seeds: int) -> None:
    print("## Replicated auction over lossy gossip (full mesh, one broadcast per drone per tick)\n")
    print(
        "| N×M | rule | p = 0 | p = 0.2 | p = 0.5 | messages/drone (p = 0.2) "
        "| identical on all drones, = centralised replay |"
    )
    print("|---|---|---|---|---|---|---|")
    rows: list[tuple[str, Case, int]] = [
        ("3×10", Case("", 3, 10, False, False), seeds),
        ("10×100", Case("", 10, 100, False, False), large_seeds),
    ]
    for label, case, n_seeds in rows:
        for name, config in (("auction", AllocatorConfig.auction()), ("chaos-bid", AllocatorConfig.chaos_bid())):
            cells: list[str] = []
            msgs = 0.0
            ok = 0
            total = 0
            for p in (0.0, 0.2, 0.5):
                ticks_done: list[int] = []
                for seed in range(n_seeds):
                    inputs = EpochInputs(0, _instance(case, seed), config)
                    done, _, delivered, _, digest = _run_ticks(inputs, np.random.default_rng(10_000 + seed), p)
                    ticks_done.append(done)
                    total += 1
                    ok += digest == centralised_replay(inputs).assignment_hash
                    if p == 0.2:
                        msgs += delivered / case.n_drones / n_seeds
                cells.append(f"{statistics.fmean(ticks_done):.1f} (max {max(ticks_done)})")
            print(f"| {label} | {name} | {' | '.join(cells)} | {msgs:.0f} | {ok}/{total} |")
    print(
        "\nTicks until every drone holds the final assignment (mean over seeds; 3×10: "
        f"{seeds} seeds, 10×100: {large_seeds}).\n"
    )


def bench_large(large_seeds: int) -> None:
    print(f"## 10×100 ({large_seeds} seeds): makespan and CPU time\n")
    print(
        "| starts | rule | makespan / SSI alone | makespan / lower bound | CPU per drone, mean (max) "
        "| whole team, one process |"
    )
    print("|---|---|---|---|---|---|")
    for base_start in (False, True):
        case = Case("", 10, 100, base_start, False)
        for name, config in (
            ("auction (default)", AllocatorConfig.auction()),
            ("auction, SSI alone", AllocatorConfig.auction(local_search=False)),
            ("chaos-bid", AllocatorConfig.chaos_bid()),
        ):
            vs_ssi: list[float] = []
            vs_lb: list[float] = []
            per_drone: list[float] = []
            per_drone_max: list[float] = []
            team: list[float] = []
            for seed in range(large_seeds):
                inst = _instance(case, seed)
                ssi = allocate(inst, AllocatorConfig.auction(local_search=False)).makespan_us
                inputs = EpochInputs(0, inst, config)
                t0 = time.process_time()
                result = centralised_replay(inputs)
                team.append(time.process_time() - t0)
                vs_ssi.append(result.makespan_us / ssi)
                vs_lb.append(result.makespan_us / _lower_bound_us(compile_problem(inst)))
                _, _, _, cpu, digest = _run_ticks(inputs, np.random.default_rng(seed), 0.0)
                assert digest == result.assignment_hash
                per_drone.append(statistics.fmean(cpu.values()))
                per_drone_max.append(max(cpu.values()))
            print(
                f"| {'base' if base_start else 'random'} | {name} | {statistics.fmean(vs_ssi):.3f} "
                f"({min(vs_ssi):.3f}–{max(vs_ssi):.3f}) | {statistics.fmean(vs_lb):.2f} | "
                f"{statistics.fmean(per_drone):.3f} s ({max(per_drone_max):.3f} s) | "
                f"{statistics.fmean(team):.3f} s |"
            )
    print(
        "\nCPU per drone: process time inside that drone's AllocationNode calls in a lossless full-mesh run "
        "(own bids, merging, closing rounds, local search, hashing), single thread.\n"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=100, help="instances per small row (default 100)")
    parser.add_argument("--large-seeds", type=int, default=5, help="10×100 instances (default 5)")
    parser.add_argument("--gossip-seeds", type=int, default=50, help="3×10 gossip instances (default 50)")
    args = parser.parse_args(argv)
    sections: list[Callable[[], None]] = [
        lambda: bench_quality(args.seeds),
        lambda: bench_large(args.large_seeds),
        lambda: bench_gossip(args.gossip_seeds, args.large_seeds),
    ]
    t0 = time.perf_counter()
    for section in sections:
        section()
        sys.stdout.flush()
    print(f"_Benchmark wall time {time.perf_counter() - t0:.1f} s._")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
