"""Unit tests of the simulated vehicle's physics core (control.md §1, §2.3, §2.4, §4, §7 items 10-12)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

import simvehicle.world.physics as ph
import simvehicle.world.quadrotor as quad
from simvehicle.world.params import GRAVITY_M_S2 as G
from simvehicle.world.params import QuadParams, pack_params

DT = ph.DEFAULT_DT_S
NO_GROUND = -1e9
REPO = Path(__file__).resolve().parents[2]
FloatArray = npt.NDArray[np.float64]


class Batch:
    """N vehicles' arrays for `advance`."""

    def __init__(
        self,
        states: Sequence[FloatArray],
        filts: Sequence[FloatArray],
        cmds: Sequence[FloatArray],
        params: Sequence[QuadParams],
        ground_z: Sequence[float] | None = None,
    ) -> None:
        self.state = np.array(states, dtype=np.float64).reshape(-1, ph.STATE_SIZE)
        n = self.state.shape[0]
        self.filt = np.array(filts, dtype=np.float64).reshape(n, ph.FILTER_SIZE)
        self.cmd = np.array(cmds, dtype=np.float64).reshape(n, ph.CMD_SIZE)
        self.params = pack_params(params)
        self.ground = np.full(n, NO_GROUND) if ground_z is None else np.array(ground_z, dtype=np.float64)
        self.out = np.zeros((n, ph.OUT_SIZE))

    def step(self, n_steps: int = 5, dt_s: float = DT) -> FloatArray:
        ph.advance(self.state, self.filt, self.cmd, self.params, self.ground, dt_s, n_steps, self.out)
        return self.out

    def run(self, t_s: float, n_steps: int = 5) -> FloatArray:
        """Run for t_s in calls of n_steps; return the states after each call, shape (K, N, 17)."""
        calls = round(t_s / (n_steps * DT))
        hist = np.empty((calls, *self.state.shape))
        for k in range(calls):
            self.step(n_steps)
            hist[k] = self.state
        return hist


def single(
    state: FloatArray,
    cmd: FloatArray,
    params: QuadParams | None = None,
    filt: FloatArray | None = None,
    ground_z: float = NO_GROUND,
) -> Batch:
    p = QuadParams() if params is None else params
    f = quad.level_filter(quad.euler_from_quat(state[ph.QUAT])[2]) if filt is None else filt
    return Batch([state], [f], [cmd], [p], [ground_z])


def roll_pitch_yaw(hist: FloatArray) -> FloatArray:
    return np.array([quad.euler_from_quat(s[ph.QUAT]) for s in hist])


# ============================================================================ mixer (§1.2, §7 item 10)


def test_mixer_round_trip_is_identity() -> None:
    for p in (QuadParams.paper(), QuadParams.paper_battery()):
        m = quad.mixer_matrix(p)
        assert_allclose(m @ quad.mixer_inverse(p), np.eye(4), atol=1e-12)
        assert_allclose(quad.mixer_inverse(p), np.linalg.inv(m), rtol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_single_torque_command_produces_only_that_torque(axis: int) -> None:
    p = QuadParams()
    tau = np.zeros(3)
    tau[axis] = 0.05
    sq = quad.mix(p.weight_n, tau, p, saturate=True)
    assert np.all(sq > 0.0)
    wrench = quad.mixer_matrix(p) @ sq
    assert_allclose(wrench, [p.weight_n, *tau], atol=1e-12)
    # Same through the plant: body accelerations only about that axis.
    s = quad.hover_state(p, (0.0, 0.0, 5.0))
    s[ph.ROTOR] = np.sqrt(sq)
    ds = quad.rhs(0.0, s, s[ph.ROTOR], p)
    expected = np.zeros(3)
    expected[axis] = tau[axis] / p.inertia_kg_m2[axis]
    assert_allclose(ds[ph.RATE], expected, atol=1e-12)
    assert_allclose(ds[ph.VEL], 0.0, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    thrust_frac=st.floats(0.0, 1.0),
    tau=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-1.0, 1.0)),
)
def test_saturated_mixer_keeps_thrust_and_priorities(thrust_frac: float, tau: tuple[float, float, float]) -> None:
    p = QuadParams()
    thrust = thrust_frac * p.max_thrust_n
    sq = quad.mix(thrust, tau, p, saturate=True)
    o2_max = p.rotor_speed_max_rad_s**2
    assert np.all(sq >= 0.0) and np.all(sq <= o2_max)
    wrench = quad.mixer_matrix(p) @ sq
    assert_allclose(wrench[0], thrust, rtol=1e-9, atol=1e-9)  # thrust has priority
    # Roll/pitch torque is the requested one scaled by a common k in [0, 1]; yaw likewise.
    k_rp = [w / t for w, t in zip(wrench[1:3], tau[:2], strict=True) if abs(t) > 1e-6]
    if k_rp:
        assert min(k_rp) >= 0.0 - 1e-9 and max(k_rp) <= 1.0 + 1e-9
        assert max(k_rp) - min(k_rp) < 1e-6
    if abs(tau[2]) > 1e-6:
        assert -1e-9 <= wrench[3] / tau[2] <= 1.0 + 1e-9
    exact = quad.mix(thrust, tau, p)
    if np.all(exact >= 0.0) and np.all(exact <= o2_max):
        assert_allclose(sq, exact, rtol=1e-12, atol=1e-9)


