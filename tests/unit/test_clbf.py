"""Properties of the CLBF core (control.md §7 items 1–5, 9) on the double-integrator design model.

Two simulators live here (test_baselines imports them):

* :func:`rk4_feedback`: ṗ = v, v̇ = a(t, p, v), RK4 with the feedback re-evaluated at every stage
  (the continuous-time law, §7 "exact on the design model").
* :func:`simulate_lagged`: the outer loop at 100 Hz with zero-order hold into a first-order lag
  ȧ = (a_cmd − a)/τ (τ ≈ 0.1 s mimics the inner loop), integrated exactly per step.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from onboard.control.barriers import BarrierRow, RowKind, barrier_rows
from onboard.control.certificate import ControlOutput
from onboard.control.clbf import ClbfController, clbf_step, filtered_step
from onboard.control.clf import lyapunov_value
from onboard.control.gains import G_M_S2, ClbfGains, Neighbour, VehicleState
from onboard.control.geometry import Geofence, Sphere, Vec3, dot, norm
from onboard.control.qp import solve_qp
from onboard.control.reference import CircleReference, HoldReference, Reference
from onboard.control.saturation import achievable, attitude_setpoint
from onboard.control.switch import softplus_switch, switch_gain

# --------------------------------------------------------------------------------------------------
# Simulators


def rk4_feedback(
    accel: Callable[[float, Vec3, Vec3], Vec3], p0: Vec3, v0: Vec3, t_end: float, dt: float
) -> list[tuple[float, Vec3, Vec3]]:
    """Integrate ṗ = v, v̇ = accel(t, p, v) with RK4; returns [(t, p, v)] at every step."""
    p, v, t = p0, v0, 0.0
    out = [(t, p, v)]
    for _ in range(round(t_end / dt)):
        a1 = accel(t, p, v)
        p2 = tuple(p[i] + 0.5 * dt * v[i] for i in range(3))
        v2 = tuple(v[i] + 0.5 * dt * a1[i] for i in range(3))
        a2 = accel(t + 0.5 * dt, p2, v2)  # type: ignore[arg-type]
        p3 = tuple(p[i] + 0.5 * dt * v2[i] for i in range(3))
        v3 = tuple(v[i] + 0.5 * dt * a2[i] for i in range(3))
        a3 = accel(t + 0.5 * dt, p3, v3)  # type: ignore[arg-type]
        p4 = tuple(p[i] + dt * v3[i] for i in range(3))
        v4 = tuple(v[i] + dt * a3[i] for i in range(3))
        a4 = accel(t + dt, p4, v4)  # type: ignore[arg-type]
        p = tuple(p[i] + dt / 6.0 * (v[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]) for i in range(3))  # type: ignore[assignment]
        v = tuple(v[i] + dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]) for i in range(3))  # type: ignore[assignment]
        t += dt
        out.append((t, p, v))
    return out


@dataclass
class LagPlant:
    """Double integrator behind a first-order lag, exact zero-order-hold discretisation per step."""

    pos: list[float]
    vel: list[float]
    tau_s: float = 0.1
    acc: list[float] | None = None

    def step(self, u: Vec3, dt: float) -> None:
        if self.acc is None:
            self.acc = [0.0, 0.0, 0.0]
        tau = self.tau_s
        if tau <= 0.0:
            for i in range(3):
                self.pos[i] += dt * self.vel[i] + 0.5 * dt * dt * u[i]
                self.vel[i] += dt * u[i]
                self.acc[i] = u[i]
            return
        ex = math.exp(-dt / tau)
        for i in range(3):
            d = self.acc[i] - u[i]
            self.pos[i] += self.vel[i] * dt + 0.5 * u[i] * dt * dt + d * tau * (dt - tau * (1.0 - ex))
            self.vel[i] += u[i] * dt + d * tau * (1.0 - ex)
            self.acc[i] = u[i] + d * ex

    @property
    def state(self) -> VehicleState:
        return VehicleState((self.pos[0], self.pos[1], self.pos[2]), (self.vel[0], self.vel[1], self.vel[2]))


Log = list[tuple[float, Vec3, Vec3, ControlOutput]]


def simulate_lagged(
    control: Callable[[float, VehicleState], ControlOutput],
    p0: Vec3,
    t_end: float,
    v0: Vec3 = (0.0, 0.0, 0.0),
    dt: float = 0.01,
    tau_s: float = 0.1,
) -> Log:
    """Outer loop at 1/dt with ZOH into the lagged double integrator; returns [(t, p, v, output)]."""
    plant = LagPlant(list(p0), list(v0), tau_s)
    log: Log = []
    for k in range(round(t_end / dt) + 1):
        t = k * dt
        s = plant.state
        out = control(t, s)
        log.append((t, s.pos_enu_m, s.vel_enu_m_s, out))
        plant.step(out.acc_enu_m_s2, dt)
    return log


def settle_time(samples: Sequence[tuple[float, float]], threshold: float) -> float | None:
    """Last time the error was ≥ threshold (None if it never was)."""
    last = None
    for t, e in samples:
        if e >= threshold:
            last = t
    return last


@dataclass(frozen=True)
class S2Metrics:
    clearance_m: float
    start_s: float
    back_10cm_s: float | None
    back_5cm_s: float | None
    back_2cm_s: float | None
    max_dev_m: float


def s2_metrics(log: Log, circle: CircleReference, center: Vec3, radius: float,
               t0: float = 8.0, t1: float = 28.0) -> S2Metrics:
    """§6.2 metrics: clearance to the surface over [t0, t1]; durations from the first |e| > 10 cm."""
    win = [(t, p) for t, p, _, _ in log if t0 <= t <= t1]
    errs = [(t, math.dist(p, circle.at(t).pos_enu_m)) for t, p in win]
    clearance = min(math.dist(p, center) - radius for _, p in win)
    start = next(t for t, e in errs if e > 0.1)

    def dur(thr: float) -> float | None:
        last = settle_time(errs, thr)
        return None if last is None or last > t1 - 0.5 else last - start

    return S2Metrics(clearance, start, dur(0.1), dur(0.05), dur(0.02), max(e for _, e in errs))


# Gains with limits far away: the pure design model of §2 (property 1 needs an unsaturated CLF; §2.2's
# gains keep the sampled states' commands inside the 85° cone).
WIDE = replace(ClbfGains.circle(), k1=0.6, k2=1.5, tilt_max_rad=math.radians(85.0), acc_z_max_m_s2=1e3,
               acc_z_min_m_s2=-0.999 * G_M_S2)

coord = st.floats(-8.0, 8.0, allow_nan=False)
vel = st.floats(-2.0, 2.0, allow_nan=False)
vec_p = st.tuples(coord, coord, coord)
vec_v = st.tuples(vel, vel, vel)


# --------------------------------------------------------------------------------------------------
# §7 property 1: CLF decrease


@settings(max_examples=20, deadline=None)
@given(p0=vec_p, v0=vec_v, goal=vec_p)
def test_clf_decreases_monotonically(p0: Vec3, v0: Vec3, goal: Vec3) -> None:
    ref = HoldReference(goal).at(0.0)

    def accel(t: float, p: Vec3, v: Vec3) -> Vec3:
        return clbf_step(VehicleState(p, v), ref, gains=WIDE).acc_enu_m_s2

    traj = rk4_feedback(accel, p0, v0, 6.0, 0.004)
    vs = [lyapunov_value(VehicleState(p, v), ref, WIDE) for _, p, v in traj]
    assume(vs[0] > 1e-6)
    for a, b in itertools.pairwise(vs):
        assert b <= a * (1.0 + 1e-9) + 1e-15
    assert vs[-1] < vs[0]


@settings(max_examples=30, deadline=None)
@given(p=vec_p, v=vec_v, goal=vec_p, rv=vec_v)
def test_certificate_vdot_matches_design_model(p: Vec3, v: Vec3, goal: Vec3, rv: Vec3) -> None:
    ref = Reference(goal, rv, (0.1, -0.2, 0.05))
    out = clbf_step(VehicleState(p, v), ref, gains=WIDE)
    c = out.certificate
    assert not c.saturated
    assert c.lyapunov_v == pytest.approx(lyapunov_value(VehicleState(p, v), ref, WIDE))
    assert c.lyapunov_v_dot == pytest.approx(c.lyapunov_v_dot_clf, rel=1e-9, abs=1e-9)
    assert c.lyapunov_v_dot < 0.0 or c.lyapunov_v < 1e-12
    # Finite difference of V along the design model confirms V̇.
    h = 1e-6
    a = out.acc_enu_m_s2
    r2 = Reference(tuple(goal[i] + h * rv[i] + 0.5 * h * h * ref.acc_enu_m_s2[i] for i in range(3)),  # type: ignore[arg-type]
                   tuple(rv[i] + h * ref.acc_enu_m_s2[i] for i in range(3)), ref.acc_enu_m_s2)  # type: ignore[arg-type]
    s2 = VehicleState(tuple(p[i] + h * v[i] + 0.5 * h * h * a[i] for i in range(3)),  # type: ignore[arg-type]
                      tuple(v[i] + h * a[i] for i in range(3)))  # type: ignore[arg-type]
    fd = (lyapunov_value(s2, r2, WIDE) - c.lyapunov_v) / h
    assert fd == pytest.approx(c.lyapunov_v_dot, rel=1e-3, abs=1e-4)


# --------------------------------------------------------------------------------------------------
# §7 property 2: barrier invariance from safe starts, reference through the sphere


@settings(max_examples=30, deadline=None)
@given(
    center=vec_p,
    radius=st.floats(0.3, 2.0),
    p0=vec_p,
    v0=vec_v,
    direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    speed=st.floats(0.3, 1.5),
    bypass=st.booleans(),
)
def test_barrier_invariance(center: Vec3, radius: float, p0: Vec3, v0: Vec3, direction: Vec3,
                            speed: float, bypass: bool) -> None:
    dn = norm(direction)
    assume(dn > 0.2)
    u = tuple(x / dn for x in direction)
    gains = ClbfGains.circle(bypass=bypass)
    sphere = Sphere(center, radius)
    # Reference line through the centre, reaching it at t = 3 s.
    start = tuple(center[i] - 3.0 * speed * u[i] for i in range(3))

    def ref_at(t: float) -> Reference:
        return Reference(tuple(start[i] + t * speed * u[i] for i in range(3)),  # type: ignore[arg-type]
                         tuple(speed * x for x in u))  # type: ignore[arg-type]

    row0 = barrier_rows(VehicleState(p0, v0), (sphere,), gains=gains)[0]
    assume(row0.h_m > 0.05 and row0.beta_m_s >= 0.0)
    budget_ok = True

    def accel(t: float, p: Vec3, v: Vec3) -> Vec3:
        nonlocal budget_ok
        out = clbf_step(VehicleState(p, v), ref_at(t), (sphere,), (), gains)
        budget_ok &= not out.certificate.budget_exceeded
        return out.acc_enu_m_s2

    traj = rk4_feedback(accel, p0, v0, 7.0, 0.005)
    hmin = min(math.dist(p, center) - radius - gains.margin_m for _, p, _ in traj)
    assert budget_ok, "sample outside the theorem's budget condition"
    assert hmin >= -1e-3


def test_barrier_holds_with_default_limits_and_fast_approach() -> None:
    """Head-on at 2 m/s into a sphere on the reference line: saturation keeps the barrier row."""
    gains = ClbfGains.circle(bypass=False)
    sphere = Sphere((5.0, 0.0, 10.0), 1.0)

    def accel(t: float, p: Vec3, v: Vec3) -> Vec3:
        ref = Reference((t * 1.5, 0.0, 10.0), (1.5, 0.0, 0.0))
        return clbf_step(VehicleState(p, v), ref, (sphere,), (), gains).acc_enu_m_s2

    traj = rk4_feedback(accel, (0.0, 0.0, 10.0), (2.0, 0.0, 0.0), 8.0, 0.005)
    assert min(math.dist(p, sphere.center_enu_m) - 1.2 for _, p, _ in traj) >= -1e-3


# --------------------------------------------------------------------------------------------------
# §7 property 3: reciprocal split


@settings(max_examples=100, deadline=None)
@given(pi=vec_p, pj=vec_p, vi=vec_v, vj=vec_v)
def test_reciprocal_rows_sum_to_pairwise_row(pi: Vec3, pj: Vec3, vi: Vec3, vj: Vec3) -> None:
    assume(math.dist(pi, pj) > 1e-3)
    g = ClbfGains.circle()
    ri = barrier_rows(VehicleState(pi, vi), (), (Neighbour(pj, vj),), g)[0]
    rj = barrier_rows(VehicleState(pj, vj), (), (Neighbour(pi, vi),), g)[0]
    assert ri.kind is RowKind.AGENT and rj.kind is RowKind.AGENT
    for a, b in zip(ri.normal, rj.normal, strict=True):
        assert a == pytest.approx(-b, abs=1e-12)
    # Full pairwise row: a non-reciprocal neighbour with ā = 0 gives b̃_ij.
    full = barrier_rows(VehicleState(pi, vi), (), (Neighbour(pj, vj, reciprocal=False),), g)[0]
    assert ri.bound_m_s2 + rj.bound_m_s2 == pytest.approx(full.bound_m_s2, rel=1e-9, abs=1e-9)
    assert ri.h_m == pytest.approx(rj.h_m) and ri.beta_m_s == pytest.approx(rj.beta_m_s)
    # Hence any a_i, a_j meeting both halves meets n_ijᵀ(a_i − a_j) ≥ b̃_ij.
    ai = tuple(ri.bound_m_s2 * x for x in ri.normal)
    aj = tuple(rj.bound_m_s2 * x for x in rj.normal)
    rel = tuple(ai[k] - aj[k] for k in range(3))
    assert dot(ri.normal, rel) >= full.bound_m_s2 - 1e-9 * (1 + abs(full.bound_m_s2))  # type: ignore[arg-type]


def test_non_cooperating_mover_adds_acceleration_bound() -> None:
    g = ClbfGains.circle()
    s = VehicleState((0.0, 0.0, 10.0), (1.0, 0.0, 0.0))
    base = barrier_rows(s, (Sphere((3.0, 0.0, 10.0), 0.5, (-1.0, 0.0, 0.0)),), (), g)[0]
    robust = barrier_rows(s, (Sphere((3.0, 0.0, 10.0), 0.5, (-1.0, 0.0, 0.0), 0.7),), (), g)[0]
    assert robust.bound_m_s2 == pytest.approx(base.bound_m_s2 + 0.7)


# --------------------------------------------------------------------------------------------------
# §7 property 4: switch bounds and derivative


@settings(max_examples=300, deadline=None)
@given(c=st.floats(-50.0, 50.0), eps=st.floats(1e-3, 1.0))
def test_softplus_switch_bounds(c: float, eps: float) -> None:
    lam = softplus_switch(c, eps)
    lo = max(c, 0.0)
    assert lo <= lam <= lo + eps * math.log(2.0) + 1e-12
    h = 1e-6 * max(1.0, eps)
    fd = (softplus_switch(c + h, eps) - softplus_switch(c - h, eps)) / (2 * h)
    assert fd == pytest.approx(switch_gain(c, eps), abs=1e-5)
    assert switch_gain(c, eps) == pytest.approx(0.5 * (1.0 + math.tanh(c / (2.0 * eps))))


# --------------------------------------------------------------------------------------------------
# §7 property 5: closed form = QP for one row as ε → 0; QP correctness for 2–4 rows


@settings(max_examples=100, deadline=None)
@given(p=vec_p, v=vec_v, center=vec_p, goal=vec_p, eps=st.sampled_from([0.3, 0.05, 1e-3, 1e-5]))
def test_single_row_closed_form_matches_qp(p: Vec3, v: Vec3, center: Vec3, goal: Vec3, eps: float) -> None:
    assume(math.dist(p, center) > 0.1)
    g = replace(WIDE, eps_m_s2=eps, bypass=replace(WIDE.bypass, enabled=False))
    s = VehicleState(p, v)
    sphere = Sphere(center, 0.05)
    ref = HoldReference(goal).at(0.0)
    soft = clbf_step(s, ref, (sphere,), (), g)
    assume(not soft.certificate.saturated)
    row = barrier_rows(s, (sphere,), (), g)[0]
    qp = solve_qp(soft.acc_nominal_enu_m_s2, [row.normal], [row.bound_m_s2])
    assert qp.feasible
    diff = math.dist(soft.acc_enu_m_s2, qp.acc_enu_m_s2)
    assert diff <= eps * math.log(2.0) + 1e-9
    hard = filtered_step(s, ref, soft.acc_nominal_enu_m_s2, (sphere,), (), g, hard_switch=True)
    if not hard.certificate.saturated:
        assert math.dist(hard.acc_enu_m_s2, qp.acc_enu_m_s2) <= 1e-9 * (1 + norm(qp.acc_enu_m_s2))


def _hildreth(a0: Vec3, normals: Sequence[Vec3], bounds: Sequence[float], iters: int = 20000) -> Vec3:
    """Independent reference: Hildreth's dual coordinate ascent for min |a − a0|², Nᵀa ≥ b."""
    mu = [0.0] * len(normals)
    a = list(a0)
    for _ in range(iters):
        for j, n in enumerate(normals):
            viol = bounds[j] - (n[0] * a[0] + n[1] * a[1] + n[2] * a[2])
            step = max(-mu[j], viol / dot(n, n))
            mu[j] += step
            for k in range(3):
                a[k] += step * n[k]
    return (a[0], a[1], a[2])


unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda x: norm(x) > 0.2).map(
    lambda x: (x[0] / norm(x), x[1] / norm(x), x[2] / norm(x))
)


@settings(max_examples=60, deadline=None)
@given(a0=vec_v, rows=st.lists(st.tuples(unit, st.floats(-3.0, 3.0)), min_size=2, max_size=4))
def test_qp_kkt_and_matches_independent_solver(a0: Vec3, rows: list[tuple[Vec3, float]]) -> None:
    normals = [n for n, _ in rows]
    bounds = [b for _, b in rows]
    # Keep only feasible instances: a point satisfying all rows with slack (found by the reference).
    ref = _hildreth(a0, normals, bounds)
    assume(all(dot(n, ref) >= b - 1e-6 for n, b in rows))
    res = solve_qp(a0, normals, bounds)
    assert res.feasible
    a = res.acc_enu_m_s2
    # KKT: primal feasibility, dual feasibility, stationarity, complementary slackness.
    for (n, b), mu in zip(rows, res.multipliers, strict=True):
        assert dot(n, a) >= b - 1e-7
        assert mu >= 0.0
        assert mu * (dot(n, a) - b) == pytest.approx(0.0, abs=1e-7)
    recon = tuple(a0[k] + sum(mu * n[k] for (n, _), mu in zip(rows, res.multipliers, strict=True)) for k in range(3))
    assert math.dist(recon, a) <= 1e-9 * (1 + norm(a))
    assert math.dist(a, ref) <= 1e-4 * (1 + norm(a))


