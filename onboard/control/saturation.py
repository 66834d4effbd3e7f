"""The achievable set A and the prioritised saturation (CLBF step 5, control.md §2.4, §3.4), and the
attitude that realises a command (§2.3).

Pure, float arithmetic on tuples (hot path).

Theory of operation
-------------------
A is what the inner loop can fly: tilt ≤ θ_max (|a_xy| ≤ (g + a_z) tan θ_max) and a_z ∈ [a_z,min, a_z,max];
r_A (:attr:`~onboard.control.gains.ClbfGains.acc_budget_m_s2`) is the largest ball around a = 0 inside
it. :func:`clip_to_achievable` clips a_z, then scales a_xy into the tilt cone (the nominal, §2.4).
The filtered command gets the prioritised saturation instead (§3.4): if a ∉ A, keep the normal
component of the most conflicting active row, a_n = max(b_j, clip(n_jᵀa, ±r_A)), and shrink the
tangential part as little as needed (bisection, never below the ball |a| ≤ r_A ⊂ A). A row that needs
b_j > r_A is outside the theorem's budget: best effort, and the certificate says so.
"""

from __future__ import annotations

import math

from onboard.control.barriers import Row
from onboard.control.gains import G_M_S2, ClbfGains
from onboard.control.geometry import Vec3

__all__ = ["achievable", "attitude_setpoint", "clip_to_achievable", "prioritised_saturation"]


def achievable(acc_enu_m_s2: Vec3, gains: ClbfGains) -> bool:
    """True if a lies in A: a_z within limits and tilt ≤ θ_max (|a_xy| ≤ (g + a_z) tan θ_max)."""
    ax, ay, az = acc_enu_m_s2
    return _in_a(ax, ay, az, gains)


def _in_a(ax: float, ay: float, az: float, g: ClbfGains) -> bool:
    if az < g.acc_z_min_m_s2 - 1e-12 or az > g.acc_z_max_m_s2 + 1e-12:
        return False
    lim = (G_M_S2 + az) * math.tan(g.tilt_max_rad)
    return ax * ax + ay * ay <= lim * lim * (1.0 + 1e-12) + 1e-24


def clip_to_achievable(ax: float, ay: float, az: float, g: ClbfGains) -> tuple[float, float, float, bool]:
    """Clip a_z to its range, then scale a_xy into the tilt cone (§2.4)."""
    clipped = False
    if az < g.acc_z_min_m_s2:
        az, clipped = g.acc_z_min_m_s2, True
    elif az > g.acc_z_max_m_s2:
        az, clipped = g.acc_z_max_m_s2, True
    lim = (G_M_S2 + az) * math.tan(g.tilt_max_rad)
    r2 = ax * ax + ay * ay
    if r2 > lim * lim:
        k = lim / math.sqrt(r2)
        ax, ay, clipped = ax * k, ay * k, True
    return ax, ay, az, clipped


def prioritised_saturation(
    ax: float, ay: float, az: float, row: Row | None, g: ClbfGains
) -> tuple[float, float, float, bool, bool]:
    """§3.4: returns (a, saturated, budget_exceeded)."""
    if _in_a(ax, ay, az, g):
        return ax, ay, az, False, False
    if row is None:
        x, y, z, _ = clip_to_achievable(ax, ay, az, g)
        return x, y, z, True, False
    r_a = g.acc_budget_m_s2
    nx, ny, nz, b = row[0], row[1], row[2], row[3]
    an = nx * ax + ny * ay + nz * az
    an_new = max(b, min(max(an, -r_a), r_a))
    if an_new > r_a:
        # Outside the theorem's budget: best effort (normal first, then clip) and say so.
        x, y, z, _ = clip_to_achievable(an_new * nx, an_new * ny, an_new * nz, g)
        return x, y, z, True, True
    tx, ty, tz = ax - an * nx, ay - an * ny, az - an * nz
    px, py, pz = an_new * nx, an_new * ny, an_new * nz
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    if tn < 1e-12:
        return px, py, pz, True, False
    if _in_a(px + tx, py + ty, pz + tz, g):
        return px + tx, py + ty, pz + tz, True, False
    lo = min(1.0, math.sqrt(max(r_a * r_a - an_new * an_new, 0.0)) / tn)  # ball ⊂ A: always feasible
    hi = 1.0
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        if _in_a(px + mid * tx, py + mid * ty, pz + mid * tz, g):
            lo = mid
        else:
            hi = mid
    return px + lo * tx, py + lo * ty, pz + lo * tz, True, False



def attitude_setpoint(acc_enu_m_s2: Vec3, yaw_rad: float) -> tuple[float, float, float]:
    """Invert an ENU acceleration to (roll φ_d, pitch θ_d, specific thrust |f|) (§2.3, ZYX Euler, FLU).

    f = a + g e3; φ_d = asin((f_x sψ − f_y cψ)/|f|), θ_d = atan2(f_x cψ + f_y sψ, f_z). Multiply |f| by
    the mass (and project on the current body z axis) for U1.

    Returns
    -------
    tuple[float, float, float]
        Roll (rad), pitch (rad), specific thrust (m/s²).
    """
    fx, fy, fz = acc_enu_m_s2[0], acc_enu_m_s2[1], acc_enu_m_s2[2] + G_M_S2
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    if fn < 1e-9:
        return 0.0, 0.0, 0.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    roll = math.asin(max(-1.0, min(1.0, (fx * s - fy * c) / fn)))
    pitch = math.atan2(fx * c + fy * s, fz)
    return roll, pitch, fn
