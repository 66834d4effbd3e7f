"""Gains, limits and inputs of the CLBF step: :class:`ClbfGains` (with the bypass's :class:`BypassParams`),
the vehicle's translational state and a neighbouring drone as a moving sphere.

Values only (frozen dataclasses, validated on construction); equations refer to ``shared/design/control.md``
(§2.2 gains and cruise speed, §2.4 the achievable set A and its budget r_A, §3.3 the switch width ε,
§3.4 the budget condition γ1 ≤ r_A/v̄).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from onboard.control.geometry import ZERO3, Vec3

__all__ = ["G_M_S2", "BypassParams", "ClbfGains", "Neighbour", "VehicleState"]

G_M_S2 = 9.81


@dataclass(frozen=True, slots=True)
class BypassParams:
    """Reference bending around predicted conflicts (:mod:`onboard.control.bypass`, step 0).

    Parameters
    ----------
    enabled
        Switch the bypass on or off (off = the paper's / prototype's braking-only behaviour).
    margin_m
        Bypass radius beyond the safe radius ρ: the bent reference passes at ρ_b = ρ + margin, m.
    width_factor
        Shortest ramp of the bump, in units of ρ_b: L_r ≥ width_factor·ρ_b.
    acc_max_m_s2
        Bound on the bump's own lateral acceleration 6K(|w|/L_r)² (K ≤ ρ_b), enforced by the ramp length
        L_r ≥ |w|·√(6ρ_b/acc_max); the plateau is then as short as keeps the bent path outside ρ_b.
    smooth_m
        Width of the smooth max that starts the bump when the reference's own miss distance is large, m.
    agents
        Also bend around neighbouring drones (half each for reciprocal ones).
    """

    enabled: bool = True
    margin_m: float = 0.25
    width_factor: float = 0.3
    acc_max_m_s2: float = 3.0
    smooth_m: float = 0.02
    agents: bool = True


def _acc_z_max(mass_kg: float, thrust_max_n: float, tilt_max_rad: float) -> float:
    """Vertical limit of §2.4: 0.85·(T_max/m)·cos θ_max − g, m/s²."""
    return 0.85 * thrust_max_n / mass_kg * math.cos(tilt_max_rad) - G_M_S2


@dataclass(frozen=True, slots=True)
class ClbfGains:
    """Gains and limits of the CLBF outer loop (control.md §2.2, §2.4, §3.3, §3.4).

    Parameters
    ----------
    k1
        Position gain, 1/s.
    k2
        Velocity gain, 1/s.
    length_scale_m
        L of the bounded-gradient CLF, m; relative cruise speed (k1 + 1/k2)·L.
    gamma1, gamma2
        Barrier class-K gains γ1, γ2, 1/s.
    eps_m_s2
        Softplus width ε, m/s².
    tilt_max_rad
        Tilt limit θ_max, rad.
    acc_z_min_m_s2, acc_z_max_m_s2
        Vertical acceleration limits, m/s² (z up).
    vehicle_radius_m
        r_q added to every sphere radius, m (0 reproduces the paper's point-mass result).
    margin_m
        δ added to every sphere radius, m.
    agent_separation_m
        D_s, the centre-to-centre separation kept from other drones, m.
    bypass
        Reference-bending parameters.
    """

    k1: float = 0.6
    k2: float = 1.5
    length_scale_m: float = 2.0
    gamma1: float = 2.0
    gamma2: float = 3.0
    eps_m_s2: float = 0.05
    tilt_max_rad: float = math.radians(35.0)
    acc_z_min_m_s2: float = -0.7 * G_M_S2
    acc_z_max_m_s2: float = _acc_z_max(0.65, 27.2, math.radians(35.0))
    vehicle_radius_m: float = 0.0
    margin_m: float = 0.2
    agent_separation_m: float = 1.0
    bypass: BypassParams = field(default_factory=BypassParams)

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "length_scale_m", "gamma1", "gamma2", "eps_m_s2", "agent_separation_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ClbfGains.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.tilt_max_rad < 0.5 * math.pi:
            raise ValueError(f"tilt_max_rad must be in (0, pi/2), got {self.tilt_max_rad}")
        if not (-G_M_S2 < self.acc_z_min_m_s2 < 0.0 < self.acc_z_max_m_s2):
            raise ValueError(
                f"need -g < acc_z_min_m_s2 < 0 < acc_z_max_m_s2, got {self.acc_z_min_m_s2}, {self.acc_z_max_m_s2}"
            )
        if self.vehicle_radius_m < 0.0 or self.margin_m < 0.0:
            raise ValueError("vehicle_radius_m and margin_m must be >= 0")

    @classmethod
    def circle(cls, mass_kg: float = 0.65, thrust_max_n: float = 27.2, bypass: bool = True) -> ClbfGains:
        """Circle-mission preset (S1/S2): k1 1.2, k2 2.0, L 1.1 m, γ1 2, γ2 3, ε 0.05, δ 0.2 m.

        k1, k2 are twice §2.2's 0.6, 1.5 (linearised ωn 1.84 rad/s, ζ 0.87): the bypass's re-join is a
        tracking transient of the bent reference, and at §2.2's gains its 0.1–0.2 m residual took > 1 s to
        fall below 5 cm (S2 family: back on track in up to 4 s; docs/benchmarks.md). L shrinks from 2.0 m
        to 1.1 m so the far-field command stays as gentle as §2.2's (relative cruise (k1 + 1/k2)L = 1.87 m/s,
        peak |a| 4.8 m/s² from S1's 7.07 m start); only the local (linearised) loop is faster.
        """
        tilt = math.radians(35.0)
        return cls(
            k1=1.2,
            k2=2.0,
            length_scale_m=1.1,
            acc_z_max_m_s2=_acc_z_max(mass_kg, thrust_max_n, tilt),
            bypass=BypassParams(enabled=bypass),
        )

    @classmethod
    def waypoint(cls, mass_kg: float = 0.65, thrust_max_n: float = 27.2, bypass: bool = True) -> ClbfGains:
        """Waypoint-mission preset (S3): L 2.4 m (3.04 m/s cruise) and γ1 1.8 ≤ r_A/v̄ (§3.4)."""
        tilt = math.radians(35.0)
        return cls(
            length_scale_m=2.4,
            gamma1=1.8,
            acc_z_max_m_s2=_acc_z_max(mass_kg, thrust_max_n, tilt),
            bypass=BypassParams(enabled=bypass),
        )

    def with_bypass(self, enabled: bool) -> ClbfGains:
        """Return a copy with the reference bypass switched on or off."""
        return replace(self, bypass=replace(self.bypass, enabled=enabled))

    @property
    def acc_budget_m_s2(self) -> float:
        """r_A = min(g sin θ_max, a_z,max, −a_z,min): the largest ball around a = 0 inside A (§2.4)."""
        return min(G_M_S2 * math.sin(self.tilt_max_rad), self.acc_z_max_m_s2, -self.acc_z_min_m_s2)

    @property
    def cruise_speed_m_s(self) -> float:
        """Relative cruise speed (k1 + 1/k2)·L of the bounded-gradient CLF, m/s (§2.2)."""
        return (self.k1 + 1.0 / self.k2) * self.length_scale_m


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Translational state of the vehicle, local ENU.

    Parameters
    ----------
    pos_enu_m
        Position p, m.
    vel_enu_m_s
        Velocity v, m/s.
    yaw_rad
        Current yaw, rad (informational; the CLF does not use it).
    """

    pos_enu_m: Vec3
    vel_enu_m_s: Vec3 = ZERO3
    yaw_rad: float = 0.0


@dataclass(frozen=True, slots=True)
class Neighbour:
    """Another drone as a moving sphere (§3.2): only its shared position and velocity.

    Parameters
    ----------
    pos_enu_m
        Its position, m.
    vel_enu_m_s
        Its velocity, m/s.
    drone_id
        Its MAVLink sysid (informational, carried into the certificate row source).
    reciprocal
        True if it runs the same filter (half responsibility); False treats it as a non-cooperating
        mover with full responsibility and the acceleration bound below.
    acc_bound_m_s2
        ā_j for a non-reciprocal neighbour, m/s².
    """

    pos_enu_m: Vec3
    vel_enu_m_s: Vec3 = ZERO3
    drone_id: int = 0
    reciprocal: bool = True
    acc_bound_m_s2: float = 0.0