def test_saturated_yaw_does_not_steal_thrust_or_roll() -> None:
    p = QuadParams()
    sq = quad.mix(p.weight_n, (0.0, 0.0, 5.0), p, saturate=True)  # ~30x the available yaw torque
    wrench = quad.mixer_matrix(p) @ sq
    assert_allclose(wrench[:3], [p.weight_n, 0.0, 0.0], atol=1e-9)
    assert 0.1 < wrench[3] < 0.2  # all the yaw that fits: d T / b = 0.15 N m


def test_mixer_signs_follow_rotor_layout() -> None:
    p = QuadParams()
    h2 = p.hover_rotor_speed_rad_s**2
    m = quad.mixer_matrix(p)
    left = m @ (h2 * np.array([1.1, 1.0, 1.1, 1.0]))  # rotors 1, 3 on the left
    rear = m @ (h2 * np.array([1.0, 1.0, 1.1, 1.1]))  # rotors 3, 4 at the rear
    cw = m @ (h2 * np.array([1.0, 1.1, 1.1, 1.0]))  # rotors 2, 3 spin CW: reaction torque +z
    assert left[1] > 0 and abs(left[2]) < 1e-12 and abs(left[3]) < 1e-12
    assert rear[2] > 0 and abs(rear[1]) < 1e-12
    assert cw[3] > 0


def test_hover_rotor_speed_and_rhs_equilibrium() -> None:
    for p in (QuadParams.paper(), QuadParams.paper_battery()):
        omega_h = math.sqrt(p.mass_kg * G / (4 * p.thrust_coeff_n_s2))
        assert_allclose(p.hover_rotor_speed_rad_s, omega_h, rtol=1e-15)
        s = quad.hover_state(p, (1.0, 2.0, 3.0), yaw_rad=0.7)
        assert_allclose(quad.rhs(0.0, s, s[ph.ROTOR], p), 0.0, atol=1e-12)
        assert_allclose(quad.mix(p.weight_n, np.zeros(3), p), omega_h**2, rtol=1e-12)


# ============================================================================ plant and integrator


@pytest.mark.parametrize("params", [QuadParams.paper(), QuadParams.paper_battery()])
@pytest.mark.parametrize("yaw", [0.0, 2.5])
def test_hover_holds_position_for_5_s(params: QuadParams, yaw: float) -> None:
    p0 = np.array([3.0, -4.0, 10.0])
    b = single(quad.hover_state(params, p0, yaw), quad.hover_command(yaw), params)
    hist = b.run(5.0)
    assert np.max(np.linalg.norm(hist[:, 0, ph.POS] - p0, axis=1)) < 1e-3
    assert_allclose(roll_pitch_yaw(hist[:, 0])[-1], [0.0, 0.0, yaw], atol=1e-9)
    assert_allclose(b.out[0, ph.OUT_THRUST_N], params.weight_n, rtol=1e-9)


def test_free_fall_with_motors_off() -> None:
    z0 = 100.0
    s = quad.make_state((1.0, 2.0, z0), vel_enu_m_s=(0.5, 0.0, 0.0))
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), motors_on=False))
    hist = b.run(2.0)
    t = np.arange(1, hist.shape[0] + 1) * 5 * DT
    assert_allclose(hist[:, 0, 2], z0 - 0.5 * G * t**2, rtol=1e-12)
    assert_allclose(hist[:, 0, 5], -G * t, rtol=1e-12)
    assert_allclose(hist[:, 0, 0], 1.0 + 0.5 * t, rtol=1e-12)
    assert b.out[0, ph.OUT_ON_GROUND] == 0.0


