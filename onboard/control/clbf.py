"""Backstepping CLBF outer loop: CLF + barrier rows + tanh/softplus switch + small QP + saturation.

Pure control core (no I/O, no clock): state, reference and time come in as arguments, a
:class:`ControlOutput` (acceleration command, local ENU, z up, m/s²; yaw setpoint; safety certificate)
comes out. Equations refer to ``shared/design/control.md``.

Theory of operation
-------------------
One step, :func:`clbf_step`, in this order (§2.4 "saturate a_clf, apply the barrier, then the
prioritised saturation"):

0. **Reference bypass** (optional, :class:`BypassParams`; not in the paper). A CBF filter with an obstacle
   on the path only *brakes* along the obstacle normal and then slides around it, so the vehicle falls
   behind and needs the slow CLF catch-up (control.md §3.5, §8: 4.3 s back below 10 cm in S2). Instead,
   the reference is bent around each predicted conflict before the CLF sees it. For every sphere or
   neighbour, from the reference's own relative motion (r = p_r − c, w = ṗ_r − u): the along-path
   distance to the closest approach x·W = −rᵀw/|w|, the miss vector m = r + τw (⟂ w); the bent
   reference is p_r + δ with δ = share·K·φ(x)·ê, φ(x) = (1 − x²)³ on |x| < 1 (C²), the bump half-width
   W = max(``width_factor``·ρ_b, |w|·√(6K/``acc_max_m_s2``)) (wider at speed, so the bump's own lateral
   acceleration stays ≤ acc_max), ρ_b = ρ + ``margin_m``, K = softplus(ρ_b − mᵀê) the lateral deficit and
   ê ⟂ w the side: the reference's miss direction plus the vehicle's own offset across the path (so the
   side chosen sticks once the vehicle has moved) plus a keep-right tie-break (opposite world sides for
   two reciprocal drones, each taking share = ½). With W ≥ 2.5ρ_b the bent path stays outside ρ_b for the
   straight-line prediction. δ̇, δ̈ (feed-forward) are central differences of δ along the reference's own
   local quadratic model, exact to O(h²). The CLF then tracks a path that already goes around, keeping
   the along-path speed, so the barrier rarely has to brake.
1. **CLF** (§2.1). e = p − p_r, σ(e) = e/√(1+|e|²/L²) (bounded gradient of
   V1 = L²(√(1+|e|²/L²) − 1)), α = ṗ_r − k1σ, z = v − α, V = V1 + ½|z|²,
   a_clf = α̇ − σ − k2 z, giving V̇ = −k1|σ|² − k2|z|² on the design model ṗ = v, v̇ = a.
   a_clf is clipped to the achievable set A (tilt ≤ θ_max, a_z ∈ [a_z,min, a_z,max]).
2. **Barrier rows** (§3.1–3.2). For spheres, agents and geofence planes/cylinder:
   h_j (≥ 0 safe), β_j = ḣ_j + γ1 h_j, and the row n_jᵀa ≥ b_j with
   b_j = n_jᵀa_j − κ_j − (γ1+γ2)ḣ_j − γ1γ2 h_j (κ_j the curvature term of the distance). Reciprocal
   agents take half: n_ijᵀa_i ≥ ½ b̃_ij. Non-cooperating movers add their acceleration bound ā_j.
3. **Switch** (§3.3). c_j = b_j − n_jᵀa_nom, a = a_nom + Σ_j λ(c_j) n_j with the softplus
   λ(c) = ε ln(1 + e^{c/ε}); dλ/dc = ½(1 + tanh(c/2ε)) is the paper's tanh switch. Rows with
   c_j < −20ε contribute exactly 0 (λ < 2.1e-9·ε there; the cut keeps the hot path cheap).
4. **Exact QP** (§3.3) when two contributing normals are obtuse (n_iᵀn_j < 0) *and* the sum actually
   violates a row: min |a − a_nom|² s.t. n_jᵀa ≥ b_j, solved by enumerating active sets of ≤ 3 rows
   (in R³, Carathéodory: 3 linearly independent active rows always suffice) among the 6 most conflicting
   rows (all rows if that fails), closed-form KKT (Cramer's rule), feasibility checked on *all* rows.
   The first KKT point found is the unique optimum (strictly convex objective). No solver package.
5. **Prioritised saturation** (§3.4). If a ∉ A: keep the normal component of the most conflicting active
   row, a_n = max(b_j, clip(n_jᵀa, ±r_A)), and shrink the tangential part as little as needed
   (bisection, never below the ball |a| ≤ r_A ⊂ A).

Safety argument (with the bypass)
---------------------------------
The invariance lemma of §3.1 needs only n_jᵀa(t) ≥ b_j(t) for the command actually applied, whatever
the nominal: with h_j(0) ≥ 0 and β_j(0) ≥ 0 it gives β_j ≥ 0, then h_j ≥ 0. Steps 3–4 enforce every row
for *any* a_nom (exactly for one row or non-obtuse rows, by λ(c) ≥ max(c, 0); by the QP otherwise), and
step 5 keeps the most conflicting row under the budget condition of §3.4, max b_j ≤ γ1·v̄ + ā_j ≤ r_A,
a condition on the barrier demand, not on the nominal. The bypass changes only the reference, hence
only a_nom, before the filter; the filter is always applied last, so the bypass cannot break safety.
It enters the budget only through v̄: the bent reference is faster than p_r by at most |δ̇| (S2: 1.9 vs
1.57 m/s), which must be counted in v̄ when choosing γ1 ≤ r_A/v̄. Liveness: δ is compactly supported
along the path (|x| < 1), so once an obstacle is more than W behind, δ = 0 and V with respect to the
original reference resumes V̇ = −k1|σ|² − k2|z|² < 0; during the encounter the bend and the barrier
correction are bounded, transient inputs (ISS, §3.3). The bypass is a heuristic, not a planner: several
obstacles just add their bends, and the barrier remains the guarantee. Not covered (as in §3.4):
inner-loop lag, sampling, estimation error (use the margin δ).

Certificate
-----------
:class:`SafetyCertificate` reports V, V̇ for the command applied (design model), V̇ of the pure CLF,
every row's h_j, β_j, b_j, c_j, λ_j and the residual n_jᵀa − b_j after saturation, which rows were
active, whether the QP path ran (and was feasible), whether saturation clipped, and whether the
prioritised row exceeded the budget r_A.

Performance: the hot path is float arithmetic on tuples (one numpy ufunc on a 3-vector costs about as
much as the whole CLF); see ``bench/bench_clbf.py``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from itertools import combinations
from typing import Protocol

from onboard.control.geometry import ZERO3, Geofence, Sphere, Vec3
from onboard.control.reference import (
    CircleReference,
    HoldReference,
    Mission,
    Reference,
    ReferenceSource,
    RouteTracker,
    WaypointRoute,
)

__all__ = [
    "G_M_S2",
    "BarrierRow",
    "BypassParams",
    "ClbfController",
    "ClbfGains",
    "ControlOutput",
    "Controller",
    "Geofence",
    "Neighbour",
    "QpResult",
    "RowKind",
    "SafetyCertificate",
    "Sphere",
    "VehicleState",
    "achievable",
    "attitude_setpoint",
    "barrier_rows",
    "clbf_step",
    "filtered_step",
    "lyapunov_value",
    "reference_source",
    "softplus_switch",
    "solve_qp",
    "switch_gain",
]

G_M_S2 = 9.81
_CUTOFF = 20.0  # rows with c < -_CUTOFF*eps contribute exactly 0 (softplus < 2.1e-9 eps there)
_QP_CANDIDATES = 6


# --------------------------------------------------------------------------------------------------
# Parameters and value types


@dataclass(frozen=True, slots=True)
class BypassParams:
    """Reference bending around predicted conflicts (module docstring, step 0).

    Parameters
    ----------
    enabled
        Switch the bypass on or off (off = the paper's / prototype's braking-only behaviour).
    margin_m
        Bypass radius beyond the safe radius ρ: the bent reference passes at ρ_b = ρ + margin, m.
    width_factor
        Half-width of the bump along the path, W ≥ width_factor·ρ_b (≥ 2.5 keeps the bent reference
        outside ρ_b for the straight-line prediction).
    acc_max_m_s2
        Bound on the bump's own lateral acceleration K|φ''|(|w|/W)² ≤ 6K(|w|/W)², enforced by widening W
        at speed: W ≥ |w|·√(6K/acc_max).
    smooth_m
        Width of the smooth max that starts the bump when the reference's own miss distance is large, m.
    agents
        Also bend around neighbouring drones (half each for reciprocal ones).
    """

    enabled: bool = True
    margin_m: float = 0.15
    width_factor: float = 3.0
    acc_max_m_s2: float = 2.5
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
        """Circle-mission preset (S1/S2, §2.2): k1 0.6, k2 1.5, L 2.0 m, γ1 2, γ2 3, ε 0.05, δ 0.2 m."""
        tilt = math.radians(35.0)
        return cls(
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


class RowKind(Enum):
    """What a barrier row protects against."""

    SPHERE = "sphere"
    AGENT = "agent"
    CEILING = "ceiling"
    FLOOR = "floor"
    CYLINDER = "cylinder"


@dataclass(frozen=True, slots=True)
class BarrierRow:
    """One barrier constraint n_jᵀa ≥ b_j (§3.1) with its barrier values.

    Parameters
    ----------
    kind
        Obstacle, agent or geofence face.
    source_index
        Index into the obstacle or neighbour sequence (0 for geofence faces).
    normal
        Unit normal n_j (direction that increases h_j), ENU.
    bound_m_s2
        b_j, m/s² (already halved for reciprocal agents).
    h_m
        Position barrier h_j, m (≥ 0 safe).
    beta_m_s
        β_j = ḣ_j + γ1 h_j, m/s (≥ 0 is the second invariance premise).
    """

    kind: RowKind
    source_index: int
    normal: Vec3
    bound_m_s2: float
    h_m: float
    beta_m_s: float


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


# --------------------------------------------------------------------------------------------------
# Switch and small QP


def softplus_switch(c: float, eps: float) -> float:
    """λ(c) = ε ln(1 + e^{c/ε}) (§3.3), evaluated without overflow; ε > 0."""
    x = c / eps
    if x > 0.0:
        return c + eps * math.log1p(math.exp(-x))
    return eps * math.log1p(math.exp(x))


def switch_gain(c: float, eps: float) -> float:
    """dλ/dc = ½(1 + tanh(c/2ε)), the paper's tanh switch (§3.3)."""
    return 0.5 * (1.0 + math.tanh(c / (2.0 * eps)))


