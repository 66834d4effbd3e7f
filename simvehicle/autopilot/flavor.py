"""The one interface a flavour implements: what differs between PX4 and ArduPilot, and nothing else.

`FlavorRules` declares, as class constants, a flavour's texts, results and parameter names, and, as abstract
hooks, the decisions that differ: arming checks, the take-off, entering OFFBOARD/GUIDED and DO_REPOSITION,
how long and when an external setpoint counts, speed limits and RTL altitudes, and the failsafes. The shared
state machine `simvehicle.autopilot.core.Autopilot` calls a hook exactly where the flavours part ways; the
flavour modules `simvehicle.autopilot.px4` and `simvehicle.autopilot.ardupilot` implement all of them, so
fidelity work on one flavour stays in its module. A hook reads and writes the autopilot's state (it is a
method of the `Autopilot` subclass) and never does I/O.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

from simvehicle.autopilot.guidance import GuidanceGains, SpeedLimits, Target
from simvehicle.autopilot.interface import BootTimeline, MavResult, SensedState, Setpoint, Vec3
from skybid.flavors import Flavor, FlightMode
from skybid.missionproto import MissionItem


class FlavorRules(ABC):
    """What an autopilot flavour declares and decides (see the module docstring)."""

    FLAVOR: ClassVar[Flavor]
    INITIAL_MODE: ClassVar[FlightMode]  # the mode after boot
    CAPACITY_PARAM: ClassVar[str]  # battery capacity [mAh]
    OFFBOARD_TIMEOUT_PARAM: ClassVar[str]  # how long an external setpoint stays fresh [s]
    PREARM_DENIED: ClassVar[tuple[str, MavResult]]  # arming before the pre-arm period ends: text, result
    ARMED_TEXT: ClassVar[str]
    TAKEOFF_DISARMED_RESULT: ClassVar[MavResult]  # NAV_TAKEOFF while disarmed (the vehicle stays disarmed)
    NO_MISSION_RESULT: ClassVar[MavResult]  # MISSION mode without a mission
    FIRST_MISSION_SEQ: ClassVar[int]  # the first item AUTO flies (ArduPilot keeps home in item 0)
    MISSION_DONE_TEXT: ClassVar[str]
    GCS_LOST_TEXT: ClassVar[str]
    DEFAULT_PREARM_S: ClassVar[float]  # boot to pre-arm OK when a scenario does not say (GPS lock / EKF ready)
    REAL_BOOT: ClassVar[BootTimeline]  # the real autopilot's boot, measured (``--boot-timeline real``)
    # -- protocol answers as the real one gives them (tests/fidelity fixtures) --
    BOOT_SYSTEM_STATUS: ClassVar[int]  # HEARTBEAT system_status until the pre-arm period ends (MAV_STATE)
    UNKNOWN_MESSAGE_RESULT: ClassVar[MavResult]  # REQUEST_MESSAGE of a message it cannot produce
    UNKNOWN_INTERVAL_RESULT: ClassVar[MavResult]  # SET_MESSAGE_INTERVAL of a message it cannot produce
    PROTOCOL_VERSION_RESULT: ClassVar[MavResult]  # REQUEST_MESSAGE(PROTOCOL_VERSION); ACCEPTED: it is sent
    REPLY_BEFORE_ACK: ClassVar[frozenset[int]]  # commands whose reply message goes out before the COMMAND_ACK
    MISSION_FRAMES_STORED: ClassVar[dict[int, int]]  # frame an uploaded item is stored (and downloaded) in
    ACKED_ON_RECEIPT: ClassVar[frozenset[int]]  # commands ACKed ACCEPTED as they arrive, then with their result
    DOWNLOAD_BUSY_UNTIL_ACK: ClassVar[bool]  # a mission download stays open until the client's MISSION_ACK
    # AVAILABLE_MODES: the modes skybid flies, in the real one's order: (mode, MAV_STANDARD_MODE, name, properties)
    AVAILABLE_MODES: ClassVar[tuple[tuple[FlightMode, int, str, int], ...]]
    VALIDATES_LATITUDE: ClassVar[bool]  # a mission item with |lat| > 90 is rejected (INVALID_PARAM5_X)
    HOME_IS_MISSION_ITEM_0: ClassVar[bool]  # an empty mission at boot is served as one item: home
    MISSION_COMMANDS: ClassVar[frozenset[int]]  # MAV_CMDs a mission item may carry (others: UNSUPPORTED)

    @staticmethod
    @abstractmethod
    def store_mission_item(item: MissionItem) -> MissionItem:
        """An uploaded item as the flavour stores it, i.e. as a download serves it back."""

    @classmethod
    @abstractmethod
    def battery_params(cls, capacity_mah: float) -> dict[str, float]:
        """The battery parameters a user sets for a pack of ``capacity_mah`` (before scenario overrides)."""
    # -- command acceptance (the MAVLink server hands these over as they come) ------------------------
    @abstractmethod
    def do_set_mode(self, now: float, custom_mode: int, custom_sub_mode: float) -> MavResult:
        """MAV_CMD_DO_SET_MODE: param2 (custom mode, finite) and param3 (custom sub mode, as received)."""

    @abstractmethod
    def change_speed(self, speed_m_s: float) -> None:
        """MAV_CMD_DO_CHANGE_SPEED with a positive ground speed: the cruise speed parameter follows it."""

    # -- status and arming -----------------------------------------------------------------------
    @abstractmethod
    def position_valid(self, now: float) -> bool:
        """Does the estimator have a position (and send LOCAL_POSITION_NED)?"""

    @abstractmethod
    def _arming_refused_by_mode(self, now: float) -> MavResult | None:
        """A flavour's extra arming check on the current mode (after the common ones): its result, or None."""

    @abstractmethod
    def _after_disarm(self) -> None:
        """Just disarmed (by command, kill switch or auto-disarm): a flavour's change of mode, if any."""

    @abstractmethod
    def _disarm_delay_s(self) -> float:
        """Auto-disarm delay on the ground [s] (0: never)."""

    # -- modes and take-off ----------------------------------------------------------------------
    @abstractmethod
    def _refuse_mode(self, now: float, mode: FlightMode) -> MavResult | None:
        """A flavour's refusal of a mode change (checked before the common ones), or None."""

    @abstractmethod
    def _enter_offboard(self, here: Vec3) -> None:
        """The mode has just become OFFBOARD (PX4 OFFBOARD, ArduPilot GUIDED) at ``here``."""

    @abstractmethod
    def _enter_reposition(self, now: float) -> None:
        """The mode DO_REPOSITION flies in (the hold point is set after this)."""

    @abstractmethod
    def _takeoff(self, now: float, alt_param_m: float, here: Vec3) -> MavResult:
        """NAV_TAKEOFF of an armed vehicle at ``here`` (param7 as received)."""

    @property
    @abstractmethod
    def flying_own_takeoff(self) -> bool:
        """An ArduPilot GUIDED take-off in progress: the companion must stay quiet (a setpoint cancels it)."""

    # -- external setpoints (OFFBOARD / GUIDED) --------------------------------------------------
    @abstractmethod
    def _after_setpoint(self) -> None:
        """A new external setpoint has just been stored."""

    @abstractmethod
    def _setpoint_usable(self, now: float, s: SensedState, sp: Setpoint) -> bool:
        """Does the latest setpoint ``sp`` still steer the vehicle (fresh enough, allowed now)?"""

    @abstractmethod
    def _offboard_follows_setpoints(self) -> bool:
        """Armed in OFFBOARD: are the setpoints flying the vehicle now?"""

    @abstractmethod
    def _wants_climb_in_mode(self, now: float, s: SensedState) -> bool:
        """`_wants_climb` for the modes other than TAKEOFF and MISSION."""

    # -- guidance --------------------------------------------------------------------------------
    @abstractmethod
    def _limits(self) -> SpeedLimits:
        """Speed limits of the autopilot's own guidance (missions, RTL, hold)."""

    @abstractmethod
    def _offboard_limits(self) -> SpeedLimits:
        """Speed limits while following external setpoints."""

    def _tilt_time_constant_s(self) -> float:
        """Real dynamics: the attitude loop's time constant for the tilt (0: immediate)."""
        return 0.0

    def _takeoff_climb_limit(self, now: float) -> float:
        """PX4's AUTO.TAKEOFF: the climb-speed limit at ``now`` [m/s] (only PX4 has a TAKEOFF mode)."""
        return 0.0

    @abstractmethod
    def _shape(self, target: Target, s: SensedState, dt_s: float) -> Target:
        """What the position controller flies for ``target`` this tick (ArduPilot shapes it, PX4 does not)."""

    @abstractmethod
    def _gains(self) -> GuidanceGains:
        """The position controller's gains and acceleration limits, from the served parameters (MPC_* / PSC_*)."""

    @abstractmethod
    def _land_speed(self, height_m: float) -> float:
        """Descent speed of LAND at ``height_m`` above the ground [m/s]."""

    @abstractmethod
    def _manual_target(self) -> Target:
        """What a manual mode (ALTCTL, STABILIZED, MANUAL) flies with no RC in the simulator."""

    @abstractmethod
    def _rtl_alt_m(self) -> float:
        """RTL's return altitude (ENU up) [m]."""

    @abstractmethod
    def _rtl_final_above_home_m(self) -> float:
        """RTL descends over home to this height above it, then lands [m]."""

    @abstractmethod
    def _acceptance_radius_m(self) -> float:
        """Waypoint acceptance radius when the item's param2 does not set one [m]."""

    # -- failsafes -------------------------------------------------------------------------------
    @abstractmethod
    def _offboard_loss(self, now: float) -> None:
        """The failsafe for a lost setpoint stream (PX4's COM_OBL_RC_ACT), if the flavour has one."""

    @abstractmethod
    def _datalink_loss_action(self) -> tuple[float, FlightMode | None]:
        """GCS heartbeat timeout [s] and the mode it switches to (None: no action), from the parameters."""

    @abstractmethod
    def _battery(self, now: float) -> None:
        """Battery failsafes: warn, and land or return, at the flavour's thresholds (each level once)."""