def test_motors_off_spin_rotors_down() -> None:
    p = QuadParams()
    s = quad.hover_state(p, (0.0, 0.0, 50.0))
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, G), motors_on=False), p)
    hist = b.run(0.2)
    t = np.arange(1, hist.shape[0] + 1) * 5 * DT
    expected = p.hover_rotor_speed_rad_s * np.exp(-t / p.motor_tau_s)
    for j in range(4):
        assert_allclose(hist[:, 0, ph.S_ROTOR + j], expected, rtol=1e-5)
    assert b.out[0, ph.OUT_THRUST_N] < 1e-3 * p.weight_n
    assert b.out[0, ph.OUT_CURRENT_A] < 1e-3
    # The filter follows the (unchanged, level) attitude, ready for re-arming.
    assert_allclose(b.filt[0], 0.0, atol=1e-12)


def test_rearming_in_the_air_recovers_hover() -> None:
    p = QuadParams()
    s = quad.hover_state(p, (0.0, 0.0, 50.0))
    s[ph.RATE] = (0.5, -0.3, 0.2)  # tumbling a little while the motors are off
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, G), motors_on=False), p)
    b.run(0.3)
    tilted = quad.euler_from_quat(b.state[0, ph.QUAT])
    assert max(abs(tilted[0]), abs(tilted[1])) > 0.05
    assert_allclose(b.filt[0, :3], tilted, atol=2e-3)  # set at the start of the last step
    b.cmd[0] = quad.hover_command(0.0)
    b.run(3.0)
    assert_allclose(roll_pitch_yaw(b.state)[0], 0.0, atol=1e-3)
    assert_allclose(b.state[0, ph.RATE], 0.0, atol=1e-3)


def _rotating_case() -> tuple[QuadParams, FloatArray, FloatArray]:
    p = QuadParams(linear_drag_n_s2_m2=0.05)
    s = quad.make_state(
        pos_enu_m=(0.0, 0.0, 10.0),
        vel_enu_m_s=(1.0, -0.5, 0.2),
        q_wxyz=quad.quat_from_euler(0.2, -0.1, 0.5),
        rate_body_rad_s=(0.8, -0.6, 1.2),
        rotor_speed_rad_s=[p.hover_rotor_speed_rad_s] * 4,
    )
    cmd = p.hover_rotor_speed_rad_s * np.array([1.03, 0.97, 1.01, 0.995])
    return p, s, cmd


def _rk4_run(p: QuadParams, s: FloatArray, cmd: FloatArray, t_end: float, dt: float) -> FloatArray:
    x = s.copy()
    for _ in range(round(t_end / dt)):
        x = quad.rk4_step(x, cmd, p, dt)
    return x


def test_rk4_matches_solve_ivp_with_rotation() -> None:
    scipy_integrate = pytest.importorskip("scipy.integrate")
    p, s, cmd = _rotating_case()
    t_end = 1.0
    ref = scipy_integrate.solve_ivp(quad.rhs, (0.0, t_end), s, method="DOP853", args=(cmd, p), rtol=1e-12,
                                    atol=1e-12).y[:, -1]
    x = _rk4_run(p, s, cmd, t_end, DT)
    # The case really rotates: roughly a radian about each axis.
    assert np.linalg.norm(x[ph.RATE]) > 1.0
    assert abs(quad.euler_from_quat(x[ph.QUAT])[2] - 0.5) > 0.5
    assert_allclose(x, ref, rtol=0.0, atol=1e-8)


def test_rk4_is_fourth_order() -> None:
    p, s, cmd = _rotating_case()
    ref = _rk4_run(p, s, cmd, 0.4, DT / 8)
    err_h = np.max(np.abs(_rk4_run(p, s, cmd, 0.4, 2 * DT) - ref))
    err_h2 = np.max(np.abs(_rk4_run(p, s, cmd, 0.4, DT) - ref))
    assert 10.0 < err_h / err_h2 < 22.0  # 2^4 = 16


def test_quaternion_stays_normalised() -> None:
    p, s, cmd = _rotating_case()
    x = _rk4_run(p, s, cmd, 0.5, DT)
    assert abs(np.linalg.norm(x[ph.QUAT]) - 1.0) < 1e-14


