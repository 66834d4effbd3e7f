"""The velocity the controller flies on is made consistent with the autopilot's position (onboard.control.estimate)."""

from __future__ import annotations

import math

import pytest

from onboard.control.estimate import ConsistentVelocity, VelocityFilterParams

W_RAD_S = 2.0 * math.pi / 20.0  # S1's circle: 5 m radius, 20 s period


def circle(t_s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    c, s = math.cos(W_RAD_S * t_s), math.sin(W_RAD_S * t_s)
    return (5.0 * c, 5.0 * s, 10.0), (-5.0 * W_RAD_S * s, 5.0 * W_RAD_S * c, 0.0)


def fly(f: ConsistentVelocity, bias: tuple[float, float, float], duration_s: float, dt_s: float = 0.01
        ) -> tuple[float, float, float]:
    out = (0.0, 0.0, 0.0)
    for k in range(round(duration_s / dt_s) + 1):
        t = k * dt_s
        pos, vel = circle(t)
        out = f.velocity(t, pos, (vel[0] + bias[0], vel[1] + bias[1], vel[2] + bias[2]))
    return out


def test_a_steady_velocity_bias_is_removed() -> None:
    # ArduCopter's measured case: the reported velocity 1.7 cm/s off in east and north.
    f = ConsistentVelocity()
    v = fly(f, (-0.017, -0.017, 0.0), 20.0)
    _, true_v = circle(20.0)
    assert max(abs(a - b) for a, b in zip(v, true_v, strict=True)) < 2e-4
    assert f.bias_m_s == pytest.approx((-0.017, -0.017, 0.0), abs=2e-4)


def test_a_consistent_estimate_is_left_alone_even_while_accelerating() -> None:
    f = ConsistentVelocity()
    fly(f, (0.0, 0.0, 0.0), 20.0)
    assert max(abs(b) for b in f.bias_m_s) < 1e-5  # the trapezoid rule: a centripetal 0.49 m/s² leaves no bias


def test_the_filter_follows_at_its_time_constant() -> None:
    f = ConsistentVelocity(VelocityFilterParams(time_constant_s=2.0))
    fly(f, (0.1, 0.0, 0.0), 2.0)
    assert 0.1 * (1 - math.exp(-1.0)) * 0.95 < f.bias_m_s[0] < 0.1 * (1 - math.exp(-1.0)) * 1.05


def test_gaps_and_repeats_are_not_differenced() -> None:
    f = ConsistentVelocity()
    f.velocity(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    f.velocity(1.0, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # 1 s later: a gap (a new sortie), no update
    assert f.bias_m_s == (0.0, 0.0, 0.0)
    f.velocity(1.0, (9.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # the same time again
    assert f.bias_m_s == (0.0, 0.0, 0.0)


def test_a_position_jump_moves_the_bias_only_within_its_bound() -> None:
    f = ConsistentVelocity(VelocityFilterParams(max_bias_m_s=0.3))
    f.velocity(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    f.velocity(0.01, (-1000.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # an estimator reset: 100 km/s "velocity"
    assert f.bias_m_s[0] == pytest.approx(0.3)


def test_disabled_passes_the_reported_velocity_through() -> None:
    f = ConsistentVelocity(VelocityFilterParams(enabled=False))
    assert fly(f, (0.5, 0.0, 0.0), 3.0) == pytest.approx(tuple(a + b for a, b in zip(circle(3.0)[1], (0.5, 0, 0),
                                                                                      strict=True)))


@pytest.mark.parametrize("bad", [{"time_constant_s": 0.0}, {"max_gap_s": -1.0}, {"max_bias_m_s": -0.1}])
def test_bad_parameters_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        VelocityFilterParams(**bad)
