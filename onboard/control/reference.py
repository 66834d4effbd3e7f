"""Reference generators for the outer loop: circle, hold, and a governed waypoint route.

Theory of operation
-------------------
Every generator produces a :class:`Reference` (p_r, ṗ_r, p̈_r, ψ_d) in local ENU, the input of the
backstepping CLF (control.md §2.1), which uses ṗ_r in the virtual velocity and p̈_r as feed-forward.

* :class:`CircleReference` and :class:`HoldReference` are pure functions of time (S1/S2, §6.1–6.2).
* :class:`WaypointRoute` is a route *specification* (waypoints + :class:`RouteParams`);
  :class:`RouteTracker` flies it as a time-parameterised path:

  - **Geometry.** The polyline start → w1 → … → wn with each interior corner replaced by a circular fillet
    tangent to both legs, sized so the path passes within ``corner_cut_m`` of the waypoint (fly-through,
    below the 0.5 m "reached" radius of §6.3). Position and direction are continuous (C¹ path), so
    ṗ_r has no jumps at corners.
  - **Speed profile.** The reference moves along the path at ``cruise_m_s``, limited on each fillet to
    √(a_lat·R) (so the feed-forward stays inside the acceleration budget) and ramped with tangential
    acceleration ``acc_tan_m_s2``: braking before a slow fillet, a full stop at the last waypoint (and at a
    180° reversal), rate-limited acceleration after a start or a corner.
  - **Waiting (progress governor).** The progress rate is ṡ = g(|p − p_r|)·v_profile(s), rate-limited by
    ``acc_tan_m_s2``, with g = 1 while the tracking error is below ``lag_free_m``, a smoothstep down to
    g = 0 at ``lag_stop_m``. So when the vehicle falls behind, e.g. while a barrier brakes it around an
    obstacle or another drone, the reference slows and finally waits instead of running away. A runaway
    reference would make the bounded-gradient CLF chase it at its relative cruise speed
    (k1 + 1/k2)·L on top of the route speed, i.e. faster than the budget the barrier theorem of §3.4
    assumed (v̄), and would cut the corners of the route. Choice: the governor acts on the full error
    norm (not only the along-track deficit) because a lateral detour also means the vehicle is "behind".
    The rate limit keeps ṗ_r continuous; its p̈_r is the actual (piecewise-constant) s̈ plus the fillet's
    centripetal term, so the feed-forward is consistent with the reference actually produced.
  - **Replacement.** :meth:`RouteTracker.replace` restarts a new route from the vehicle's current
    position with the current speed along the first leg, so a re-auction mid-flight causes no jump.

Trackers keep state (progress s, ṡ, last time) but never read a clock: time comes in as ``t_s``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from onboard.control.geometry import ZERO3, Vec3, dot, norm, normalize, sub, vec3


@dataclass(frozen=True, slots=True)
class Reference:
    """Reference for the outer loop (control.md §2.1): p_r, ṗ_r, p̈_r in local ENU, and the yaw setpoint.

    Parameters
    ----------
    pos_enu_m
        Reference position p_r, m.
    vel_enu_m_s
        Reference velocity ṗ_r, m/s.
    acc_enu_m_s2
        Reference acceleration p̈_r, m/s² (feed-forward).
    yaw_rad
        Yaw setpoint ψ_d, rad, ENU convention (0 = facing east, counter-clockwise positive).
    """

    pos_enu_m: Vec3
    vel_enu_m_s: Vec3 = ZERO3
    acc_enu_m_s2: Vec3 = ZERO3
    yaw_rad: float = 0.0


class ReferenceSource(Protocol):
    """Anything that produces a reference at time ``t_s`` given the vehicle position."""

    def sample(self, t_s: float, pos_enu_m: Vec3) -> Reference:
        """Return the reference at time ``t_s`` (s); ``pos_enu_m`` (m) is the vehicle position."""
        ...


@dataclass(frozen=True, slots=True)
class CircleReference:
    """Horizontal circle p_r(t) = c + r(cos θ, sin θ, 0), θ = 2π t/T + φ0 (scenarios S1/S2, §6.1).

    Parameters
    ----------
    center_enu_m
        Circle centre, local ENU, m.
    radius_m
        Radius r, m (> 0).
    period_s
        Period T, s; positive flies counter-clockwise seen from above, negative clockwise.
    phase_rad
        Phase φ0 at t = 0, rad.
    yaw_rad
        Constant yaw setpoint, rad.
    """

    center_enu_m: Vec3
    radius_m: float
    period_s: float
    phase_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if not self.radius_m > 0.0:
            raise ValueError(f"circle radius must be > 0, got {self.radius_m}")
        if self.period_s == 0.0 or not math.isfinite(self.period_s):
            raise ValueError(f"circle period must be finite and non-zero, got {self.period_s}")

    @classmethod
    def s1(cls) -> CircleReference:
        """Scenarios S1/S2: centre (0, 0, 10), radius 5 m, period 20 s, phase 0."""
        return cls((0.0, 0.0, 10.0), 5.0, 20.0)

    def at(self, t_s: float) -> Reference:
        """Return the reference at time ``t_s`` (s): analytic position, velocity and acceleration."""
        w = 2.0 * math.pi / self.period_s
        th = w * t_s + self.phase_rad
        c, s = math.cos(th), math.sin(th)
        r = self.radius_m
        cx, cy, cz = self.center_enu_m
        rw = r * w
        rw2 = r * w * w
        return Reference(
            (cx + r * c, cy + r * s, cz), (-rw * s, rw * c, 0.0), (-rw2 * c, -rw2 * s, 0.0), self.yaw_rad
        )

    def sample(self, t_s: float, pos_enu_m: Vec3) -> Reference:
        """Return :meth:`at` (the circle does not wait for the vehicle; S1/S2 metrics are against it)."""
        return self.at(t_s)


@dataclass(frozen=True, slots=True)
class HoldReference:
    """Regulation to a fixed point: p_r = const, ṗ_r = p̈_r = 0.

    Parameters
    ----------
    pos_enu_m
        Hold position, local ENU, m.
    yaw_rad
        Yaw setpoint, rad.
    """

    pos_enu_m: Vec3
    yaw_rad: float = 0.0

    def at(self, t_s: float) -> Reference:
        """Return the constant reference (``t_s`` is ignored)."""
        return Reference(self.pos_enu_m, ZERO3, ZERO3, self.yaw_rad)

    def sample(self, t_s: float, pos_enu_m: Vec3) -> Reference:
        """Return the constant reference."""
        return Reference(self.pos_enu_m, ZERO3, ZERO3, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class RouteParams:
    """How a waypoint route is flown (see the module docstring).

    Parameters
    ----------
    cruise_m_s
        Path speed on straight legs, m/s (S3: 3.04 m/s, the waypoint gains' CLF cruise).
    corner_cut_m
        Largest distance by which a fillet passes an interior waypoint, m (keep below the 0.5 m reached
        radius minus the tracking error).
    acc_lat_max_m_s2
        Centripetal limit on fillets, m/s²; the fillet speed is √(a_lat·R).
    acc_tan_m_s2
        Along-path acceleration of the reference, m/s² (profile braking is planned at 0.8 of it; the
        governor may brake at up to twice it).
    lag_free_m
        Tracking error below which the reference runs at full profile speed, m.
    lag_stop_m
        Tracking error at which the reference waits, m.
    yaw_rad
        Yaw setpoint along the route, rad.
    """

    cruise_m_s: float = 3.04
    corner_cut_m: float = 0.3
    acc_lat_max_m_s2: float = 2.5
    acc_tan_m_s2: float = 1.5
    lag_free_m: float = 1.0
    lag_stop_m: float = 3.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("cruise_m_s", "corner_cut_m", "acc_lat_max_m_s2", "acc_tan_m_s2", "lag_free_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"RouteParams.{name} must be > 0, got {getattr(self, name)}")
        if not self.lag_stop_m > self.lag_free_m:
            raise ValueError(f"lag_stop_m {self.lag_stop_m} must exceed lag_free_m {self.lag_free_m}")


@dataclass(frozen=True, slots=True)
class WaypointRoute:
    """A route specification: fly through ``waypoints`` in order (the last one is a stop).

    The start point is not part of the specification: a tracker starts the route from wherever the
    vehicle is when the route is (re)assigned.
    """

    waypoints_enu_m: tuple[Vec3, ...]
    params: RouteParams = RouteParams()

    def __post_init__(self) -> None:
        if not self.waypoints_enu_m:
            raise ValueError("a route needs at least one waypoint")


Mission = CircleReference | HoldReference | WaypointRoute
"""What a controller is asked to do (see ``onboard.control.clbf.Controller.set_mission``)."""


# --------------------------------------------------------------------------------------------------
# Route geometry: lines and circular fillets, parameterised by arc length s.

_CREEP_M_S = 0.05
_BRAKE_FRACTION = 0.8  # braking ramps are planned at 0.8·a_t so the rate-limited tracker can follow them


@dataclass(frozen=True, slots=True)
class _Piece:
    """A line (radius 0) or a circular arc of the path, starting at arc length ``s0_m``.

    Line: p(σ) = start + σ·u. Arc: centre C = start + R·n̂, p(θ) = C + R(−cos θ n̂ + sin θ u), θ = σ/R.
    """

    s0_m: float
    length_m: float
    start_enu_m: Vec3
    u: Vec3
    n_hat: Vec3
    radius_m: float

    def point(self, sigma_m: float) -> tuple[Vec3, Vec3, Vec3]:
        """Return position (m), unit tangent and curvature vector (1/m) at local arc length ``sigma_m``."""
        sx, sy, sz = self.start_enu_m
        ux, uy, uz = self.u
        if self.radius_m == 0.0:
            return (sx + sigma_m * ux, sy + sigma_m * uy, sz + sigma_m * uz), self.u, ZERO3
        r = self.radius_m
        nx, ny, nz = self.n_hat
        th = sigma_m / r
        c, s = math.cos(th), math.sin(th)
        # p = start + R n̂ + R(−cos θ n̂ + sin θ u) = start + R((1 − cos θ) n̂ + sin θ u)
        pos = (
            sx + r * ((1.0 - c) * nx + s * ux),
            sy + r * ((1.0 - c) * ny + s * uy),
            sz + r * ((1.0 - c) * nz + s * uz),
        )
        tangent = (s * nx + c * ux, s * ny + c * uy, s * nz + c * uz)
        curv = ((c * nx - s * ux) / r, (c * ny - s * uy) / r, (c * nz - s * uz) / r)
        return pos, tangent, curv


@dataclass(frozen=True, slots=True)
class _SpeedLimit:
    """Speed limit ``v_m_s`` on the arc-length interval [s_a, s_b]."""

    s_a_m: float
    s_b_m: float
    v_m_s: float


@dataclass(frozen=True, slots=True)
class RoutePath:
    """The geometric path of a route from a start point: fillet-blended polyline plus speed limits.

    Build it with :meth:`build`; :class:`RouteTracker` does that for you.
    """

    pieces: tuple[_Piece, ...]
    limits: tuple[_SpeedLimit, ...]
    waypoint_s_m: tuple[float, ...]
    length_m: float
    end_enu_m: Vec3
    params: RouteParams

    @classmethod
    def build(cls, start_enu_m: Vec3, route: WaypointRoute) -> RoutePath:
        """Build the path start → waypoints with circular fillets at interior corners.

        Parameters
        ----------
        start_enu_m
            Start point, local ENU, m (the vehicle position at assignment).
        route
            Waypoints and parameters.
        """
        prm = route.params
        raw = [vec3(start_enu_m), *(vec3(w) for w in route.waypoints_enu_m)]
        # Drop repeated points but remember which input waypoint each kept point stands for.
        pts: list[Vec3] = [raw[0]]
        owner: list[list[int]] = [[]]
        for i, w in enumerate(raw[1:]):
            if norm(sub(w, pts[-1])) < 1e-6:
                owner[-1].append(i)
            else:
                pts.append(w)
                owner.append([i])
        n_wp = len(route.waypoints_enu_m)
        if len(pts) == 1:
            return cls((), (), tuple(0.0 for _ in range(n_wp)), 0.0, pts[0], prm)

        dirs = [normalize(sub(pts[k + 1], pts[k])) for k in range(len(pts) - 1)]
        lens = [norm(sub(pts[k + 1], pts[k])) for k in range(len(pts) - 1)]
        # Per interior point k (1..n-2): tangent length d_t, radius R, deflection phi.
        fillets: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
        for k in range(1, len(pts) - 1):
            u_in, u_out = dirs[k - 1], dirs[k]
            phi = math.acos(max(-1.0, min(1.0, dot(u_in, u_out))))
            if phi < 1e-4 or phi > math.pi - 1e-3:
                fillets.append((0.0, 0.0, phi))
                continue
            radius = prm.corner_cut_m / (1.0 / math.cos(0.5 * phi) - 1.0)
            d_t = radius * math.tan(0.5 * phi)
            d_max = 0.5 * min(lens[k - 1], lens[k])
            if d_t > d_max:
                d_t = d_max
                radius = d_t / math.tan(0.5 * phi)
            fillets.append((d_t, radius, phi))
        fillets.append((0.0, 0.0, 0.0))

        pieces: list[_Piece] = []
        limits: list[_SpeedLimit] = []
        point_s: list[float] = [0.0]
        s = 0.0
        for k in range(len(pts) - 1):
            u = dirs[k]
            d_start = fillets[k][0]
            d_end = fillets[k + 1][0]
            a = (pts[k][0] + d_start * u[0], pts[k][1] + d_start * u[1], pts[k][2] + d_start * u[2])
            seg = lens[k] - d_start - d_end
            if seg > 1e-9:
                pieces.append(_Piece(s, seg, a, u, ZERO3, 0.0))
                s += seg
            k1 = k + 1
            if k1 < len(pts) - 1:
                d_t, radius, phi = fillets[k1]
                if radius > 0.0:
                    u_out = dirs[k1]
                    perp = (u_out[0] - dot(u_out, u) * u[0], u_out[1] - dot(u_out, u) * u[1],
                            u_out[2] - dot(u_out, u) * u[2])
                    t_in = (pts[k1][0] - d_t * u[0], pts[k1][1] - d_t * u[1], pts[k1][2] - d_t * u[2])
                    arc_len = radius * phi
                    pieces.append(_Piece(s, arc_len, t_in, u, normalize(perp), radius))
                    v_lim = min(prm.cruise_m_s, math.sqrt(prm.acc_lat_max_m_s2 * radius))
                    limits.append(_SpeedLimit(s, s + arc_len, v_lim))
                    point_s.append(s + 0.5 * arc_len)
                    s += arc_len
                else:
                    point_s.append(s)
                    if phi > 1.0:  # a reversal (straight-through corners have phi ~ 0): stop there
                        limits.append(_SpeedLimit(s, s, 0.0))
            else:
                point_s.append(s)
        limits.append(_SpeedLimit(s, s, 0.0))  # stop at the last waypoint

        wp_s = [0.0] * n_wp
        for kept, idxs in enumerate(owner):
            for i in idxs:
                wp_s[i] = point_s[kept]
        return cls(tuple(pieces), tuple(limits), tuple(wp_s), s, pts[-1], prm)

    def point(self, s_m: float) -> tuple[Vec3, Vec3, Vec3]:
        """Return position (m), unit tangent and curvature vector (1/m) at arc length ``s_m``."""
        if not self.pieces:
            return self.end_enu_m, (1.0, 0.0, 0.0), ZERO3
        if s_m >= self.length_m:
            last = self.pieces[-1]
            pos, tangent, _ = last.point(last.length_m)
            return pos, tangent, ZERO3
        starts = [p.s0_m for p in self.pieces]
        i = max(0, bisect.bisect_right(starts, s_m) - 1)
        piece = self.pieces[i]
        return piece.point(max(0.0, s_m - piece.s0_m))

    def speed_limit(self, s_m: float) -> float:
        """Profile speed at ``s_m`` (m/s): cruise, the fillet limits ahead with braking ramps, the end stop.

        Limits behind ``s_m`` are not needed: the tracker rate-limits its acceleration anyway.
        """
        prm = self.params
        v2 = prm.cruise_m_s * prm.cruise_m_s
        two_a = 2.0 * _BRAKE_FRACTION * prm.acc_tan_m_s2
        for lim in self.limits[:-1]:
            if lim.s_b_m < s_m:
                continue
            dist = lim.s_a_m - s_m if lim.s_a_m > s_m else 0.0
            cand = lim.v_m_s * lim.v_m_s + two_a * dist
            if cand < v2:
                v2 = cand
        # A creep floor lets the reference pass an interior stop point (a reversal). The final stop has
        # no floor: its ramp reaches 0 at the end, and the tracker clamps s there (last step ≤ 2·a·dt).
        v_end2 = two_a * max(self.length_m - s_m, 0.0)
        return min(max(math.sqrt(v2), _CREEP_M_S), math.sqrt(v_end2))


class RouteTracker:
    """Flies a :class:`WaypointRoute` as a governed, time-parameterised reference (module docstring).

    Parameters
    ----------
    route
        The route to fly.
    t_s
        Time of assignment, s.
    pos_enu_m
        Vehicle position at assignment (start of the path), local ENU, m.
    vel_enu_m_s
        Vehicle velocity at assignment, m/s; its component along the first leg (clipped to
        [0, cruise]) is the initial path speed.
    """

    __slots__ = ("_acc_tan", "_path", "_s", "_sdot", "_t")

    def __init__(self, route: WaypointRoute, t_s: float, pos_enu_m: Vec3, vel_enu_m_s: Vec3 = ZERO3) -> None:
        self._path = RoutePath.build(pos_enu_m, route)
        self._s = 0.0
        self._sdot = 0.0
        self._t = t_s
        self._acc_tan = 0.0
        self._init_speed(vel_enu_m_s)

    def _init_speed(self, vel_enu_m_s: Vec3) -> None:
        if self._path.pieces:
            _, tangent, _ = self._path.point(0.0)
            v0 = dot(vec3(vel_enu_m_s), tangent)
            self._sdot = min(max(v0, 0.0), self._path.speed_limit(0.0))

    def replace(self, route: WaypointRoute, t_s: float, pos_enu_m: Vec3, vel_enu_m_s: Vec3 = ZERO3) -> None:
        """Replace the route mid-flight, starting from the current vehicle position and speed."""
        self._path = RoutePath.build(pos_enu_m, route)
        self._s = 0.0
        self._sdot = 0.0
        self._t = t_s
        self._acc_tan = 0.0
        self._init_speed(vel_enu_m_s)

    @property
    def path(self) -> RoutePath:
        """The current path geometry."""
        return self._path

    @property
    def progress_m(self) -> float:
        """Arc length flown by the reference, m."""
        return self._s

    @property
    def finished(self) -> bool:
        """True once the reference has stopped at the last waypoint."""
        return self._s >= self._path.length_m and self._sdot == 0.0

    @property
    def next_waypoint_index(self) -> int:
        """Index of the first waypoint the reference has not yet passed (len(waypoints) when finished)."""
        return bisect.bisect_right(self._path.waypoint_s_m, self._s - 1e-9) if not self.finished else len(
            self._path.waypoint_s_m
        )

    def governor(self, lag_m: float) -> float:
        """Progress factor g ∈ [0, 1] for tracking error ``lag_m`` (m): 1 below lag_free, 0 above lag_stop."""
        prm = self._path.params
        if lag_m <= prm.lag_free_m:
            return 1.0
        if lag_m >= prm.lag_stop_m:
            return 0.0
        x = (lag_m - prm.lag_free_m) / (prm.lag_stop_m - prm.lag_free_m)
        return 1.0 - x * x * (3.0 - 2.0 * x)

    def sample(self, t_s: float, pos_enu_m: Vec3, bend_enu_m: Vec3 = ZERO3) -> Reference:
        """Advance the reference to ``t_s`` (s) given the vehicle position ``pos_enu_m`` (m) and return it.

        ``bend_enu_m`` (m) is an offset the controller deliberately adds to the reference (the CLBF
        bypass); the governor measures the tracking error against p_r + bend, so a planned detour
        does not count as falling behind.

        Raises
        ------
        ValueError
            If time goes backwards.
        """
        path = self._path
        prm = path.params
        dt = t_s - self._t
        if dt < 0.0:
            raise ValueError(f"time went backwards: {t_s} < {self._t}")
        if dt > 0.0 and path.pieces:
            dt = min(dt, 0.2)  # a long gap (pause) must not teleport the reference
            p_now, _, _ = path.point(self._s)
            g = self.governor(
                math.dist(pos_enu_m, (p_now[0] + bend_enu_m[0], p_now[1] + bend_enu_m[1], p_now[2] + bend_enu_m[2]))
            )
            target = g * path.speed_limit(self._s)
            dv = prm.acc_tan_m_s2 * dt
            # Accelerate at ≤ a_t; brake at ≤ 2·a_t (profile ramps need 0.8·a_t, the rest serves the
            # governor when the vehicle falls behind).
            sdot_new = min(max(target, self._sdot - 2.0 * dv), self._sdot + dv)
            s_new = self._s + 0.5 * (self._sdot + sdot_new) * dt
            if s_new >= path.length_m:
                # Arrive: the final ramp has braked to ≤ 1.6·a_t·dt, so the last step only drops a few
                # cm/s; report no tangential acceleration rather than that one-step spike.
                s_new = path.length_m
                sdot_new = 0.0
                self._acc_tan = 0.0
            else:
                self._acc_tan = (sdot_new - self._sdot) / dt
            self._s, self._sdot = s_new, sdot_new
            self._t = t_s
        elif dt > 0.0:
            self._t = t_s
        pos, tangent, curv = path.point(self._s)
        sd = self._sdot
        at = self._acc_tan if sd > 0.0 or self._s < path.length_m else 0.0
        sd2 = sd * sd
        vel = (sd * tangent[0], sd * tangent[1], sd * tangent[2])
        acc = (at * tangent[0] + sd2 * curv[0], at * tangent[1] + sd2 * curv[1], at * tangent[2] + sd2 * curv[2])
        return Reference(pos, vel, acc, prm.yaw_rad)


def hold_here(pos_enu_m: Sequence[float], yaw_rad: float = 0.0) -> HoldReference:
    """Return a :class:`HoldReference` at ``pos_enu_m`` (m), converting any 3-sequence."""
    return HoldReference(vec3(pos_enu_m), yaw_rad)
