"""The dynamics calibration of issue #16 (deliverable 4), as data and pure functions.

`SEQUENCE` is the setpoint sequence flown against a real autopilot and against skybid's flavour
(`tests.fidelity.dynamics_flight` flies it): take-off by command to 10 m, then the setpoint kinds the onboard
module sends, answered one per LOCAL_POSITION_NED sample (50 Hz): a position step, a velocity step,
acceleration-only steps, a full (position + velocity + acceleration) move, holds in between, and a landing by
MAV_CMD_NAV_LAND. `metrics` turns a trace (the LOCAL_POSITION_NED samples, stamped with ``time_boot_ms``, and
the phase each belonged to) into the figures compared within `TOLERANCE`.

Everything here is pure: no I/O, no clock; times are the vehicle's.
"""

from __future__ import annotations

import enum
import itertools
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

Vec3 = tuple[float, float, float]

TAKEOFF_ALT_M = 10.0
TOLERANCE = 0.10  # every metric within 10 % of the real autopilot's


class Kind(enum.Enum):
    HOLD = "hold"  # position setpoint: where the previous position target was (or the vehicle, after vel/acc)
    POSITION = "position"  # position setpoint: the hold point + value_ned
    VELOCITY = "velocity"  # velocity-only setpoint value_ned
    ACCELERATION = "acceleration"  # acceleration-only setpoint value_ned
    FULL = "full"  # position + velocity + acceleration of a minimum-jerk move by value_ned over move_s


@dataclass(frozen=True, slots=True)
class Phase:
    id: str
    kind: Kind
    duration_s: float
    value_ned: Vec3 = (0.0, 0.0, 0.0)
    move_s: float = 0.0  # FULL only


SEQUENCE: tuple[Phase, ...] = (
    Phase("hold_start", Kind.HOLD, 4.0),
    Phase("pos_step", Kind.POSITION, 10.0, (5.0, 0.0, 0.0)),
    Phase("vel_step", Kind.VELOCITY, 5.0, (2.0, 0.0, 0.0)),
    Phase("hold_after_vel", Kind.HOLD, 6.0),
    Phase("acc_fwd", Kind.ACCELERATION, 1.0, (2.0, 0.0, 0.0)),
    Phase("acc_back", Kind.ACCELERATION, 1.0, (-2.0, 0.0, 0.0)),
    Phase("hold_after_acc", Kind.HOLD, 6.0),
    Phase("full_move", Kind.FULL, 8.0, (-5.0, 0.0, 0.0), move_s=5.0),
)


def sequence_as_json() -> list[dict[str, object]]:
    """The sequence as the fixtures record it (a changed sequence needs new fixtures)."""
    return [{"id": p.id, "kind": p.kind.value, "duration_s": p.duration_s, "value_ned": list(p.value_ned),
             "move_s": p.move_s} for p in SEQUENCE]