# ============================================================================ battery (§1.5, §7 item 12)

# Paper Table 2: throttle, current per motor [A], thrust per motor [g], rpm.
TABLE_2 = [
    (0.50, 3.4, 370, 7000),
    (0.65, 4.4, 410, 7800),
    (0.75, 5.3, 470, 8500),
    (0.85, 7.4, 610, 9300),
    (1.00, 8.5, 700, 10000),
]


@pytest.mark.parametrize(("throttle", "current_a", "thrust_g", "rpm"), TABLE_2)
def test_current_model_reproduces_table_2(throttle: float, current_a: float, thrust_g: float, rpm: float) -> None:
    p = QuadParams()
    thrust_n = thrust_g * 1e-3 * G
    assert abs(p.motor_current_a(thrust_n) - current_a) <= 0.35
    # Through the kernel's current: four rotors at the speed that gives that thrust.
    omega = math.sqrt(thrust_n / p.thrust_coeff_n_s2)
    assert_allclose(quad.battery_current_a([omega] * 4, p), 4 * p.motor_current_a(thrust_n), rtol=1e-12)
    s = quad.hover_state(p, (0.0, 0.0, 10.0))
    s[ph.ROTOR] = omega
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), motors_on=False), p)
    b.step(n_steps=0)
    assert_allclose(b.out[0, ph.OUT_CURRENT_A], 4 * p.motor_current_a(thrust_n), rtol=1e-12)


def test_table_2_rotor_fit_is_consistent() -> None:
    b_fit = QuadParams().thrust_coeff_n_s2
    for _, _, thrust_g, rpm in TABLE_2:
        omega = rpm * 2 * math.pi / 60
        assert abs(b_fit * omega**2 / (thrust_g * 1e-3 * G) - 1.0) < 0.09  # residuals +8..-7 % (§1.3)


def test_hover_at_1_kg_draws_8_47_a_and_integrates_charge() -> None:
    p = QuadParams.paper_battery()
    b = single(quad.hover_state(p, (0.0, 0.0, 10.0)), quad.hover_command(), p)
    out = b.step(n_steps=500)  # 1 s
    assert_allclose(out[0, ph.OUT_CURRENT_A], 8.47, atol=0.005)
    assert_allclose(out[0, ph.OUT_CHARGE_AH], out[0, ph.OUT_CURRENT_A] / 3600.0, rtol=1e-9)
    # Charge is per call, not cumulative.
    out2 = b.step(n_steps=500).copy()
    assert_allclose(out2[0, ph.OUT_CHARGE_AH], out[0, ph.OUT_CHARGE_AH], rtol=1e-9)
    b2 = single(
        quad.hover_state(p, (0.0, 0.0, 10.0)), quad.hover_command(), QuadParams(mass_kg=1.0, avionics_current_a=0.5)
    )
    assert_allclose(b2.step(n_steps=5)[0, ph.OUT_CURRENT_A], 8.47 + 0.5, atol=0.005)


# ============================================================================ inner loop (§4)


def _step_response(axis: int, target: float, t_s: float = 2.0, yaw0: float = 0.0) -> tuple[FloatArray, FloatArray]:
    p = QuadParams()
    angles = [0.0, 0.0, yaw0]
    angles[axis] = target
    cmd = quad.make_command(angles[0], angles[1], angles[2], (0.0, 0.0, G))
    b = single(quad.hover_state(p, (0.0, 0.0, 50.0), yaw0), cmd, p)
    hist = b.run(t_s, n_steps=1)
    return roll_pitch_yaw(hist[:, 0]), np.arange(1, hist.shape[0] + 1) * DT


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("target", [0.2, -0.3])
def test_attitude_tracks_step_command(axis: int, target: float) -> None:
    eta, t = _step_response(axis, target)
    x = eta[:, axis]
    # Settles within 2 % by 1 s and stays there; the other axes stay quiet.
    assert np.all(np.abs(x[t >= 1.0] - target) < 0.02 * abs(target))
    overshoot = np.max(np.sign(target) * (x - target)) / abs(target)
    assert overshoot < 0.1  # ~5 %: the 50 rad/s motor lag is outside the design model
    others = [k for k in range(3) if k != axis]
    assert np.max(np.abs(eta[:, others])) < 1e-3
    # Half way there quickly (linearised wn ~ 10 rad/s behind a 40 rad/s filter).
    assert t[np.argmax(np.abs(x) >= 0.5 * abs(target))] < 0.25


