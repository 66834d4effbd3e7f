"""What the vehicle link knows about its vehicle, and what it can ask of it: frozen values in the local ENU frame.

Everything here is in the scenario frame (ENU, metres, z up; yaw from east, counter-clockwise, radians). The
conversion from MAVLink's NED happens once, in `onboard.vehicle.link_receive` (in) and
`onboard.vehicle.link_setpoints` (out), through `skybid.frames`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from skybid.flavors import Flavor, FlightMode
from skybid.mavenums import LandedState as LandedState  # re-exported: part of this module's API

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Sample:
    """One LOCAL_POSITION_NED of the vehicle, the thing a controller answers.

    Parameters
    ----------
    time_boot_ms:
        The vehicle's ``time_boot_ms`` of the sample; a setpoint answering it carries the same stamp.
    pos_enu_m, vel_enu_m_s:
        Position and velocity in the local ENU frame (m, m/s).
    yaw_rad:
        Latest heading from ATTITUDE (ENU yaw, rad); ``nan`` before the first ATTITUDE.
    """

    time_boot_ms: int
    pos_enu_m: Vec3
    vel_enu_m_s: Vec3
    yaw_rad: float = math.nan


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE as ZYX Euler angles of the FLU body in ENU (rad)."""

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True)
class Battery:
    """SYS_STATUS / BATTERY_STATUS; ``soc_frac`` is None while the vehicle does not report it."""

    voltage_v: float
    current_a: float | None
    soc_frac: float | None


@dataclass(frozen=True, slots=True)
class Home:
    """HOME_POSITION: in the local frame (ENU) and geodetic."""

    pos_enu_m: Vec3
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT."""

    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_rel_m: float


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A snapshot of everything the link knows (None: not reported yet).

    ``ready`` means armable: the SYS_STATUS pre-arm check is healthy, a position estimate is flowing and the
    home position is known. ``vehicle_time_s`` is the link's monotonic measure of vehicle time (from the
    ``time_boot_ms`` of received telemetry), which all its timeouts use.
    """

    sysid: int | None
    flavor: Flavor | None
    connected: bool
    armed: bool
    mode: FlightMode | None
    custom_mode: int
    landed_state: LandedState
    ready: bool
    prearm_ok: bool
    sample: Sample | None
    attitude: Attitude | None
    battery: Battery | None
    home: Home | None
    global_position: GlobalPosition | None
    vehicle_time_s: float | None


# -- setpoints ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class AccelerationSetpoint:
    """Acceleration in ENU (m/s², gravity not included) and heading (ENU yaw; None: keep the vehicle's)."""

    acc_enu_m_s2: Vec3
    yaw_rad: float | None = None


@dataclass(frozen=True, slots=True)
class VelocitySetpoint:
    vel_enu_m_s: Vec3
    yaw_rad: float | None = None


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    pos_enu_m: Vec3
    yaw_rad: float | None = None


@dataclass(frozen=True, slots=True)
class TrajectorySetpoint:
    """Position, velocity and acceleration together (the autopilot's own position controller tracks the
    position and velocity with the acceleration as feed-forward), ENU."""

    pos_enu_m: Vec3
    vel_enu_m_s: Vec3
    acc_enu_m_s2: Vec3
    yaw_rad: float | None = None


Setpoint = AccelerationSetpoint | VelocitySetpoint | PositionSetpoint | TrajectorySetpoint
