"""Seeded family of S1/S2 circle variants beyond the shipped geometry (issue 17, item 3).

:func:`variant` is a pure function of ``(seed, with_obstacle)``: radius 3–6 m, period 12–24 s, circle
altitude 5–12 m above ground, the base anywhere (x, y in ±40 m, on a 0–1 m high pad), the start up to 7 m
from the reference's point at t = 0 (straight above the base: take-offs go straight up), and for S2 one
sphere of radius 0.3–0.6 m centred on the circle at any phase, with a margin δ of 0.2–0.3 m. The sphere
is placed where the reference reaches it 10 s after the start or later (within one lap), so tracking is
established first, as the avoidance metric needs (bridge/metrics.py). :func:`scenario_toml` writes it
as a scenario file for ``skybid run`` (docs/scenarios.md); :func:`misses` checks the issue's S1/S2
targets (or an autopilot's, bridge/control_targets.py) on a run's result and the certificate log's series.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from bridge.control_targets import Targets, back_on_track_s, window_figures

__all__ = ["S1_CONVERGE_S", "CircleVariant", "misses", "s1_figures", "scenario_toml", "variant"]

Vec3 = tuple[float, float, float]

S1_CONVERGE_S = 8.0  # first below 2 cm by then, and below 2 cm for good after
S1_RMS_M = 0.01  # RMS tracking error after S1_CONVERGE_S
S2_CLEARANCE_M = 0.2
S2_BACK_S = 3.0  # back below 5 cm within this after the first deviation above 10 cm
OBSTACLE_AFTER_S = 10.0
S2_TAIL_S = 8.0  # mission time after the reference passes the obstacle centre
S1_DURATION_S = 18.0  # RMS and max error over the 10 s after S1_CONVERGE_S


@dataclass(frozen=True, slots=True)
class CircleVariant:
    """One generated circle scenario (ENU, m, s)."""

    seed: int
    center_enu_m: Vec3
    radius_m: float
    period_s: float
    start_enu_m: Vec3
    base_enu_m: Vec3
    duration_s: float
    obstacle_center_enu_m: Vec3 | None = None
    obstacle_radius_m: float = 0.0
    margin_m: float = 0.2
    obstacle_time_s: float | None = None  # when the reference passes the obstacle centre

    @property
    def start_offset_m(self) -> float:
        """Distance of the start from the reference at t = 0, m."""
        c = self.center_enu_m
        return math.dist(self.start_enu_m, (c[0] + self.radius_m, c[1], c[2]))

    @property
    def name(self) -> str:
        return f"circle-variant-{'s2' if self.obstacle_center_enu_m else 's1'}-{self.seed}"


def _r(x: float) -> float:
    return round(x, 3)


def variant(seed: int, with_obstacle: bool) -> CircleVariant:
    """The variant of ``seed`` (S2 if ``with_obstacle``, else S1); same seed, same geometry."""
    rng = random.Random(seed * 2 + (1 if with_obstacle else 0))
    for _ in range(1000):
        radius = _r(rng.uniform(3.0, 6.0))
        period = _r(rng.uniform(12.0, 24.0))
        alt = _r(rng.uniform(5.0, 12.0))
        center = (_r(rng.uniform(-40.0, 40.0)), _r(rng.uniform(-40.0, 40.0)), alt)
        p0 = (center[0] + radius, center[1], alt)  # CircleReference at t = 0 (phase 0)
        # Start: a random direction, up to 7 m from p0, at least 2.5 m above a 0-1 m pad.
        off = rng.uniform(0.0, 7.0)
        u = rng.uniform(-1.0, 1.0)
        az = rng.uniform(0.0, 2.0 * math.pi)
        c = math.sqrt(1.0 - u * u)
        start = (_r(p0[0] + off * c * math.cos(az)), _r(p0[1] + off * c * math.sin(az)), _r(alt + off * u))
        base = (start[0], start[1], _r(rng.uniform(0.0, 1.0)))
        if start[2] - base[2] < 2.5:
            continue
        if not with_obstacle:
            return CircleVariant(seed, center, radius, period, start, base, S1_DURATION_S)
        t_obs = _r(rng.uniform(OBSTACLE_AFTER_S, OBSTACLE_AFTER_S + period))
        th = 2.0 * math.pi * t_obs / period
        ob = (_r(center[0] + radius * math.cos(th)), _r(center[1] + radius * math.sin(th)), alt)
        ob_r = _r(rng.uniform(0.3, 0.6))
        margin = _r(rng.uniform(0.2, 0.3))
        # Keep the start and the vertical take-off column well away from the sphere.
        if math.dist(start, ob) < ob_r + 1.5 or math.hypot(start[0] - ob[0], start[1] - ob[1]) < ob_r + 1.5:
            continue
        return CircleVariant(seed, center, radius, period, start, base, _r(t_obs + S2_TAIL_S), ob, ob_r, margin,
                             t_obs)
    raise AssertionError("unreachable: the rejection sampler always finds a variant")


def _vec(v: Vec3) -> str:
    return f"[{v[0]!r}, {v[1]!r}, {v[2]!r}]"


def scenario_toml(v: CircleVariant) -> str:
    """The variant as a scenario file (docs/scenarios.md), point-mass vehicle as in S1/S2."""
    lines = [f'name = "{v.name}"',
             f'description = "generated S1/S2 variant, seed {v.seed} (bridge/circle_variants.py)"',
             f"seed = {v.seed}", ""]
    if v.obstacle_center_enu_m is not None:
        lines += ["[world]", f"obstacles = [{{ center = {_vec(v.obstacle_center_enu_m)}, "
                  f"radius_m = {v.obstacle_radius_m!r} }}]", ""]
    lines += ["[[drones]]", "id = 1", f"base = {_vec(v.base_enu_m)}", "collision_radius_m = 0.0", "",
              "[mission]", 'kind = "circle"', 'controller = "clbf"',
              f"takeoff_alt_m = {_r(v.start_enu_m[2] - v.base_enu_m[2])!r}",
              f"safety_margin_m = {v.margin_m!r}", "vehicle_radius_m = 0.0", "",
              "[mission.circle]", f"center = {_vec(v.center_enu_m)}", f"radius_m = {v.radius_m!r}",
              f"period_s = {v.period_s!r}", f"start = {_vec(v.start_enu_m)}", f"duration_s = {v.duration_s!r}", ""]
    return "\n".join(lines)


def s1_figures(times: Sequence[float], errors: Sequence[float], until_s: float | None = None,
               below_m: float = 0.02) -> tuple[float | None, float, float]:
    """(first time below ``below_m``, max error after S1_CONVERGE_S, RMS after S1_CONVERGE_S), up to ``until_s``."""
    first = next((t for t, e in zip(times, errors, strict=True) if e < below_m), None)
    rms, peak = window_figures(times, errors, S1_CONVERGE_S, until_s)
    return first, peak, rms


def misses(v: CircleVariant, result: Mapping[str, object], times: Sequence[float], errors: Sequence[float],
           targets: Targets = Targets(), refs: Sequence[Vec3] | None = None) -> list[str]:
    """The targets this run misses (empty: all met). For S2 variants only S1's first time below the S1
    threshold is checked: the bypass starts bending the reference seconds before the sphere. With targets
    other than the issue's (an autopilot's noise floor, bridge/control_targets.py) the back-on-track time is
    measured here from ``refs`` with their thresholds instead of taken from the result."""
    t = targets
    out: list[str] = []
    if not result.get("completed"):
        out.append("run not completed")
    first, peak, rms = s1_figures(times, errors, below_m=t.s1_below_m)
    if first is None or first > t.s1_by_s:
        out.append(f"S1 first below {t.s1_below_m:.3f} m at {first} s > {t.s1_by_s} s")
    if v.obstacle_center_enu_m is None and peak >= t.s1_below_m:
        out.append(f"S1 max error after {S1_CONVERGE_S} s {peak:.4f} m >= {t.s1_below_m:.3f} m")
    if v.obstacle_center_enu_m is None and rms > t.s1_rms_m:
        out.append(f"S1 RMS after {S1_CONVERGE_S} s {rms:.4f} m > {t.s1_rms_m:.4f} m")
    if v.obstacle_center_enu_m is not None:
        clr = result.get("min_obstacle_clearance_m")
        if not isinstance(clr, float | int) or clr < t.s2_clearance_m:
            out.append(f"S2 clearance {clr} m < {t.s2_clearance_m} m")
        back = result.get("avoidance_duration_s")
        if not t.is_default:
            if refs is None:
                raise ValueError("targets other than the issue's need the reference series")
            obstacles = [(v.obstacle_center_enu_m, v.obstacle_radius_m)]
            back = back_on_track_s(times, errors, refs, obstacles, t)
        if not isinstance(back, float | int) or back > t.s2_back_s:
            out.append(f"S2 back below {t.s2_recovered_m:.3f} m after {back} s > {t.s2_back_s} s")
        if result.get("collisions"):
            out.append(f"S2 collisions {result.get('collisions')}")
    return out