def min_jerk(offset_ned: Vec3, move_s: float, t_s: float) -> tuple[Vec3, Vec3, Vec3]:
    """Position offset, velocity and acceleration of a rest-to-rest minimum-jerk move at ``t_s``."""
    tau = min(max(t_s / move_s, 0.0), 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / move_s if 0.0 < tau < 1.0 else 0.0
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / move_s**2 if 0.0 < tau < 1.0 else 0.0
    pos = (offset_ned[0] * s, offset_ned[1] * s, offset_ned[2] * s)
    vel = (offset_ned[0] * ds, offset_ned[1] * ds, offset_ned[2] * ds)
    acc = (offset_ned[0] * dds, offset_ned[1] * dds, offset_ned[2] * dds)
    return pos, vel, acc


# -- the trace -----------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Sample:
    """One LOCAL_POSITION_NED, NED, with the phase it was answered in ("takeoff", a SEQUENCE id, "land")."""

    t_ms: int
    phase: str
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3


@dataclass(frozen=True, slots=True)
class Trace:
    samples: tuple[Sample, ...]
    phase_start_ms: dict[str, int]  # first sample time of each phase (takeoff: when NAV_TAKEOFF was sent)
    anchor_ned_m: dict[str, Vec3]  # each phase's hold point / reference origin
    disarmed_ms: int | None  # vehicle time of the first disarmed report after the landing
    ground_down_m: float  # the NED z of the vehicle resting on the ground before take-off


def _phase(trace: Trace, pid: str) -> list[Sample]:
    return [s for s in trace.samples if s.phase == pid]


def _since(samples: Sequence[Sample], t0_ms: int) -> list[tuple[float, Sample]]:
    return [((s.t_ms - t0_ms) / 1000.0, s) for s in samples]


def _crossing(ts: Sequence[tuple[float, float]], level: float) -> float | None:
    """First time the series reaches ``level`` (rising), linearly interpolated."""
    for (t0, v0), (t1, v1) in itertools.pairwise(ts):
        if v0 < level <= v1:
            return t0 + (level - v0) / (v1 - v0) * (t1 - t0) if v1 != v0 else t1
    if ts and ts[0][1] >= level:
        return ts[0][0]
    return None


def _slope(ts: Sequence[tuple[float, float]]) -> float:
    """Least-squares slope of (t, v)."""
    n = len(ts)
    if n < 2:
        return math.nan
    mt = sum(t for t, _ in ts) / n
    mv = sum(v for _, v in ts) / n
    den = sum((t - mt) ** 2 for t, _ in ts)
    return sum((t - mt) * (v - mv) for t, v in ts) / den if den > 0 else math.nan


def _windowed_rates(ts: Sequence[tuple[float, float]], window_s: float) -> list[tuple[float, float]]:
    """(t, slope of v over the window centred on t): a derivative robust to sensor noise and uneven rates."""
    out = []
    half = window_s / 2
    lo = hi = 0
    for t, _ in ts:
        while ts[lo][0] < t - half:
            lo += 1
        while hi < len(ts) and ts[hi][0] <= t + half:
            hi += 1
        win = ts[lo:hi]
        if len(win) >= 3 and win[-1][0] - win[0][0] >= 0.6 * window_s:
            out.append((t, _slope(win)))
    return out


def _r(v: float | None, nd: int = 3) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, nd)


def metrics(trace: Trace) -> dict[str, float | None]:
    """The calibration figures of one trace (units in the names; None where the trace lacks the event)."""
    m: dict[str, float | None] = {}
    m |= _takeoff_metrics(trace)
    m |= _position_step_metrics(trace)
    m |= _velocity_step_metrics(trace)
    m |= _acceleration_metrics(trace)
    m |= _full_move_metrics(trace)
    m |= _land_metrics(trace)
    return m


def _takeoff_metrics(trace: Trace) -> dict[str, float | None]:
    samples = _phase(trace, "takeoff")
    t0 = trace.phase_start_ms.get("takeoff")
    none: dict[str, float | None] = {"takeoff_liftoff_delay_s": None, "takeoff_climb_time_s": None,
                                     "takeoff_climb_speed_m_s": None}
    if not samples or t0 is None:
        return none
    alt = [(t, trace.ground_down_m - s.pos_ned_m[2]) for t, s in _since(samples, t0)]
    climb = [(t, -s.vel_ned_m_s[2]) for t, s in _since(samples, t0)
             if 0.2 * TAKEOFF_ALT_M <= trace.ground_down_m - s.pos_ned_m[2] <= 0.8 * TAKEOFF_ALT_M]
    # Lift-off: 0.3 m up (above the estimate's noise on the ground); the climb: from there to 90 % of 10 m.
    liftoff, top = _crossing(alt, 0.3), _crossing(alt, 0.9 * TAKEOFF_ALT_M)
    return {"takeoff_liftoff_delay_s": _r(liftoff),
            "takeoff_climb_time_s": _r(top - liftoff) if top is not None and liftoff is not None else None,
            "takeoff_climb_speed_m_s": _r(statistics.median(v for _, v in climb)) if climb else None}


def _position_step_metrics(trace: Trace) -> dict[str, float | None]:
    samples = _phase(trace, "pos_step")
    step = next(p for p in SEQUENCE if p.id == "pos_step").value_ned[0]
    x0 = trace.anchor_ned_m["pos_step"][0]
    t0 = trace.phase_start_ms["pos_step"]
    frac = [(t, (s.pos_ned_m[0] - x0) / step) for t, s in _since(samples, t0)]
    t10, t90 = _crossing(frac, 0.1), _crossing(frac, 0.9)
    peak = max((f for _, f in frac), default=math.nan)
    speed = max((math.hypot(s.vel_ned_m_s[0], s.vel_ned_m_s[1]) for s in samples), default=math.nan)
    vel = [(t, s.vel_ned_m_s[0]) for t, s in _since(samples, t0)]
    acc = _windowed_rates(vel, 0.2)
    return {"pos_step_rise_time_s": _r(t90 - t10) if t10 is not None and t90 is not None else None,
            "pos_step_time_to_90pct_s": _r(t90),
            "pos_step_overshoot_pct": _r(max(0.0, peak - 1.0) * 100.0, 1),
            "pos_step_peak_speed_m_s": _r(speed),
            "pos_step_peak_accel_m_s2": _r(max((a for _, a in acc), default=math.nan))}


