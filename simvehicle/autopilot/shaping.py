"""ArduCopter's kinematic input shaping (AP_Math/control.cpp's shape_accel, shape_vel_accel and
shape_pos_vel_accel, as AC_PosControl uses them): a target (position, velocity, acceleration) is not flown
directly; a reference state moves towards it with bounded speed, acceleration and jerk, and the position
controller tracks the reference with its feed-forward. PX4's OFFBOARD has no such stage (setpoints go straight
to the controller), so only the ArduPilot flavour uses this.

Pure: `Shaper` holds the reference state; `step` takes the tick's ``dt_s``. Horizontal axes are shaped as one
2-D vector (direction kept), the vertical axis on its own, as AC_PosControl does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from simvehicle.autopilot.guidance import Target, Vec3


@dataclass(frozen=True, slots=True)
class ShapingLimits:
    vel_xy_m_s: float  # WPNAV_SPEED
    vel_up_m_s: float  # WPNAV_SPEED_UP
    vel_down_m_s: float  # WPNAV_SPEED_DN
    acc_xy_m_s2: float  # WPNAV_ACCEL
    acc_z_m_s2: float  # WPNAV_ACCEL_Z
    jerk_xy_m_s3: float  # PSC_JERK_XY
    jerk_z_m_s3: float  # PSC_JERK_Z


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt_s: float) -> float:
    """ArduPilot's sqrt_controller: p * error near zero, sqrt(2 a (|e| - a / 2p^2)) beyond a / p^2, never
    more than closes the error within one step."""
    if second_ord_lim <= 0.0 or p <= 0.0:
        out = p * error if p > 0.0 else (math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error)
                                          if second_ord_lim > 0.0 else 0.0)
    else:
        linear = second_ord_lim / (p * p)
        if abs(error) > linear:
            out = math.copysign(math.sqrt(2.0 * second_ord_lim * (abs(error) - linear / 2.0)), error)
        else:
            out = p * error
    if dt_s > 0.0:
        out = max(-abs(error) / dt_s, min(abs(error) / dt_s, out))
    return out


def _limit2(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        return x * limit / n, y * limit / n
    return x, y


def _sqrt2(ex: float, ey: float, p: float, lim: float, dt_s: float) -> tuple[float, float]:
    n = math.hypot(ex, ey)
    if n <= 0.0:
        return 0.0, 0.0
    k = sqrt_controller(n, p, lim, dt_s) / n
    return ex * k, ey * k


class Shaper:
    """The reference state AC_PosControl flies: position, velocity and acceleration, ENU."""

    def __init__(self) -> None:
        self.pos: list[float] | None = None
        self.vel = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]

    def reset(self, pos_enu_m: Vec3, vel_enu_m_s: Vec3) -> None:
        """Start from the vehicle's state (AC_PosControl's init_*_controller)."""
        self.pos = list(pos_enu_m)
        self.vel = list(vel_enu_m_s)
        self.acc = [0.0, 0.0, 0.0]

    def step(self, target: Target, pos_enu_m: Vec3, vel_enu_m_s: Vec3, lim: ShapingLimits, dt_s: float) -> Target:
        """Advance the reference towards ``target`` by ``dt_s``; the target the controller should fly now."""
        if self.pos is None:
            self.reset(pos_enu_m, vel_enu_m_s)
        assert self.pos is not None
        t_acc = target.acc_enu_m_s2 or (0.0, 0.0, 0.0)
        if target.pos_enu_m is None and target.vel_enu_m_s is None:
            # GUIDED's accel control (input_accel_NE/U): the acceleration is shaped by the jerk limit and
            # integrated into the reference, whose velocity and position stay stabilised (GUID_OPTIONS 0).
            ax, ay = _limit2(t_acc[0], t_acc[1], lim.acc_xy_m_s2)
            self._shape_accel_xy(ax, ay, lim.jerk_xy_m_s3, dt_s)
            self.acc[2] += max(-lim.jerk_z_m_s3 * dt_s, min(lim.jerk_z_m_s3 * dt_s, t_acc[2] - self.acc[2]))
            return self._integrate(dt_s)
        t_vel = target.vel_enu_m_s or (0.0, 0.0, 0.0)
        # Horizontal: position -> velocity (shape_pos_vel_accel_xy), velocity -> acceleration (shape_vel_accel).
        vx, vy = t_vel[0], t_vel[1]
        if target.pos_enu_m is not None:
            kpv = 0.5 * lim.jerk_xy_m_s3 / lim.acc_xy_m_s2
            cx, cy = _sqrt2(target.pos_enu_m[0] - self.pos[0], target.pos_enu_m[1] - self.pos[1], kpv,
                            0.5 * lim.acc_xy_m_s2, dt_s)
            cx, cy = _limit2(cx, cy, lim.vel_xy_m_s)
            vx, vy = vx + cx, vy + cy
        kpa = lim.jerk_xy_m_s3 / lim.acc_xy_m_s2
        ax, ay = _sqrt2(vx - self.vel[0], vy - self.vel[1], kpa, lim.jerk_xy_m_s3, dt_s)
        ax, ay = _limit2(ax, ay, lim.acc_xy_m_s2)
        self._shape_accel_xy(ax + t_acc[0], ay + t_acc[1], lim.jerk_xy_m_s3, dt_s)
        # Vertical, on its own.
        vz = t_vel[2]
        if target.pos_enu_m is not None:
            kpv_z = 0.5 * lim.jerk_z_m_s3 / lim.acc_z_m_s2
            vz += max(-lim.vel_down_m_s, min(lim.vel_up_m_s, sqrt_controller(
                target.pos_enu_m[2] - self.pos[2], kpv_z, 0.5 * lim.acc_z_m_s2, dt_s)))
        az = max(-lim.acc_z_m_s2, min(lim.acc_z_m_s2, sqrt_controller(
            vz - self.vel[2], lim.jerk_z_m_s3 / lim.acc_z_m_s2, lim.jerk_z_m_s3, dt_s))) + t_acc[2]
        self.acc[2] += max(-lim.jerk_z_m_s3 * dt_s, min(lim.jerk_z_m_s3 * dt_s, az - self.acc[2]))
        return self._integrate(dt_s)

    def _integrate(self, dt_s: float) -> Target:
        assert self.pos is not None
        for i in range(3):  # update_pos_vel_accel: integrate the reference
            self.pos[i] += self.vel[i] * dt_s + 0.5 * self.acc[i] * dt_s * dt_s
            self.vel[i] += self.acc[i] * dt_s
        return Target((self.pos[0], self.pos[1], self.pos[2]), (self.vel[0], self.vel[1], self.vel[2]),
                      (self.acc[0], self.acc[1], self.acc[2]))

    def _shape_accel_xy(self, ax: float, ay: float, jerk: float, dt_s: float) -> None:
        if dt_s <= 0.0:
            return
        dx, dy = _limit2(ax - self.acc[0], ay - self.acc[1], jerk * dt_s)
        self.acc[0] += dx
        self.acc[1] += dy