def test_qp_reports_infeasible_rows() -> None:
    res = solve_qp((0.0, 0.0, 0.0), [(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)], [1.0, 1.0])
    assert not res.feasible


def test_qp_path_between_two_obstacles() -> None:
    """Vehicle in a wedge between two spheres with obtuse normals, nominal pushing into both.

    n1 = (0.8, 0.6, 0), n2 = (−0.8, 0.6, 0) (n1ᵀn2 = −0.28), h = 0.1 m, v = 0, so b = −γ1γ2 h = −0.6;
    a_nom = (0, −3, 0) violates both; the softplus sum would still violate them, the QP gives
    μ = 1.2/0.72 on both and a = (0, −1, 0).
    """
    g = ClbfGains.circle(bypass=False)
    obs = (Sphere((-0.64, -0.48, 10.0), 0.5), Sphere((0.64, -0.48, 10.0), 0.5))
    s = VehicleState((0.0, 0.0, 10.0))
    out = filtered_step(s, Reference((0.0, 0.0, 10.0)), (0.0, -3.0, 0.0), obs, (), g, hard_switch=False)
    c = out.certificate
    assert c.qp_used and c.qp_feasible and c.rows_hold
    assert c.active == (True, True)
    assert out.acc_enu_m_s2 == pytest.approx((0.0, -1.0, 0.0), abs=1e-9)
    # Non-obtuse pair: the softplus sum is exact, no QP.
    obs2 = (Sphere((-0.64, -0.48, 10.0), 0.5), Sphere((-0.48, -0.64, 10.0), 0.5))
    out2 = filtered_step(s, Reference((0.0, 0.0, 10.0)), (0.0, -3.0, 0.0), obs2, (), g, hard_switch=False)
    assert not out2.certificate.qp_used and out2.certificate.rows_hold