@dataclass(frozen=True, slots=True)
class QpResult:
    """Solution of min |a − a0|² s.t. n_jᵀa ≥ b_j.

    Parameters
    ----------
    acc_enu_m_s2
        The minimiser a (a0 unchanged if infeasible), m/s².
    multipliers
        KKT multipliers μ_j ≥ 0, one per row (a = a0 + Σ μ_j n_j).
    feasible
        False if no KKT point exists within the enumerated active sets (constraints contradict).
    """

    acc_enu_m_s2: Vec3
    multipliers: tuple[float, ...]
    feasible: bool


def _qp_raw(
    ax: float, ay: float, az: float, rows: Sequence[tuple[float, float, float, float]], candidates: Sequence[int]
) -> tuple[float, float, float, dict[int, float]] | None:
    """Enumerate active sets of size 1..3 among ``candidates``; return (a, {row: μ}) or None."""
    cs = [r[3] - (r[0] * ax + r[1] * ay + r[2] * az) for r in rows]

    def feasible(x: float, y: float, z: float) -> bool:
        return all(r[0] * x + r[1] * y + r[2] * z >= r[3] - 1e-09 * (1.0 + abs(r[3])) for r in rows)

    for i in candidates:
        mu = cs[i]
        if mu < 0.0:
            continue
        r = rows[i]
        x, y, z = ax + mu * r[0], ay + mu * r[1], az + mu * r[2]
        if feasible(x, y, z):
            return x, y, z, {i: mu}
    for i, j in combinations(candidates, 2):
        ri, rj = rows[i], rows[j]
        g = ri[0] * rj[0] + ri[1] * rj[1] + ri[2] * rj[2]
        det = 1.0 - g * g
        if det < 1e-10:
            continue
        mi = (cs[i] - g * cs[j]) / det
        mj = (cs[j] - g * cs[i]) / det
        if mi < -1e-12 or mj < -1e-12:
            continue
        mi, mj = max(mi, 0.0), max(mj, 0.0)
        x = ax + mi * ri[0] + mj * rj[0]
        y = ay + mi * ri[1] + mj * rj[1]
        z = az + mi * ri[2] + mj * rj[2]
        if feasible(x, y, z):
            return x, y, z, {i: mi, j: mj}
    for i, j, k in combinations(candidates, 3):
        ri, rj, rk = rows[i], rows[j], rows[k]
        gij = ri[0] * rj[0] + ri[1] * rj[1] + ri[2] * rj[2]
        gik = ri[0] * rk[0] + ri[1] * rk[1] + ri[2] * rk[2]
        gjk = rj[0] * rk[0] + rj[1] * rk[1] + rj[2] * rk[2]
        # Gram matrix [[1, gij, gik], [gij, 1, gjk], [gik, gjk, 1]]; Cramer's rule.
        det = 1.0 + 2.0 * gij * gik * gjk - gij * gij - gik * gik - gjk * gjk
        if det < 1e-10:
            continue
        bi, bj, bk = cs[i], cs[j], cs[k]
        c11, c22, c33 = 1.0 - gjk * gjk, 1.0 - gik * gik, 1.0 - gij * gij
        c12, c13, c23 = gik * gjk - gij, gij * gjk - gik, gij * gik - gjk
        mi = (c11 * bi + c12 * bj + c13 * bk) / det
        mj = (c12 * bi + c22 * bj + c23 * bk) / det
        mk = (c13 * bi + c23 * bj + c33 * bk) / det
        if mi < -1e-12 or mj < -1e-12 or mk < -1e-12:
            continue
        mi, mj, mk = max(mi, 0.0), max(mj, 0.0), max(mk, 0.0)
        x = ax + mi * ri[0] + mj * rj[0] + mk * rk[0]
        y = ay + mi * ri[1] + mj * rj[1] + mk * rk[1]
        z = az + mi * ri[2] + mj * rj[2] + mk * rk[2]
        if feasible(x, y, z):
            return x, y, z, {i: mi, j: mj, k: mk}
    return None


