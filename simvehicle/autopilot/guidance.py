"""The vehicle's own position/velocity controller: target (position, velocity, acceleration feed-forward)
-> desired acceleration in ENU. A cascaded P-position / PID-velocity loop with speed and acceleration limits,
as PX4's and ArduPilot's multicopter position controllers are; each flavour fills `GuidanceGains` from its
served parameters (MPC_* / PSC_*), so a PARAM_SET takes effect at the next tick.

The integral and derivative terms need memory between ticks: `TrackerState`, owned by the autopilot and
handed in with the tick's ``dt_s``. Without a state (or with zero I/D gains) this is the plain P-P cascade."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class GuidanceGains:
    kp_pos_xy_1_s: float = 0.95
    kp_pos_z_1_s: float = 1.0
    kp_vel_xy_1_s: float = 1.8
    kp_vel_z_1_s: float = 3.0
    acc_max_xy_m_s2: float = 5.0
    acc_max_z_m_s2: float = 4.0
    ki_vel_xy_1_s2: float = 0.0  # integral of the velocity error [m/s^2 per m/s s]
    ki_vel_z_1_s2: float = 0.0
    kd_vel_xy: float = 0.0  # on the (low-passed) measured acceleration, as PX4's D term
    kd_vel_z: float = 0.0
    vel_deriv_lp_hz: float = 5.0  # PX4 MPC_VELD_LP
    d_on_error: bool = False  # D on the velocity error's derivative (ArduPilot's PID) instead of on the measurement
    int_max_xy_m_s2: float = 5.0  # the integrator's bound [m/s^2]
    int_max_z_m_s2: float = 9.81


@dataclass(slots=True)
class TrackerState:
    """The velocity loop's memory: integral [m/s^2], low-passed measured acceleration, last velocity."""

    integral: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_lp: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    last_vel: Vec3 | None = None

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self.acc_lp = [0.0, 0.0, 0.0]
        self.last_vel = None


@dataclass(frozen=True, slots=True)
class SpeedLimits:
    xy_m_s: float
    up_m_s: float
    down_m_s: float


@dataclass(frozen=True, slots=True)
class Target:
    """What the position controller should achieve; None fields are free."""

    pos_enu_m: Vec3 | None = None
    vel_enu_m_s: Vec3 | None = None
    acc_enu_m_s2: Vec3 | None = None


def _clip_norm2(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        return x * limit / n, y * limit / n
    return x, y


def _update_derivative(vel: Vec3, gains: GuidanceGains, state: TrackerState, dt_s: float) -> None:
    if state.last_vel is not None and dt_s > 0.0:
        alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * gains.vel_deriv_lp_hz)) if gains.vel_deriv_lp_hz > 0 else 1.0
        for i in range(3):
            raw = (vel[i] - state.last_vel[i]) / dt_s
            state.acc_lp[i] += alpha * (raw - state.acc_lp[i])
    state.last_vel = vel


def track(pos_enu_m: Vec3, vel_enu_m_s: Vec3, target: Target, limits: SpeedLimits,
          gains: GuidanceGains = GuidanceGains(), state: TrackerState | None = None, dt_s: float = 0.0) -> Vec3:
    """Desired acceleration (ENU, m/s²) that brings the vehicle to ``target``.

    A position error turns into a velocity demand (limited per axis group), the velocity error into an
    acceleration demand (PID, limited), plus the target's feed-forward terms. A velocity-only target is a pure
    velocity loop; an acceleration-only target passes straight through (the integral is kept, unused, as
    PX4 keeps it). The integral only grows while the demand is not saturated (anti-windup).
    """
    if state is not None:
        _update_derivative(vel_enu_m_s, gains, state, dt_s)
    if target.pos_enu_m is None and target.vel_enu_m_s is None:
        return target.acc_enu_m_s2 or (0.0, 0.0, 0.0)
    vx, vy, vz = target.vel_enu_m_s or (0.0, 0.0, 0.0)
    if target.pos_enu_m is not None:
        px, py, pz = target.pos_enu_m
        cx, cy = _clip_norm2(gains.kp_pos_xy_1_s * (px - pos_enu_m[0]),
                             gains.kp_pos_xy_1_s * (py - pos_enu_m[1]), limits.xy_m_s)
        vx, vy = _clip_norm2(vx + cx, vy + cy, limits.xy_m_s)
        vz = vz + gains.kp_pos_z_1_s * (pz - pos_enu_m[2])
    vz = max(-limits.down_m_s, min(limits.up_m_s, vz))
    ex, ey, ez = vx - vel_enu_m_s[0], vy - vel_enu_m_s[1], vz - vel_enu_m_s[2]
    ix = iy = iz = dx = dy = dz = 0.0
    if state is not None:
        ix, iy, iz = state.integral
        ref = target.acc_enu_m_s2 if gains.d_on_error and target.acc_enu_m_s2 is not None else (0.0, 0.0, 0.0)
        dx, dy, dz = (gains.kd_vel_xy * (state.acc_lp[0] - ref[0]), gains.kd_vel_xy * (state.acc_lp[1] - ref[1]),
                      gains.kd_vel_z * (state.acc_lp[2] - ref[2]))
    raw_x = gains.kp_vel_xy_1_s * ex + ix - dx
    raw_y = gains.kp_vel_xy_1_s * ey + iy - dy
    ax, ay = _clip_norm2(raw_x, raw_y, gains.acc_max_xy_m_s2)
    raw_z = gains.kp_vel_z_1_s * ez + iz - dz
    az = max(-gains.acc_max_z_m_s2, min(gains.acc_max_z_m_s2, raw_z))
    if state is not None and dt_s > 0.0:
        if (ax, ay) == (raw_x, raw_y):
            state.integral[0], state.integral[1] = _clip_norm2(ix + gains.ki_vel_xy_1_s2 * ex * dt_s,
                                                               iy + gains.ki_vel_xy_1_s2 * ey * dt_s,
                                                               gains.int_max_xy_m_s2)
        if az == raw_z:
            state.integral[2] = max(-gains.int_max_z_m_s2,
                                    min(gains.int_max_z_m_s2, iz + gains.ki_vel_z_1_s2 * ez * dt_s))
    if target.acc_enu_m_s2 is not None:
        fx, fy, fz = target.acc_enu_m_s2
        ax, ay, az = ax + fx, ay + fy, az + fz
    return (ax, ay, az)


def distance(a: Vec3, b: Vec3) -> float:
    return math.dist(a, b)


def horizontal_distance(a: Vec3, b: Vec3) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])
