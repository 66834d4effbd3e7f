"""Run metrics from the logs of a run, with no I/O: the numbers of `result.json`.

Definitions (control.md §6.1–6.2 and the issue's list):

* ``convergence_time_s``: the first mission time after which the tracking error stays below 2 cm until the
  end (None if it never settles).
* ``tracking_rmse_m``: RMS tracking error after convergence.
* ``min_obstacle_clearance_m``: minimum distance from the vehicle centre to any obstacle surface.
* ``avoidance_duration_s``: from the first time the error exceeds 10 cm near an obstacle (the reference within
  ``NEAR_OBSTACLE_M`` of its surface) after tracking was established (error below 5 cm), until it is back
  below 5 cm. "Near" keeps a controller's own overshoot elsewhere from counting as avoidance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

CONVERGED_M = 0.02
DEVIATION_M = 0.10
RECOVERED_M = 0.05
NEAR_OBSTACLE_M = 3.0


@dataclass(frozen=True, slots=True)
class TrackingMetrics:
    convergence_time_s: float | None
    tracking_rmse_m: float | None
    min_obstacle_clearance_m: float | None
    avoidance_duration_s: float | None
    avoidance_start_s: float | None
    first_below_m: dict[str, float | None]


def first_time_below(times: Sequence[float], errors: Sequence[float], threshold_m: float) -> float | None:
    return next((t for t, e in zip(times, errors, strict=True) if e < threshold_m), None)


def convergence_time(times: Sequence[float], errors: Sequence[float], threshold_m: float = CONVERGED_M
                     ) -> float | None:
    settled: float | None = None
    for t, e in zip(times, errors, strict=True):
        if e >= threshold_m:
            settled = None
        elif settled is None:
            settled = t
    return settled


def clearance(positions: Sequence[Vec3], obstacles: Sequence[tuple[Vec3, float]]) -> float | None:
    if not obstacles or not positions:
        return None
    return min(math.dist(p, c) - r for p in positions for c, r in obstacles)


def avoidance(times: Sequence[float], errors: Sequence[float], references: Sequence[Vec3],
              obstacles: Sequence[tuple[Vec3, float]], deviation_m: float = DEVIATION_M,
              recovered_m: float = RECOVERED_M) -> tuple[float | None, float | None]:
    """(start, duration) of the first deviation above 10 cm near an obstacle after the error was below 5 cm
    (other thresholds for an autopilot with a noise floor above them: bridge/control_targets.py)."""
    tracking = False
    start: float | None = None
    for t, e, r in zip(times, errors, references, strict=True):
        if start is None:
            if e < recovered_m:
                tracking = True
            elif tracking and e > deviation_m and clearance([r], obstacles) is not None and \
                    min(math.dist(r, c) - rad for c, rad in obstacles) < NEAR_OBSTACLE_M:
                start = t
        elif e < recovered_m:
            return start, t - start
    return start, None


def tracking_metrics(times: Sequence[float], errors: Sequence[float], positions: Sequence[Vec3],
                     references: Sequence[Vec3], obstacles: Sequence[tuple[Vec3, float]]) -> TrackingMetrics:
    conv = convergence_time(times, errors)
    rmse = None
    if conv is not None:
        tail = [e for t, e in zip(times, errors, strict=True) if t >= conv]
        rmse = math.sqrt(sum(e * e for e in tail) / len(tail)) if tail else None
    start, duration = avoidance(times, errors, references, obstacles) if obstacles else (None, None)
    return TrackingMetrics(
        convergence_time_s=conv, tracking_rmse_m=rmse,
        min_obstacle_clearance_m=clearance(positions, obstacles),
        avoidance_duration_s=duration, avoidance_start_s=start,
        first_below_m={f"{thr:g}": first_time_below(times, errors, thr) for thr in (0.10, 0.05, 0.02)},
    )
