"""What crosses the autopilot's boundary, in engineering units (ENU/FLU, SI): the setpoints and attitude targets
the MAVLink server hands in (converted at the MAVLink edge), the estimator state the world hands in every tick,
the inner-loop command the autopilot hands back to the physics, and the events it queues for the server
(STATUSTEXT, MISSION_ITEM_REACHED, MISSION_CURRENT). Plain frozen values, no behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass

from skybid.mavenums import LandedState as LandedState  # re-exported: part of the autopilot's API
from skybid.mavenums import MavResult as MavResult
from skybid.mavenums import Severity as Severity

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: Severity
    text: str


@dataclass(frozen=True, slots=True)
class ItemReached:
    seq: int


@dataclass(frozen=True, slots=True)
class CurrentItemChanged:
    seq: int


Event = StatusText | ItemReached | CurrentItemChanged


@dataclass(frozen=True, slots=True)
class Setpoint:
    """An external setpoint in ENU (converted at the MAVLink edge); None = ignored by the type mask."""

    pos_enu_m: Vec3 | None = None
    vel_enu_m_s: Vec3 | None = None
    acc_enu_m_s2: Vec3 | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    type_mask: int = 0
    time_boot_ms: int = 0


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET in ENU/FLU: ZYX Euler angles and thrust as a fraction of the maximum."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_frac: float
    time_boot_ms: int = 0


@dataclass(frozen=True, slots=True)
class SensedState:
    """What the autopilot's estimator knows (perfect state in the simulator)."""

    pos_enu_m: Vec3
    vel_enu_m_s: Vec3
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    on_ground: bool
    charge_used_ah: float


@dataclass(frozen=True, slots=True)
class InnerCommand:
    """For the attitude loop: desired acceleration (or explicit attitude + thrust) and yaw."""

    acc_enu_m_s2: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    motors_on: bool = False
    attitude: AttitudeTarget | None = None
    idle: bool = False  # armed on the ground: spin at idle, do not lift off


@dataclass(frozen=True, slots=True)
class BootTimeline:
    """Vehicle seconds from power-on to each stage of an autopilot's boot (``skybid sim --boot-timeline``)."""

    link_s: float  # first MAVLink output; before it the vehicle is silent and ignores what it is sent
    standby_s: float  # HEARTBEAT system_status leaves BOOT (ArduPilot) / UNINIT (PX4)
    origin_s: float  # EKF origin and home set (ArduPilot sends HOME_POSITION then)
    armable_s: float  # pre-arm checks pass
    position_s: float  # position estimate good (ArduPilot: LOCAL_POSITION_NED, arming in position modes)

    @classmethod
    def fast(cls, ready_s: float) -> BootTimeline:
        """skybid's default: talking at once, everything else at ``ready_s`` (the pre-arm delay)."""
        return cls(0.0, ready_s, ready_s, ready_s, ready_s)


@dataclass(frozen=True, slots=True)
class VehicleOptions:
    """Behaviour switches of one simulated vehicle that are not autopilot parameters."""

    prearm_delay_s: float = 2.0  # PX4: GPS lock; ArduPilot: the EKF-not-ready period
    max_thrust_n: float = 27.2
    mass_kg: float = 0.65
    # The autopilot's own response as the real one has it (``skybid sim --dynamics real``): PX4's take-off
    # spool-up and ramp, land detector and landing-speed profile, ArduPilot's GUIDED input shaping, and the
    # velocity loop's integral and derivative terms. Off by default: take-offs, landings and setpoints stay
    # immediate, which keeps missions short and the companion's own control (CLBF) in charge.
    real_dynamics: bool = False
    boot: BootTimeline | None = None  # None: BootTimeline.fast(prearm_delay_s)