def solve_qp(acc0_enu_m_s2: Vec3, normals: Sequence[Vec3], bounds_m_s2: Sequence[float]) -> QpResult:
    """Exact min |a − a0|² s.t. n_jᵀa ≥ b_j by active-set enumeration (§3.3), unit normals, no solver.

    Parameters
    ----------
    acc0_enu_m_s2
        Nominal a0, m/s².
    normals
        Unit normals n_j.
    bounds_m_s2
        Bounds b_j, m/s².

    Returns
    -------
    QpResult
        Minimiser, multipliers and feasibility.
    """
    rows = [(n[0], n[1], n[2], b) for n, b in zip(normals, bounds_m_s2, strict=True)]
    ax, ay, az = acc0_enu_m_s2
    if all(r[0] * ax + r[1] * ay + r[2] * az >= r[3] - 1e-9 * (1.0 + abs(r[3])) for r in rows):
        return QpResult((ax, ay, az), tuple(0.0 for _ in rows), True)
    res = _qp_solve_rows(ax, ay, az, rows)
    if res is None:
        return QpResult((ax, ay, az), tuple(0.0 for _ in rows), False)
    x, y, z, mus = res
    return QpResult((x, y, z), tuple(mus.get(i, 0.0) for i in range(len(rows))), True)


def _qp_solve_rows(
    ax: float, ay: float, az: float, rows: Sequence[tuple[float, float, float, float]]
) -> tuple[float, float, float, dict[int, float]] | None:
    """Try the most conflicting rows first, then all rows."""
    order = sorted(range(len(rows)), key=lambda j: -(rows[j][3] - (rows[j][0] * ax + rows[j][1] * ay
                                                                    + rows[j][2] * az)))
    res = _qp_raw(ax, ay, az, rows, order[:_QP_CANDIDATES])
    if res is None and len(rows) > _QP_CANDIDATES:
        res = _qp_raw(ax, ay, az, rows, order)
    return res