def test_yaw_step_takes_the_short_way_round() -> None:
    eta, t = _step_response(2, -3.0, yaw0=3.0)  # 0.28 rad across +-pi, not 6 rad the long way
    yaw = eta[:, 2]
    err = np.abs(np.angle(np.exp(1j * (yaw + 3.0))))
    assert np.all(err[t >= 1.5] < 0.02 * 0.283)
    assert np.all(np.abs(np.angle(np.exp(1j * (yaw - 3.0)))) < 0.4)  # never far from the start
    assert np.max(np.abs(eta[:, :2])) < 1e-3


@pytest.mark.parametrize(
    ("f_enu", "yaw", "expected_acc"),
    [
        ((1.0, 0.0, G), 0.0, (1.0, 0.0, 0.0)),
        ((0.0, 1.0, G), 0.0, (0.0, 1.0, 0.0)),
        ((1.0, 0.0, G), math.pi / 2, (1.0, 0.0, 0.0)),  # ENU direction, whatever the heading
        ((-2.0, 1.5, G + 1.0), -2.0, (-2.0, 1.5, 1.0)),
    ],
)
def test_specific_force_command_accelerates_in_enu_direction(
    f_enu: tuple[float, float, float], yaw: float, expected_acc: tuple[float, float, float]
) -> None:
    p = QuadParams()
    roll, pitch = quad.attitude_from_specific_force(f_enu, yaw, p.tilt_max_rad)
    b = single(quad.hover_state(p, (0.0, 0.0, 50.0), yaw), quad.make_command(roll, pitch, yaw, f_enu), p)
    b.run(2.0)
    v1 = b.state[0, ph.VEL].copy()
    b.run(1.0)
    acc = b.state[0, ph.VEL] - v1
    assert_allclose(acc, expected_acc, atol=2e-3)


def test_roll_pitch_commands_are_clipped_to_tilt_max() -> None:
    p = QuadParams()
    b = single(quad.hover_state(p, (0.0, 0.0, 50.0)), quad.make_command(1.2, 0.0, 0.0, (0.0, 0.0, G)), p)
    hist = b.run(2.0)
    roll = roll_pitch_yaw(hist[:, 0])[:, 0]
    assert_allclose(roll[-1], p.tilt_max_rad, atol=1e-3)


# ============================================================================ kinematics helpers (§2.3, §2.4)

angles = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(roll=st.floats(-1.4, 1.4), pitch=st.floats(-1.4, 1.4), yaw=angles)
def test_euler_quat_round_trip(roll: float, pitch: float, yaw: float) -> None:
    q = quad.quat_from_euler(roll, pitch, yaw)
    assert_allclose(np.linalg.norm(q), 1.0, atol=1e-14)
    got = np.array(quad.euler_from_quat(q))
    # yaw = -pi and +pi are the same heading: compare angles on the circle.
    assert_allclose(np.angle(np.exp(1j * (got - (roll, pitch, yaw)))), 0.0, atol=1e-9)
    assert_allclose(quad.rotation_matrix_from_quat(q), quad.rotation_matrix_from_euler(roll, pitch, yaw), atol=1e-14)


@settings(max_examples=300, deadline=None)
@given(
    tilt=st.floats(0.0, math.radians(34.9)),
    heading=angles,
    norm=st.floats(0.1, 40.0),
    yaw=angles,
)
def test_attitude_from_specific_force_round_trip(tilt: float, heading: float, norm: float, yaw: float) -> None:
    f = norm * np.array([math.sin(tilt) * math.cos(heading), math.sin(tilt) * math.sin(heading), math.cos(tilt)])
    roll, pitch = quad.attitude_from_specific_force(f, yaw, math.radians(35.0))
    z_body = quad.rotation_matrix_from_euler(roll, pitch, yaw)[:, 2]
    assert_allclose(z_body, f / norm, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    f=st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-30, 30)).filter(lambda v: math.hypot(*v) > 0.1),
    yaw=angles,
)
def test_attitude_from_specific_force_limits_tilt(f: tuple[float, float, float], yaw: float) -> None:
    tilt_max = math.radians(35.0)
    roll, pitch = quad.attitude_from_specific_force(f, yaw, tilt_max)
    z_body = quad.rotation_matrix_from_euler(roll, pitch, yaw)[:, 2]
    assert math.acos(min(1.0, z_body[2])) <= tilt_max + 1e-9
    fx, fy, _ = f
    if math.hypot(fx, fy) > 1e-6 and math.hypot(z_body[0], z_body[1]) > 1e-6:
        # Horizontal direction of the thrust is kept.
        assert fx * z_body[0] + fy * z_body[1] > 0.0
        assert abs(fx * z_body[1] - fy * z_body[0]) <= 1e-9 * math.hypot(fx, fy)


