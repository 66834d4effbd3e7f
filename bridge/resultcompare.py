"""What of a run's ``result.json`` must be the same whichever way it was run (multi-process or ``--in-process``),
and the comparison (pure).

Measured (docs/benchmarks.md, "Identical results across modes"): two multi-process lockstep runs of the same
scenario and seed agree on every decision (assignment, who visits what, returns and their reasons, completion,
collisions, depletions) but not always to the tick: an onboard process reacts to a finished action (ready,
take-off done) a few milliseconds of wall time late, and the world, whose samples the link answers by itself
meanwhile, runs on 1-3 ticks; under load more. So event times are compared to ``TIME_TOL_S``, distances and
charges to a small tolerance, and what depends on the wall clock or the transport is left out:

* wall time and real-time factor (and the in-process run's ``timing``), the output folder, the mode flag;
* MAVLink frame counts and gossip message counts (heartbeats and re-publications follow the wall clock);
* ``final_soc`` (a drone charging on its pad after the mission gains charge until it is stopped, in wall time).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

TIME_TOL_S = 0.05  # 5 ticks: two multi-process runs differ by up to 0.03 s in the event times we measured
DISTANCE_TOL_M = 0.01
SOC_TOL = 0.005

EXCLUDED = frozenset({"wall_time_s", "real_time_factor", "out_dir", "in_process", "mavlink", "stopped_by_operator",
                      "final_soc", "messages", "timing"})
_TIME_KEYS = ("_s", "at_s")
_DISTANCE_KEYS = ("_m",)
_SOC_KEYS = ("soc", "min_soc", "soc_at_returns")


def _tolerance(key: str) -> float:
    if key in _SOC_KEYS:
        return SOC_TOL
    if key.endswith(_DISTANCE_KEYS):
        return DISTANCE_TOL_M
    if key.endswith(_TIME_KEYS):
        return TIME_TOL_S
    return 0.0


def differences(a: Any, b: Any, path: str = "", key: str = "") -> list[str]:
    """Where two results differ beyond what may differ between runs (empty: the same)."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            if k in EXCLUDED:
                continue
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'first' if k in a else 'second'}")
                continue
            out += differences(a[k], b[k], f"{path}.{k}", str(k))
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in differences(x, y, f"{path}[{i}]", key)]
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float) or not isinstance(b, int | float):
        return [] if a == b else [f"{path}: {a!r} vs {b!r}"]
    tol = _tolerance(key)
    if math.isnan(a) and math.isnan(b):
        return []
    if abs(a - b) <= tol + 1e-9:
        return []
    return [f"{path}: {a!r} vs {b!r}" + (f" (tolerance {tol:g})" if tol else "")]
