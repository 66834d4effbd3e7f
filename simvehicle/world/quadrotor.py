"""The quadrotor model in plain Python, one vehicle at a time, around the physics kernel (for tests and tools).

Builds the kernel's state, filter and command rows (`make_state`, `hover_state`, `make_command` ...), evaluates
its dynamics and integrator once (`rhs`, `rk4_step`, python-control / `solve_ivp` shaped), and offers the
model's algebra on its own: rotations, the X mixer and its inverse, tilt saturation, the specific-force
inversion, the battery current. The scalar code is the kernel's own (`simvehicle.world.physics`'
``register_jitable`` helpers), called as plain Python, so nothing here triggers a compilation except `rhs` and
`rk4_step`, which run the jitted kernel pieces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from simvehicle.world.params import PARAMS_SIZE, QuadParams
from simvehicle.world.physics import (
    _G,
    CMD_FORCE,
    CMD_MOTORS_ON,
    CMD_PITCH,
    CMD_ROLL,
    CMD_SIZE,
    CMD_YAW,
    DEFAULT_DT_S,
    FILTER_SIZE,
    POS,
    QUAT,
    RATE,
    ROTOR,
    STATE_SIZE,
    VEL,
    FloatArray,
    _attitude_from_force_s,
    _euler_from_quat_s,
    _mix_saturated,
    _quat_from_euler_s,
    _rhs_into,
    _rk4_step_into,
    _saturate_acc_s,
)

__all__ = [
    "attitude_from_specific_force",
    "battery_current_a",
    "command_from_acceleration",
    "euler_from_quat",
    "hover_command",
    "hover_state",
    "level_filter",
    "make_command",
    "make_state",
    "mix",
    "mixer_inverse",
    "mixer_matrix",
    "quat_from_euler",
    "rhs",
    "rk4_step",
    "rotation_matrix_from_euler",
    "rotation_matrix_from_quat",
    "saturate_acceleration",
]


# =====================================================================================================
# Python-side entry points to the kernel pieces (for tests and tools)
# =====================================================================================================


def _params_row(params: QuadParams | FloatArray) -> FloatArray:
    if isinstance(params, QuadParams):
        return params.to_array()
    row = np.ascontiguousarray(params, dtype=np.float64)
    if row.shape != (PARAMS_SIZE,):
        raise ValueError(f"params row must have shape ({PARAMS_SIZE},), got {row.shape}")
    return row


def rhs(
    t_s: float,
    state: npt.ArrayLike,
    rotor_speed_cmd_rad_s: npt.ArrayLike,
    params: QuadParams | FloatArray,
) -> FloatArray:
    """Continuous plant dynamics s' = f(s, Omega_cmd) (control.md §1.1), python-control shape.

    Parameters
    ----------
    t_s : float
        Time [s]; unused (time-invariant), kept for `scipy.integrate.solve_ivp`.
    state : array_like, shape (STATE_SIZE,)
        State row as in `advance`.
    rotor_speed_cmd_rad_s : array_like, shape (4,)
        Rotor speed command [rad/s].
    params : QuadParams or ndarray, shape (PARAMS_SIZE,)
        Vehicle parameters.

    Returns
    -------
    ndarray, shape (STATE_SIZE,)
        Time derivative of the state.
    """
    s = np.ascontiguousarray(state, dtype=np.float64)
    w = np.ascontiguousarray(rotor_speed_cmd_rad_s, dtype=np.float64)
    ds = np.empty(STATE_SIZE, dtype=np.float64)
    _rhs_into(s, w, _params_row(params), ds)
    return ds


def rk4_step(
    state: npt.ArrayLike,
    rotor_speed_cmd_rad_s: npt.ArrayLike,
    params: QuadParams | FloatArray,
    dt_s: float = DEFAULT_DT_S,
) -> FloatArray:
    """One RK4 step of `rhs` with the rotor command held, quaternion renormalised: the integrator of
    `advance`. Returns a new state row, shape (STATE_SIZE,)."""
    s = np.array(state, dtype=np.float64)
    w = np.ascontiguousarray(rotor_speed_cmd_rad_s, dtype=np.float64)
    scratch = np.empty((5, STATE_SIZE), dtype=np.float64)
    _rk4_step_into(s, w, _params_row(params), float(dt_s), scratch)
    return s


# =====================================================================================================
# Plain-Python helpers (no compilation)
# =====================================================================================================


def euler_from_quat(q_wxyz: npt.ArrayLike) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) [rad] of a unit quaternion (w, x, y, z), body FLU -> world ENU."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=np.float64).reshape(4))
    return _euler_from_quat_s(w, x, y, z)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Unit quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll), shape (4,)."""
    return np.array(_quat_from_euler_s(roll_rad, pitch_rad, yaw_rad), dtype=np.float64)


