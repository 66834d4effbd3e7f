"""Backstepping CLBF outer loop: CLF + barrier rows + tanh/softplus switch + small QP + saturation.

Pure control core (no I/O, no clock): state, reference and time come in as arguments, a
:class:`~onboard.control.certificate.ControlOutput` (acceleration command, local ENU, z up, m/s²; yaw
setpoint; safety certificate) comes out. Equations refer to ``shared/design/control.md``. This module
assembles the step and puts it behind the :class:`Controller` interface; each part, with its theory of
operation, lives in its own module.

Theory of operation
-------------------
One step, :func:`clbf_step`, in this order (§2.4 "saturate a_clf, apply the barrier, then the
prioritised saturation"):

0. **Reference bypass** (optional, :class:`~onboard.control.gains.BypassParams`; not in the paper;
   :mod:`onboard.control.bypass`): the reference is bent around each predicted conflict before the CLF
   sees it, so the CLF tracks a path that already goes around and the barrier rarely has to brake.
1. **CLF** (§2.1, :mod:`onboard.control.clf`): a_clf with V̇ = −k1|σ|² − k2|z|² on the design model
   ṗ = v, v̇ = a, clipped to the achievable set A (tilt ≤ θ_max, a_z ∈ [a_z,min, a_z,max];
   :mod:`onboard.control.saturation`).
2. **Barrier rows** (§3.1–3.2, :mod:`onboard.control.barriers`): for spheres, agents and geofence
   planes/cylinder, h_j (≥ 0 safe), β_j = ḣ_j + γ1 h_j, and the row n_jᵀa ≥ b_j.
3. **Switch** (§3.3, :mod:`onboard.control.switch`): c_j = b_j − n_jᵀa_nom, a = a_nom + Σ_j λ(c_j) n_j
   with the softplus λ(c) = ε ln(1 + e^{c/ε}), whose derivative is the paper's tanh switch.
4. **Exact QP** (§3.3, :mod:`onboard.control.qp`) when two contributing normals are obtuse *and* the sum
   actually violates a row: min |a − a_nom|² s.t. n_jᵀa ≥ b_j by active-set enumeration, no solver.
5. **Prioritised saturation** (§3.4, :mod:`onboard.control.saturation`): if a ∉ A, keep the normal
   component of the most conflicting active row and shrink the tangential part as little as needed.

Steps 3–5 and the certificate (:mod:`onboard.control.certificate`) are
:func:`~onboard.control.switch.filter_nominal`; :func:`filtered_step` applies them to an external
nominal (PID-BF, §5.1).

Safety argument (with the bypass)
---------------------------------
The invariance lemma of §3.1 needs only n_jᵀa(t) ≥ b_j(t) for the command actually applied, whatever the
nominal: with h_j(0) ≥ 0 and β_j(0) ≥ 0 it gives β_j ≥ 0, then h_j ≥ 0. Steps 3–4 enforce every row for
*any* a_nom (exactly for one row or non-obtuse rows, by λ(c) ≥ max(c, 0); by the QP otherwise), and step 5
keeps the most conflicting row under the budget condition of §3.4, max b_j ≤ γ1·v̄ + ā_j ≤ r_A, a
condition on the barrier demand, not on the nominal. The bypass changes only the reference, hence only
a_nom, before the filter; the filter is always applied last, so the bypass cannot break safety. It enters
the budget only through v̄: the bent reference is faster than p_r by at most |δ̇| (S2 with the plateau bump:
2.15 vs 1.57 m/s), which must be counted in v̄ when choosing γ1 ≤ r_A/v̄. Liveness: δ is compactly
supported along the path (|s| < s0 + L_r; as in :mod:`onboard.control.bypass`), so once an obstacle is
more than s0 + L_r behind, δ = 0
and V with respect to the original reference resumes V̇ = −k1|σ|² − k2|z|² < 0; during the encounter the
bend and the barrier correction are bounded, transient inputs (ISS, §3.3). The bypass is a heuristic, not
a planner: several obstacles just add their bends, and the barrier remains the guarantee. Not covered (as
in §3.4): sampling and estimation error (use the margin δ).

What is actually sent (the real autopilots)
-------------------------------------------
The lemma holds for the acceleration the vehicle *executes*, so the runners put an execution stage
(:mod:`onboard.control.execution`) around this step: (1) the velocity is made the derivative of the
position it is certified against (:mod:`onboard.control.estimate`; the autopilots' estimates are not
consistent, ArduCopter's by 1.7 cm/s); (2) the step is taken for the state predicted over the autopilot's
response lag, with the acceleration already commanded until then, so the certified command is the one in
force when it takes effect (the lag of §3.4's "inner loop", 0.1 s on the real autopilots); (3) where the
autopilot executes the setpoint open-loop (PX4), an observer cancels what it does not execute (drag), so
executed ≈ certified up to the observer's error; where it closes its own loop on the setpoint
(ArduCopter), that loop does it. The autopilot must also be able to follow the command: ArduCopter's
input shaping limits its rate of change to ``PSC_JERK_XY`` (the launcher sets the maximum, 20 m/s³). What
remains uncertified is the residual of (2) and (3), bounded but not zero: the margin δ covers it.

Performance: the hot path is float arithmetic on tuples (one numpy ufunc on a 3-vector costs about as
much as the whole CLF); the parts are module-level functions called directly, so the split into
modules adds no per-step indirection. See ``bench/bench_clbf.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from onboard.control.barriers import raw_rows
from onboard.control.bypass import bend_reference
from onboard.control.certificate import ControlOutput
from onboard.control.clf import clf_terms
from onboard.control.gains import ClbfGains, Neighbour, VehicleState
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
from onboard.control.saturation import clip_to_achievable
from onboard.control.switch import filter_nominal

__all__ = ["ClbfController", "Controller", "clbf_step", "filtered_step", "next_source", "reference_source"]


_DEFAULT_GAINS = ClbfGains()


def clbf_step(
    state: VehicleState,
    ref: Reference,
    obstacles: Sequence[Sphere] = (),
    neighbours: Sequence[Neighbour] = (),
    gains: ClbfGains = _DEFAULT_GAINS,
    fence: Geofence | None = None,
) -> ControlOutput:
    """One CLBF outer-loop step (module docstring, steps 0–5).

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
        ref, bent = bend_reference(ref, px, py, pz, obstacles, neighbours, gains)
    clf = clf_terms(state, ref, gains)
    ax, ay, az, _ = clip_to_achievable(clf[0], clf[1], clf[2], gains)
    rows = raw_rows(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, gains)
    return filter_nominal(ref, clf, (ax, ay, az), rows, gains, False, bent)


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
    clf = clf_terms(state, ref, gains)
    an = acc_nominal_enu_m_s2
    ax, ay, az, _ = clip_to_achievable(an[0], an[1], an[2], gains)
    px, py, pz = state.pos_enu_m
    vx, vy, vz = state.vel_enu_m_s
    rows = raw_rows(px, py, pz, vx, vy, vz, obstacles, neighbours, fence, gains)
    return filter_nominal(ref, clf, (ax, ay, az), rows, gains, hard_switch, False)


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
