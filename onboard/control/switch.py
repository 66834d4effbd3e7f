"""The tanh/softplus switch (CLBF step 3, control.md §3.3) and the filter that runs steps 3–5 on a nominal.

Pure, float arithmetic on tuples (hot path): :func:`filter_nominal` takes the clipped nominal and the
barrier rows, applies the switch (or the exact QP, :mod:`onboard.control.qp`), the prioritised
saturation (:mod:`onboard.control.saturation`) and writes the certificate
(:mod:`onboard.control.certificate`). It is one function on purpose: the rows are walked once for the
switch, and the parts it calls are module-level functions (no per-step dispatch).

Theory of operation
-------------------
c_j = b_j − n_jᵀa_nom, a = a_nom + Σ_j λ(c_j) n_j with the softplus λ(c) = ε ln(1 + e^{c/ε});
dλ/dc = ½(1 + tanh(c/2ε)) is the paper's tanh switch. Rows with c_j < −20ε contribute exactly 0
(λ < 2.1e-9·ε there; the cut keeps the hot path cheap). Since λ(c) ≥ max(c, 0), the sum enforces a
single row, or non-obtuse rows, exactly; when two contributing normals are obtuse (n_iᵀn_j < 0) *and*
the sum violates a row, the exact QP replaces it. The hard switch λ = max(0, c) (PID-BF, §5.1) is the
closed-form CBF-QP.
"""

from __future__ import annotations

import math

from onboard.control.barriers import Row
from onboard.control.certificate import ControlOutput, SafetyCertificate
from onboard.control.clf import ClfTerms
from onboard.control.gains import ClbfGains
from onboard.control.qp import qp_solve_rows
from onboard.control.reference import Reference
from onboard.control.saturation import prioritised_saturation

__all__ = ["filter_nominal", "softplus_switch", "switch_gain"]

_CUTOFF = 20.0  # rows with c < -_CUTOFF*eps contribute exactly 0 (softplus < 2.1e-9 eps there)


def softplus_switch(c: float, eps: float) -> float:
    """λ(c) = ε ln(1 + e^{c/ε}) (§3.3), evaluated without overflow; ε > 0."""
    x = c / eps
    if x > 0.0:
        return c + eps * math.log1p(math.exp(-x))
    return eps * math.log1p(math.exp(x))


def switch_gain(c: float, eps: float) -> float:
    """dλ/dc = ½(1 + tanh(c/2ε)), the paper's tanh switch (§3.3)."""
    return 0.5 * (1.0 + math.tanh(c / (2.0 * eps)))


def filter_nominal(
    ref: Reference,
    clf: ClfTerms,
    nom: tuple[float, float, float],
    rows: list[Row],
    g: ClbfGains,
    hard: bool,
    bypass_active: bool,
) -> ControlOutput:
    """Switch/QP, prioritised saturation, certificate (steps 3–5) for the clipped nominal ``nom``.

    ``clf`` is the CLF of ``ref`` (for V, V̇ in the certificate), ``hard`` selects λ = max(0, c), and
    ``bypass_active`` is only reported.
    """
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
            res = qp_solve_rows(ax0, ay0, az0, [(r[0], r[1], r[2], r[3]) for r in rows])
            if res is None:
                qp_feasible = False
            else:
                ax, ay, az, mus = res
                lam = [0.0] * len(rows)
                active = [i in mus and mus[i] > 0.0 for i in range(len(rows))]
    # Prioritised saturation keeps the most conflicting contributing row.
    best: Row | None = None
    best_c = -math.inf
    for i, r in enumerate(rows):
        if active[i] and conf[i] > best_c:
            best_c, best = conf[i], r
    ax, ay, az, saturated, budget = prioritised_saturation(ax, ay, az, best, g)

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