# --------------------------------------------------------------------------------------------------
# Barrier rows

_Row = tuple[float, float, float, float, float, float, RowKind, int]  # nx ny nz b h beta kind source


def _rows_raw(
    px: float, py: float, pz: float, vx: float, vy: float, vz: float,
    obstacles: Sequence[Sphere], neighbours: Sequence[Neighbour], fence: Geofence | None, g: ClbfGains,
) -> list[_Row]:
    g1, g2 = g.gamma1, g.gamma2
    g12s, g12p = g1 + g2, g1 * g2
    inflate = g.vehicle_radius_m + g.margin_m
    rows: list[_Row] = []
    for idx, ob in enumerate(obstacles):
        cx, cy, cz = ob.center_enu_m
        ux, uy, uz = ob.vel_enu_m_s
        dx, dy, dz = px - cx, py - cy, pz - cz
        ell = math.sqrt(dx * dx + dy * dy + dz * dz)
        if ell < 1e-9:
            nx, ny, nz, ell = 0.0, 0.0, 1.0, 1e-9
        else:
            nx, ny, nz = dx / ell, dy / ell, dz / ell
        wx, wy, wz = vx - ux, vy - uy, vz - uz
        hd = nx * wx + ny * wy + nz * wz
        h = ell - (ob.radius_m + inflate)
        kappa = (wx * wx + wy * wy + wz * wz - hd * hd) / ell
        b = -kappa - g12s * hd - g12p * h + ob.acc_bound_m_s2
        rows.append((nx, ny, nz, b, h, hd + g1 * h, RowKind.SPHERE, idx))
    ds = g.agent_separation_m
    for idx, nb in enumerate(neighbours):
        cx, cy, cz = nb.pos_enu_m
        ux, uy, uz = nb.vel_enu_m_s
        dx, dy, dz = px - cx, py - cy, pz - cz
        ell = math.sqrt(dx * dx + dy * dy + dz * dz)
        if ell < 1e-9:
            nx, ny, nz, ell = 0.0, 0.0, 1.0, 1e-9
        else:
            nx, ny, nz = dx / ell, dy / ell, dz / ell
        wx, wy, wz = vx - ux, vy - uy, vz - uz
        hd = nx * wx + ny * wy + nz * wz
        h = ell - ds
        kappa = (wx * wx + wy * wy + wz * wz - hd * hd) / ell
        bt = -kappa - g12s * hd - g12p * h
        b = 0.5 * bt if nb.reciprocal else bt + nb.acc_bound_m_s2
        rows.append((nx, ny, nz, b, h, hd + g1 * h, RowKind.AGENT, idx))
    if fence is not None:
        if fence.alt_max_m is not None:
            h = fence.alt_max_m - pz
            hd = -vz
            rows.append((0.0, 0.0, -1.0, -g12s * hd - g12p * h, h, hd + g1 * h, RowKind.CEILING, 0))
        if fence.alt_min_m is not None:
            h = pz - fence.alt_min_m
            hd = vz
            rows.append((0.0, 0.0, 1.0, -g12s * hd - g12p * h, h, hd + g1 * h, RowKind.FLOOR, 0))
        if fence.radius_m is not None:
            bx, by, _ = fence.base_enu_m
            dx, dy = px - bx, py - by
            rho = math.sqrt(dx * dx + dy * dy)
            if rho > 1e-9:
                nx, ny = -dx / rho, -dy / rho  # inward
                hd = nx * vx + ny * vy
                h = fence.radius_m - rho
                # ḧ = nᵀa − (|v_xy|² − ḣ²)/ρ: staying inside a circle needs centripetal acceleration.
                kappa = (vx * vx + vy * vy - hd * hd) / rho
                rows.append((nx, ny, 0.0, kappa - g12s * hd - g12p * h, h, hd + g1 * h, RowKind.CYLINDER, 0))
    return rows


def barrier_rows(
    state: VehicleState,
    obstacles: Sequence[Sphere] = (),
    neighbours: Sequence[Neighbour] = (),
    gains: ClbfGains | None = None,
    fence: Geofence | None = None,
) -> tuple[BarrierRow, ...]:
    """Return every barrier row (§3.1, §3.2, geofence) for ``state``; spheres, neighbours, then fence.

    Parameters
    ----------
    state
        Vehicle state.
    obstacles
        Spheres (inflated by ``gains.vehicle_radius_m + gains.margin_m``).
    neighbours
        Other drones (safe distance ``gains.agent_separation_m``).
    gains
        Gains (γ1, γ2, radii); default :class:`ClbfGains`.
    fence
        Optional geofence.
    """
    g = gains if gains is not None else _DEFAULT_GAINS
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    return tuple(
        BarrierRow(r[6], r[7], (r[0], r[1], r[2]), r[3], r[4], r[5])
        for r in _rows_raw(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, g)
    )