def _velocity_step_metrics(trace: Trace) -> dict[str, float | None]:
    samples = _phase(trace, "vel_step")
    phase = next(p for p in SEQUENCE if p.id == "vel_step")
    target = phase.value_ned[0]
    t0 = trace.phase_start_ms["vel_step"]
    vel = [(t, s.vel_ned_m_s[0]) for t, s in _since(samples, t0)]
    steady = [v for t, v in vel if t >= phase.duration_s - 2.0]
    acc = _windowed_rates(vel, 0.2)
    jerk = _windowed_rates(acc, 0.2)
    return {"vel_step_time_to_90pct_s": _r(_crossing(vel, 0.9 * target)),
            "vel_step_steady_speed_m_s": _r(statistics.fmean(steady)) if steady else None,
            "vel_step_overshoot_pct": _r(max(0.0, max(v for _, v in vel) / target - 1.0) * 100.0, 1) if vel else None,
            "vel_step_peak_accel_m_s2": _r(max((a for _, a in acc), default=math.nan)),
            "vel_step_peak_jerk_m_s3": _r(max((j for _, j in jerk), default=math.nan), 2)}


def _acceleration_metrics(trace: Trace) -> dict[str, float | None]:
    fwd, back = _phase(trace, "acc_fwd"), _phase(trace, "acc_back")
    t0 = trace.phase_start_ms["acc_fwd"]
    cmd = next(p for p in SEQUENCE if p.id == "acc_fwd").value_ned[0]
    vel = [(t, s.vel_ned_m_s[0]) for t, s in _since(fwd + back, t0)]
    v_start = vel[0][1] if vel else 0.0
    dv = [(t, v - v_start) for t, v in vel]
    fwd_s = next(p for p in SEQUENCE if p.id == "acc_fwd").duration_s
    mean_fwd = _slope([(t, v) for t, v in dv if 0.5 * fwd_s <= t <= fwd_s])
    mean_back = _slope([(t, v) for t, v in dv if fwd_s + 0.5 <= t <= fwd_s + 1.0])
    # Lag: when the velocity change reaches what the commanded acceleration gives in 0.25 s, minus 0.25 s
    # (early in the step, so that drag, which caps PX4 SIH's gain near 1 m/s, does not decide it).
    t_quarter = _crossing(dv, cmd * 0.25)
    peak = max((v for _, v in dv), default=math.nan)
    return {"acc_fwd_measured_m_s2": _r(mean_fwd), "acc_back_measured_m_s2": _r(mean_back),
            "acc_lag_s": _r(t_quarter - 0.25) if t_quarter is not None else None,
            "acc_peak_speed_m_s": _r(peak)}


def _full_move_metrics(trace: Trace) -> dict[str, float | None]:
    phase = next(p for p in SEQUENCE if p.id == "full_move")
    samples = _phase(trace, "full_move")
    t0 = trace.phase_start_ms["full_move"]
    x0 = trace.anchor_ned_m["full_move"][0]
    errs = []
    for t, s in _since(samples, t0):
        ref = min_jerk(phase.value_ned, phase.move_s, t)[0][0]
        errs.append((t, s.pos_ned_m[0] - (x0 + ref)))
    during = [abs(e) for t, e in errs if t <= phase.move_s]
    speed = max((abs(s.vel_ned_m_s[0]) for s in samples), default=math.nan)
    return {"full_move_max_error_m": _r(max(during, default=math.nan)),
            "full_move_peak_speed_m_s": _r(speed)}


