"""What one CLBF step returns: the command with its :class:`SafetyCertificate` (:class:`ControlOutput`).

Values only.

Certificate
-----------
:class:`SafetyCertificate` reports V, V̇ for the command applied (design model), V̇ of the pure CLF,
every row's h_j, β_j, b_j, c_j, λ_j and the residual n_jᵀa − b_j after saturation, which rows were
active, whether the QP path ran (and was feasible), whether saturation clipped, and whether the
prioritised row exceeded the budget r_A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.control.barriers import RowKind
from onboard.control.geometry import Vec3
from onboard.control.reference import Reference

__all__ = ["ControlOutput", "SafetyCertificate"]


@dataclass(frozen=True, slots=True)
class SafetyCertificate:
    """What the step guarantees, and the numbers behind it (module docstring, "Certificate").

    All row tuples are parallel and ordered as the rows: spheres, then neighbours, then geofence faces.

    Parameters
    ----------
    lyapunov_v
        V = V1(e) + ½|z|² (m² and m²/s², unit-weighted as in §2.1).
    lyapunov_v_dot
        V̇ for the command actually applied, on the design model (ṗ = v, v̇ = a).
    lyapunov_v_dot_clf
        −k1|σ|² − k2|z|², V̇ of the pure CLF command.
    row_kinds, row_sources
        Kind and source index of every row.
    h_m, beta_m_s, bound_m_s2
        h_j (m), β_j (m/s), b_j (m/s²).
    conflict_m_s2
        c_j = b_j − n_jᵀa_nom, m/s² (> 0: the nominal would violate the row).
    switch_m_s2
        λ(c_j), the correction applied along n_j by the switch (0 on the QP path).
    residual_m_s2
        n_jᵀa − b_j for the final command, m/s² (≥ 0: the row holds).
    active
        Row contributed to the correction (λ_j > 0, or in the QP active set).
    qp_used
        The exact QP replaced the softplus sum.
    qp_feasible
        The QP found a point satisfying all rows (True when not used).
    saturated
        The prioritised saturation changed the command.
    budget_exceeded
        The prioritised row needed |b_j| > r_A, outside the theorem of §3.4.
    bypass_active
        The reference was bent around a predicted conflict (V, V̇ refer to the bent reference).
    """

    lyapunov_v: float
    lyapunov_v_dot: float
    lyapunov_v_dot_clf: float
    row_kinds: tuple[RowKind, ...]
    row_sources: tuple[int, ...]
    h_m: tuple[float, ...]
    beta_m_s: tuple[float, ...]
    bound_m_s2: tuple[float, ...]
    conflict_m_s2: tuple[float, ...]
    switch_m_s2: tuple[float, ...]
    residual_m_s2: tuple[float, ...]
    active: tuple[bool, ...]
    qp_used: bool
    qp_feasible: bool
    saturated: bool
    budget_exceeded: bool
    bypass_active: bool

    @property
    def min_h_m(self) -> float:
        """Smallest h_j (inf without rows), m."""
        return min(self.h_m) if self.h_m else math.inf

    @property
    def rows_hold(self) -> bool:
        """True if the final command satisfies every row (tolerance 1e-9 relative)."""
        return all(r >= -1e-9 * (1.0 + abs(b)) for r, b in zip(self.residual_m_s2, self.bound_m_s2, strict=True))


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One outer-loop output.

    Parameters
    ----------
    acc_enu_m_s2
        Acceleration command, local ENU, z up, m/s², saturated (inside A). Add g·e3 for the specific force.
    yaw_rad
        Yaw setpoint, rad.
    certificate
        Safety certificate of this step.
    reference
        The reference that was tracked: the input reference, or its bent version when the bypass is
        active (measure mission tracking error against the input).
    acc_nominal_enu_m_s2
        The nominal before the barrier filter (saturated CLF or PID), m/s².
    """

    acc_enu_m_s2: Vec3
    yaw_rad: float
    certificate: SafetyCertificate
    reference: Reference
    acc_nominal_enu_m_s2: Vec3
