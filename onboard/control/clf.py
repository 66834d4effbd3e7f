"""The bounded-gradient backstepping CLF (CLBF step 1, control.md §2.1): a_clf, V and V̇.

Pure, float arithmetic on tuples (hot path).

Theory of operation
-------------------
e = p − p_r, σ(e) = e/√(1+|e|²/L²) (bounded gradient of V1 = L²(√(1+|e|²/L²) − 1)), α = ṗ_r − k1σ,
z = v − α, V = V1 + ½|z|², a_clf = α̇ − σ − k2 z, giving V̇ = −k1|σ|² − k2|z|² on the design model
ṗ = v, v̇ = a. :func:`clf_terms` also returns (σ, z, α̇, ė), so that V̇ of any other command a is
σᵀė + zᵀ(a − α̇) (the certificate's V̇ for the command actually applied). The step then clips a_clf to
the achievable set A (:func:`onboard.control.saturation.clip_to_achievable`).
"""

from __future__ import annotations

import math

from onboard.control.gains import ClbfGains, VehicleState
from onboard.control.reference import Reference

__all__ = ["ClfDiagnostics", "ClfTerms", "clf_terms", "lyapunov_value"]

ClfDiagnostics = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
"""(σ, z, α̇, ė) as 12 floats: what V̇ = σᵀė + zᵀ(a − α̇) of a command a needs."""
ClfTerms = tuple[float, float, float, float, float, ClfDiagnostics]
"""a_clf (3 floats), V, V̇ of a_clf, and the :data:`ClfDiagnostics`."""


def lyapunov_value(state: VehicleState, ref: Reference, gains: ClbfGains) -> float:
    """V = L²(√(1+|e|²/L²) − 1) + ½|v − α|² (§2.1)."""
    return clf_terms(state, ref, gains)[3]


def clf_terms(state: VehicleState, ref: Reference, g: ClbfGains) -> ClfTerms:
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
