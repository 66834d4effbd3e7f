"""The state the controller flies on: the autopilot's velocity made consistent with its own position.

Pure control core (no I/O, no clock): samples come in as arguments.

Why
---
The CLBF's design model is ṗ = v: the velocity it damps with must be the derivative of the position it
tracks. The real autopilots' estimates are not consistent in that sense. Measured over S1 on the real SITL
builds (LOCAL_POSITION_NED, position change against the integral of the reported velocity, docs/results.md):
ArduCopter's velocity is 1.7 cm/s off in east and north, steadily; PX4 SIH's (EKF2 fusing a noisy GPS) by up
to 10 cm/s horizontally and 12 cm/s vertically, drifting. A PD-like loop settles where the position error
balances the velocity bias, e = (k_d/k_p)·b: with ArduCopter it held the vehicle 1.6 cm off in a fixed
direction for the whole circle, about all of S1's error there.

A complementary filter keeps the reported velocity's fast part and takes its slow part from the position:

    b̂ ← b̂ + (Δt/τ)·(v̄_rep − Δp/Δt − b̂),   v = v_rep − b̂,

with v̄_rep the mean of the reported velocities at both ends of Δt (the trapezoid rule, so a steady
acceleration leaves no bias).

Over times shorter than τ the controller damps with the autopilot's velocity (smooth, no
differentiation noise); over longer times the velocity is the position's derivative, so the loop settles
on the position. On skybid's own vehicles b ≈ 0 and nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.control.geometry import Vec3

__all__ = ["ConsistentVelocity", "VelocityFilterParams", "predict"]


@dataclass(frozen=True, slots=True)
class VelocityFilterParams:
    """Tuning of :class:`ConsistentVelocity`.

    Parameters
    ----------
    time_constant_s
        τ, over which the velocity is made the position's derivative, s.
    max_bias_m_s
        Bound on each axis of b̂, m/s: a larger inconsistency is not an estimator's bias (a position reset).
    max_gap_s
        Samples further apart than this are not differenced (a gap, a new sortie).
    enabled
        False: the reported velocity as is.
    """

    time_constant_s: float = 2.0
    max_bias_m_s: float = 0.5
    max_gap_s: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        if not (self.time_constant_s > 0.0 and self.max_bias_m_s >= 0.0 and self.max_gap_s > 0.0):
            raise ValueError("time_constant_s and max_gap_s must be > 0, max_bias_m_s >= 0")


class ConsistentVelocity:
    """Velocity bias estimator (module docstring). Call :meth:`velocity` once per sample, in time order."""

    def __init__(self, params: VelocityFilterParams | None = None) -> None:
        self.params = params if params is not None else VelocityFilterParams()
        self._t_s: float | None = None
        self._pos: Vec3 = (0.0, 0.0, 0.0)
        self._vel: Vec3 = (0.0, 0.0, 0.0)
        self._bias: Vec3 = (0.0, 0.0, 0.0)

    @property
    def bias_m_s(self) -> Vec3:
        """b̂, the reported velocity minus the position's derivative (ENU), m/s."""
        return self._bias

    def velocity(self, t_s: float, pos_enu_m: Vec3, vel_enu_m_s: Vec3) -> Vec3:
        """The velocity to control with (ENU, m/s) for the sample at ``t_s``."""
        p = self.params
        if not p.enabled:
            return vel_enu_m_s
        prev = self._t_s
        if prev is not None and t_s <= prev:
            return _sub(vel_enu_m_s, self._bias)  # a repeated or older sample: no new information
        if prev is not None and t_s - prev <= p.max_gap_s:
            dt = t_s - prev
            k = min(1.0, dt / p.time_constant_s)
            lim = p.max_bias_m_s
            self._bias = tuple(  # type: ignore[assignment]
                max(-lim, min(lim, b + k * (0.5 * (v + v0) - (x - x0) / dt - b)))
                for b, v, v0, x, x0 in zip(self._bias, vel_enu_m_s, self._vel, pos_enu_m, self._pos, strict=True))
        self._t_s = t_s
        self._pos = pos_enu_m
        self._vel = vel_enu_m_s
        return _sub(vel_enu_m_s, self._bias)


def _sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def predict(pos_enu_m: Vec3, vel_enu_m_s: Vec3, acc_enu_m_s2: Vec3, horizon_s: float) -> tuple[Vec3, Vec3]:
    """Position and velocity ``horizon_s`` ahead under a constant acceleration (ENU).

    Why: an acceleration setpoint takes effect only after the autopilot's response lag (its attitude loop
    and input shaping: about 0.1 s on ArduCopter, 40 ms on skybid's vehicles, measured; docs/results.md).
    The controller acts on where the vehicle will be when its command takes effect, with the acceleration
    already commanded until then, so the lag does not make the loop overshoot: on ArduCopter, S2's return
    to the circle after the sphere took 5.1 s without the prediction and 2.0 s with it.
    """
    h = horizon_s
    p = (pos_enu_m[0] + h * (vel_enu_m_s[0] + 0.5 * h * acc_enu_m_s2[0]),
         pos_enu_m[1] + h * (vel_enu_m_s[1] + 0.5 * h * acc_enu_m_s2[1]),
         pos_enu_m[2] + h * (vel_enu_m_s[2] + 0.5 * h * acc_enu_m_s2[2]))
    v = (vel_enu_m_s[0] + h * acc_enu_m_s2[0], vel_enu_m_s[1] + h * acc_enu_m_s2[1],
         vel_enu_m_s[2] + h * acc_enu_m_s2[2])
    return p, v