# --------------------------------------------------------------------------------------------------
# Saturation and certificate


@settings(max_examples=100, deadline=None)
@given(p=vec_p, v=st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(-6, 6)), goal=vec_p,
       center=vec_p, radius=st.floats(0.3, 2.0))
def test_output_always_achievable_and_rows_hold_within_budget(p: Vec3, v: Vec3, goal: Vec3, center: Vec3,
                                                              radius: float) -> None:
    g = ClbfGains.circle()
    out = clbf_step(VehicleState(p, v), HoldReference(goal).at(0.0), (Sphere(center, radius),), (), g)
    assert achievable(out.acc_enu_m_s2, g)
    c = out.certificate
    if not c.budget_exceeded and c.active[0]:
        assert c.residual_m_s2[0] >= -1e-9 * (1 + abs(c.bound_m_s2[0]))
    assert len(c.h_m) == len(c.beta_m_s) == len(c.conflict_m_s2) == len(c.active) == 1


def test_certificate_contents_for_all_row_kinds() -> None:
    g = ClbfGains.circle()
    fence = Geofence((0.0, 0.0, 0.0), radius_m=20.0, alt_max_m=15.0, alt_min_m=1.0)
    s = VehicleState((2.0, 1.0, 10.0), (1.0, 0.0, 0.0))
    out = clbf_step(s, Reference((3.0, 1.0, 10.0)), (Sphere((5.0, 1.0, 10.0), 0.5),),
                    (Neighbour((2.0, 4.0, 10.0), (0.0, -1.0, 0.0), drone_id=7),), g, fence)
    c = out.certificate
    assert c.row_kinds == (RowKind.SPHERE, RowKind.AGENT, RowKind.CEILING, RowKind.FLOOR, RowKind.CYLINDER)
    assert c.h_m[2] == pytest.approx(5.0) and c.h_m[3] == pytest.approx(9.0)
    assert c.h_m[4] == pytest.approx(20.0 - math.hypot(2.0, 1.0))
    assert c.rows_hold and c.min_h_m == min(c.h_m)
    rows: tuple[BarrierRow, ...] = barrier_rows(s, (Sphere((5.0, 1.0, 10.0), 0.5),), (), g, fence)
    assert [r.kind for r in rows] == [RowKind.SPHERE, RowKind.CEILING, RowKind.FLOOR, RowKind.CYLINDER]
    assert out.yaw_rad == 0.0


