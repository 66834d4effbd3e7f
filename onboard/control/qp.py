"""The exact small QP (CLBF step 4, control.md §3.3): min |a − a_nom|² s.t. n_jᵀa ≥ b_j, no solver package.

Pure, float arithmetic on tuples.

Theory of operation
-------------------
Used when two contributing normals are obtuse (n_iᵀn_j < 0) *and* the softplus sum actually violates
a row (the test is in :func:`onboard.control.switch.filter_nominal`). Solved by enumerating active sets
of ≤ 3 rows (in R³, Carathéodory: 3 linearly independent active rows always suffice) among the 6 most
conflicting rows (all rows if that fails), closed-form KKT (Cramer's rule), feasibility checked on
*all* rows. The first KKT point found is the unique optimum (strictly convex objective).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

from onboard.control.geometry import Vec3

__all__ = ["QpResult", "qp_solve_rows", "solve_qp"]

_QP_CANDIDATES = 6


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
    res = qp_solve_rows(ax, ay, az, rows)
    if res is None:
        return QpResult((ax, ay, az), tuple(0.0 for _ in rows), False)
    x, y, z, mus = res
    return QpResult((x, y, z), tuple(mus.get(i, 0.0) for i in range(len(rows))), True)


def qp_solve_rows(
    ax: float, ay: float, az: float, rows: Sequence[tuple[float, float, float, float]]
) -> tuple[float, float, float, dict[int, float]] | None:
    """Try the most conflicting rows first, then all rows."""
    order = sorted(range(len(rows)), key=lambda j: -(rows[j][3] - (rows[j][0] * ax + rows[j][1] * ay
                                                                    + rows[j][2] * az)))
    res = _qp_raw(ax, ay, az, rows, order[:_QP_CANDIDATES])
    if res is None and len(rows) > _QP_CANDIDATES:
        res = _qp_raw(ax, ay, az, rows, order)
    return res
