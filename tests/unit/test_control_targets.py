"""Issue 17's targets and an autopilot's noise floor (bridge/control_targets.py)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.circle_variants import misses, variant
from bridge.control_targets import (
    CertSeries,
    NoiseFloor,
    Targets,
    noise_floor,
    read_certificates,
    targets_for,
    window_figures,
)


def test_a_quiet_autopilot_keeps_the_issues_targets() -> None:
    assert targets_for(None) == Targets()
    assert targets_for(NoiseFloor(rms_m=0.002, peak_m=0.005)) == Targets()  # ArduCopter-like: 1.5x below them


def test_a_noisy_autopilot_gets_one_and_a_half_times_its_floor() -> None:
    t = targets_for(NoiseFloor(rms_m=0.25, peak_m=0.6))  # PX4 SIH-like
    assert t.s1_rms_m == pytest.approx(0.375) and t.s1_below_m == pytest.approx(0.9)
    assert t.s2_recovered_m == pytest.approx(0.9) and t.s2_deviation_m == pytest.approx(1.8)
    assert t.s2_clearance_m == 0.2 and t.s2_back_s == 3.0 and t.s1_by_s == 8.0  # not scaled: safety and time
    assert not t.is_default


def test_the_floor_is_the_hold_error_over_the_s1_window() -> None:
    times = tuple(k * 0.1 for k in range(200))
    errors = tuple(1.0 if t < 8.0 else (0.3 if k % 2 else 0.1) for k, t in enumerate(times))
    floor = noise_floor(CertSeries(times, errors, ((0.0, 0.0, 0.0),) * len(times)))
    assert floor.peak_m == 0.3 and floor.rms_m == pytest.approx(math.sqrt((0.09 + 0.01) / 2), rel=1e-2)
    assert window_figures((), ()) == (math.inf, math.inf)


def test_certificates_read_back(tmp_path: Path) -> None:
    path = tmp_path / "certificates.csv"
    path.write_text("t_s,err_m,ref_x_m,ref_y_m,ref_z_m,other\n0.0,1.5,1,2,3,x\n0.1,0.5,4,5,6,y\n")
    assert read_certificates(path) == CertSeries((0.0, 0.1), (1.5, 0.5), ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0)))
    assert read_certificates(tmp_path / "missing.csv") == CertSeries((), (), ())


def test_s2_back_on_track_is_measured_with_the_scaled_thresholds() -> None:
    v = variant(0, True)
    assert v.obstacle_center_enu_m is not None and v.obstacle_time_s is not None
    times = [k * 0.1 for k in range(round(v.duration_s * 10) + 1)]
    near, far = v.obstacle_center_enu_m, (1e3, 1e3, 1e3)
    refs = [near if abs(t - v.obstacle_time_s) < 2.0 else far for t in times]
    # Noisy tracking at 0.3 m, a 1.5 m bump at the sphere for 2 s, then back to 0.3 m.
    errors = [1.5 if 0.0 <= t - v.obstacle_time_s < 2.0 else (0.3 if t > 3.0 else 5.0) for t in times]
    result = {"completed": True, "min_obstacle_clearance_m": 0.3, "avoidance_duration_s": None, "collisions": 0}
    noisy = targets_for(NoiseFloor(rms_m=0.25, peak_m=0.4))  # recovered 0.6 m, deviation 1.2 m
    assert misses(v, result, times, errors, noisy, refs) == []
    slow = [1.5 if 0.0 <= t - v.obstacle_time_s < 4.0 else e for t, e in zip(times, errors, strict=True)]
    assert any("back below" in m for m in misses(v, result, times, slow, noisy, refs))
    with pytest.raises(ValueError):
        misses(v, result, times, errors, noisy)
    # Never off by more than the scaled deviation: back on track at once, once tracking was established.
    within = [0.5 if 0.0 <= t - v.obstacle_time_s < 4.0 else e for t, e in zip(times, errors, strict=True)]
    assert misses(v, result, times, within, noisy, refs) == []
    never = [1.0] * len(times)
    assert any("back below" in m for m in misses(v, result, times, never, noisy, refs))