def test_gains_presets_and_validation() -> None:
    g = ClbfGains.circle()
    assert g.acc_budget_m_s2 == pytest.approx(5.63, abs=0.01)
    assert ClbfGains.circle(mass_kg=1.0).acc_budget_m_s2 == pytest.approx(5.63, abs=0.01)
    assert g.cruise_speed_m_s == pytest.approx(1.87, abs=1e-3)  # (1.2 + 1/2.0)·1.1: the circle preset
    w = ClbfGains.waypoint()
    assert w.cruise_speed_m_s == pytest.approx(3.04, abs=1e-2)
    assert w.gamma1 * w.cruise_speed_m_s <= w.acc_budget_m_s2
    assert not g.with_bypass(False).bypass.enabled
    with pytest.raises(ValueError):
        ClbfGains(k1=0.0)
    with pytest.raises(ValueError):
        ClbfGains(tilt_max_rad=2.0)
    with pytest.raises(ValueError):
        Sphere((0.0, 0.0, 0.0), -1.0)


@settings(max_examples=100, deadline=None)
@given(a=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5)), yaw=st.floats(-math.pi, math.pi))
def test_attitude_setpoint_round_trip(a: Vec3, yaw: float) -> None:
    roll, pitch, thrust = attitude_setpoint(a, yaw)
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # R = Rz(ψ)Ry(θ)Rx(φ); R e3 = third column.
    re3 = (cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr)
    f = (a[0], a[1], a[2] + G_M_S2)
    for k in range(3):
        assert thrust * re3[k] == pytest.approx(f[k], abs=1e-9)


