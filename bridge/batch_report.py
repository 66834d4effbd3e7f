"""What ``skybid batch`` reports (pure): the seed range, one row per run, the progress line, the summary table
and the command that replays a failing seed. The runner (`bridge.batch`) does the processes and files."""

from __future__ import annotations

import re
import shlex
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

MAX_SEEDS = 100_000
MAX_SEED = 2**63 - 1  # a TOML integer

# The CSV's columns, in order (the JSON rows have the same keys).
COLUMNS = ("seed", "status", "completed", "collisions", "depleted", "makespan_s", "min_separation_m",
           "min_obstacle_clearance_m", "real_time_factor", "sim_time_s", "wall_s", "exit_code", "reason",
           "scenario_file", "out_dir", "replay", "host")

_RANGE = re.compile(r"^\s*(\d+)\s*(?:\.\.\s*(\d+)\s*)?$")


class SeedRangeError(ValueError):
    pass


def parse_seeds(text: str) -> range:
    """``A..B`` (both included) or a single ``N``; seeds are non-negative integers."""
    m = _RANGE.match(text)
    if not m:
        raise SeedRangeError(f"expected a seed range A..B (e.g. 1..20) or one seed N, got {text!r}")
    lo = int(m.group(1))
    hi = int(m.group(2)) if m.group(2) is not None else lo
    if hi < lo:
        raise SeedRangeError(f"empty seed range {text!r}: the last seed ({hi}) is below the first ({lo})")
    if hi > MAX_SEED:
        raise SeedRangeError(f"seed {hi} is too large (at most {MAX_SEED})")
    if hi - lo + 1 > MAX_SEEDS:
        raise SeedRangeError(f"{hi - lo + 1} seeds in {text!r}: at most {MAX_SEEDS} per batch")
    return range(lo, hi + 1)


def replay_command(scenario_file: str) -> str:
    """The one command that flies a variant again, as the batch flew it (lockstep: the same result)."""
    return f"skybid run {shlex.quote(scenario_file)} --speed max"


def failure_reason(result: Mapping[str, Any] | None, exit_code: int) -> str:
    """'' for a run that passed, else why it failed (the first that applies)."""
    if result is None:
        return f"no result.json (skybid run exited with {exit_code})"
    reasons = []
    if int(result.get("collisions") or 0):
        reasons.append(f"{result['collisions']} collision(s)")
    if int(result.get("depleted") or 0):
        reasons.append(f"{result['depleted']} depleted battery(ies)")
    if not result.get("completed"):
        reasons.append("mission not completed")
    if exit_code not in (0, 1):
        reasons.append(f"skybid run exited with {exit_code}")
    return ", ".join(reasons)


def make_row(seed: int, result: Mapping[str, Any] | None, *, exit_code: int, wall_s: float, scenario_file: str,
             out_dir: str, host: str = "") -> dict[str, Any]:
    """One run's row from its result.json (None: it wrote none)."""
    r: Mapping[str, Any] = result or {}
    reason = failure_reason(result, exit_code)
    # Makespan: first take-off to last landing for a waypoint mission, the flown time for a circle.
    makespan = r.get("all_landed_s")
    if makespan is None and r.get("mission_completed") is not None and "waypoints" not in r:
        makespan = r.get("sim_time_s")
    return {
        "seed": seed, "status": "FAILED" if reason else "ok", "completed": bool(r.get("completed", False)),
        "collisions": int(r.get("collisions") or 0), "depleted": int(r.get("depleted") or 0),
        "makespan_s": makespan, "min_separation_m": r.get("min_separation_m"),
        "min_obstacle_clearance_m": r.get("min_obstacle_clearance_m"),
        "real_time_factor": r.get("real_time_factor"), "sim_time_s": r.get("sim_time_s"),
        "wall_s": round(wall_s, 2), "exit_code": exit_code, "reason": reason, "scenario_file": scenario_file,
        "out_dir": out_dir, "replay": replay_command(scenario_file) if reason else "", "host": host,
    }


def progress_line(total: int, done: int, failed: int, running: int, elapsed_s: float, width: int = 24) -> str:
    """``[#######.........]  3/8 runs  1 failed  2 running  41 s  ETA 70 s``: plain text, no terminal codes."""
    filled = round(width * done / total) if total else width
    eta = f"  ETA {elapsed_s / done * (total - done):.0f} s" if 0 < done < total else ""
    return (f"[{'#' * filled}{'.' * (width - filled)}] {done:>{len(str(total))}}/{total} runs  {failed} failed  "
            f"{running} running  {elapsed_s:.0f} s{eta}")


def _num(v: Any, digits: int = 2) -> str:
    return "-" if v is None else f"{float(v):.{digits}f}"


def _stats(xs: Sequence[float]) -> str:
    if not xs:
        return "-"
    return f"median {statistics.median(xs):.2f}, min {min(xs):.2f}, max {max(xs):.2f}"


def summary(rows: Sequence[Mapping[str, Any]], *, total: int, wall_s: float, interrupted: bool = False,
            max_table_rows: int = 50) -> str:
    """The end-of-batch text: a table of the runs (only the failures beyond ``max_table_rows``), the totals,
    throughput, and each failing seed with the command that replays it."""
    rows = sorted(rows, key=lambda r: int(r["seed"]))
    failed = [r for r in rows if r["status"] != "ok"]
    shown = rows if len(rows) <= max_table_rows else failed
    head = ("seed", "status", "completed", "collisions", "depletions", "makespan s", "closest drone m",
            "obstacle clear m", "RTF", "wall s")
    table = [[str(r["seed"]), str(r["status"]), "yes" if r["completed"] else "no", str(r["collisions"]),
              str(r["depleted"]), _num(r["makespan_s"], 1), _num(r["min_separation_m"]),
              _num(r["min_obstacle_clearance_m"]), _num(r["real_time_factor"], 1), _num(r["wall_s"], 1)]
             for r in shown]
    widths = [max(len(h), *(len(row[i]) for row in table)) if table else len(h) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in table]
    if len(shown) < len(rows):
        lines.append(f"({len(rows) - len(shown)} passing runs not shown; every run is in the CSV and JSON)")
    seps = [float(r["min_separation_m"]) for r in rows if r["min_separation_m"] is not None]
    clears = [float(r["min_obstacle_clearance_m"]) for r in rows if r["min_obstacle_clearance_m"] is not None]
    per_hour = len(rows) / wall_s * 3600.0 if wall_s > 0 else 0.0
    lines += [
        "",
        f"runs {len(rows)}/{total}{' (interrupted: the others did not finish)' if interrupted else ''}: "
        f"completed {sum(1 for r in rows if r['completed'])}, failed {len(failed)}, "
        f"collisions {sum(int(r['collisions']) for r in rows)}, depletions {sum(int(r['depleted']) for r in rows)}",
        f"makespan s: {_stats([float(r['makespan_s']) for r in rows if r['makespan_s'] is not None])}",
        f"closest approach: drones {min(seps):.2f} m, obstacles {min(clears):.2f} m" if seps and clears else
        f"closest approach: drones {_num(min(seps) if seps else None)} m, "
        f"obstacles {_num(min(clears) if clears else None)} m",
        f"real-time factor: {_stats([float(r['real_time_factor']) for r in rows if r['real_time_factor']])}",
        f"wall {wall_s:.1f} s, {per_hour:.0f} missions/hour",
    ]
    for r in failed:
        lines.append(f"FAILED seed {r['seed']}: {r['reason']}")
        lines.append(f"  replay: {r['replay']}")
    return "\n".join(lines)
