"""Benchmark of one CLBF outer-loop step (onboard/control/clbf.py) and the design-model scenario numbers.

Usage (from the repository root)::

    .venv/bin/python bench/bench_clbf.py              # step timings
    .venv/bin/python bench/bench_clbf.py --scenarios  # + S1/S2/S3/agents on the lagged double integrator

Targets: ≤ 30 µs per step with 1 constraint, ≤ 100 µs with 20. Timings are the best of several repeats
(µs per call). Besides the shipped float/tuple implementation it times two alternatives of the *same*
core (CLF + sphere rows + softplus sum + clip, no bypass/QP/certificate) and checks they agree with it:
numpy vectorised over the rows, and a numba ``njit`` kernel called from Python.
"""

from __future__ import annotations

import argparse
import itertools
import math
import random
import statistics
import sys
import timeit
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onboard.control.baselines import PidBfController, make_controller
from onboard.control.certificate import ControlOutput
from onboard.control.clbf import Controller, clbf_step
from onboard.control.gains import G_M_S2, ClbfGains, Neighbour, VehicleState
from onboard.control.geometry import Sphere
from onboard.control.reference import CircleReference, WaypointRoute


def best_us(fn: Callable[[], object], number: int = 400, repeat: int = 9) -> float:
    """Best-of-``repeat`` time per call, µs."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def make_obstacles(n: int, seed: int = 1) -> tuple[Sphere, ...]:
    """The S2 sphere plus n − 1 random spheres around it (most rows inactive, as in a real scene)."""
    rng = random.Random(seed)
    obs = [Sphere((-5.0, 0.0, 10.0), 0.5)]
    for _ in range(n - 1):
        obs.append(Sphere((-5.0 + rng.uniform(-6, 6), rng.uniform(-6, 6), 10.0 + rng.uniform(-3, 3)),
                          rng.uniform(0.3, 1.0)))
    return tuple(obs)


# --------------------------------------------------------------------------------------------------
# Alternative implementations of the core (for comparison only)


def numpy_core(p: np.ndarray, v: np.ndarray, rp: np.ndarray, rv: np.ndarray, ra: np.ndarray,
               centers: np.ndarray, rho: np.ndarray, g: ClbfGains) -> np.ndarray:
    """CLF + sphere rows + softplus sum + tilt/vertical clip, numpy, vectorised over rows."""
    k1, k2, ll = g.k1, g.k2, g.length_scale_m
    e = p - rp
    ev = v - rv
    s = 1.0 / math.sqrt(1.0 + float(e @ e) / (ll * ll))
    sig = s * e
    z = ev + k1 * sig
    dsig = s * ev - (s ** 3 / (ll * ll)) * float(e @ ev) * e
    a = ra - k1 * dsig - sig - k2 * z
    lim_z = np.clip(a[2], g.acc_z_min_m_s2, g.acc_z_max_m_s2)
    lim = (G_M_S2 + lim_z) * math.tan(g.tilt_max_rad)
    r = math.hypot(a[0], a[1])
    if r > lim:
        a = np.array([a[0] * lim / r, a[1] * lim / r, lim_z])
    else:
        a = np.array([a[0], a[1], lim_z])
    d = p - centers
    ell = np.sqrt(np.einsum("ij,ij->i", d, d))
    n = d / ell[:, None]
    hd = n @ v
    h = ell - rho
    kappa = (float(v @ v) - hd * hd) / ell
    b = -kappa - (g.gamma1 + g.gamma2) * hd - g.gamma1 * g.gamma2 * h
    c = b - n @ a
    eps = g.eps_m_s2
    lam = np.where(c < -20 * eps, 0.0, np.logaddexp(0.0, c / eps) * eps)
    out: np.ndarray = a + lam @ n
    return out


def make_numba_core() -> Callable[..., np.ndarray] | None:
    """The same core as an njit kernel, or None if numba is unavailable."""
    try:
        from numba import njit
    except ImportError:
        return None

    @njit(cache=False)
    def core(p, v, rp, rv, ra, centers, rho, prm):  # type: ignore[no-untyped-def]
        k1, k2, ll, g1, g2, eps = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
        zmin, zmax, tant = prm[6], prm[7], prm[8]
        out = np.empty(3)
        e0, e1, e2 = p[0] - rp[0], p[1] - rp[1], p[2] - rp[2]
        w0, w1, w2 = v[0] - rv[0], v[1] - rv[1], v[2] - rv[2]
        s = 1.0 / math.sqrt(1.0 + (e0 * e0 + e1 * e1 + e2 * e2) / (ll * ll))
        c3 = s * s * s / (ll * ll) * (e0 * w0 + e1 * w1 + e2 * w2)
        a0 = ra[0] - k1 * (s * w0 - c3 * e0) - s * e0 - k2 * (w0 + k1 * s * e0)
        a1 = ra[1] - k1 * (s * w1 - c3 * e1) - s * e1 - k2 * (w1 + k1 * s * e1)
        a2 = ra[2] - k1 * (s * w2 - c3 * e2) - s * e2 - k2 * (w2 + k1 * s * e2)
        a2 = min(max(a2, zmin), zmax)
        lim = (9.81 + a2) * tant
        r = math.sqrt(a0 * a0 + a1 * a1)
        if r > lim:
            a0, a1 = a0 * lim / r, a1 * lim / r
        sx, sy, sz = 0.0, 0.0, 0.0
        vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        for j in range(centers.shape[0]):
            d0, d1, d2 = p[0] - centers[j, 0], p[1] - centers[j, 1], p[2] - centers[j, 2]
            ell = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            n0, n1, n2 = d0 / ell, d1 / ell, d2 / ell
            hd = n0 * v[0] + n1 * v[1] + n2 * v[2]
            h = ell - rho[j]
            b = -(vv - hd * hd) / ell - (g1 + g2) * hd - g1 * g2 * h
            c = b - (n0 * a0 + n1 * a1 + n2 * a2)
            if c < -20.0 * eps:
                continue
            x = c / eps
            lam = c + eps * math.log1p(math.exp(-x)) if x > 0 else eps * math.log1p(math.exp(x))
            sx += lam * n0
            sy += lam * n1
            sz += lam * n2
        out[0], out[1], out[2] = a0 + sx, a1 + sy, a2 + sz
        return out

    return core


def bench_steps() -> None:
    circle = CircleReference.s1()
    ref = circle.at(9.5)  # half a second before the reference reaches the S2 sphere
    state = VehicleState((-4.85, 1.45, 10.0), (0.45, -1.5, 0.0))
    g = ClbfGains.circle()
    g_nb = g.with_bypass(False)
    print("one clbf_step (float/tuple implementation, shipped), µs per call")
    print(f"{'constraints':>12} {'bypass on':>10} {'bypass off':>11} {'rows active':>12}")
    for n in (1, 5, 20):
        obs = make_obstacles(n)
        t_on = best_us(partial(clbf_step, state, ref, obs, (), g))
        t_off = best_us(partial(clbf_step, state, ref, obs, (), g_nb))
        act = sum(clbf_step(state, ref, obs, (), g).certificate.active)
        print(f"{n:>12} {t_on:>10.1f} {t_off:>11.1f} {act:>12}")
    nbs = tuple(Neighbour((-5.0 + i, 3.0, 10.0), (0.0, -1.0, 0.0), i) for i in range(4))
    obs5 = make_obstacles(16)
    print(f"16 spheres + 4 neighbours, bypass on: {best_us(partial(clbf_step, state, ref, obs5, nbs, g)):.1f} µs")

    print("\nalternatives of the same core (CLF + sphere rows + softplus + clip; no bypass/QP/certificate)")
    t0 = timeit.default_timer()
    core_nb = make_numba_core()
    if core_nb is not None:
        p0 = np.zeros(3)
        core_nb(p0 + 1.0, p0, p0, p0, p0, np.ones((1, 3)) * 5.0, np.ones(1), np.ones(9))
        print(f"(numba JIT compile of the kernel: {timeit.default_timer() - t0:.2f} s at first call)")
    prm = np.array([g.k1, g.k2, g.length_scale_m, g.gamma1, g.gamma2, g.eps_m_s2, g.acc_z_min_m_s2,
                    g.acc_z_max_m_s2, math.tan(g.tilt_max_rad)])
    print(f"{'constraints':>12} {'float/tuple':>12} {'numpy':>8} {'numba kernel':>13} {'numba+conv':>11}")
    for n in (1, 5, 20):
        obs = make_obstacles(n)
        p, v = np.array(state.pos_enu_m), np.array(state.vel_enu_m_s)
        rp, rv, ra = np.array(ref.pos_enu_m), np.array(ref.vel_enu_m_s), np.array(ref.acc_enu_m_s2)
        centers = np.array([o.center_enu_m for o in obs])
        rho = np.array([o.radius_m + g.margin_m for o in obs])
        exact = clbf_step(state, ref, obs, (), g_nb)
        a_np = numpy_core(p, v, rp, rv, ra, centers, rho, g)
        skip = exact.certificate.qp_used or exact.certificate.saturated
        ok = skip or bool(np.allclose(a_np, exact.acc_enu_m_s2, atol=1e-9))
        t_float = best_us(partial(clbf_step, state, ref, obs, (), g_nb))
        t_np = best_us(partial(numpy_core, p, v, rp, rv, ra, centers, rho, g))
        line = f"{n:>12} {t_float:>12.1f} {t_np:>8.1f}"
        if core_nb is not None:
            a_nb = core_nb(p, v, rp, rv, ra, centers, rho, prm)
            ok = ok and (skip or bool(np.allclose(a_nb, exact.acc_enu_m_s2, atol=1e-9)))
            t_k = best_us(partial(core_nb, p, v, rp, rv, ra, centers, rho, prm))

            def with_conversion(obs: tuple[Sphere, ...] = obs) -> tuple[float, ...]:
                cs = np.array([o.center_enu_m for o in obs])
                rr = np.array([o.radius_m + g.margin_m for o in obs])
                out = core_nb(np.array(state.pos_enu_m), np.array(state.vel_enu_m_s), np.array(ref.pos_enu_m),
                              np.array(ref.vel_enu_m_s), np.array(ref.acc_enu_m_s2), cs, rr, prm)
                return tuple(out.tolist())

            t_kc = best_us(with_conversion)
            line += f" {t_k:>13.1f} {t_kc:>11.1f}"
        print(line + ("" if ok else "   MISMATCH"))
    print("(float/tuple column includes rows, certificate and dataclass construction; the numba kernel "
          "column excludes building arrays from the dataclasses, 'numba+conv' includes it)")

    pid = PidBfController(g)
    pid.set_mission(0.0, VehicleState((0.0, 0.0, 5.0)), circle)
    obs1 = make_obstacles(1)
    tick = itertools.count()

    def pid_step() -> object:
        return pid.step(0.01 * next(tick), state, obs1)

    print(f"\none PidBfController.step, 1 sphere: {best_us(pid_step):.1f} µs")


# --------------------------------------------------------------------------------------------------
# Scenario numbers on the lagged double integrator (τ = 0.1 s)


def _step_with(ctrl: Controller, obs: tuple[Sphere, ...], t: float, s: VehicleState) -> ControlOutput:
    return ctrl.step(t, s, obs)


def scenarios() -> None:
    from tests.unit.test_baselines import S3_OBS, S3_START, WPS
    from tests.unit.test_clbf import S2_SPHERE, _swap, s2_metrics, settle_time, simulate_lagged

    circle = CircleReference.s1()

    def run(name: str, gains: ClbfGains, obs: tuple[Sphere, ...], tau: float = 0.1):  # type: ignore[no-untyped-def]
        ctrl = make_controller(name, gains)
        ctrl.set_mission(0.0, VehicleState((0.0, 0.0, 5.0)), circle)
        return simulate_lagged(partial(_step_with, ctrl, obs), (0.0, 0.0, 5.0), 30.0, tau_s=tau)

    print("\nS1 (from (0,0,5) at rest), lagged double integrator τ = 0.1 s")
    for name in ("clbf", "pid-bf"):
        log = run(name, ClbfGains.circle(), ())
        errs = [(t, math.dist(p, circle.at(t).pos_enu_m)) for t, p, _, _ in log]
        conv = [settle_time(errs, x) for x in (0.1, 0.05, 0.02)]
        rms = math.sqrt(statistics.fmean(e * e for t, e in errs if t > 15.0))
        amax = max(math.hypot(*o.acc_enu_m_s2) for *_, o in log)
        print(f"  {name:7s} |e|<10/5/2 cm at {conv} s, steady RMS {rms * 1e3:.1f} mm, max|a| {amax:.2f} m/s²")

    print("S2 (sphere (-5,0,10) r 0.5, δ 0.2): clearance to surface, durations from first |e|>10 cm")
    for tau in (0.1, 0.0, 0.15):
        for label, name, gains in (("clbf+bypass", "clbf", ClbfGains.circle()),
                                   ("clbf", "clbf", ClbfGains.circle(bypass=False)),
                                   ("pid-bf", "pid-bf", ClbfGains.circle())):
            m = s2_metrics(run(name, gains, (S2_SPHERE,), tau), circle, S2_SPHERE.center_enu_m, 0.5)
            durs = "/".join("never" if d is None else f"{d:.2f}" for d in (m.back_10cm_s, m.back_5cm_s, m.back_2cm_s))
            print(f"  τ={tau:4.2f} {label:12s} clearance {m.clearance_m:.3f} m, start {m.start_s:.2f} s, "
                  f"back <10/5/2 cm after {durs} s, max dev {m.max_dev_m:.2f} m")
    phys = ClbfGains.circle()
    from dataclasses import replace

    phys = replace(phys, vehicle_radius_m=0.36, margin_m=0.1)
    for label, gains in (("clbf+bypass", phys), ("clbf", phys.with_bypass(False))):
        m = s2_metrics(run("clbf", gains, (S2_SPHERE,)), circle, S2_SPHERE.center_enu_m, 0.5)
        d10 = "never" if m.back_10cm_s is None else f"{m.back_10cm_s:.2f}"
        print(f"  physical radius ρ=0.96 {label:12s} clearance {m.clearance_m:.3f} m, back <10 cm after {d10} s")

    print("S3 Q1 legs (cruise 3.04 m/s): waypoint reach times (within 0.5 m)")
    for label, name, gains in (("clbf+bypass", "clbf", ClbfGains.waypoint()),
                               ("clbf", "clbf", ClbfGains.waypoint(bypass=False)),
                               ("pid-bf", "pid-bf", ClbfGains.waypoint()),
                               ("grid", "grid", ClbfGains.waypoint())):
        ctrl = make_controller(name, gains)
        ctrl.set_mission(0.0, VehicleState(S3_START), WaypointRoute(WPS), S3_OBS)
        log = simulate_lagged(partial(_step_with, ctrl, S3_OBS), S3_START, 60.0)
        reached: list[float] = []
        for t, p, _, _ in log:
            if len(reached) < len(WPS) and math.dist(p, WPS[len(reached)]) < 0.5:
                reached.append(t)
        t_end = reached[-1] if len(reached) == len(WPS) else 60.0
        length = sum(math.dist(a[1], b[1]) for a, b in itertools.pairwise(log) if a[0] < t_end)
        clr = min(math.dist(p, S3_OBS[0].center_enu_m) - 0.5 for _, p, _, _ in log)
        print(f"  {label:12s} reach {[round(x, 2) for x in reached]} s, path {length:.1f} m, clearance {clr:.2f} m")

    print("Agents: head-on swap at 10 m, hold references 20 m apart, no lag")
    for offset in (0.2, 0.0):
        for bypass in (True, False):
            dmin, e1, e2 = _swap(offset, bypass)
            print(f"  offset {offset:.1f} m bypass={bypass!s:5}: min separation {dmin:.3f} m (D_s 1.0), "
                  f"final errors {e1:.3f}/{e2:.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", action="store_true", help="also print the double-integrator scenario numbers")
    args = ap.parse_args(argv)
    bench_steps()
    if args.scenarios:
        scenarios()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