# --------------------------------------------------------------------------------------------------
# Geofence, agents


def test_geofence_rows_keep_vehicle_inside() -> None:
    g = ClbfGains.circle()
    fence = Geofence((0.0, 0.0, 0.0), radius_m=6.0, alt_max_m=12.0)
    target = Reference((15.0, 5.0, 20.0))  # outside both the cylinder and the ceiling

    def ctrl(t: float, s: VehicleState) -> ControlOutput:
        return clbf_step(s, target, (), (), g, fence)

    log = simulate_lagged(ctrl, (0.0, 0.0, 10.0), 20.0, tau_s=0.0)
    assert max(p[2] for _, p, _, _ in log) <= 12.0 + 1e-3
    assert max(math.hypot(p[0], p[1]) for _, p, _, _ in log) <= 6.0 + 1e-3
    final = log[-1][1]
    assert math.hypot(final[0], final[1]) > 5.8 and final[2] > 11.8  # pressed against the fence


def _swap(offset: float, bypass: bool, t_end: float = 20.0) -> tuple[float, float, float]:
    """Head-on swap at 10 m with a lateral offset; returns (min separation, final errors)."""
    g = ClbfGains.waypoint(bypass=bypass)
    p1, p2 = (-10.0, 0.5 * offset, 10.0), (10.0, -0.5 * offset, 10.0)
    c1, c2 = ClbfController(g), ClbfController(g)
    c1.set_mission(0.0, VehicleState(p1), HoldReference(p2))
    c2.set_mission(0.0, VehicleState(p2), HoldReference(p1))
    a, b = LagPlant(list(p1), [0.0] * 3, 0.0), LagPlant(list(p2), [0.0] * 3, 0.0)
    dmin = math.inf
    dt = 0.01
    for k in range(round(t_end / dt)):
        t = k * dt
        sa, sb = a.state, b.state
        oa = c1.step(t, sa, (), (Neighbour(sb.pos_enu_m, sb.vel_enu_m_s, 2),))
        ob = c2.step(t, sb, (), (Neighbour(sa.pos_enu_m, sa.vel_enu_m_s, 1),))
        a.step(oa.acc_enu_m_s2, dt)
        b.step(ob.acc_enu_m_s2, dt)
        dmin = min(dmin, math.dist(a.pos, b.pos))
    return dmin, math.dist(a.pos, p2), math.dist(b.pos, p1)