# --------------------------------------------------------------------------------------------------
# Achievable set and saturation


def achievable(acc_enu_m_s2: Vec3, gains: ClbfGains) -> bool:
    """True if a lies in A: a_z within limits and tilt ≤ θ_max (|a_xy| ≤ (g + a_z) tan θ_max)."""
    ax, ay, az = acc_enu_m_s2
    return _in_a(ax, ay, az, gains)


def _in_a(ax: float, ay: float, az: float, g: ClbfGains) -> bool:
    if az < g.acc_z_min_m_s2 - 1e-12 or az > g.acc_z_max_m_s2 + 1e-12:
        return False
    lim = (G_M_S2 + az) * math.tan(g.tilt_max_rad)
    return ax * ax + ay * ay <= lim * lim * (1.0 + 1e-12) + 1e-24


def _clip_a(ax: float, ay: float, az: float, g: ClbfGains) -> tuple[float, float, float, bool]:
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


def _prioritised(
    ax: float, ay: float, az: float, row: _Row | None, g: ClbfGains
) -> tuple[float, float, float, bool, bool]:
    """§3.4: returns (a, saturated, budget_exceeded)."""
    if _in_a(ax, ay, az, g):
        return ax, ay, az, False, False
    if row is None:
        x, y, z, _ = _clip_a(ax, ay, az, g)
        return x, y, z, True, False
    r_a = g.acc_budget_m_s2
    nx, ny, nz, b = row[0], row[1], row[2], row[3]
    an = nx * ax + ny * ay + nz * az
    an_new = max(b, min(max(an, -r_a), r_a))
    if an_new > r_a:
        # Outside the theorem's budget: best effort (normal first, then clip) and say so.
        x, y, z, _ = _clip_a(an_new * nx, an_new * ny, an_new * nz, g)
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


# --------------------------------------------------------------------------------------------------
# CLF, bypass, filter


def lyapunov_value(state: VehicleState, ref: Reference, gains: ClbfGains) -> float:
    """V = L²(√(1+|e|²/L²) − 1) + ½|v − α|² (§2.1)."""
    return _clf(state, ref, gains)[3]


def _clf(
    state: VehicleState, ref: Reference, g: ClbfGains
) -> tuple[float, float, float, float, float, tuple[float, float, float, float, float, float, float, float, float,
                                                 float, float, float]]:
    """Return a_clf (3), V, V̇_clf and (σ, z, α̇, ė) for V̇ of other commands."""
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    rx, ry, rz = ref.pos_enu_m
    rvx, rvy, rvz = ref.vel_enu_m_s
    rax, ray, raz = ref.acc_enu_m_s2
    k1, k2, ll = g.k1, g.k2, g.length_scale_m
    il2 = 1.0 / (ll * ll)
    ex, ey, ez = px - rx, py - ry, pz - rz
    e2 = ex * ex + ey * ey + ez * ez
    q = math.sqrt(1.0 + e2 * il2)
    s = 1.0 / q
    sx, sy, sz = s * ex, s * ey, s * ez
    zx, zy, zz = vx - rvx + k1 * sx, vy - rvy + k1 * sy, vz - rvz + k1 * sz
    evx, evy, evz = vx - rvx, vy - rvy, vz - rvz
    # Dσ ė = s ė − (s³/L²) e (eᵀė)
    c3 = s * s * s * il2 * (ex * evx + ey * evy + ez * evz)
    dax = rax - k1 * (s * evx - c3 * ex)
    day = ray - k1 * (s * evy - c3 * ey)
    daz = raz - k1 * (s * evz - c3 * ez)
    ax = dax - sx - k2 * zx
    ay = day - sy - k2 * zy
    az = daz - sz - k2 * zz
    s2 = sx * sx + sy * sy + sz * sz
    z2 = zx * zx + zy * zy + zz * zz
    v = ll * ll * (q - 1.0) + 0.5 * z2
    vdot = -k1 * s2 - k2 * z2
    return ax, ay, az, v, vdot, (sx, sy, sz, zx, zy, zz, dax, day, daz, evx, evy, evz)


