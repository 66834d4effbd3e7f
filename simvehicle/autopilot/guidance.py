"""The vehicle's own position/velocity controller: target (position, velocity, acceleration feed-forward)
-> desired acceleration in ENU. A cascaded P-position / P-velocity loop with speed limits, as PX4's and
ArduPilot's multicopter position controllers are in shape (not in tuning)."""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class GuidanceGains:
    kp_pos_xy_1_s: float = 0.95
    kp_pos_z_1_s: float = 1.0
    kp_vel_xy_1_s: float = 1.8
    kp_vel_z_1_s: float = 3.0
    acc_max_xy_m_s2: float = 5.0
    acc_max_z_m_s2: float = 4.0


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


def track(pos_enu_m: Vec3, vel_enu_m_s: Vec3, target: Target, limits: SpeedLimits,
          gains: GuidanceGains = GuidanceGains()) -> Vec3:
    """Desired acceleration (ENU, m/s²) that brings the vehicle to ``target``.

    A position error turns into a velocity demand (limited per axis group), the velocity error into an
    acceleration demand (limited), plus the target's feed-forward terms. A velocity-only target is a pure
    velocity loop; an acceleration-only target passes straight through.
    """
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
    ax, ay = _clip_norm2(gains.kp_vel_xy_1_s * (vx - vel_enu_m_s[0]),
                         gains.kp_vel_xy_1_s * (vy - vel_enu_m_s[1]), gains.acc_max_xy_m_s2)
    az = max(-gains.acc_max_z_m_s2, min(gains.acc_max_z_m_s2, gains.kp_vel_z_1_s * (vz - vel_enu_m_s[2])))
    if target.acc_enu_m_s2 is not None:
        fx, fy, fz = target.acc_enu_m_s2
        ax, ay, az = ax + fx, ay + fy, az + fz
    return (ax, ay, az)


def distance(a: Vec3, b: Vec3) -> float:
    return math.dist(a, b)


def horizontal_distance(a: Vec3, b: Vec3) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])
