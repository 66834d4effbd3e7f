"""Issue 17's S1/S2 targets, with the noise floor of an autopilot whose own estimate is noisier than them.

Pure: figures from series, no I/O except :func:`read_certificates` (one CSV of a run).

* **Targets** (`Targets`): S1 first below 2 cm by 8 s and below it for good after, RMS ≤ 1 cm after 8 s;
  S2 clearance ≥ 0.2 m and back below 5 cm within 3 s of deviating by more than 10 cm near the obstacle.
* **Noise floor** (`NoiseFloor`): the autopilot's *own* position hold at the circle's start, measured the
  same way (LOCAL_POSITION_NED against the hold point, the same window after 8 s): `skybid run CIRCLE
  --autopilot KIND --own-control hold`. Where 1.5× the floor exceeds a target, the target becomes 1.5× the
  floor (:func:`targets_for`): the issue's "within 1.5× of the autopilot's own position hold". The S2
  thresholds scale the same way (recovered: 1.5× the floor's peak; deviation: twice that).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bridge.metrics import avoidance

__all__ = [
    "FLOOR_FACTOR",
    "CertSeries",
    "NoiseFloor",
    "Targets",
    "back_on_track_s",
    "noise_floor",
    "read_certificates",
    "targets_for",
    "window_figures",
]

Vec3 = tuple[float, float, float]

FLOOR_FACTOR = 1.5
CONVERGE_S = 8.0


@dataclass(frozen=True, slots=True)
class Targets:
    """Thresholds of S1/S2 (defaults: the issue's, for an estimate quieter than them)."""

    s1_below_m: float = 0.02
    s1_rms_m: float = 0.01
    s1_by_s: float = CONVERGE_S
    s2_clearance_m: float = 0.2
    s2_back_s: float = 3.0
    s2_recovered_m: float = 0.05
    s2_deviation_m: float = 0.10

    @property
    def is_default(self) -> bool:
        return self == Targets()


@dataclass(frozen=True, slots=True)
class NoiseFloor:
    """The autopilot's own hold over the S1 window: RMS and peak error (m)."""

    rms_m: float
    peak_m: float


@dataclass(frozen=True, slots=True)
class CertSeries:
    """The certificate log's time (mission s), |e| (m) and reference position (ENU m), row by row."""

    times_s: tuple[float, ...]
    errors_m: tuple[float, ...]
    refs_enu_m: tuple[Vec3, ...]


def read_certificates(path: Path) -> CertSeries:
    """Read a run's ``droneN/certificates.csv`` (empty series if it is missing)."""
    if not path.exists():
        return CertSeries((), (), ())
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return CertSeries(tuple(float(r["t_s"]) for r in rows), tuple(float(r["err_m"]) for r in rows),
                      tuple((float(r["ref_x_m"]), float(r["ref_y_m"]), float(r["ref_z_m"])) for r in rows))


def window_figures(times: Sequence[float], errors: Sequence[float], from_s: float = CONVERGE_S,
                   until_s: float | None = None) -> tuple[float, float]:
    """(RMS, peak) of the error from ``from_s`` (to ``until_s``); (inf, inf) for an empty window."""
    tail = [e for t, e in zip(times, errors, strict=True) if t >= from_s and (until_s is None or t <= until_s)]
    if not tail:
        return math.inf, math.inf
    return math.sqrt(sum(e * e for e in tail) / len(tail)), max(tail)


def noise_floor(hold: CertSeries, until_s: float | None = None) -> NoiseFloor:
    """The floor from an ``--own-control hold`` run's certificate log (errors against the hold point)."""
    rms, peak = window_figures(hold.times_s, hold.errors_m, CONVERGE_S, until_s)
    return NoiseFloor(rms, peak)


def back_on_track_s(times: Sequence[float], errors: Sequence[float], refs: Sequence[Vec3],
                    obstacles: Sequence[tuple[Vec3, float]], targets: Targets) -> float | None:
    """S2's time from deviating near the obstacle until back on track, with ``targets``' thresholds; 0 when
    tracking was established and never left the recovered band past the obstacle (an autopilot whose noise
    band is wider than the deviation); None when it never got back."""
    start, back = avoidance(times, errors, refs, obstacles, targets.s2_deviation_m, targets.s2_recovered_m)
    if start is None and any(e < targets.s2_recovered_m for e in errors):
        return 0.0
    return back


def targets_for(floor: NoiseFloor | None) -> Targets:
    """The targets for an autopilot with this floor (module docstring); the issue's when it is quiet."""
    base = Targets()
    if floor is None:
        return base
    below = max(base.s1_below_m, FLOOR_FACTOR * floor.peak_m)
    recovered = max(base.s2_recovered_m, FLOOR_FACTOR * floor.peak_m)
    return Targets(s1_below_m=below, s1_rms_m=max(base.s1_rms_m, FLOOR_FACTOR * floor.rms_m),
                   s2_recovered_m=recovered, s2_deviation_m=max(base.s2_deviation_m, 2.0 * recovered))
