"""The physics kernel of the simulated X quadrotor: plant, inner attitude loop, mixer, battery, ground.

No I/O, no clock, no asyncio. The hot path is one numba kernel, `advance`, that steps N vehicles in place:

* plant (control.md §1.1): p, v, unit quaternion (scalar first, body FLU -> world ENU), body rates and
  first-order rotor speeds; full rigid body ``J w' = tau - w x J w``; optional quadratic and linear drag;
* integrator (§1.4): classic RK4 at ``dt_s`` with the rotor-speed command held over each step, quaternion
  renormalised after each step;
* inner loop (§4), evaluated once per step: exact critically damped command filter, backstepping with exact
  ZYX Euler kinematics, thrust ``U1 = m f . (R e3)`` (§2.3) clipped to ``[0, T_max]``, corrected X mixer
  (§1.2) keeping ``Omega^2`` in ``[0, Omega_max^2]`` by prioritised desaturation (thrust, then roll/pitch,
  then yaw; identical to the plain inverse while nothing saturates); ``motors_on == 0`` commands
  ``Omega = 0``;
* battery (§1.5): ``I = sum_i c (b Omega_i^2)^e + I_avionics``, integrated with the trapezoidal rule;
* ground: the plane ``z = ground_z_m[i]``; see `advance`;
* per-tick batch helpers for the world (`commands_from_demands`, `read_attitudes`): one compiled call for
  all vehicles.

Why this kernel stays one module (over the ~600-line guide): numba's on-disk cache (``cache=True``) is
invalidated only when the file of the cached function changes; it does not notice a change to a jitted
callee or to a global constant defined in another file (numba's documented caching limitation), and would
silently keep running the old machine code. So everything the compiled `advance` and the batch helpers
reach (the row layouts, the scalar ``_jitable`` helpers, the kernel pieces) lives here. The plain-Python
views of the same model (state and command rows, one-off `rhs` / `rk4_step`, rotations, the mixer,
saturation) are in `simvehicle.world.quadrotor`. The one outside input is the parameter row's ``P_*`` index
layout from `simvehicle.world.params`: whoever changes it must clear numba's cache (``__pycache__/*.nbi``).

Array layouts (float64 rows, one per vehicle) are fixed by the index constants below. The scalar helpers are
``register_jitable``: plain Python when `simvehicle.world.quadrotor` calls them, compiled inline into the
kernel; the functions decorated ``_jit`` (`advance`, its pieces, the batch helpers) run compiled code.

Importing this module compiles nothing: numba compiles `advance` lazily on its first call and caches the
machine code on disk (``cache=True``), so later processes only load it. With ``NUMBA_DISABLE_JIT=1`` the same
kernel runs as plain Python (slowly), which is what the benchmark compares against.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt
from numba.extending import register_jitable

from simvehicle.world.params import (
    GRAVITY_M_S2,
    P_ARM,
    P_ATT_K1,
    P_ATT_K2,
    P_ATT_OMEGA_F,
    P_AVIONICS_A,
    P_CURRENT_COEFF,
    P_CURRENT_EXP,
    P_DRAG_COEFF,
    P_IX,
    P_IY,
    P_IZ,
    P_LINEAR_DRAG,
    P_MASS,
    P_MOTOR_TAU,
    P_ROTOR_MAX,
    P_THRUST_COEFF,
    P_TILT_MAX,
    P_VELOCITY_DRAG,
    PARAMS_SIZE,
)

__all__ = [
    "ATT_SIZE",
    "CMD_FORCE",
    "CMD_FX",
    "CMD_FY",
    "CMD_FZ",
    "CMD_MOTORS_ON",
    "CMD_PITCH",
    "CMD_ROLL",
    "CMD_SIZE",
    "CMD_YAW",
    "DEFAULT_DT_S",
    "DEMAND_ACCEL",
    "DEMAND_ATTITUDE",
    "DEMAND_IDLE",
    "DEMAND_SIZE",
    "D_MODE",
    "D_MOTORS_ON",
    "D_X",
    "D_Y",
    "D_YAW",
    "D_Z",
    "FILTER_SIZE",
    "FILT_ETA",
    "FILT_ETA_DOT",
    "IDLE_SPECIFIC_FORCE_M_S2",
    "OUT_CHARGE_AH",
    "OUT_CURRENT_A",
    "OUT_IMPACT_SPEED_M_S",
    "OUT_ON_GROUND",
    "OUT_SIZE",
    "OUT_THRUST_N",
    "POS",
    "QUAT",
    "RATE",
    "ROTOR",
    "STATE_SIZE",
    "S_POS",
    "S_QUAT",
    "S_RATE",
    "S_ROTOR",
    "S_VEL",
    "VEL",
    "Vec3",
    "advance",
    "commands_from_demands",
    "read_attitudes",
]

FloatArray = npt.NDArray[np.float64]
#: A 3-vector, shape (3,), float64.
Vec3 = npt.NDArray[np.float64]

DEFAULT_DT_S = 0.002  # 500 Hz plant and inner loop (control.md §1.4)

# ---------------------------------------------------------------- state row (STATE_SIZE = 17)
S_POS = 0  # p_enu [m], 3 entries
S_VEL = 3  # v_enu [m/s], 3 entries
S_QUAT = 6  # q = (w, x, y, z), body FLU -> world ENU, 4 entries
S_RATE = 10  # w_body FLU [rad/s], 3 entries
S_ROTOR = 13  # Omega_1..4 [rad/s] (1 FL CCW, 2 FR CW, 3 RL CW, 4 RR CCW), 4 entries
STATE_SIZE = 17
POS = slice(S_POS, S_POS + 3)
VEL = slice(S_VEL, S_VEL + 3)
QUAT = slice(S_QUAT, S_QUAT + 4)
RATE = slice(S_RATE, S_RATE + 3)
ROTOR = slice(S_ROTOR, S_ROTOR + 4)

# ---------------------------------------------------------------- filter row (FILTER_SIZE = 6)
# eta_d = (phi_d, theta_d, psi_d) [rad] and eta_d_dot [rad/s] of the command filter (control.md §4.1).
FILTER_SIZE = 6
FILT_ETA = slice(0, 3)
FILT_ETA_DOT = slice(3, 6)

# ---------------------------------------------------------------- command row (CMD_SIZE = 7)
CMD_ROLL = 0  # phi_c [rad], ZYX Euler, ENU/FLU
CMD_PITCH = 1  # theta_c [rad]
CMD_YAW = 2  # psi_c [rad]
CMD_FX = 3  # desired specific force f = a + g e3, world ENU [m/s^2]
CMD_FY = 4
CMD_FZ = 5
CMD_MOTORS_ON = 6  # 1.0 motors armed / 0.0 motors stopped
CMD_SIZE = 7
CMD_FORCE = slice(CMD_FX, CMD_FZ + 1)

# ---------------------------------------------------------------- output row (OUT_SIZE = 5)
OUT_CHARGE_AH = 0  # charge drawn during the call [Ah]
OUT_CURRENT_A = 1  # battery current at the end of the last step [A]
OUT_ON_GROUND = 2  # 1.0 if resting on the ground after the last step, else 0.0
OUT_IMPACT_SPEED_M_S = 3  # max downward speed at ground contact during the call [m/s], 0 if none
OUT_THRUST_N = 4  # rotor thrust b * sum(Omega_i^2) at the end of the call [N]
OUT_SIZE = 5

_G = GRAVITY_M_S2
_TWO_PI = 2.0 * math.pi
_COS_THETA_MIN = 1e-6  # guards the Euler-rate map T(eta) at the (never reached) pitch singularity

_F = TypeVar("_F", bound=Callable[..., Any])


def _jit(fn: _F) -> _F:
    """numba.njit(cache=True) that keeps the function's type for mypy.

    ``error_model="numpy"`` drops Python's ZeroDivisionError checks (faster; divisions are guarded anyway).
    No fastmath: results must stay IEEE-exact and deterministic.
    """
    return cast(_F, numba.njit(cache=True, error_model="numpy")(fn))


def _jitable(fn: _F) -> _F:
    """numba's register_jitable, typed: plain Python when called from Python, compiled inline into a jitted
    caller. Lets the public helpers share the kernel's scalar code without compiling anything."""
    jitable: _F = register_jitable(fn)
    return jitable