def test_attitude_from_specific_force_examples() -> None:
    assert quad.attitude_from_specific_force((0.0, 0.0, G), 1.0) == (0.0, 0.0)
    assert quad.attitude_from_specific_force((0.0, 0.0, 0.0), 0.0) == (0.0, 0.0)
    roll, pitch = quad.attitude_from_specific_force((1.0, 0.0, G), 0.0)
    assert roll == 0.0 and pitch == pytest.approx(math.atan2(1.0, G))  # +x: nose down, pitch > 0 in FLU
    roll, pitch = quad.attitude_from_specific_force((0.0, 1.0, G), 0.0)
    assert roll == pytest.approx(-math.asin(1.0 / math.hypot(1.0, G))) and pitch == 0.0


@settings(max_examples=300, deadline=None)
@given(a=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50)))
def test_saturate_acceleration_bounds(a: tuple[float, float, float]) -> None:
    p = QuadParams()
    out = quad.saturate_acceleration(a, p)
    assert -0.7 * G - 1e-12 <= out[2] <= p.max_accel_up_m_s2 + 1e-12
    horiz = math.hypot(out[0], out[1])
    assert horiz <= (G + out[2]) * math.tan(p.tilt_max_rad) + 1e-9
    # Direction of the horizontal part is kept; unsaturated input is returned unchanged.
    if horiz > 0:
        assert abs(a[0] * out[1] - a[1] * out[0]) <= 1e-9 * (1 + math.hypot(a[0], a[1]))
    inside = -0.7 * G <= a[2] <= p.max_accel_up_m_s2 and math.hypot(a[0], a[1]) <= (G + a[2]) * math.tan(p.tilt_max_rad)
    if inside:
        assert_allclose(out, a, rtol=0, atol=0)


def test_saturate_acceleration_radius_of_achievable_ball() -> None:
    for p in (QuadParams.paper(), QuadParams.paper_battery()):
        r_a = min(G * math.sin(p.tilt_max_rad), p.max_accel_up_m_s2, 0.7 * G)
        assert_allclose(r_a, 5.63, atol=0.005)  # control.md §2.4
        for direction in np.eye(3).tolist() + (-np.eye(3)).tolist():
            a = 0.999 * r_a * np.array(direction)
            assert_allclose(quad.saturate_acceleration(a, p), a)


def test_command_from_acceleration() -> None:
    p = QuadParams()
    c = quad.command_from_acceleration((1.0, 0.0, 0.0), 0.3, p)
    assert_allclose(c[ph.CMD_FORCE], (1.0, 0.0, G))
    assert c[ph.CMD_YAW] == 0.3 and c[ph.CMD_MOTORS_ON] == 1.0
    assert (c[ph.CMD_ROLL], c[ph.CMD_PITCH]) == quad.attitude_from_specific_force((1.0, 0.0, G), 0.3)
    c = quad.command_from_acceleration((0.0, 0.0, -50.0), 0.0, p, motors_on=False)
    assert_allclose(c[ph.CMD_FORCE], (0.0, 0.0, 0.3 * G))
    assert c[ph.CMD_MOTORS_ON] == 0.0


# ============================================================================ ground contact


@pytest.mark.parametrize("ground_z", [0.0, 12.5])
def test_vehicle_on_ground_with_motors_off_stays_put(ground_z: float) -> None:
    s = quad.make_state((1.0, 2.0, ground_z), q_wxyz=quad.quat_from_euler(0.0, 0.0, 1.0))
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), motors_on=False), ground_z=ground_z)
    hist = b.run(2.0)
    assert np.all(hist[:, 0, 2] == ground_z)
    assert np.all(hist[:, 0, ph.VEL] == 0.0)
    assert_array_equal(hist[-1, 0, :2], [1.0, 2.0])
    assert b.out[0, ph.OUT_ON_GROUND] == 1.0
    assert b.out[0, ph.OUT_IMPACT_SPEED_M_S] == 0.0
    assert b.out[0, ph.OUT_CURRENT_A] == 0.0


