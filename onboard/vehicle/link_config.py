"""What the onboard link is configured with (`LinkConfig`), the MAVLink numbers it speaks (common.xml), and the
errors of asking it for something it cannot do.

`LinkConfig` is checked when it is made (`LinkConfigError`); the core raises `LocalProtocolError` when the
application asks for something it cannot do in its current state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from skybid import flavors
from skybid.flavors import Flavor
from skybid.mavcodec import SigningConfig

# -- MAVLink numbers (common.xml) ----------------------------------------------------------------------------
MSG_HEARTBEAT, MSG_SYS_STATUS, MSG_SYSTEM_TIME = 0, 1, 2
MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT = 30, 31, 32, 33
MSG_BATTERY_STATUS, MSG_HOME_POSITION, MSG_EXTENDED_SYS_STATE = 147, 242, 245

CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_ARM_DISARM = 176, 400
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512

MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 6, 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE, MAV_STATE_POWEROFF = 4, 7
MAV_FRAME_LOCAL_NED = 1
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
SYS_STATUS_PREARM_CHECK = 0x10000000
MODE_FLAG_CUSTOM_MODE_ENABLED = flavors.MODE_FLAG_CUSTOM_MODE_ENABLED
MODE_FLAG_SAFETY_ARMED = flavors.MODE_FLAG_SAFETY_ARMED


class LinkConfigError(ValueError):
    """A `LinkConfig` value that cannot work."""


class LocalProtocolError(RuntimeError):
    """The application asked the link for something it cannot do in its current state."""


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """How the onboard link talks to its autopilot. All durations are *vehicle* time unless named ``_wall_``.

    Parameters
    ----------
    vehicle_sysid:
        Only talk to this system (None: the first autopilot heard).
    own_sysid, own_compid:
        Our ids; ``own_sysid`` None = the vehicle's sysid (the MAVLink convention for a companion computer).
    flavor:
        Override the flavour read from HEARTBEAT.autopilot.
    control_rate_hz:
        LOCAL_POSITION_NED rate requested, i.e. the rate samples arrive and setpoints go out.
    attitude_rate_hz, status_rate_hz, battery_rate_hz, global_position_rate_hz:
        Rates of ATTITUDE (10-50 Hz), SYS_STATUS + EXTENDED_SYS_STATE, BATTERY_STATUS, GLOBAL_POSITION_INT.
    command_timeout_s, command_attempts, in_progress_timeout_s:
        COMMAND_LONG retry policy (MAVSDK: 0.5 s, 4 sends; a slow link needs more).
    wall_timeout_factor:
        Every deadline of D vehicle seconds also expires after ``factor * D`` wall seconds.
    link_timeout_s, silence_timeout_wall_s:
        Link lost after this long without a HEARTBEAT (vehicle time) or without any frame (wall time).
    stream_timeout_s, home_request_interval_s:
        Re-request a stream not seen for this long; re-request HOME_POSITION this often until it arrives.
    ready_timeout_s, arm_timeout_s, arm_retry_interval_s, mode_timeout_s, takeoff_timeout_s, land_timeout_s:
        Action deadlines (ArduPilot's EKF needs ~40 s after boot before it can arm).
    takeoff_tolerance_m:
        Takeoff is done within this distance below the target altitude.
    offboard_prestream_s:
        PX4: setpoints must have streamed this long before OFFBOARD is requested.
    guided_takeoff_hold:
        ArduPilot: keep answering samples (with a hold at the takeoff target) during the GUIDED takeoff.
        Off by default because a real ArduCopter treats any SET_POSITION_TARGET in GUIDED as a new target
        (``ModeGuided::set_destination`` leaves the TakeOff sub-mode), so a copter still on the ground stays
        at ground idle. `skybid sim` does not model that; turn it on there for a lockstep run that never
        waits on its grace period.
    signing:
        MAVLink 2 signing (sign outgoing; with ``accept_unsigned=False`` unsigned input is dropped).
    resume_after_link_loss:
        When the link was lost while we flew the vehicle and its failsafe changed the mode meanwhile (PX4:
        COM_OF_LOSS_T then COM_OBL_RC_ACT, e.g. Hold), re-enter the offboard mode once the link is back, if
        the vehicle is still armed and flying (`FailsafeResume`; a failed re-entry is an `OperatorTakeover`).
    """

    vehicle_sysid: int | None = None
    own_sysid: int | None = None
    own_compid: int = MAV_COMP_ID_ONBOARD_COMPUTER
    flavor: Flavor | None = None
    control_rate_hz: float = 100.0
    attitude_rate_hz: float = 20.0
    status_rate_hz: float = 2.0
    battery_rate_hz: float = 1.0
    global_position_rate_hz: float = 5.0
    command_timeout_s: float = 1.5
    command_attempts: int = 4
    in_progress_timeout_s: float = 3.0
    wall_timeout_factor: float = 4.0
    link_timeout_s: float = 3.0
    silence_timeout_wall_s: float = 3.0
    stream_timeout_s: float = 3.0
    home_request_interval_s: float = 2.0
    ready_timeout_s: float = 120.0
    arm_timeout_s: float = 60.0
    arm_retry_interval_s: float = 1.0
    mode_timeout_s: float = 3.0
    takeoff_timeout_s: float = 90.0
    takeoff_tolerance_m: float = 0.5
    land_timeout_s: float = 300.0
    offboard_prestream_s: float = 0.3
    guided_takeoff_hold: bool = False
    signing: SigningConfig | None = None
    resume_after_link_loss: bool = True

    def __post_init__(self) -> None:
        for name in ("vehicle_sysid", "own_sysid"):
            value = getattr(self, name)
            if value is not None and not 1 <= value <= 255:
                raise LinkConfigError(f"{name} must be 1..255, got {value}")
        if not 1 <= self.own_compid <= 255:
            raise LinkConfigError(f"own_compid must be 1..255, got {self.own_compid}")
        if not 1.0 <= self.control_rate_hz <= 1000.0:
            raise LinkConfigError(f"control_rate_hz must be 1..1000, got {self.control_rate_hz}")
        if not 10.0 <= self.attitude_rate_hz <= 50.0:
            raise LinkConfigError(f"attitude_rate_hz must be 10..50, got {self.attitude_rate_hz}")
        if self.command_attempts < 1:
            raise LinkConfigError(f"command_attempts must be >= 1, got {self.command_attempts}")
        if self.wall_timeout_factor < 1.0:
            raise LinkConfigError(f"wall_timeout_factor must be >= 1, got {self.wall_timeout_factor}")
        for name in ("status_rate_hz", "battery_rate_hz", "global_position_rate_hz", "command_timeout_s",
                     "in_progress_timeout_s", "link_timeout_s", "silence_timeout_wall_s", "stream_timeout_s",
                     "home_request_interval_s", "ready_timeout_s", "arm_timeout_s", "arm_retry_interval_s",
                     "mode_timeout_s", "takeoff_timeout_s", "takeoff_tolerance_m", "land_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LinkConfigError(f"{name} must be positive, got {value}")
