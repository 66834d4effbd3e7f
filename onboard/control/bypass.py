"""Reference bypass (CLBF step 0, not in the paper): bend the reference around predicted conflicts.

Pure, float arithmetic on tuples (hot path); parameters in :class:`onboard.control.gains.BypassParams`.

Theory of operation
-------------------
A CBF filter with an obstacle on the path only *brakes* along the obstacle normal and then slides around
it, so the vehicle falls behind and needs the slow CLF catch-up (control.md §3.5, §8: 4.3 s back below
10 cm in S2). Instead, the reference is bent around each predicted conflict before the CLF sees it. For
every sphere or neighbour, from the reference's own relative motion (r = p_r − c, w = ṗ_r − u): the
along-path distance to the closest approach s = −rᵀw/|w|, the miss vector m = r + τw (⟂ w); the bent
reference is p_r + δ with δ = share·K·φ·ê, where K = softplus(ρ_b − mᵀê) is the lateral deficit,
ρ_b = ρ + ``margin_m``, and ê ⟂ w the side: the reference's miss direction plus the vehicle's own offset
across the path (so the side chosen sticks once the vehicle has moved) plus a keep-right tie-break
(opposite world sides for two reciprocal drones, each taking share = ½). The bump φ is a **plateau**
φ = 1 for |s| ≤ s0 with C¹ ramps φ = (1 − x²)³, x = (|s| − s0)/L_r, on each side: the ramp is as short as
the bump's own lateral acceleration 6K(|w|/L_r)² ≤ ``acc_max_m_s2`` allows for the largest deficit, a
direct hit K = ρ_b (L_r = |w|·√(6ρ_b/acc_max), at least ``width_factor``·ρ_b), and the plateau s0 is the
shortest that keeps the bent path outside ρ_b for the straight-line prediction (tabulated s0/ρ_b against
L_r/ρ_b, :data:`_PLATEAU`, above the exact values by ≥ 0.01). The shape along the path is fixed by ρ_b
so that a deficit K that changes as a curved reference turns only scales the bump, without moving its
ends (a K-dependent ramp made the bump start and end abruptly on the circles). The deviation from p_r
thus lasts about (2s0 + 1.5L_r)/|w|, which at slow references is far shorter than the former
(1 − x²)³ bump over W ≥ 2.5ρ_b (S2 family: 4 s back on track at 0.96 m/s before, docs/benchmarks.md).
δ̇, δ̈ (feed-forward) are central differences of δ along the reference's own local quadratic model, exact
to O(h²) (δ̈ jumps by a bounded amount where a ramp meets the plateau; the CLF sees a bounded input).
The CLF then tracks a path that already goes around, keeping
the along-path speed, so the barrier rarely has to brake.

The bypass changes only the reference, before the barrier filter, so it cannot break safety; why, and
what it costs the budget, is the safety argument in :mod:`onboard.control.clbf`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from onboard.control.gains import BypassParams, ClbfGains, Neighbour
from onboard.control.geometry import Sphere, Vec3
from onboard.control.reference import Reference

__all__ = ["bend_reference"]


# Shortest plateau half-length s0/K that keeps the bent path outside ρ_b, against the ramp length q = L_r/K
# (miss 0, K = ρ_b): s0 = max over u of √(1 − (1−u²)⁶) − u·q, tabulated at q = 0, 0.25, ..., 2.5 (+0.02).
_PLATEAU = (1.02, 0.83, 0.69, 0.55, 0.43, 0.33, 0.23, 0.16, 0.09, 0.04, 0.02)


def _plateau(q: float) -> float:
    """s0/K for a ramp of q·K (linear interpolation of :data:`_PLATEAU`, above the exact values)."""
    i = q * 4.0
    if i >= 10.0:
        return 0.02
    k = int(i)
    f = i - k
    return _PLATEAU[k] + f * (_PLATEAU[k + 1] - _PLATEAU[k])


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
    ramp_min, margin, c6 = bp.width_factor, bp.margin_m, 6.0 / bp.acc_max_m_s2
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
        # Cheap rejects: mᵀê ≥ |m| − 2(|o| + 1e-3), so K ≈ 0 beyond; the reach is s0 + L_r (below).
        if mm - slack > rho_b:
            continue
        al = abs(rw) / wn
        if al >= 1.02 * rho_b + max(ramp_min * rho_b, wn * math.sqrt(c6 * rho_b)):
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
        # The shape along the path is fixed by ρ_b (the largest deficit K of a direct hit), so that a
        # deficit that changes as the path turns scales the bump without moving its ends.
        ramp = max(ramp_min * rho_b, wn * math.sqrt(c6 * rho_b))
        x = (al - _plateau(ramp / rho_b) * rho_b) / ramp  # distance past the plateau, in ramps
        if x >= 1.0:
            continue
        u = 1.0 if x <= 0.0 else 1.0 - x * x
        sw = min(1.0, (wn - 0.05) / 0.15)  # fade out for an (almost) stopped reference
        d0 = share * sw * sw * (3.0 - 2.0 * sw) * k * u * u * u
        if used is not None:
            used.append(idx)
        dpx += d0 * ex
        dpy += d0 * ey
        dpz += d0 * ez
    return dpx, dpy, dpz


_BEND_H_S = 0.01


def bend_reference(
    ref: Reference, px: float, py: float, pz: float,
    obstacles: Sequence[Sphere], neighbours: Sequence[Neighbour], g: ClbfGains,
) -> tuple[Reference, bool]:
    """Bend the reference around predicted conflicts (module docstring).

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