def _bend_offset(
    rpx: float, rpy: float, rpz: float, rvx: float, rvy: float, rvz: float,
    ox: float, oy: float, oz: float,
    items: Sequence[tuple[Vec3, Vec3, float, float]], bp: BypassParams, dt_s: float, used: list[int] | None,
) -> tuple[float, float, float]:
    """Offset δ that bends the reference point (rp, rv) around every item (centre, velocity, ρ, share).

    ``dt_s`` shifts the items' centres along their velocity (for the finite differences); the indices
    of the items that bend are appended to ``used`` if given.
    """
    dpx = dpy = dpz = 0.0
    sm = bp.smooth_m
    wf, margin, c6 = bp.width_factor, bp.margin_m, 6.0 / bp.acc_max_m_s2
    slack = 2.0 * (math.sqrt(ox * ox + oy * oy + oz * oz) + 1e-3) + 20.0 * sm
    for idx, ((cx, cy, cz), (ux, uy, uz), rho, share) in enumerate(items):
        wx, wy, wz = rvx - ux, rvy - uy, rvz - uz
        w2 = wx * wx + wy * wy + wz * wz
        if w2 < 0.0025:
            continue
        wn = math.sqrt(w2)
        rho_b = rho + margin
        rx, ry, rz = rpx - cx - ux * dt_s, rpy - cy - uy * dt_s, rpz - cz - uz * dt_s
        rw = rx * wx + ry * wy + rz * wz
        tau = -rw / w2
        mx, my, mz = rx + tau * wx, ry + tau * wy, rz + tau * wz
        mm = math.sqrt(mx * mx + my * my + mz * mz)
        # Cheap rejects: mᵀê ≥ |m| − 2(|o| + 1e-3), so K ≈ 0 beyond; K ≤ ρ_b + |m| + ε bounds W.
        if mm - slack > rho_b:
            continue
        al = abs(rw) / wn
        if al >= wf * rho_b and al * al >= w2 * c6 * (rho_b + mm + sm):
            continue
        # Side: the reference's own miss direction, plus the vehicle's offset across the path (which
        # keeps the chosen side once the bump has moved the vehicle), plus a keep-right tie-break.
        po = (ox * wx + oy * wy + oz * wz) / w2
        hw = math.sqrt(wx * wx + wy * wy)
        rgx, rgy = (wy / hw, -wx / hw) if hw > 1e-6 else (1.0, 0.0)
        qx = mx + (ox - po * wx) + 1e-3 * rgx
        qy = my + (oy - po * wy) + 1e-3 * rgy
        qz = mz + (oz - po * wz)
        qn = math.sqrt(qx * qx + qy * qy + qz * qz)
        if qn < 1e-12:
            continue
        ex, ey, ez = qx / qn, qy / qn, qz / qn
        me = mx * ex + my * ey + mz * ez
        y = (rho_b - me) / sm
        k = sm * (y + math.log1p(math.exp(-y))) if y > 0.0 else sm * math.log1p(math.exp(y))
        width = max(wf * rho_b, wn * math.sqrt(c6 * k))
        x = -rw / (wn * width)  # along-path distance to the closest approach, in widths
        if x <= -1.0 or x >= 1.0:
            continue
        u = 1.0 - x * x
        sw = min(1.0, (wn - 0.05) / 0.15)  # fade out for an (almost) stopped reference
        d0 = share * sw * sw * (3.0 - 2.0 * sw) * k * u * u * u
        if used is not None:
            used.append(idx)
        dpx += d0 * ex
        dpy += d0 * ey
        dpz += d0 * ez
    return dpx, dpy, dpz


_BEND_H_S = 0.01


def _bypass(
    ref: Reference, px: float, py: float, pz: float,
    obstacles: Sequence[Sphere], neighbours: Sequence[Neighbour], g: ClbfGains,
) -> tuple[Reference, bool]:
    """Bend the reference around predicted conflicts (module docstring, step 0).

    δ(t) is evaluated on the reference's local quadratic model p_r ± ṗ_r h + ½p̈_r h² (and the items'
    constant-velocity motion); central differences give δ̇, δ̈ (exact to O(h²) for a
    constant-acceleration reference), so the feed-forward is consistent with the bent path.
    """
    bp = g.bypass
    inflate = g.vehicle_radius_m + g.margin_m
    items: list[tuple[Vec3, Vec3, float, float]] = [
        (ob.center_enu_m, ob.vel_enu_m_s, ob.radius_m + inflate, 1.0) for ob in obstacles
    ]
    if bp.agents:
        ds = g.agent_separation_m
        items.extend((nb.pos_enu_m, nb.vel_enu_m_s, ds, 0.5 if nb.reciprocal else 1.0) for nb in neighbours)
    rpx, rpy, rpz = ref.pos_enu_m
    rvx, rvy, rvz = ref.vel_enu_m_s
    rax, ray, raz = ref.acc_enu_m_s2
    ox, oy, oz = px - rpx, py - rpy, pz - rpz
    used: list[int] = []
    d0 = _bend_offset(rpx, rpy, rpz, rvx, rvy, rvz, ox, oy, oz, items, bp, 0.0, used)
    if not used:
        return ref, False
    # Differences only over the items that bend now: one entering within h contributes O((2h/T)³).
    near = [items[i] for i in used]
    h = _BEND_H_S
    hh = 0.5 * h * h
    dp = _bend_offset(rpx + rvx * h + rax * hh, rpy + rvy * h + ray * hh, rpz + rvz * h + raz * hh,
                      rvx + rax * h, rvy + ray * h, rvz + raz * h, ox, oy, oz, near, bp, h, None)
    dm = _bend_offset(rpx - rvx * h + rax * hh, rpy - rvy * h + ray * hh, rpz - rvz * h + raz * hh,
                      rvx - rax * h, rvy - ray * h, rvz - raz * h, ox, oy, oz, near, bp, -h, None)
    i2h, ih2 = 0.5 / h, 1.0 / (h * h)
    return (
        Reference(
            (rpx + d0[0], rpy + d0[1], rpz + d0[2]),
            (rvx + (dp[0] - dm[0]) * i2h, rvy + (dp[1] - dm[1]) * i2h, rvz + (dp[2] - dm[2]) * i2h),
            (rax + (dp[0] - 2.0 * d0[0] + dm[0]) * ih2, ray + (dp[1] - 2.0 * d0[1] + dm[1]) * ih2,
             raz + (dp[2] - 2.0 * d0[2] + dm[2]) * ih2),
            ref.yaw_rad,
        ),
        True,
    )