# =====================================================================================================
# Scalar helpers, shared by the kernel (compiled inline) and the plain-Python public helpers.
# =====================================================================================================


@_jitable
def _wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return angle_rad - _TWO_PI * math.floor((angle_rad + math.pi) / _TWO_PI)


@_jitable
def _euler_from_quat_s(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (phi, theta, psi) of a unit quaternion: phi = atan2(R32, R33), theta = -asin(R31),
    psi = atan2(R21, R11) (control.md §1.1)."""
    r31 = 2.0 * (x * z - w * y)
    r32 = 2.0 * (y * z + w * x)
    r33 = 1.0 - 2.0 * (x * x + y * y)
    r21 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (y * y + z * z)
    r31 = min(1.0, max(-1.0, r31))
    return math.atan2(r32, r33), -math.asin(r31), math.atan2(r21, r11)


@_jitable
def _quat_from_euler_s(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr = math.cos(0.5 * roll)
    sr = math.sin(0.5 * roll)
    cp = math.cos(0.5 * pitch)
    sp = math.sin(0.5 * pitch)
    cy = math.cos(0.5 * yaw)
    sy = math.sin(0.5 * yaw)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


@_jitable
def _saturate_acc_s(
    ax: float, ay: float, az: float, up: float, down: float, tilt_max: float
) -> tuple[float, float, float]:
    """control.md §2.4: a_z in [-down, up], then |a_xy| <= (g + a_z) tan(theta_max), direction kept."""
    az = min(up, max(-down, az))
    limit = (_G + az) * math.tan(tilt_max)
    horiz = math.sqrt(ax * ax + ay * ay)
    if horiz > limit:
        k = limit / horiz
        ax *= k
        ay *= k
    return ax, ay, az


@_jitable
def _attitude_from_force_s(fx: float, fy: float, fz: float, yaw: float, tilt_max: float) -> tuple[float, float]:
    """control.md §2.3 inversion f -> (phi_d, theta_d), with f tilted back to the tilt limit if needed."""
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if norm < 1e-9:
        return 0.0, 0.0
    horiz = math.sqrt(fx * fx + fy * fy)
    if math.atan2(horiz, fz) > tilt_max:
        if horiz < 1e-12:  # straight down: no horizontal direction to keep
            fx, fy, fz = 0.0, 0.0, norm
        else:
            scale = norm * math.sin(tilt_max) / horiz
            fx, fy, fz = fx * scale, fy * scale, norm * math.cos(tilt_max)
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    roll = math.asin(min(1.0, max(-1.0, (fx * sy - fy * cy) / norm)))
    pitch = math.atan2(fx * cy + fy * sy, fz)
    return roll, pitch


@_jitable
def _fit_scale(base: float, delta: float, upper: float, scale: float) -> float:
    """Largest k in [0, scale] with base + k delta in [0, upper], for 0 <= base <= upper."""
    if delta > 0.0:
        room = upper - base
        if room < scale * delta:
            scale = max(0.0, room / delta)
    elif delta < 0.0 and base < -scale * delta:
        scale = max(0.0, -base / delta)
    return scale


@_jitable
def _mix_saturated(
    thrust_n: float, tau_x: float, tau_y: float, tau_z: float, b: float, ab: float, d: float, o2_max: float
) -> tuple[float, float, float, float]:
    """Inverse X mixer (§1.2, S S^T = 4 I) with prioritised desaturation; returns Omega_1..4^2.

    Implements §1.2's "desaturate yaw first": thrust (expected in [0, T_max]) has priority, then the roll/pitch
    torque is scaled down until every Omega^2 fits [0, o2_max], then as much of the yaw torque as still fits
    is added. Yaw authority is tiny (d/b = 0.024 m), so plain clipping of a saturated yaw command would add
    large unwanted thrust and roll/pitch torque. Without saturation this is exactly M^-1.
    """
    base = min(o2_max, max(0.0, 0.25 * thrust_n / b))
    x_ab = 0.25 * tau_x / ab
    y_ab = 0.25 * tau_y / ab
    z_d = 0.25 * tau_z / d
    rp1 = x_ab - y_ab
    rp2 = -x_ab - y_ab
    rp3 = x_ab + y_ab
    rp4 = -x_ab + y_ab
    e1 = base + rp1 - z_d
    e2 = base + rp2 + z_d
    e3 = base + rp3 + z_d
    e4 = base + rp4 - z_d
    if (0.0 <= e1 <= o2_max and 0.0 <= e2 <= o2_max and 0.0 <= e3 <= o2_max and 0.0 <= e4 <= o2_max):
        return (e1, e2, e3, e4)  # feasible: exactly M^-1 (yaw may be what keeps a rotor above zero)
    k = _fit_scale(base, rp1, o2_max, 1.0)
    k = _fit_scale(base, rp2, o2_max, k)
    k = _fit_scale(base, rp3, o2_max, k)
    k = _fit_scale(base, rp4, o2_max, k)
    sq1 = base + k * rp1
    sq2 = base + k * rp2
    sq3 = base + k * rp3
    sq4 = base + k * rp4
    k = _fit_scale(sq1, -z_d, o2_max, 1.0)
    k = _fit_scale(sq2, z_d, o2_max, k)
    k = _fit_scale(sq3, z_d, o2_max, k)
    k = _fit_scale(sq4, -z_d, o2_max, k)
    # The final clip only absorbs rounding.
    return (
        min(o2_max, max(0.0, sq1 - k * z_d)),
        min(o2_max, max(0.0, sq2 + k * z_d)),
        min(o2_max, max(0.0, sq3 + k * z_d)),
        min(o2_max, max(0.0, sq4 - k * z_d)),
    )


# =====================================================================================================
# Kernel pieces (jitted; also plain Python under NUMBA_DISABLE_JIT=1)
# =====================================================================================================


@_jit
def _rhs_into(s: FloatArray, omega_cmd: FloatArray, p: FloatArray, ds: FloatArray) -> None:
    """Continuous dynamics ds = f(s, Omega_cmd) (control.md §1.1), written into `ds`.

    s (17,), omega_cmd (4,) [rad/s], p (PARAMS_SIZE,), ds (17,).
    """
    m = p[P_MASS]
    b = p[P_THRUST_COEFF]
    d = p[P_DRAG_COEFF]
    ab = p[P_ARM] / math.sqrt(2.0) * b
    ix = p[P_IX]
    iy = p[P_IY]
    iz = p[P_IZ]
    inv_tau = 1.0 / p[P_MOTOR_TAU]
    cd = p[P_LINEAR_DRAG]
    kv = p[P_VELOCITY_DRAG] / m

    vx = s[3]
    vy = s[4]
    vz = s[5]
    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    wx = s[10]
    wy = s[11]
    wz = s[12]
    o1 = s[13] * s[13]
    o2 = s[14] * s[14]
    o3 = s[15] * s[15]
    o4 = s[16] * s[16]

    # Corrected X mixer (§1.2): rotors 1 FL, 2 FR, 3 RL, 4 RR; 1 and 4 CCW.
    thrust = b * (o1 + o2 + o3 + o4)
    tau_x = ab * (o1 - o2 + o3 - o4)
    tau_y = ab * (-o1 - o2 + o3 + o4)
    tau_z = d * (-o1 + o2 + o3 - o4)

    # Body z axis in the world frame: third column of R(q).
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)

    ds[0] = vx
    ds[1] = vy
    ds[2] = vz
    a_t = thrust / m
    if cd > 0.0 or kv > 0.0:
        k = -cd / m * math.sqrt(vx * vx + vy * vy + vz * vz) - kv
        ds[3] = a_t * r13 + k * vx
        ds[4] = a_t * r23 + k * vy
        ds[5] = a_t * r33 - _G + k * vz
    else:
        ds[3] = a_t * r13
        ds[4] = a_t * r23
        ds[5] = a_t * r33 - _G
    # q' = 1/2 q (x) (0, w)
    ds[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    ds[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    ds[8] = 0.5 * (qw * wy + qz * wx - qx * wz)
    ds[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    # J w' = tau - w x J w
    ds[10] = (tau_x - (iz - iy) * wy * wz) / ix
    ds[11] = (tau_y - (ix - iz) * wz * wx) / iy
    ds[12] = (tau_z - (iy - ix) * wx * wy) / iz
    for j in range(4):
        ds[13 + j] = (omega_cmd[j] - s[13 + j]) * inv_tau


@_jit
def _rk4_step_into(s: FloatArray, omega_cmd: FloatArray, p: FloatArray, dt_s: float, scratch: FloatArray) -> None:
    """One RK4 step of `_rhs_into` in place on `s`, Omega_cmd held; then renormalise q.

    scratch (5, STATE_SIZE) holds k1..k4 and the stage state.
    """
    k1 = scratch[0]
    k2 = scratch[1]
    k3 = scratch[2]
    k4 = scratch[3]
    y = scratch[4]
    h2 = 0.5 * dt_s
    _rhs_into(s, omega_cmd, p, k1)
    for j in range(STATE_SIZE):
        y[j] = s[j] + h2 * k1[j]
    _rhs_into(y, omega_cmd, p, k2)
    for j in range(STATE_SIZE):
        y[j] = s[j] + h2 * k2[j]
    _rhs_into(y, omega_cmd, p, k3)
    for j in range(STATE_SIZE):
        y[j] = s[j] + dt_s * k3[j]
    _rhs_into(y, omega_cmd, p, k4)
    h6 = dt_s / 6.0
    for j in range(STATE_SIZE):
        s[j] = s[j] + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
    n = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
    for j in range(6, 10):
        s[j] = s[j] / n


@_jit
def _battery_current(s: FloatArray, p: FloatArray) -> float:
    """Battery current I = sum_i c (b Omega_i^2)^e + I_avionics [A] (control.md §1.5)."""
    b = p[P_THRUST_COEFF]
    c = p[P_CURRENT_COEFF]
    e = p[P_CURRENT_EXP]
    total: float = p[P_AVIONICS_A]
    for j in range(4):
        t = b * s[13 + j] * s[13 + j]
        if t > 0.0:
            total += c * math.pow(t, e)
    return total


@_jit
def _inner_loop(s: FloatArray, f: FloatArray, c: FloatArray, p: FloatArray, dt_s: float, omega_cmd: FloatArray) -> None:
    """Attitude backstepping (control.md §4) and thrust (§2.3) for one step; writes Omega_cmd.

    Uses the filter state at the start of the step for the control law, then advances the filter over
    dt_s with its exact zero-order-hold solution (critically damped, so stable for any dt). With the motors
    off, Omega_cmd = 0 and the filter is set to the current attitude at rest.
    """
    if c[CMD_MOTORS_ON] < 0.5:
        # Motors stopped: no command, and the filter follows the attitude so that re-arming in the air
        # starts from where the vehicle is rather than from a stale target.
        for j in range(4):
            omega_cmd[j] = 0.0
        roll, pitch, yaw = _euler_from_quat_s(s[6], s[7], s[8], s[9])
        f[0] = roll
        f[1] = pitch
        f[2] = yaw
        f[3] = 0.0
        f[4] = 0.0
        f[5] = 0.0
        return

    m = p[P_MASS]
    b = p[P_THRUST_COEFF]
    d = p[P_DRAG_COEFF]
    ab = p[P_ARM] / math.sqrt(2.0) * b
    ix = p[P_IX]
    iy = p[P_IY]
    iz = p[P_IZ]
    k1 = p[P_ATT_K1]
    k2 = p[P_ATT_K2]
    wf = p[P_ATT_OMEGA_F]
    tilt = p[P_TILT_MAX]
    omega_max = p[P_ROTOR_MAX]

    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    wx = s[10]
    wy = s[11]
    wz = s[12]

    # Attitude, and Euler rates eta' = T(eta) w (§4.2).
    # sin/cos of phi and theta straight from R (R31 = -s th, R32 = c th s phi, R33 = c th c phi): same values
    # as sin(atan2(...)) etc. without four trig calls.
    phi, theta, psi = _euler_from_quat_s(qw, qx, qy, qz)
    r32 = 2.0 * (qy * qz + qw * qx)
    r33 = 1.0 - 2.0 * (qx * qx + qy * qy)
    cth = math.sqrt(r32 * r32 + r33 * r33)
    if cth < _COS_THETA_MIN:
        cth = _COS_THETA_MIN
        sphi = math.sin(phi)
        cphi = math.cos(phi)
    else:
        sphi = r32 / cth
        cphi = r33 / cth
    sth = -min(1.0, max(-1.0, 2.0 * (qx * qz - qw * qy)))
    tth = sth / cth
    phi_dot = wx + sphi * tth * wy + cphi * tth * wz
    theta_dot = cphi * wy - sphi * wz
    psi_dot = (sphi * wy + cphi * wz) / cth

    # Command, roll/pitch limited to the tilt bound (keeps eta far from the Euler singularity).
    phi_c = min(tilt, max(-tilt, c[CMD_ROLL]))
    theta_c = min(tilt, max(-tilt, c[CMD_PITCH]))
    psi_c = c[CMD_YAW]

    # Command filter (§4.1): eta_d'' = wf^2 (eta_c - eta_d) - 2 wf eta_d'. Errors e0 = eta_d - eta_c; the
    # yaw error is wrapped so the filter turns the short way round.
    e0_phi = f[0] - phi_c
    e0_th = f[1] - theta_c
    e0_psi = _wrap_pi(f[2] - psi_c)
    phi_d = f[0]
    th_d = f[1]
    psi_d = f[2]
    phi_d_dot = f[3]
    th_d_dot = f[4]
    psi_d_dot = f[5]
    wf2 = wf * wf
    phi_d_dd = -wf2 * e0_phi - 2.0 * wf * phi_d_dot
    th_d_dd = -wf2 * e0_th - 2.0 * wf * th_d_dot
    psi_d_dd = -wf2 * e0_psi - 2.0 * wf * psi_d_dot
    # Exact ZOH step: e(t) = (e0 + (v0 + wf e0) t) exp(-wf t), v(t) = (v0 - wf (v0 + wf e0) t) exp(-wf t).
    decay = math.exp(-wf * dt_s)
    bb = phi_d_dot + wf * e0_phi
    f[0] = phi_c + (e0_phi + bb * dt_s) * decay
    f[3] = (phi_d_dot - wf * bb * dt_s) * decay
    bb = th_d_dot + wf * e0_th
    f[1] = theta_c + (e0_th + bb * dt_s) * decay
    f[4] = (th_d_dot - wf * bb * dt_s) * decay
    bb = psi_d_dot + wf * e0_psi
    f[2] = _wrap_pi(psi_c + (e0_psi + bb * dt_s) * decay)
    f[5] = (psi_d_dot - wf * bb * dt_s) * decay

    # Backstepping (§4.3): nu = eta_d'' - (K1 + K2)(eta' - eta_d') - (1 + K1 K2) e1.
    e1_phi = phi - phi_d
    e1_th = theta - th_d
    e1_psi = _wrap_pi(psi - psi_d)
    kd = k1 + k2
    kp = 1.0 + k1 * k2
    nu_phi = phi_d_dd - kd * (phi_dot - phi_d_dot) - kp * e1_phi
    nu_th = th_d_dd - kd * (theta_dot - th_d_dot) - kp * e1_th
    nu_psi = psi_d_dd - kd * (psi_dot - psi_d_dot) - kp * e1_psi

    # T'(eta) w = dT/dphi w phi' + dT/dtheta w theta'.
    c2 = cth * cth
    sq_cr = sphi * wy + cphi * wz
    cq_sr = cphi * wy - sphi * wz
    td0 = phi_dot * tth * cq_sr + theta_dot * sq_cr / c2
    td1 = -phi_dot * sq_cr
    td2 = phi_dot * cq_sr / cth + theta_dot * sq_cr * sth / c2
    u0 = nu_phi - td0
    u1 = nu_th - td1
    u2 = nu_psi - td2
    # w'_des = T^-1 u with T^-1 = [[1, 0, -s th], [0, c phi, s phi c th], [0, -s phi, c phi c th]].
    wdx = u0 - sth * u2
    wdy = cphi * u1 + sphi * cth * u2
    wdz = -sphi * u1 + cphi * cth * u2
    # tau = J w'_des + w x J w
    tau_x = ix * wdx + (iz - iy) * wy * wz
    tau_y = iy * wdy + (ix - iz) * wz * wx
    tau_z = iz * wdz + (iy - ix) * wx * wy

    # Thrust U1 = m f . (R e3) with the current attitude (§2.3), clipped to [0, T_max].
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    u_thrust = m * (c[CMD_FX] * r13 + c[CMD_FY] * r23 + c[CMD_FZ] * r33)
    t_max = 4.0 * b * omega_max * omega_max
    u_thrust = min(t_max, max(0.0, u_thrust))

    # Mixer with prioritised desaturation (thrust, then roll/pitch, then yaw).
    sq1, sq2, sq3, sq4 = _mix_saturated(u_thrust, tau_x, tau_y, tau_z, b, ab, d, omega_max * omega_max)
    omega_cmd[0] = math.sqrt(sq1)
    omega_cmd[1] = math.sqrt(sq2)
    omega_cmd[2] = math.sqrt(sq3)
    omega_cmd[3] = math.sqrt(sq4)


@_jit
def advance(
    state: FloatArray,
    filt: FloatArray,
    cmd: FloatArray,
    params: FloatArray,
    ground_z_m: FloatArray,
    dt_s: float,
    n_steps: int,
    out: FloatArray,
) -> None:
    """Advance N vehicles by ``n_steps`` RK4 steps of ``dt_s`` with the inner loop at every step, in place.

    Parameters
    ----------
    state : ndarray, shape (N, STATE_SIZE), float64
        p_enu [m] (0:3), v_enu [m/s] (3:6), q_wxyz body FLU -> world ENU (6:10), w_body FLU [rad/s] (10:13),
        rotor speeds [rad/s] (13:17). Updated in place.
    filt : ndarray, shape (N, FILTER_SIZE), float64
        Command-filter state eta_d [rad] (0:3), eta_d_dot [rad/s] (3:6). Updated in place.
    cmd : ndarray, shape (N, CMD_SIZE), float64
        [roll_c, pitch_c, yaw_c] [rad] (ZYX, ENU/FLU), desired specific force f = a + g e3 [m/s^2] (world
        ENU), motors_on (1.0/0.0). Held for the whole call. Roll and pitch are clipped to +-tilt_max.
    params : ndarray, shape (N, PARAMS_SIZE), float64
        Rows from `QuadParams.to_array`.
    ground_z_m : ndarray, shape (N,), float64
        Height of each vehicle's ground plane [m], world ENU.
    dt_s : float
        Step [s] (control.md §1.4: 0.002).
    n_steps : int
        Number of steps (5 for one 100 Hz outer-loop period).
    out : ndarray, shape (N, OUT_SIZE), float64
        Overwritten: charge drawn during the call [Ah], current at the end [A], on_ground (1/0), max
        downward speed at ground contact during the call [m/s] (0 if none), rotor thrust at the end [N].

    Notes
    -----
    Ground: after each step, if z <= ground the vehicle is in contact. Its downward speed at the moment of
    contact (from the constant-acceleration interpolation within the step) is recorded when it arrives from
    above. If the net vertical force b sum(Omega^2) R33 / m - g does not lift it, it rests: z clamped,
    v = 0, w = 0, attitude levelled to its yaw, filter reset to level. Otherwise only z is clamped and the
    downward velocity removed, so it can take off on the next step.

    Raises
    ------
    ValueError
        If an array has the wrong shape.
    """
    n = state.shape[0]
    if state.shape[1] != STATE_SIZE:
        raise ValueError("advance: state must have shape (N, STATE_SIZE)")
    if filt.shape[0] != n or filt.shape[1] != FILTER_SIZE:
        raise ValueError("advance: filt must have shape (N, FILTER_SIZE)")
    if cmd.shape[0] != n or cmd.shape[1] != CMD_SIZE:
        raise ValueError("advance: cmd must have shape (N, CMD_SIZE)")
    if params.shape[0] != n or params.shape[1] != PARAMS_SIZE:
        raise ValueError("advance: params must have shape (N, PARAMS_SIZE)")
    if ground_z_m.shape[0] != n:
        raise ValueError("advance: ground_z_m must have shape (N,)")
    if out.shape[0] != n or out.shape[1] != OUT_SIZE:
        raise ValueError("advance: out must have shape (N, OUT_SIZE)")

    scratch = np.empty((5, STATE_SIZE))
    omega_cmd = np.empty(4)
    to_ah = dt_s / 3600.0
    for i in range(n):
        s = state[i]
        f = filt[i]
        c = cmd[i]
        p = params[i]
        zg = ground_z_m[i]
        m = p[P_MASS]
        b = p[P_THRUST_COEFF]
        current = _battery_current(s, p)
        charge = 0.0
        impact = 0.0
        on_ground = 1.0 if s[2] <= zg else 0.0
        for _ in range(n_steps):
            z_prev = s[2]
            vz_prev = s[5]
            _inner_loop(s, f, c, p, dt_s, omega_cmd)
            _rk4_step_into(s, omega_cmd, p, dt_s, scratch)
            on_ground = 0.0
            if s[2] <= zg:
                vz = s[5]
                if z_prev > zg:
                    # Arrived from above during this step: speed at z = zg under the step's mean
                    # acceleration, bounded by the speeds at both ends of the step.
                    acc = (vz - vz_prev) / dt_s
                    v2 = vz_prev * vz_prev + 2.0 * acc * (zg - z_prev)
                    speed = math.sqrt(v2) if v2 > 0.0 else 0.0
                    speed = min(speed, max(abs(vz_prev), abs(vz)))
                    if vz < 0.0 and speed > impact:
                        impact = speed
                elif vz_prev < 0.0 and -vz_prev > impact:
                    impact = -vz_prev
                s[2] = zg
                if vz < 0.0:
                    s[5] = 0.0
                o_sum = 0.0
                for j in range(4):
                    o_sum += s[13 + j] * s[13 + j]
                r33 = 1.0 - 2.0 * (s[7] * s[7] + s[8] * s[8])
                if b * o_sum * r33 / m - _G <= 0.0:
                    # Rests on its legs.
                    on_ground = 1.0
                    _, _, yaw = _euler_from_quat_s(s[6], s[7], s[8], s[9])
                    qw, qx, qy, qz = _quat_from_euler_s(0.0, 0.0, yaw)
                    s[6] = qw
                    s[7] = qx
                    s[8] = qy
                    s[9] = qz
                    for j in range(3, 6):
                        s[j] = 0.0
                    for j in range(10, 13):
                        s[j] = 0.0
                    f[0] = 0.0
                    f[1] = 0.0
                    f[2] = yaw
                    f[3] = 0.0
                    f[4] = 0.0
                    f[5] = 0.0
            current_next = _battery_current(s, p)
            charge += 0.5 * (current + current_next) * to_ah
            current = current_next
        o_sum = 0.0
        for j in range(4):
            o_sum += s[13 + j] * s[13 + j]
        out[i, OUT_CHARGE_AH] = charge
        out[i, OUT_CURRENT_A] = current
        out[i, OUT_ON_GROUND] = on_ground
        out[i, OUT_IMPACT_SPEED_M_S] = impact
        out[i, OUT_THRUST_N] = b * o_sum


# =====================================================================================================
# Per-tick batch helpers for the world: one compiled call for all vehicles instead of numpy per vehicle.
# =====================================================================================================

# Demand per vehicle, float64 row of DEMAND_SIZE: what the autopilot asks of the attitude loop this tick.
D_MODE = 0  # DEMAND_ACCEL, DEMAND_ATTITUDE or DEMAND_IDLE
D_X = 1  # acceleration a_x [m/s^2] ENU, or roll [rad]
D_Y = 2  # acceleration a_y, or pitch [rad]
D_Z = 3  # acceleration a_z, or collective thrust [N]
D_YAW = 4  # yaw [rad]
D_MOTORS_ON = 5  # 1.0 / 0.0
DEMAND_SIZE = 6
DEMAND_ACCEL = 0.0  # saturate (§2.4), f = a + g e3, invert (§2.3)
DEMAND_ATTITUDE = 1.0  # explicit attitude and thrust (SET_ATTITUDE_TARGET)
DEMAND_IDLE = 2.0  # armed on the ground: level, rotors at idle well below hover thrust
IDLE_SPECIFIC_FORCE_M_S2 = 0.15 * GRAVITY_M_S2

# Attitude readout per vehicle: roll, pitch, yaw [rad] (ZYX, FLU in ENU).
ATT_SIZE = 3


@_jit
def commands_from_demands(demand: FloatArray, params: FloatArray, cmd: FloatArray) -> None:
    """Fill the command rows of `advance` from the autopilots' demands, all vehicles in one call."""
    n = demand.shape[0]
    for i in range(n):
        p = params[i]
        mode = demand[i, D_MODE]
        yaw = demand[i, D_YAW]
        if mode == DEMAND_ATTITUDE:
            roll = demand[i, D_X]
            pitch = demand[i, D_Y]
            thrust = demand[i, D_Z]
            # f = (T/m) R(roll, pitch, yaw) e3
            cr, sr = math.cos(roll), math.sin(roll)
            cp, sp = math.cos(pitch), math.sin(pitch)
            cy, sy = math.cos(yaw), math.sin(yaw)
            k = thrust / p[P_MASS]
            fx = k * (cy * sp * cr + sy * sr)
            fy = k * (sy * sp * cr - cy * sr)
            fz = k * cp * cr
        elif mode == DEMAND_IDLE:
            roll, pitch = 0.0, 0.0
            fx, fy, fz = 0.0, 0.0, IDLE_SPECIFIC_FORCE_M_S2
        else:
            t_max = 4.0 * p[P_THRUST_COEFF] * p[P_ROTOR_MAX] * p[P_ROTOR_MAX]
            up = 0.85 * t_max / p[P_MASS] * math.cos(p[P_TILT_MAX]) - _G
            ax, ay, az = _saturate_acc_s(demand[i, D_X], demand[i, D_Y], demand[i, D_Z], up, 0.7 * _G,
                                         p[P_TILT_MAX])
            fx, fy, fz = ax, ay, az + _G
            roll, pitch = _attitude_from_force_s(fx, fy, fz, yaw, p[P_TILT_MAX])
        cmd[i, CMD_ROLL] = roll
        cmd[i, CMD_PITCH] = pitch
        cmd[i, CMD_YAW] = yaw
        cmd[i, CMD_FX] = fx
        cmd[i, CMD_FY] = fy
        cmd[i, CMD_FZ] = fz
        cmd[i, CMD_MOTORS_ON] = demand[i, D_MOTORS_ON]


@_jit
def read_attitudes(state: FloatArray, att: FloatArray) -> None:
    """ZYX Euler angles of every vehicle's quaternion into `att` (N, ATT_SIZE)."""
    for i in range(state.shape[0]):
        r, p, y = _euler_from_quat_s(state[i, S_QUAT], state[i, S_QUAT + 1], state[i, S_QUAT + 2],
                                     state[i, S_QUAT + 3])
        att[i, 0] = r
        att[i, 1] = p
        att[i, 2] = y
