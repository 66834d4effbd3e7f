"""Barrier rows (CLBF step 2, control.md §3.1–3.2): one linear constraint n_jᵀa ≥ b_j per sphere, agent and
geofence face.

Pure, float arithmetic on tuples (hot path): :func:`raw_rows` builds the rows as plain tuples (:data:`Row`)
for the filter, :func:`barrier_rows` the same rows as :class:`BarrierRow` values.

Theory of operation
-------------------
For spheres, agents and geofence planes/cylinder: h_j (≥ 0 safe), β_j = ḣ_j + γ1 h_j, and the row
n_jᵀa ≥ b_j with b_j = n_jᵀa_j − κ_j − (γ1+γ2)ḣ_j − γ1γ2 h_j (κ_j the curvature term of the distance).
Reciprocal agents take half: n_ijᵀa_i ≥ ½ b̃_ij. Non-cooperating movers add their acceleration bound ā_j.
Spheres are inflated by the vehicle radius r_q and the margin δ; agents keep the separation D_s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

from onboard.control.gains import ClbfGains, Neighbour, VehicleState
from onboard.control.geometry import Geofence, Sphere, Vec3

__all__ = ["BarrierRow", "Row", "RowKind", "barrier_rows", "raw_rows"]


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


Row = tuple[float, float, float, float, float, float, RowKind, int]
"""One row as a plain tuple, the hot path's form of :class:`BarrierRow`: nx ny nz b h β kind source."""

_DEFAULT_GAINS = ClbfGains()


def raw_rows(
    px: float, py: float, pz: float, vx: float, vy: float, vz: float,
    obstacles: Sequence[Sphere], neighbours: Sequence[Neighbour], fence: Geofence | None, g: ClbfGains,
) -> list[Row]:
    """Every row as a :data:`Row`: spheres, neighbours, then geofence faces (as :func:`barrier_rows`)."""
    g1, g2 = g.gamma1, g.gamma2
    g12s, g12p = g1 + g2, g1 * g2
    inflate = g.vehicle_radius_m + g.margin_m
    rows: list[Row] = []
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
        for r in raw_rows(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, g)
    )