def _finish(
    state: VehicleState,
    ref: Reference,
    clf: tuple[float, float, float, float, float, tuple[float, float, float, float, float, float, float, float,
                                                         float, float, float, float]],
    nom: tuple[float, float, float],
    rows: list[_Row],
    g: ClbfGains,
    hard: bool,
    bypass_active: bool,
) -> ControlOutput:
    """Switch/QP, prioritised saturation, certificate."""
    ax0, ay0, az0 = nom
    eps = g.eps_m_s2
    cut = -_CUTOFF * eps
    conf: list[float] = []
    lam: list[float] = []
    contrib: list[int] = []
    sx = sy = sz = 0.0
    for i, r in enumerate(rows):
        c = r[3] - (r[0] * ax0 + r[1] * ay0 + r[2] * az0)
        conf.append(c)
        if hard:
            lv = c if c > 0.0 else 0.0
        elif c < cut:
            lv = 0.0
        else:
            x = c / eps
            lv = c + eps * math.log1p(math.exp(-x)) if x > 0.0 else eps * math.log1p(math.exp(x))
        lam.append(lv)
        if lv > 0.0:
            contrib.append(i)
            sx += lv * r[0]
            sy += lv * r[1]
            sz += lv * r[2]
    ax, ay, az = ax0 + sx, ay0 + sy, az0 + sz
    qp_used = False
    qp_feasible = True
    active = [lv > 0.0 for lv in lam]
    if len(contrib) >= 2:
        obtuse = False
        for ii in range(len(contrib)):
            ri = rows[contrib[ii]]
            for jj in range(ii + 1, len(contrib)):
                rj = rows[contrib[jj]]
                if ri[0] * rj[0] + ri[1] * rj[1] + ri[2] * rj[2] < 0.0:
                    obtuse = True
                    break
            if obtuse:
                break
        if obtuse and any(r[0] * ax + r[1] * ay + r[2] * az < r[3] - 1e-9 * (1.0 + abs(r[3])) for r in rows):
            qp_used = True
            res = _qp_solve_rows(ax0, ay0, az0, [(r[0], r[1], r[2], r[3]) for r in rows])
            if res is None:
                qp_feasible = False
            else:
                ax, ay, az, mus = res
                lam = [0.0] * len(rows)
                active = [i in mus and mus[i] > 0.0 for i in range(len(rows))]
    # Prioritised saturation keeps the most conflicting contributing row.
    best: _Row | None = None
    best_c = -math.inf
    for i, r in enumerate(rows):
        if active[i] and conf[i] > best_c:
            best_c, best = conf[i], r
    ax, ay, az, saturated, budget = _prioritised(ax, ay, az, best, g)

    sgx, sgy, sgz, zx, zy, zz, dax, day, daz, evx, evy, evz = clf[5]
    vdot = sgx * evx + sgy * evy + sgz * evz + zx * (ax - dax) + zy * (ay - day) + zz * (az - daz)
    cert = SafetyCertificate(
        clf[3],
        vdot,
        clf[4],
        tuple(r[6] for r in rows),
        tuple(r[7] for r in rows),
        tuple(r[4] for r in rows),
        tuple(r[5] for r in rows),
        tuple(r[3] for r in rows),
        tuple(conf),
        tuple(lam),
        tuple(r[0] * ax + r[1] * ay + r[2] * az - r[3] for r in rows),
        tuple(active),
        qp_used,
        qp_feasible,
        saturated,
        budget,
        bypass_active,
    )
    return ControlOutput((ax, ay, az), ref.yaw_rad, cert, ref, (ax0, ay0, az0))


_DEFAULT_GAINS = ClbfGains()


def clbf_step(
    state: VehicleState,
    ref: Reference,
    obstacles: Sequence[Sphere] = (),
    neighbours: Sequence[Neighbour] = (),
    gains: ClbfGains = _DEFAULT_GAINS,
    fence: Geofence | None = None,
) -> ControlOutput:
    """One CLBF outer-loop step (module docstring, steps 1–6).

    Parameters
    ----------
    state
        Vehicle position and velocity, local ENU.
    ref
        Reference p_r, ṗ_r, p̈_r, ψ_d.
    obstacles
        Spheres to avoid.
    neighbours
        Other drones (shared position and velocity).
    gains
        Gains and limits.
    fence
        Optional keep-in geofence.

    Returns
    -------
    ControlOutput
        Saturated acceleration command (ENU, m/s²), yaw setpoint and safety certificate.
    """
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    bent = False
    if gains.bypass.enabled and (obstacles or neighbours):
        ref, bent = _bypass(ref, px, py, pz, obstacles, neighbours, gains)
    clf = _clf(state, ref, gains)
    ax, ay, az, _ = _clip_a(clf[0], clf[1], clf[2], gains)
    rows = _rows_raw(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, gains)
    return _finish(state, ref, clf, (ax, ay, az), rows, gains, False, bent)