def test_drop_from_2_m_records_impact_speed() -> None:
    b = single(quad.make_state((0.0, 0.0, 2.0)), quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), False), ground_z=0.0)
    impacts = []
    for _ in range(100):
        impacts.append(b.step()[0, ph.OUT_IMPACT_SPEED_M_S])
    assert_allclose(max(impacts), math.sqrt(2 * G * 2.0), rtol=1e-6)
    assert sum(1 for v in impacts if v > 0) == 1  # recorded in one call only
    assert b.state[0, 2] == 0.0
    assert np.all(b.state[0, ph.VEL] == 0.0)
    assert b.out[0, ph.OUT_ON_GROUND] == 1.0


def test_tilted_landing_levels_to_yaw_and_resets_filter() -> None:
    p = QuadParams()
    s = quad.make_state(
        (0.0, 0.0, 0.05),
        vel_enu_m_s=(0.3, 0.0, -1.0),
        q_wxyz=quad.quat_from_euler(0.2, -0.1, 0.8),
        rate_body_rad_s=(0.5, 0.5, 0.5),
    )
    filt = np.array([0.2, -0.1, 0.8, 1.0, 1.0, 1.0])
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), False), p, filt=filt, ground_z=0.0)
    b.step(n_steps=50)
    roll, pitch, yaw = quad.euler_from_quat(b.state[0, ph.QUAT])
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
    assert abs(yaw - 0.8) < 0.05
    assert_allclose(b.filt[0], [0.0, 0.0, yaw, 0.0, 0.0, 0.0], atol=1e-12)
    assert np.all(b.state[0, ph.RATE] == 0.0)
    assert_allclose(b.out[0, ph.OUT_IMPACT_SPEED_M_S], math.sqrt(1.0 + 2 * G * 0.05), rtol=1e-3)


def test_ground_hover_command_sits_then_climb_command_takes_off() -> None:
    p = QuadParams()
    b = single(quad.make_state((0.0, 0.0, 0.0)), quad.hover_command(0.4), p, ground_z=0.0)
    b.run(1.0)  # hover thrust: spins up towards Omega_h and sits on its legs
    assert b.state[0, 2] == 0.0 and b.out[0, ph.OUT_ON_GROUND] == 1.0
    assert_allclose(quad.euler_from_quat(b.state[0, ph.QUAT])[:2], 0.0, atol=1e-12)
    assert b.out[0, ph.OUT_THRUST_N] > 0.9 * p.weight_n
    b.cmd[0] = quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, G + 2.0))
    b.run(1.0)
    assert b.out[0, ph.OUT_ON_GROUND] == 0.0
    assert 0.5 < b.state[0, 2] < 1.0  # ~1/2 * 2 m/s^2 * (1 s - spin-up)^2
    assert b.out[0, ph.OUT_IMPACT_SPEED_M_S] == 0.0


def test_landing_under_thrust_clamps_to_ground() -> None:
    p = QuadParams()
    s = quad.hover_state(p, (0.0, 0.0, 0.1))
    s[ph.S_VEL + 2] = -1.0
    b = single(s, quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, G + 0.5)), p, ground_z=0.0)
    b.step(n_steps=100)
    assert b.state[0, 2] >= 0.0
    assert 0.5 < b.out[0, ph.OUT_IMPACT_SPEED_M_S] < 1.01


# ============================================================================ batch, determinism, API


def _mixed_batch() -> tuple[list[FloatArray], list[FloatArray], list[FloatArray], list[QuadParams], list[float]]:
    ps = [QuadParams(), QuadParams.paper_battery(), QuadParams(linear_drag_n_s2_m2=0.1), QuadParams()]
    states = [
        quad.hover_state(ps[0], (0.0, 0.0, 10.0)),
        quad.hover_state(ps[1], (5.0, 0.0, 3.0), 1.0),
        quad.hover_state(ps[2], (0.0, 5.0, 20.0), -2.0),
        quad.make_state((0.0, 0.0, 1.0)),
    ]
    cmds = [
        quad.command_from_acceleration((1.0, -0.5, 0.2), 0.5, ps[0]),
        quad.command_from_acceleration((0.0, 0.0, -3.0), 1.0, ps[1]),
        quad.command_from_acceleration((-3.0, 2.0, 0.0), 2.0, ps[2]),
        quad.make_command(0.0, 0.0, 0.0, (0.0, 0.0, 0.0), False),
    ]
    filts = [quad.level_filter(), quad.level_filter(1.0), quad.level_filter(-2.0), quad.level_filter()]
    return states, filts, cmds, ps, [-1e9, 0.0, 0.0, 0.0]