def _land_metrics(trace: Trace) -> dict[str, float | None]:
    samples = _phase(trace, "land")
    none: dict[str, float | None] = {"land_descent_speed_high_m_s": None, "land_descent_speed_mid_m_s": None,
                                     "land_descent_speed_low_m_s": None, "land_touchdown_to_disarm_s": None}
    if len(samples) < 10:
        return none
    # Heights above where it came to rest (the estimate's ground drifts by decimetres over a flight).
    g = statistics.median(s.pos_ned_m[2] for s in samples[-10:])
    # Descent speeds from the height's least-squares slope over each band (PX4's vertical velocity estimate
    # disagrees with its own height by up to 30 % while it descends).
    def band(lo: float, hi: float) -> float | None:
        pts = [(s.t_ms / 1000.0, g - s.pos_ned_m[2]) for s in samples if lo <= g - s.pos_ned_m[2] <= hi]
        return _r(-_slope(pts)) if len(pts) >= 5 else None

    touchdown = next((s.t_ms for s in samples if g - s.pos_ned_m[2] <= 0.1), None)
    disarm = trace.disarmed_ms
    return {"land_descent_speed_high_m_s": band(6.0, 8.0), "land_descent_speed_mid_m_s": band(1.5, 4.0),
            "land_descent_speed_low_m_s": band(0.3, 0.8),
            "land_touchdown_to_disarm_s": _r((disarm - touchdown) / 1000.0, 2)
            if disarm is not None and touchdown is not None else None}


def mean_metrics(runs: Sequence[dict[str, float | None]]) -> dict[str, float | None]:
    """Per metric, the mean over the runs that have it (None if none has)."""
    out: dict[str, float | None] = {}
    for name in runs[0]:
        values = [v for r in runs if (v := r.get(name)) is not None]
        out[name] = _r(statistics.fmean(values)) if values else None
    return out


def spread_metrics(runs: Sequence[dict[str, float | None]]) -> dict[str, float | None]:
    """Per metric, (max - min) / |mean| over the runs: how alike the real autopilot is to itself."""
    out: dict[str, float | None] = {}
    for name in runs[0]:
        values = [v for r in runs if (v := r.get(name)) is not None]
        mean = statistics.fmean(values) if values else 0.0
        out[name] = _r((max(values) - min(values)) / abs(mean), 3) if len(values) > 1 and mean != 0 else None
    return out


def relative_difference(real: float, sim: float) -> float:
    """|sim - real| / |real| (0 when both are 0)."""
    if real == sim:
        return 0.0
    return abs(sim - real) / abs(real) if real != 0 else math.inf


def within_tolerance(real: float | None, sim: float | None, tolerance: float = TOLERANCE) -> bool:
    if real is None or sim is None:
        return real is None and sim is None
    return relative_difference(real, sim) <= tolerance


def trace_to_json(trace: Trace) -> dict[str, object]:
    """The whole trace as plain data (the fixtures keep it, gzipped, so metrics can be recomputed)."""
    phases = sorted({s.phase for s in trace.samples})
    return {"phase_start_ms": trace.phase_start_ms, "anchor_ned_m": {k: list(v) for k, v in trace.anchor_ned_m.items()},
            "disarmed_ms": trace.disarmed_ms, "ground_down_m": trace.ground_down_m, "phases": phases,
            "samples": [[s.t_ms, phases.index(s.phase), *(round(v, 3) for v in s.pos_ned_m),
                         *(round(v, 3) for v in s.vel_ned_m_s)] for s in trace.samples]}


def trace_from_json(doc: dict[str, Any]) -> Trace:
    phases = doc["phases"]
    samples = tuple(Sample(int(r[0]), phases[int(r[1])], (r[2], r[3], r[4]), (r[5], r[6], r[7]))
                    for r in doc["samples"])
    return Trace(samples, {k: int(v) for k, v in doc["phase_start_ms"].items()},
                 {k: (v[0], v[1], v[2]) for k, v in doc["anchor_ned_m"].items()}, doc["disarmed_ms"],
                 float(doc["ground_down_m"]))


def summary(trace: Trace, every_ms: int = 200) -> list[list[float | int | str]]:
    """A small trace for the fixture: [t_ms, phase, x, y, z, vx, vy, vz] every ``every_ms``, rounded to cm."""
    out: list[list[float | int | str]] = []
    next_ms = -math.inf
    for s in trace.samples:
        if s.t_ms >= next_ms:
            out.append([s.t_ms, s.phase, *(round(v, 2) for v in s.pos_ned_m), *(round(v, 2) for v in s.vel_ned_m_s)])
            next_ms = s.t_ms + every_ms
    return out
