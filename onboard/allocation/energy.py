"""Battery policy of a drone, with no I/O: the return-to-base flag of control.md §6.4.

Charge needed to finish the current leg and get home, with a margin for landing::

    Q_need = Ī · (d(p, w_next) + d(w_next, base)) / v_cruise + I_hover · t_land,   Ī = 1.15 · I_hover(m)

The flag is raised when ``Q − Q_reserve < Q_need``: the charge left, minus the reserve, no longer covers the
way to the next waypoint and home. With no next waypoint the leg is the way home alone. Distances are
straight lines plus the climb/descent; the planner's obstacle detours are covered by the 15 % current margin
and the reserve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class EnergyModel:
    """What the drone believes about its battery (from the scenario, not from the simulator)."""

    capacity_ah: float
    reserve_frac: float
    hover_current_a: float
    cruise_speed_m_s: float
    cruise_current_factor: float = 1.15
    land_time_s: float = 5.0
    vertical_speed_m_s: float = 1.0

    def __post_init__(self) -> None:
        if not (self.capacity_ah > 0 and 0 <= self.reserve_frac < 1 and self.hover_current_a > 0
                and self.cruise_speed_m_s > 0):
            raise ValueError(f"invalid energy model {self}")

    @property
    def reserve_ah(self) -> float:
        return self.capacity_ah * self.reserve_frac

    def flight_charge_ah(self, length_m: float, climb_m: float = 0.0) -> float:
        """Charge to fly ``length_m`` horizontally at cruise and ``climb_m`` vertically."""
        seconds = length_m / self.cruise_speed_m_s + abs(climb_m) / self.vertical_speed_m_s
        return self.cruise_current_factor * self.hover_current_a * seconds / 3600.0


def charge_needed_ah(model: EnergyModel, pos_enu_m: Vec3, next_wp_enu_m: Vec3 | None, base_enu_m: Vec3) -> float:
    """Q_need of control.md §6.4 (Ah)."""
    if next_wp_enu_m is None:
        length = math.hypot(pos_enu_m[0] - base_enu_m[0], pos_enu_m[1] - base_enu_m[1])
    else:
        length = math.dist(pos_enu_m, next_wp_enu_m) + math.hypot(next_wp_enu_m[0] - base_enu_m[0],
                                                                  next_wp_enu_m[1] - base_enu_m[1])
    landing = model.hover_current_a * (model.land_time_s + max(0.0, pos_enu_m[2] - base_enu_m[2])
                                       / model.vertical_speed_m_s) / 3600.0
    return model.flight_charge_ah(length) + landing


def should_return(model: EnergyModel, charge_left_ah: float, pos_enu_m: Vec3, next_wp_enu_m: Vec3 | None,
                  base_enu_m: Vec3) -> bool:
    """The return flag: the charge above the reserve no longer covers the next leg and the way home."""
    return charge_left_ah - model.reserve_ah < charge_needed_ah(model, pos_enu_m, next_wp_enu_m, base_enu_m)