def _run_batch(batch: Batch, calls: int = 150) -> FloatArray:
    outs = []
    for _ in range(calls):
        outs.append(batch.step().copy())
    return np.array(outs)


def test_two_identical_runs_are_bit_identical() -> None:
    a = Batch(*_mixed_batch())
    b = Batch(*_mixed_batch())
    oa, ob = _run_batch(a), _run_batch(b)
    assert_array_equal(a.state, b.state)
    assert_array_equal(a.filt, b.filt)
    assert_array_equal(oa, ob)


def test_batch_equals_single_runs() -> None:
    states, filts, cmds, ps, grounds = _mixed_batch()
    batch = Batch(states, filts, cmds, ps, grounds)
    out_batch = _run_batch(batch)
    assert np.any(out_batch[:, :, ph.OUT_IMPACT_SPEED_M_S] > 0)  # the dropped vehicle hits the ground
    for i in range(len(states)):
        one = Batch([states[i]], [filts[i]], [cmds[i]], [ps[i]], [grounds[i]])
        out_one = _run_batch(one)
        assert_array_equal(one.state[0], batch.state[i])
        assert_array_equal(one.filt[0], batch.filt[i])
        assert_array_equal(out_one[:, 0], out_batch[:, i])


def test_advance_rejects_bad_shapes() -> None:
    b = Batch(*_mixed_batch())
    with pytest.raises(ValueError):
        ph.advance(b.state[:, :16], b.filt, b.cmd, b.params, b.ground, DT, 1, b.out)
    with pytest.raises(ValueError):
        ph.advance(b.state, b.filt[:3], b.cmd, b.params, b.ground, DT, 1, b.out)
    with pytest.raises(ValueError):
        ph.advance(b.state, b.filt, b.cmd, b.params, b.ground[:2], DT, 1, b.out)
    with pytest.raises(ValueError):
        ph.advance(b.state, b.filt, b.cmd, b.params, b.ground, DT, 1, np.zeros((4, 3)))


def test_zero_steps_reports_without_moving() -> None:
    b = Batch(*_mixed_batch())
    before = b.state.copy()
    out = b.step(n_steps=0)
    assert_array_equal(b.state, before)
    assert np.all(out[:, ph.OUT_CHARGE_AH] == 0.0)
    assert_allclose(out[0, ph.OUT_CURRENT_A], QuadParams().hover_current_a, rtol=1e-12)


def test_import_compiles_nothing(tmp_path: Path) -> None:
    code = (
        "import simvehicle.world.physics as ph\n"
        "assert not ph.advance.signatures and not ph._rhs_into.signatures\n"
        "import os, sys\n"
        "assert not [f for _, _, files in os.walk(sys.argv[1]) for f in files]\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    env.pop("NUMBA_DISABLE_JIT", None)
    subprocess.run([sys.executable, "-c", code, str(tmp_path)], check=True, cwd=REPO, env=env, timeout=120)


def test_kernel_runs_as_plain_python_and_matches_jit(tmp_path: Path) -> None:
    """The same scenario in a child process with NUMBA_DISABLE_JIT=1 matches the jitted kernel."""
    code = (
        "import numpy as np, sys\n"
        "import simvehicle.world.physics as ph\n"
        "assert not hasattr(ph.advance, 'signatures')\n"
        "from tests.unit.test_physics import Batch, _mixed_batch, _run_batch\n"
        "b = Batch(*_mixed_batch())\n"
        "_run_batch(b, calls=20)\n"
        "np.save(sys.argv[1], b.state)\n"
    )
    path = tmp_path / "state.npy"
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, cwd=REPO, env=env, timeout=120)
    plain = np.load(path)
    b = Batch(*_mixed_batch())
    _run_batch(b, calls=20)
    assert_allclose(plain, b.state, rtol=1e-9, atol=1e-9)