def rotation_matrix_from_quat(q_wxyz: npt.ArrayLike) -> FloatArray:
    """Rotation matrix R (body FLU -> world ENU), shape (3, 3), of a quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=np.float64).reshape(4))
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def rotation_matrix_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), shape (3, 3)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


def attitude_from_specific_force(
    f_enu: npt.ArrayLike, yaw_rad: float, tilt_max_rad: float = math.radians(35.0)
) -> tuple[float, float]:
    """Roll and pitch that align the body z axis with a desired specific force (control.md §2.3).

    phi_d = asin((f_x s psi - f_y c psi)/|f|), theta_d = atan2(f_x c psi + f_y s psi, f_z), so that
    R(phi_d, theta_d, psi) e3 is parallel to f. If f tilts more than `tilt_max_rad` from e3 (or points
    down), its horizontal part is rotated back to the tilt limit, keeping |f| and the horizontal direction.

    Parameters
    ----------
    f_enu : array_like, shape (3,)
        Desired specific force f = a + g e3, world ENU [m/s^2].
    yaw_rad : float
        Desired yaw psi_d [rad], ENU (0 = facing east, counter-clockwise positive).
    tilt_max_rad : float
        Tilt limit [rad], in (0, pi/2).

    Returns
    -------
    (roll_rad, pitch_rad) : tuple of float
        ZYX Euler roll and pitch [rad]. (0, 0) when |f| is (numerically) zero.
    """
    fx, fy, fz = (float(v) for v in np.asarray(f_enu, dtype=np.float64).reshape(3))
    return _attitude_from_force_s(fx, fy, fz, yaw_rad, tilt_max_rad)


def saturate_acceleration(a_enu: npt.ArrayLike, params: QuadParams) -> FloatArray:
    """Tilt and vertical saturation of a desired acceleration (control.md §2.4).

    First a_z is clipped to [-0.7 g, 0.85 (T_max/m) cos(theta_max) - g], then the horizontal part is scaled
    down (direction kept) so that |a_xy| <= (g + a_z) tan(theta_max).

    Parameters
    ----------
    a_enu : array_like, shape (3,)
        Desired acceleration, world ENU [m/s^2].
    params : QuadParams
        Vehicle (mass, T_max, tilt_max_rad).

    Returns
    -------
    ndarray, shape (3,)
        Saturated acceleration [m/s^2].
    """
    ax, ay, az = (float(v) for v in np.asarray(a_enu, dtype=np.float64).reshape(3))
    sat = _saturate_acc_s(ax, ay, az, params.max_accel_up_m_s2, params.max_accel_down_m_s2, params.tilt_max_rad)
    return np.array(sat, dtype=np.float64)


def command_from_acceleration(
    a_enu: npt.ArrayLike, yaw_rad: float, params: QuadParams, motors_on: bool = True
) -> FloatArray:
    """Command row for `advance` from a desired acceleration: saturate (§2.4), f = a + g e3, invert (§2.3)."""
    a = saturate_acceleration(a_enu, params)
    f = a + np.array([0.0, 0.0, _G])
    roll, pitch = attitude_from_specific_force(f, yaw_rad, params.tilt_max_rad)
    return make_command(roll, pitch, yaw_rad, f, motors_on)


def mixer_matrix(params: QuadParams) -> FloatArray:
    """M with [T, tau_x, tau_y, tau_z] = M [Omega_1^2 .. Omega_4^2] (control.md §1.2), shape (4, 4)."""
    b = params.thrust_coeff_n_s2
    ab = params.arm_xy_m * b
    d = params.drag_coeff_nm_s2
    sign = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0], [-1.0, -1.0, 1.0, 1.0], [-1.0, 1.0, 1.0, -1.0]])
    matrix: FloatArray = np.diag([b, ab, ab, d]) @ sign
    return matrix


def mixer_inverse(params: QuadParams) -> FloatArray:
    """Closed-form M^-1 = 1/4 S^T diag(1/b, 1/(ab), 1/(ab), 1/d) (S S^T = 4 I), shape (4, 4)."""
    b = params.thrust_coeff_n_s2
    ab = params.arm_xy_m * b
    d = params.drag_coeff_nm_s2
    sign = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0], [-1.0, -1.0, 1.0, 1.0], [-1.0, 1.0, 1.0, -1.0]])
    inverse: FloatArray = 0.25 * sign.T @ np.diag([1.0 / b, 1.0 / ab, 1.0 / ab, 1.0 / d])
    return inverse


def mix(thrust_n: float, torque_body_nm: npt.ArrayLike, params: QuadParams, saturate: bool = False) -> FloatArray:
    """Squared rotor speeds Omega_i^2 [rad^2/s^2], shape (4,), for a thrust [N] and FLU body torque [N m].

    ``saturate=False``: the exact inverse M^-1 (may be negative or above Omega_max^2). ``saturate=True``: what
    the kernel commands: thrust clipped to [0, T_max], then prioritised desaturation (roll/pitch, then yaw).
    """
    tau = np.asarray(torque_body_nm, dtype=np.float64).reshape(3)
    if saturate:
        thrust = min(params.max_thrust_n, max(0.0, float(thrust_n)))
        ab = params.arm_xy_m * params.thrust_coeff_n_s2
        sq = _mix_saturated(
            thrust,
            float(tau[0]),
            float(tau[1]),
            float(tau[2]),
            params.thrust_coeff_n_s2,
            ab,
            params.drag_coeff_nm_s2,
            params.rotor_speed_max_rad_s**2,
        )
        return np.array(sq, dtype=np.float64)
    exact: FloatArray = mixer_inverse(params) @ np.array([thrust_n, tau[0], tau[1], tau[2]], dtype=np.float64)
    return exact


def battery_current_a(rotor_speed_rad_s: npt.ArrayLike, params: QuadParams) -> float:
    """Battery current I = sum_i c (b Omega_i^2)^e + I_avionics [A] (control.md §1.5)."""
    omega = np.asarray(rotor_speed_rad_s, dtype=np.float64).reshape(4)
    total = params.avionics_current_a
    for w in omega:
        total += params.motor_current_a(params.thrust_coeff_n_s2 * float(w) ** 2)
    return total


def make_state(
    pos_enu_m: Sequence[float] | FloatArray = (0.0, 0.0, 0.0),
    vel_enu_m_s: Sequence[float] | FloatArray = (0.0, 0.0, 0.0),
    q_wxyz: Sequence[float] | FloatArray = (1.0, 0.0, 0.0, 0.0),
    rate_body_rad_s: Sequence[float] | FloatArray = (0.0, 0.0, 0.0),
    rotor_speed_rad_s: Sequence[float] | FloatArray = (0.0, 0.0, 0.0, 0.0),
) -> FloatArray:
    """Build one state row, shape (STATE_SIZE,); the quaternion is normalised."""
    s = np.empty(STATE_SIZE, dtype=np.float64)
    s[POS] = pos_enu_m
    s[VEL] = vel_enu_m_s
    q = np.asarray(q_wxyz, dtype=np.float64)
    s[QUAT] = q / np.linalg.norm(q)
    s[RATE] = rate_body_rad_s
    s[ROTOR] = rotor_speed_rad_s
    return s


def hover_state(
    params: QuadParams, pos_enu_m: Sequence[float] | FloatArray = (0.0, 0.0, 0.0), yaw_rad: float = 0.0
) -> FloatArray:
    """State row of a level vehicle at rest with all rotors at Omega_h = sqrt(m g / 4 b)."""
    return make_state(
        pos_enu_m=pos_enu_m,
        q_wxyz=quat_from_euler(0.0, 0.0, yaw_rad),
        rotor_speed_rad_s=[params.hover_rotor_speed_rad_s] * 4,
    )


def level_filter(yaw_rad: float = 0.0) -> FloatArray:
    """Command-filter row at rest at level attitude with the given yaw, shape (FILTER_SIZE,)."""
    f = np.zeros(FILTER_SIZE, dtype=np.float64)
    f[2] = yaw_rad
    return f


def make_command(
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    f_enu_m_s2: Sequence[float] | FloatArray,
    motors_on: bool = True,
) -> FloatArray:
    """Command row, shape (CMD_SIZE,): attitude [rad], specific force f = a + g e3 [m/s^2] ENU, motors."""
    c = np.empty(CMD_SIZE, dtype=np.float64)
    c[CMD_ROLL] = roll_rad
    c[CMD_PITCH] = pitch_rad
    c[CMD_YAW] = yaw_rad
    c[CMD_FORCE] = f_enu_m_s2
    c[CMD_MOTORS_ON] = 1.0 if motors_on else 0.0
    return c


def hover_command(yaw_rad: float = 0.0) -> FloatArray:
    """Command row for hover: level, f = g e3, motors on."""
    return make_command(0.0, 0.0, yaw_rad, (0.0, 0.0, _G), True)