@pytest.mark.parametrize("offset", [0.2, 0.0])
def test_agent_head_on_swap_safe_and_reaches_goals(offset: float) -> None:
    dmin, e1, e2 = _swap(offset, bypass=True)
    assert dmin >= 1.0 - 1e-3
    assert e1 < 0.05 and e2 < 0.05


def test_agent_symmetric_swap_without_bypass_is_at_least_safe() -> None:
    dmin, _, _ = _swap(0.0, bypass=False, t_end=12.0)
    assert dmin >= 1.0 - 1e-3


def _pass_a_landing_neighbour(reciprocal: bool, acc_bound_m_s2: float) -> float:
    """Soak seed 1064 in miniature: drone A flies along y = 0 at 10 m; from t = 4 s neighbour B, 1 m off
    the path, starts an autopilot LAND with a 2.2 m/s drift towards the path, which LAND only brakes
    (3.5 m/s²), while descending at 0.7 m/s. B never avoids. Returns the closest approach, m."""
    g = replace(ClbfGains.waypoint(), agent_separation_m=1.5)
    p0 = (-10.0, 0.0, 10.0)
    ctrl = ClbfController(g)
    ctrl.set_mission(0.0, VehicleState(p0), HoldReference((10.0, 0.0, 10.0)))
    a = LagPlant(list(p0), [0.0] * 3, 0.1)
    drift_m_s, brake_m_s2, dt = 2.2, 3.5, 0.01
    dmin = math.inf
    for k in range(1200):
        t = k * dt
        s = max(0.0, t - 4.0)
        u = min(s, drift_m_s / brake_m_s2)
        b_pos = (0.0, -1.0 + drift_m_s * u - 0.5 * brake_m_s2 * u * u, 10.0 - 0.7 * s)
        b_vel = (0.0, drift_m_s - brake_m_s2 * u if s > 0.0 else 0.0, -0.7 if s > 0.0 else 0.0)
        b = Neighbour(b_pos, b_vel, 2, reciprocal=reciprocal, acc_bound_m_s2=acc_bound_m_s2)
        a.step(ctrl.step(t, a.state, (), (b,)).acc_enu_m_s2, dt)
        dmin = min(dmin, math.dist(a.pos, b_pos))
    assert math.dist(a.pos, (10.0, 0.0, 10.0)) < 0.05  # and it still gets there
    return dmin