def filtered_step(
    state: VehicleState,
    ref: Reference,
    acc_nominal_enu_m_s2: Vec3,
    obstacles: Sequence[Sphere] = (),
    neighbours: Sequence[Neighbour] = (),
    gains: ClbfGains = _DEFAULT_GAINS,
    fence: Geofence | None = None,
    hard_switch: bool = True,
) -> ControlOutput:
    """Apply the barrier filter and prioritised saturation to an external nominal (PID-BF, §5.1).

    The certificate's V and V̇ are those of the CLF with ``gains`` (diagnostic only for other laws).

    Parameters
    ----------
    state, ref, obstacles, neighbours, gains, fence
        As :func:`clbf_step`.
    acc_nominal_enu_m_s2
        Nominal acceleration, m/s² (clipped to A first).
    hard_switch
        λ = max(0, c) (the closed-form CBF-QP) if True, else the softplus switch.
    """
    clf = _clf(state, ref, gains)
    ax, ay, az, _ = _clip_a(acc_nominal_enu_m_s2[0], acc_nominal_enu_m_s2[1], acc_nominal_enu_m_s2[2], gains)
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    rows = _rows_raw(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, gains)
    return _finish(state, ref, clf, (ax, ay, az), rows, gains, hard_switch, False)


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


# --------------------------------------------------------------------------------------------------
# Controller interface


class Controller(Protocol):
    """The small interface behind which ``clbf``, ``pid-bf`` and ``grid`` are interchangeable."""

    def set_mission(
        self, t_s: float, state: VehicleState, mission: Mission, obstacles: Sequence[Sphere] = ()
    ) -> None:
        """Start (or replace mid-flight) a mission at time ``t_s`` (s) from ``state``.

        ``obstacles`` are the static obstacles known at assignment (planners use them).
        """
        ...

    def step(
        self,
        t_s: float,
        state: VehicleState,
        obstacles: Sequence[Sphere] = (),
        neighbours: Sequence[Neighbour] = (),
    ) -> ControlOutput:
        """Return the command at time ``t_s`` (s)."""
        ...


def next_source(current: ReferenceSource | None, t_s: float, state: VehicleState, mission: Mission
                ) -> ReferenceSource:
    """The source after (re)assigning ``mission``: a running route tracker is re-routed from where the
    vehicle is (keeping its speed), anything else starts afresh."""
    if isinstance(mission, WaypointRoute) and isinstance(current, RouteTracker):
        current.replace(mission, t_s, state.pos_enu_m, state.vel_enu_m_s)
        return current
    return reference_source(t_s, state, mission)


def reference_source(t_s: float, state: VehicleState, mission: Mission) -> ReferenceSource:
    """Turn a mission into a reference source: circle/hold as is, a route into a :class:`RouteTracker`."""
    if isinstance(mission, CircleReference | HoldReference):
        return mission
    if isinstance(mission, WaypointRoute):
        return RouteTracker(mission, t_s, state.pos_enu_m, state.vel_enu_m_s)
    raise TypeError(f"unsupported mission {mission!r}")


class ClbfController:
    """BS-CLBF behind the :class:`Controller` interface.

    Before the first mission it holds the position of the first state it sees.

    Parameters
    ----------
    gains
        Gains (default :meth:`ClbfGains.circle`).
    fence
        Optional geofence applied at every step.
    """

    name = "clbf"

    def __init__(self, gains: ClbfGains | None = None, fence: Geofence | None = None) -> None:
        self.gains = gains if gains is not None else ClbfGains.circle()
        self.fence = fence
        self._source: ReferenceSource | None = None
        self._bend: Vec3 = ZERO3

    @property
    def source(self) -> ReferenceSource | None:
        """The active reference source (a :class:`RouteTracker` for waypoint missions)."""
        return self._source

    def set_mission(
        self, t_s: float, state: VehicleState, mission: Mission, obstacles: Sequence[Sphere] = ()
    ) -> None:
        """Start or replace the mission; a route starts from the current position and speed."""
        self._source = next_source(self._source, t_s, state, mission)

    def step(
        self,
        t_s: float,
        state: VehicleState,
        obstacles: Sequence[Sphere] = (),
        neighbours: Sequence[Neighbour] = (),
    ) -> ControlOutput:
        """One step of :func:`clbf_step` on the mission's reference at ``t_s``."""
        src = self._source
        if src is None:
            src = self._source = HoldReference(state.pos_enu_m, state.yaw_rad)
        if isinstance(src, RouteTracker):
            # The route governor compares the vehicle with the reference it actually tracks (bent
            # around obstacles last step), so a deliberate detour does not make the route wait.
            ref = src.sample(t_s, state.pos_enu_m, self._bend)
        else:
            ref = src.sample(t_s, state.pos_enu_m)
        out = clbf_step(state, ref, obstacles, neighbours, self.gains, self.fence)
        if out.certificate.bypass_active:
            a, b = out.reference.pos_enu_m, ref.pos_enu_m
            self._bend = (a[0] - b[0], a[1] - b[1], a[2] - b[2])
        else:
            self._bend = ZERO3
        return out
