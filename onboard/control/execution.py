"""Where the controller meets the autopilot: the state it controls and the acceleration it sends.

Pure control core (no I/O, no clock): times and velocities come in as arguments. :class:`Execution` is one
sortie's stage: the velocity made consistent with the position (``onboard.control.estimate``), the state
predicted over the autopilot's response lag, and the disturbance observer below.

Why
---
The CLBF certifies an acceleration for the design model ṗ = v, v̇ = a (``onboard.control.clbf``, "Safety
argument"). A real autopilot executes the acceleration setpoint through its own attitude loop and airframe:
PX4 SIH's linear body drag, ArduCopter's frame drag and thrust model, the hover-thrust estimate. Measured
on the real SITL builds (docs/results.md): PX4 SIH, which executes an acceleration-only setpoint
open-loop, drags the vehicle behind the circle (16 cm along-track on S1); ArduCopter told not to stabilise
its velocity (``GUID_OPTIONS`` bit 5) executed about 0.6 of the commanded horizontal acceleration. Neither
is the acceleration the barrier certified, so the certificate would prove nothing about the flight.

The observer estimates the part of the executed acceleration the command does not explain,

    d̂ ← d̂ + (Δt/τ)·(a_meas − a_model − d̂),   a_meas = Δv/Δt,   a_model = first-order lag of a_sent,

and sends a_sent = a_cert − d̂, so the executed acceleration is a_cert up to the observer error
(bounded by how fast d changes times τ, plus the velocity noise filtered over τ). It acts in the
horizontal plane only: the autopilots keep their own vertical loops. It must not be used where the
autopilot closes its own horizontal loop around the setpoint (ArduCopter's acceleration-only GUIDED
integrates it into position and velocity targets and stabilises on them): cancelling what that loop does
makes its targets drift and the two loops fight (measured: diverged). The mission runner chooses per
autopilot (``onboard.mission.circle.execution_params``). On skybid's own vehicles d ≈ 0 and it changes
little (S1 RMS 1.7 → 4.5 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from onboard.control.estimate import ConsistentVelocity, VelocityFilterParams, predict
from onboard.control.geometry import Vec3

__all__ = ["Execution", "ExecutionObserver", "ExecutionParams", "ObserverParams"]


@dataclass(frozen=True, slots=True)
class ObserverParams:
    """Tuning of :class:`ExecutionObserver`.

    Parameters
    ----------
    time_constant_s
        τ, the filter of the residual, s: longer is quieter but follows a changing d more slowly.
    lag_s
        The autopilot's acceleration response modelled as a first-order lag, s (0: immediate).
    max_m_s2
        Bound on |d̂| (horizontal), m/s²: a disturbance beyond it is not the airframe's to cancel
        (SIH's drag at S1's 1.57 m/s is about 0.5 m/s²).
    max_gap_s
        A sample gap longer than this restarts the measurement (a new sortie, a lost link).
    enabled
        False sends the certified acceleration unchanged (the design without the observer).
    """

    time_constant_s: float = 0.5
    lag_s: float = 0.05
    max_m_s2: float = 1.0
    max_gap_s: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        if not self.time_constant_s > 0.0:
            raise ValueError(f"time_constant_s must be > 0, got {self.time_constant_s}")
        if self.lag_s < 0.0 or self.max_m_s2 < 0.0 or not self.max_gap_s > 0.0:
            raise ValueError("lag_s and max_m_s2 must be >= 0 and max_gap_s > 0")


class ExecutionObserver:
    """Horizontal acceleration disturbance observer (module docstring).

    Call :meth:`command` once per sample, in time order, with the sample's time and velocity and the
    certified acceleration; it returns the acceleration to send.
    """

    def __init__(self, params: ObserverParams | None = None) -> None:
        self.params = params if params is not None else ObserverParams()
        self.reset()

    def reset(self) -> None:
        """Forget everything (before a new sortie: the airframe's state is not the last flight's)."""
        self._t_s: float | None = None
        self._vel: Vec3 = (0.0, 0.0, 0.0)
        self._sent: tuple[float, float] = (0.0, 0.0)
        self._model: tuple[float, float] = (0.0, 0.0)
        self._d: tuple[float, float] = (0.0, 0.0)

    @property
    def estimate_m_s2(self) -> tuple[float, float]:
        """d̂ (east, north), m/s²."""
        return self._d

    def command(self, t_s: float, vel_enu_m_s: Vec3, acc_cert_enu_m_s2: Vec3) -> Vec3:
        """The acceleration to send (ENU, m/s²) so that the vehicle executes ``acc_cert_enu_m_s2``."""
        p = self.params
        if not p.enabled:
            return acc_cert_enu_m_s2
        prev = self._t_s
        if prev is not None and 0.0 < t_s - prev <= p.max_gap_s:
            dt = t_s - prev
            # The autopilot executed the previous command (through its lag) over [prev, t_s].
            k_lag = 1.0 if p.lag_s == 0.0 else 1.0 - math.exp(-dt / p.lag_s)
            mx = self._model[0] + k_lag * (self._sent[0] - self._model[0])
            my = self._model[1] + k_lag * (self._sent[1] - self._model[1])
            self._model = (mx, my)
            rx = (vel_enu_m_s[0] - self._vel[0]) / dt - mx
            ry = (vel_enu_m_s[1] - self._vel[1]) / dt - my
            k = min(1.0, dt / p.time_constant_s)
            dx = self._d[0] + k * (rx - self._d[0])
            dy = self._d[1] + k * (ry - self._d[1])
            n = math.hypot(dx, dy)
            if n > p.max_m_s2:
                dx, dy = dx * p.max_m_s2 / n, dy * p.max_m_s2 / n
            self._d = (dx, dy)
        elif prev is None or t_s - prev > p.max_gap_s:
            # (Re)start: the vehicle is taken to execute what it was told until we know better.
            self._model = (acc_cert_enu_m_s2[0], acc_cert_enu_m_s2[1])
        if prev is None or t_s > prev:
            self._t_s = t_s
            self._vel = vel_enu_m_s
        ax, ay, az = acc_cert_enu_m_s2
        sent = (ax - self._d[0], ay - self._d[1])
        self._sent = sent
        return (sent[0], sent[1], az)


@dataclass(frozen=True, slots=True)
class ExecutionParams:
    """How the controller meets an autopilot (:class:`Execution`).

    Parameters
    ----------
    response_lag_s
        The autopilot's acceleration response lag, s: the controller acts on the state predicted this far
        ahead (``onboard.control.estimate.predict``). 0 acts on the sample as it is.
    observer
        The disturbance observer (disabled for an autopilot that closes its own loop on the setpoint).
    velocity
        The velocity consistency filter.
    """

    response_lag_s: float = 0.0
    observer: ObserverParams = field(default_factory=lambda: ObserverParams(enabled=False))
    velocity: VelocityFilterParams = field(default_factory=VelocityFilterParams)

    def __post_init__(self) -> None:
        if not 0.0 <= self.response_lag_s <= 0.5:
            raise ValueError(f"response_lag_s must be in [0, 0.5] s, got {self.response_lag_s}")


class Execution:
    """Between the samples and the controller, and the controller and the setpoint (one per sortie).

    Per sample, in time order: :meth:`state` gives the state to log (the sample with a consistent velocity)
    and the state and time to control at (predicted by the response lag, with the acceleration already
    commanded); :meth:`command` turns the certified acceleration into the one to send.
    """

    def __init__(self, params: ExecutionParams | None = None) -> None:
        self.params = params if params is not None else ExecutionParams()
        self._velocity = ConsistentVelocity(self.params.velocity)
        self._observer = ExecutionObserver(self.params.observer)
        self._acc: Vec3 | None = None  # the last certified acceleration (what the vehicle is executing)

    def state(self, t_s: float, pos_enu_m: Vec3, vel_enu_m_s: Vec3) -> tuple[Vec3, Vec3, Vec3, Vec3, float]:
        """(measured position, velocity; control position, velocity; control time) for one sample."""
        vel = self._velocity.velocity(t_s, pos_enu_m, vel_enu_m_s)
        lag = self.params.response_lag_s
        if self._acc is None or lag == 0.0:
            return pos_enu_m, vel, pos_enu_m, vel, t_s
        p, v = predict(pos_enu_m, vel, self._acc, lag)
        return pos_enu_m, vel, p, v, t_s + lag

    def command(self, t_s: float, measured_vel_enu_m_s: Vec3, acc_cert_enu_m_s2: Vec3) -> Vec3:
        """The acceleration to send for the certified one (``t_s`` and velocity of the sample)."""
        self._acc = acc_cert_enu_m_s2
        return self._observer.command(t_s, measured_vel_enu_m_s, acc_cert_enu_m_s2)