def test_a_neighbour_that_does_not_avoid_gets_the_whole_separation() -> None:
    # Taken for a reciprocal drone, the landing neighbour is expected to do half, does none: 1.30 m.
    assert _pass_a_landing_neighbour(reciprocal=True, acc_bound_m_s2=0.0) < 1.4
    # Full responsibility with the margin for its acceleration (fleet_app.NON_AVOIDING_ACC_M_S2).
    assert _pass_a_landing_neighbour(reciprocal=False, acc_bound_m_s2=1.5) >= 1.5 + 0.2


# --------------------------------------------------------------------------------------------------
# Scenarios S1/S2 on the lagged double integrator (τ = 0.1 s)


def _circle_run(gains: ClbfGains, obstacles: Sequence[Sphere]) -> Log:
    ctrl = ClbfController(gains)
    circle = CircleReference.s1()
    ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 5.0)), circle)
    return simulate_lagged(lambda t, s: ctrl.step(t, s, obstacles), (0.0, 0.0, 5.0), 30.0)


def test_s1_convergence_and_steady_rms() -> None:
    log = _circle_run(ClbfGains.circle(), ())
    circle = CircleReference.s1()
    errs = [(t, math.dist(p, circle.at(t).pos_enu_m)) for t, p, _, _ in log]
    t2 = settle_time(errs, 0.02)
    assert t2 is not None and t2 < 8.0
    rms = math.sqrt(statistics.fmean(e * e for t, e in errs if t > 15.0))
    assert rms < 0.01
    assert max(norm(o.acc_enu_m_s2) for *_, o in log) < 5.0


S2_SPHERE = Sphere((-5.0, 0.0, 10.0), 0.5)


def test_s2_bypass_is_safe_and_returns_within_3s() -> None:
    m = s2_metrics(_circle_run(ClbfGains.circle(), (S2_SPHERE,)), CircleReference.s1(),
                   S2_SPHERE.center_enu_m, 0.5)
    assert m.clearance_m >= 0.2
    assert m.back_10cm_s is not None and m.back_10cm_s <= 3.0


def test_s2_without_bypass_is_safe_but_slower() -> None:
    m = s2_metrics(_circle_run(ClbfGains.circle(bypass=False), (S2_SPHERE,)), CircleReference.s1(),
                   S2_SPHERE.center_enu_m, 0.5)
    assert m.clearance_m >= 0.2
    assert m.back_10cm_s is not None and m.back_10cm_s > 3.5  # the braking-only behaviour of §8


@pytest.mark.parametrize("seed", range(4))
def test_monte_carlo_spheres_on_the_circle_stay_safe(seed: int) -> None:
    """§7 item 8 on the design model: seeded spheres on or near the circle, lagged plant."""
    import random

    rng = random.Random(seed)
    th = rng.uniform(0.0, 2.0 * math.pi)
    rr = 5.0 + rng.uniform(-0.5, 0.5)
    sphere = Sphere((rr * math.cos(th), rr * math.sin(th), 10.0 + rng.uniform(-0.3, 0.3)), rng.uniform(0.3, 1.2))
    log = _circle_run(ClbfGains.circle(), (sphere,))
    hmin = min(o.certificate.h_m[0] for t, *_, o in log if t > 0.0)
    assert hmin >= -0.02  # lag is outside the theorem; δ = 0.2 m absorbs it
    assert min(math.dist(p, sphere.center_enu_m) - sphere.radius_m for _, p, _, _ in log) >= 0.18
