"""Benchmark of the physics kernel `simvehicle.world.physics.advance`.

Prints a table with, for N = 1, 2, 10, 20 vehicles:

* the cost of one `advance` call of 5 RK4 steps (10 ms of simulated time at dt = 2 ms, inner loop at
  every step), numba-compiled and as plain Python (``NUMBA_DISABLE_JIT=1``, the same kernel source);
* the cost per vehicle-step, from calls of 500 steps (dispatch overhead amortised);
* the real-time factor the physics alone would allow (10 ms / cost of one call).

and the import time plus the first-call time of a cold compile (empty numba cache) and of a cached load.
Every measurement runs in a fresh child process so that the JIT mode and the cache directory are clean.

Usage::

    .venv/bin/python bench/bench_physics.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SIZES = (1, 2, 10, 20)
DT_S = 0.002
STEPS_PER_CALL = 5


def _make_world(n: int) -> tuple[Any, ...]:
    import numpy as np

    import simvehicle.world.physics as ph
    import simvehicle.world.quadrotor as quad
    from simvehicle.world.params import QuadParams, pack_params

    params = [QuadParams() if i % 2 == 0 else QuadParams.paper_battery() for i in range(n)]
    state = np.array([quad.hover_state(p, (3.0 * i, 0.0, 10.0), 0.1 * i) for i, p in enumerate(params)])
    filt = np.array([quad.level_filter(0.1 * i) for i in range(n)])
    cmd = np.array([quad.command_from_acceleration((0.5, -0.3, 0.1), 0.1 * i + 0.2, p) for i, p in enumerate(params)])
    return state, filt, cmd, pack_params(params), np.zeros(n), np.zeros((n, ph.OUT_SIZE))


def _time_calls(n: int, n_steps: int, budget_s: float) -> float:
    """Median over batches of the wall time of one advance call [s]."""
    import simvehicle.world.physics as ph

    state, filt, cmd, params, ground, out = _make_world(n)
    ph.advance(state, filt, cmd, params, ground, DT_S, n_steps, out)  # compile / warm up
    t0 = time.perf_counter()
    ph.advance(state, filt, cmd, params, ground, DT_S, n_steps, out)
    one = max(time.perf_counter() - t0, 1e-7)
    per_batch = max(1, int(budget_s / 7 / one))
    samples = []
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            ph.advance(state, filt, cmd, params, ground, DT_S, n_steps, out)
        samples.append((time.perf_counter() - t0) / per_batch)
    return statistics.median(samples)


def _child_timing(budget_s: float) -> dict[str, Any]:
    result: dict[str, Any] = {"call_us": {}, "step_us": {}}
    for n in SIZES:
        result["call_us"][n] = _time_calls(n, STEPS_PER_CALL, budget_s) * 1e6
        long_steps = 500
        result["step_us"][n] = _time_calls(n, long_steps, budget_s) * 1e6 / (long_steps * n)
    return result


def _child_compile() -> dict[str, Any]:
    t0 = time.perf_counter()
    import simvehicle.world.physics as ph

    import_s = time.perf_counter() - t0
    state, filt, cmd, params, ground, out = _make_world(1)
    t0 = time.perf_counter()
    ph.advance(state, filt, cmd, params, ground, DT_S, STEPS_PER_CALL, out)
    return {"import_s": import_s, "first_call_s": time.perf_counter() - t0}


def _run_child(mode: str, env_extra: dict[str, str], budget_s: float = 0.0) -> dict[str, Any]:
    env = {**os.environ, **env_extra}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, __file__, "--child", mode, "--budget", str(budget_s)],
        env=env,
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    )
    data: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="shorter timing budget")
    parser.add_argument("--child", choices=["timing", "compile"], help=argparse.SUPPRESS)
    parser.add_argument("--budget", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child == "timing":
        print(json.dumps(_child_timing(args.budget)))
        return 0
    if args.child == "compile":
        print(json.dumps(_child_compile()))
        return 0

    import numba
    import numpy

    budget = 0.3 if args.quick else 1.0
    with tempfile.TemporaryDirectory() as cache_dir:
        cache_env = {"NUMBA_CACHE_DIR": cache_dir}
        cold = _run_child("compile", cache_env)
        cached = _run_child("compile", cache_env)
        plain_import = _run_child("compile", {"NUMBA_DISABLE_JIT": "1"})
        jit = _run_child("timing", cache_env, budget)
    plain = _run_child("timing", {"NUMBA_DISABLE_JIT": "1"}, budget)

    print(f"simvehicle.world.physics.advance: RK4 dt = {DT_S * 1e3:g} ms, inner loop every step")
    print(
        f"python {sys.version.split()[0]}, numpy {numpy.__version__}, numba {numba.__version__}, {os.cpu_count()} CPUs"
    )
    print()
    header = (
        f"{'N':>3} | {'numba: 1 call':>14} | {'plain: 1 call':>14} | {'speed-up':>8} | "
        f"{'numba / veh-step':>16} | {'plain / veh-step':>16} | {'RT factor (numba)':>17}"
    )
    print(f"one call = {STEPS_PER_CALL} steps = {STEPS_PER_CALL * DT_S * 1e3:g} ms simulated; times in us")
    print(header)
    print("-" * len(header))
    for n in SIZES:
        key = str(n)
        j_call = jit["call_us"][key]
        p_call = plain["call_us"][key]
        rt = STEPS_PER_CALL * DT_S / (j_call * 1e-6)
        print(
            f"{n:>3} | {j_call:>14.2f} | {p_call:>14.0f} | {p_call / j_call:>7.0f}x | "
            f"{jit['step_us'][key]:>16.3f} | {plain['step_us'][key]:>16.1f} | {rt:>16.0f}x"
        )
    print()
    print(f"import simvehicle.world.physics (numba):  {cached['import_s'] * 1e3:8.1f} ms")
    print(f"import simvehicle.world.physics (no JIT): {plain_import['import_s'] * 1e3:8.1f} ms")
    print(f"first advance call, cold compile:       {cold['first_call_s'] * 1e3:8.1f} ms")
    print(f"first advance call, cached on disk:     {cached['first_call_s'] * 1e3:8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
