"""Physical and inner-loop parameters of the simulated X quadrotor (control.md §1.2-§1.5, §4).

`QuadParams` is the one frozen value type; `QuadParams.to_array` packs it into the float64 row that the numba
kernel in `simvehicle.world.physics` reads. The row layout is fixed by the ``P_*`` index constants below, so the
kernel never depends on field order. The kernel compiles them in as constants and numba's disk cache does not
notice a change here: after changing the layout, delete ``simvehicle/world/__pycache__``.

Defaults are the paper's vehicle (m = 0.65 kg, l = 0.23 m) with the rotor and current model fitted from the
paper's Table 2 (control.md §1.3): b = 6.205e-6 N s^2, d = 1.49e-7 N m s^2, I = 0.611 T^1.385 per motor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "GRAVITY_M_S2",
    "PARAMS_SIZE",
    "P_ARM",
    "P_ATT_K1",
    "P_ATT_K2",
    "P_ATT_OMEGA_F",
    "P_AVIONICS_A",
    "P_CURRENT_COEFF",
    "P_CURRENT_EXP",
    "P_DRAG_COEFF",
    "P_IX",
    "P_IY",
    "P_IZ",
    "P_LINEAR_DRAG",
    "P_MASS",
    "P_MOTOR_TAU",
    "P_RADIUS",
    "P_ROTOR_MAX",
    "P_THRUST_COEFF",
    "P_TILT_MAX",
    "P_VELOCITY_DRAG",
    "QuadParams",
    "pack_params",
]

#: Standard gravity used throughout the design (control.md §1.3: g = 9.81).
GRAVITY_M_S2 = 9.81

# Layout of the packed parameter row (QuadParams.to_array), one float64 each.
P_MASS = 0  # m [kg]
P_ARM = 1  # l, centre to motor [m] (roll/pitch arm is l/sqrt(2))
P_THRUST_COEFF = 2  # b [N s^2/rad^2]
P_DRAG_COEFF = 3  # d [N m s^2/rad^2]
P_IX = 4  # J_xx [kg m^2]
P_IY = 5  # J_yy [kg m^2]
P_IZ = 6  # J_zz [kg m^2]
P_MOTOR_TAU = 7  # tau_m [s]
P_ROTOR_MAX = 8  # Omega_max [rad/s]
P_CURRENT_COEFF = 9  # c in I = c T^e [A / N^e]
P_CURRENT_EXP = 10  # e [-]
P_AVIONICS_A = 11  # I_avionics [A]
P_LINEAR_DRAG = 12  # c_d in F = -c_d |v| v [N s^2/m^2]
P_RADIUS = 13  # collision radius [m]
P_TILT_MAX = 14  # theta_max [rad]
P_ATT_K1 = 15  # K1 [1/s]
P_ATT_K2 = 16  # K2 [1/s]
P_ATT_OMEGA_F = 17  # command-filter natural frequency omega_f [rad/s]
P_VELOCITY_DRAG = 18  # k in F = -k v, first-order (linear) body drag [N s/m]
PARAMS_SIZE = 19

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class QuadParams:
    """Parameters of one X-frame quadrotor and its inner attitude loop.

    Attributes
    ----------
    mass_kg : float
        Total mass m [kg].
    arm_length_m : float
        Centre-to-motor distance l [m]; the X frame's roll/pitch arm is a = l/sqrt(2) (control.md §0).
    thrust_coeff_n_s2 : float
        Rotor thrust factor b, T_i = b Omega_i^2 [N s^2/rad^2] (least-squares fit of Table 2).
    drag_coeff_nm_s2 : float
        Rotor drag-torque factor d, Q_i = d Omega_i^2 [N m s^2/rad^2].
    inertia_kg_m2 : tuple of float
        Principal inertia (J_xx, J_yy, J_zz) in the FLU body frame [kg m^2].
    motor_tau_s : float
        First-order motor time constant tau_m [s].
    rotor_speed_max_rad_s : float
        Rotor speed limit Omega_max [rad/s] (10,000 rpm).
    current_coeff_a : float
        c in the per-motor current model I = c T^e, T in N, I in A (control.md §1.3).
    current_exp : float
        e in the per-motor current model.
    avionics_current_a : float
        Constant extra battery current [A].
    linear_drag_n_s2_m2 : float
        Optional quadratic body drag c_d, F = -c_d |v| v [N s^2/m^2] (0, as in the paper).
    velocity_drag_n_s_m : float
        Optional first-order (linear) body drag k, F = -k v [N s/m] (0, as in the paper; PX4 SIH's ``SIH_KDV``).
    radius_m : float
        Physical radius used for collisions [m].
    tilt_max_rad : float
        Tilt limit theta_max [rad] for the attitude inversion and acceleration saturation (§2.3, §2.4).
    att_k1, att_k2 : float
        Backstepping gains K1, K2 of the attitude loop [1/s] (control.md §4.3).
    att_filter_omega_rad_s : float
        Natural frequency of the critically damped attitude command filter [rad/s] (§4.1).
    """

    mass_kg: float = 0.65
    arm_length_m: float = 0.23
    thrust_coeff_n_s2: float = 6.205e-6
    drag_coeff_nm_s2: float = 1.49e-7
    inertia_kg_m2: tuple[float, float, float] = (7.5e-3, 7.5e-3, 1.3e-2)
    motor_tau_s: float = 0.02
    rotor_speed_max_rad_s: float = 1047.2
    current_coeff_a: float = 0.611
    current_exp: float = 1.385
    avionics_current_a: float = 0.0
    linear_drag_n_s2_m2: float = 0.0
    velocity_drag_n_s_m: float = 0.0
    radius_m: float = 0.36
    tilt_max_rad: float = math.radians(35.0)
    att_k1: float = 10.0
    att_k2: float = 10.0
    att_filter_omega_rad_s: float = 40.0

    def __post_init__(self) -> None:
        positive = {
            "mass_kg": self.mass_kg,
            "arm_length_m": self.arm_length_m,
            "thrust_coeff_n_s2": self.thrust_coeff_n_s2,
            "drag_coeff_nm_s2": self.drag_coeff_nm_s2,
            "motor_tau_s": self.motor_tau_s,
            "rotor_speed_max_rad_s": self.rotor_speed_max_rad_s,
            "att_k1": self.att_k1,
            "att_k2": self.att_k2,
            "att_filter_omega_rad_s": self.att_filter_omega_rad_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"QuadParams.{name} must be finite and > 0, got {value!r}")
        if len(self.inertia_kg_m2) != 3 or not all(math.isfinite(j) and j > 0.0 for j in self.inertia_kg_m2):
            raise ValueError(f"QuadParams.inertia_kg_m2 must be three positive values, got {self.inertia_kg_m2!r}")
        non_negative = {
            "current_coeff_a": self.current_coeff_a,
            "current_exp": self.current_exp,
            "avionics_current_a": self.avionics_current_a,
            "linear_drag_n_s2_m2": self.linear_drag_n_s2_m2,
            "velocity_drag_n_s_m": self.velocity_drag_n_s_m,
            "radius_m": self.radius_m,
        }
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"QuadParams.{name} must be finite and >= 0, got {value!r}")
        if not 0.0 < self.tilt_max_rad < math.pi / 2.0:
            raise ValueError(f"QuadParams.tilt_max_rad must lie in (0, pi/2), got {self.tilt_max_rad!r}")
        if self.max_thrust_n <= self.mass_kg * GRAVITY_M_S2:
            raise ValueError(f"QuadParams: max thrust {self.max_thrust_n:.2f} N cannot lift {self.mass_kg} kg")

    # ----------------------------------------------------------------- presets
    @classmethod
    def paper(cls) -> QuadParams:
        """The paper's vehicle, m = 0.65 kg (Table 1), rotors and current model from Table 2."""
        return cls()

    @classmethod
    def paper_battery(cls) -> QuadParams:
        """The paper's battery scenario, total mass 1.0 kg (paper §2.4, control.md §6.4)."""
        return cls(mass_kg=1.0)

    @classmethod
    def px4_sih(cls) -> QuadParams:
        """PX4 SIH's default quadrotor X (``sihsim_quadx``): ``SIH_MASS`` 1 kg, ``SIH_T_MAX`` 5 N and
        ``SIH_Q_MAX`` 0.1 N m per rotor, roll/pitch arm ``SIH_L_ROLL`` 0.2 m, inertia ``SIH_IXX/IYY/IZZ``
        0.025/0.025/0.03 kg m^2, rotor time constant ``SIH_T_TAU`` 0.05 s, linear drag ``SIH_KDV`` 1 N per m/s,
        and PX4's tilt limit ``MPC_TILTMAX_AIR`` 45 deg (the dynamics calibration flies skybid's px4 flavour on it)."""
        omega_max2 = cls().rotor_speed_max_rad_s**2
        return cls(mass_kg=1.0, arm_length_m=0.2 * math.sqrt(2.0), thrust_coeff_n_s2=5.0 / omega_max2,
                   drag_coeff_nm_s2=0.1 / omega_max2, inertia_kg_m2=(0.025, 0.025, 0.03), motor_tau_s=0.05,
                   velocity_drag_n_s_m=1.0, tilt_max_rad=math.radians(45.0))

    @classmethod
    def arducopter_sitl(cls) -> QuadParams:
        """ArduPilot SITL's built-in multicopter frame (``--model +``, SIM_Frame's default model): 3 kg,
        hovering at 0.39 of full thrust (``hoverThrOut``), 0.35 m across, inertia from its mass ring
        (0.023/0.023/0.046 kg m^2); its momentum drag (coefficient 0.2, about 0.72 N per m/s at hover thrust)
        as linear drag and its body drag (fitted to 15.08 m/s at 45 deg, about 0.10 N s^2/m^2) as quadratic
        drag; ArduCopter's ``ANGLE_MAX`` 30 deg as the tilt limit."""
        omega_max2 = cls().rotor_speed_max_rad_s**2
        thrust_max_n = 3.0 * GRAVITY_M_S2 / 0.39
        return cls(mass_kg=3.0, arm_length_m=0.175, thrust_coeff_n_s2=thrust_max_n / 4.0 / omega_max2,
                   drag_coeff_nm_s2=0.02 * thrust_max_n / 4.0 / omega_max2, inertia_kg_m2=(0.023, 0.023, 0.046),
                   linear_drag_n_s2_m2=0.10, velocity_drag_n_s_m=0.72, tilt_max_rad=math.radians(30.0))

    # ---------------------------------------------------------- derived values
    @property
    def arm_xy_m(self) -> float:
        """Roll/pitch moment arm of the X frame, a = l/sqrt(2) [m] (control.md §1.2)."""
        return self.arm_length_m / math.sqrt(2.0)

    @property
    def weight_n(self) -> float:
        """m g [N]."""
        return self.mass_kg * GRAVITY_M_S2

    @property
    def max_thrust_n(self) -> float:
        """T_max = 4 b Omega_max^2 [N] (27.2 N with the defaults)."""
        return 4.0 * self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s**2

    @property
    def thrust_to_weight(self) -> float:
        """T_max / (m g) [-]."""
        return self.max_thrust_n / self.weight_n

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Omega_h = sqrt(m g / (4 b)) [rad/s] (507 rad/s at 0.65 kg, 629 rad/s at 1 kg)."""
        return math.sqrt(self.weight_n / (4.0 * self.thrust_coeff_n_s2))

    def motor_current_a(self, thrust_n: float) -> float:
        """Current of one motor producing `thrust_n` [N]: I = c T^e [A] (control.md §1.3)."""
        return self.current_coeff_a * math.pow(max(thrust_n, 0.0), self.current_exp)

    @property
    def hover_current_a(self) -> float:
        """Total battery current in hover [A] (4.66 A at 0.65 kg, 8.47 A at 1 kg), including avionics."""
        return 4.0 * self.motor_current_a(self.weight_n / 4.0) + self.avionics_current_a

    @property
    def max_accel_up_m_s2(self) -> float:
        """Upper vertical acceleration limit 0.85 (T_max/m) cos(theta_max) - g [m/s^2] (control.md §2.4)."""
        return 0.85 * self.max_thrust_n / self.mass_kg * math.cos(self.tilt_max_rad) - GRAVITY_M_S2

    @property
    def max_accel_down_m_s2(self) -> float:
        """Magnitude of the lower vertical acceleration limit, 0.7 g [m/s^2] (control.md §2.4)."""
        return 0.7 * GRAVITY_M_S2

    # --------------------------------------------------------------- packing
    def to_array(self) -> FloatArray:
        """Pack into the float64 row of length PARAMS_SIZE read by `simvehicle.physics.advance`.

        Returns
        -------
        numpy.ndarray
            Shape (PARAMS_SIZE,); entry k is the quantity named by the ``P_*`` constant equal to k.
        """
        row = np.empty(PARAMS_SIZE, dtype=np.float64)
        row[P_MASS] = self.mass_kg
        row[P_ARM] = self.arm_length_m
        row[P_THRUST_COEFF] = self.thrust_coeff_n_s2
        row[P_DRAG_COEFF] = self.drag_coeff_nm_s2
        row[P_IX] = self.inertia_kg_m2[0]
        row[P_IY] = self.inertia_kg_m2[1]
        row[P_IZ] = self.inertia_kg_m2[2]
        row[P_MOTOR_TAU] = self.motor_tau_s
        row[P_ROTOR_MAX] = self.rotor_speed_max_rad_s
        row[P_CURRENT_COEFF] = self.current_coeff_a
        row[P_CURRENT_EXP] = self.current_exp
        row[P_AVIONICS_A] = self.avionics_current_a
        row[P_LINEAR_DRAG] = self.linear_drag_n_s2_m2
        row[P_RADIUS] = self.radius_m
        row[P_TILT_MAX] = self.tilt_max_rad
        row[P_ATT_K1] = self.att_k1
        row[P_ATT_K2] = self.att_k2
        row[P_ATT_OMEGA_F] = self.att_filter_omega_rad_s
        row[P_VELOCITY_DRAG] = self.velocity_drag_n_s_m
        return row


def pack_params(params: Sequence[QuadParams]) -> FloatArray:
    """Stack several vehicles' parameters into the (N, PARAMS_SIZE) array used by `advance`."""
    out = np.empty((len(params), PARAMS_SIZE), dtype=np.float64)
    for i, p in enumerate(params):
        out[i] = p.to_array()
    return out
