"""ArduPilot's (ArduCopter's) flavour of the autopilot: what it does where PX4 differs.

* A pre-arm "EKF not ready" period after boot: no position (no LOCAL_POSITION_NED) and no arming until it ends.
* External setpoints act only in GUIDED and only after a take-off; entering GUIDED drops older setpoints and
  holds; velocity/acceleration targets older than GUID_TIMEOUT make it brake and hold (positions persist).
* NAV_TAKEOFF needs GUIDED + armed (param7 relative to home, else PILOT_TKOFF_ALT) and flies itself until the
  first setpoint, which on the ground cancels it; DO_REPOSITION flies in GUIDED.
* Auto-disarm after DISARM_DELAY on the ground; ALT_HOLD/STABILIZE without RC descend (throttle at zero).
* Speeds WPNAV_* and LAND_SPEED in cm/s, RTL_ALT in cm, WPNAV_RADIUS in cm; missions start at item 1 (item 0 is
  home); GCS failsafe FS_GCS_ENABLE after FS_GCS_TIMEOUT; battery BATT_LOW_MAH / BATT_CRT_MAH with
  BATT_FS_LOW_ACT / BATT_FS_CRT_ACT.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

from simvehicle.autopilot.core import Autopilot
from simvehicle.autopilot.guidance import GuidanceGains, SpeedLimits, Target
from simvehicle.autopilot.interface import BootTimeline, MavResult, SensedState, Setpoint, Severity, Vec3
from simvehicle.autopilot.shaping import Shaper, ShapingLimits
from skybid import flavors
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import (
    STANDARD_MODE_ALTITUDE_HOLD,
    STANDARD_MODE_LAND,
    STANDARD_MODE_MISSION,
    STANDARD_MODE_NON_STANDARD,
    STANDARD_MODE_POSITION_HOLD,
    STANDARD_MODE_SAFE_RECOVERY,
)
from skybid.missionproto import MissionItem

_G = 9.81


def _sqrt_controller(error: float, p: float, accel: float) -> float:
    """ArduPilot's sqrt_controller: linear (p * error) near zero, sqrt(2 a |e|) shaped beyond a / p^2."""
    if p <= 0.0 or accel <= 0.0:
        return p * error
    linear = accel / (p * p)
    if abs(error) <= linear:
        return p * error
    return math.copysign(math.sqrt(2.0 * accel * (abs(error) - linear / 2.0)), error)


class ArduPilotAutopilot(Autopilot):
    FLAVOR = Flavor.ARDUPILOT
    INITIAL_MODE = FlightMode.STABILIZED
    CAPACITY_PARAM = "BATT_CAPACITY"
    OFFBOARD_TIMEOUT_PARAM = "GUID_TIMEOUT"
    PREARM_DENIED = ("PreArm: Need Position Estimate", MavResult.FAILED)
    ARMED_TEXT = "Arming motors"
    TAKEOFF_DISARMED_RESULT = MavResult.FAILED
    NO_MISSION_RESULT = MavResult.FAILED
    FIRST_MISSION_SEQ = 1
    MISSION_DONE_TEXT = "Mission complete"
    GCS_LOST_TEXT = "GCS Failsafe"
    DEFAULT_PREARM_S = 8.0
    # ArduCopter 4.7 SITL at 1x, in its own time_boot_ms (docs/fidelity.md): HEARTBEAT at 0.9 s, STANDBY at
    # 2.8 s, EKF origin and home at 19.8 s, arming checks pass at 23.4 s (in modes that need no position), EKF
    # position ("is using GPS", LOCAL_POSITION_NED) at 41.4 s.
    REAL_BOOT = BootTimeline(link_s=0.9, standby_s=2.8, origin_s=19.8, armable_s=23.4, position_s=41.4)
    # Modes whose requires_position() is true (ArduCopter mode.h): arming in them needs a position estimate.
    POSITION_MODES: ClassVar[frozenset[FlightMode]] = frozenset({
        FlightMode.OFFBOARD, FlightMode.HOLD, FlightMode.MISSION, FlightMode.RTL, FlightMode.POSCTL, FlightMode.BRAKE})
    BOOT_SYSTEM_STATUS = 1  # BOOT until the EKF is ready
    UNKNOWN_MESSAGE_RESULT = MavResult.FAILED
    UNKNOWN_INTERVAL_RESULT = MavResult.DENIED
    PROTOCOL_VERSION_RESULT = MavResult.FAILED  # ArduCopter 4.7 does not produce PROTOCOL_VERSION
    REPLY_BEFORE_ACK = frozenset({410})  # GET_HOME_POSITION only; REQUEST_MESSAGE and 520 ACK first
    # AP_Mission keeps no _INT frames: they are stored and served as the plain ones.
    MISSION_FRAMES_STORED: ClassVar[dict[int, int]] = {5: 0, 6: 3, 11: 10}
    ACKED_ON_RECEIPT: ClassVar[frozenset[int]] = frozenset()
    DOWNLOAD_BUSY_UNTIL_ACK = False
    # In mode-number order, each with its name; the standard modes are skybid's reading of the names. The real
    # one lists 24; these are the ones skybid flies.
    AVAILABLE_MODES = tuple(
        (mode, std, flavors.mode_name(Flavor.ARDUPILOT, mode), 0) for mode, std in (
            (FlightMode.STABILIZED, STANDARD_MODE_NON_STANDARD), (FlightMode.MANUAL, STANDARD_MODE_NON_STANDARD),
            (FlightMode.ALTCTL, STANDARD_MODE_ALTITUDE_HOLD), (FlightMode.MISSION, STANDARD_MODE_MISSION),
            (FlightMode.OFFBOARD, STANDARD_MODE_NON_STANDARD), (FlightMode.HOLD, STANDARD_MODE_POSITION_HOLD),
            (FlightMode.RTL, STANDARD_MODE_SAFE_RECOVERY), (FlightMode.LAND, STANDARD_MODE_LAND),
            (FlightMode.POSCTL, STANDARD_MODE_NON_STANDARD), (FlightMode.BRAKE, STANDARD_MODE_NON_STANDARD)))
    VALIDATES_LATITUDE = True
    HOME_IS_MISSION_ITEM_0 = True
    # AP_Mission's copter commands: NAV_* (incl. SPLINE_WAYPOINT, GUIDED_ENABLE, DELAY, PAYLOAD_PLACE,
    # SCRIPT_TIME, ATTITUDE_TIME), CONDITION_*, DO_* (jump, speed, home, relay, servo, ROI, camera, mount,
    # gripper, fence, winch, sprayer, AUX function...).
    MISSION_COMMANDS = frozenset({16, 17, 18, 19, 20, 21, 22, 30, 31, 42, 82, 92, 93, 94, 112, 113, 114, 115, 177,
                                  178, 179, 180, 181, 182, 183, 184, 185, 189, 191, 194, 195, 196, 197, 200, 201,
                                  202, 203, 204, 205, 206, 207, 211, 212, 213, 214, 215, 216, 217, 218, 219, 220,
                                  221, 222, 223, 530, 531, 600, 601, 1000, 1001, 2000, 2001, 2500, 2501, 3000,
                                  30001, 30002, 31000, 42600, 42703, 42704})

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._shaper = Shaper()  # AC_PosControl's reference state in GUIDED

    @staticmethod
    def store_mission_item(item: MissionItem) -> MissionItem:
        # AP_Mission keeps no current flag (a download serves 0), and of NAV_LAND only param1 and the yaw
        # direction, served as param4 -1 (counter-clockwise) or 1.
        if item.command == 21:
            return dataclasses.replace(item, current=0, param2=0.0, param3=0.0,
                                       param4=-1.0 if item.param4 < 0 else 1.0)
        return dataclasses.replace(item, current=0) if item.current else item

    @classmethod
    def battery_params(cls, capacity_mah: float) -> dict[str, float]:
        # Thresholds in mAh: keep them at PX4's fractions of this battery.
        return {"BATT_CAPACITY": round(capacity_mah), "BATT_LOW_MAH": round(0.15 * capacity_mah),
                "BATT_CRT_MAH": round(0.07 * capacity_mah)}

    # -- command acceptance --------------------------------------------------------------------------
    def do_set_mode(self, now: float, custom_mode: int, custom_sub_mode: float) -> MavResult:
        mode = flavors.decode_mode(Flavor.ARDUPILOT, custom_mode)
        if mode is None:
            return MavResult.DENIED
        if mode is FlightMode.BRAKE and not self.in_air:
            return MavResult.DENIED
        return self.set_mode(now, mode)

    def change_speed(self, speed_m_s: float) -> None:
        self.params.set("WPNAV_SPEED", speed_m_s * 100)

    # -- status and arming ---------------------------------------------------------------------------
    def position_valid(self, now: float) -> bool:
        """ArduPilot's EKF has no position (and sends no LOCAL_POSITION_NED) until its boot gets one."""
        return now >= self.boot.position_s

    def _arming_refused_by_mode(self, now: float) -> MavResult | None:
        if self.mode in self.POSITION_MODES and not self.position_valid(now):
            self._say(Severity.CRITICAL, "Arm: Need Position Estimate")
            return MavResult.FAILED
        return None

    def _after_disarm(self) -> None:
        pass  # the mode stays what it was

    def _disarm_delay_s(self) -> float:
        if self._has_flown and self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.MISSION):
            # LAND (and RTL's and AUTO's landing) disarms once land_complete holds: its detector's 1 s; with real
            # dynamics also once the motors have spooled down to ground idle (MOT_SPOOL_TIM_DN, 0: MOT_SPOOL_TIME).
            if not self.options.real_dynamics:
                return 1.0
            p = self.params
            spool = p.get("MOT_SPOOL_TIM_DN") if p.get("MOT_SPOOL_TIM_DN") > 0 else p.get("MOT_SPOOL_TIME")
            return 1.0 + max(spool, 0.0)
        return self.params.get("DISARM_DELAY")

    # -- modes and take-off --------------------------------------------------------------------------
    def _refuse_mode(self, now: float, mode: FlightMode) -> MavResult | None:
        return None

    def _enter_offboard(self, here: Vec3) -> None:
        # GUIDED starts by holding here; setpoints sent before (outside GUIDED, or in an earlier GUIDED
        # session) are not acted on, as on ArduPilot.
        self._hold_point = here
        self.latest_setpoint = None
        self.latest_attitude = None
        self._ap_brake_stopped = False
        if not self.in_air:
            self._guided_takeoff_done = False

    def _enter_reposition(self, now: float) -> None:
        self._set_mode(FlightMode.OFFBOARD, now)
        self.latest_setpoint = None

    def _takeoff(self, now: float, alt_param_m: float, here: Vec3) -> MavResult:
        if self.mode is not FlightMode.OFFBOARD:
            self._say(Severity.CRITICAL, "Takeoff: mode must be GUIDED")
            return MavResult.FAILED
        if self.in_air:
            return MavResult.FAILED
        alt_rel = alt_param_m if math.isfinite(alt_param_m) and alt_param_m > 0 else max(
            1.0, self.params.get("PILOT_TKOFF_ALT") / 100.0)
        self._takeoff_alt_m = self.home_enu_m[2] + alt_rel
        self._hold_point = (here[0], here[1], self._takeoff_alt_m)
        self.latest_setpoint = None
        self._guided_takeoff_done = True
        return MavResult.ACCEPTED

    @property
    def flying_own_takeoff(self) -> bool:
        return (self.armed and self.mode is FlightMode.OFFBOARD
                and self._guided_takeoff_done and self.latest_setpoint is None)

    # -- external setpoints (GUIDED) -----------------------------------------------------------------
    def _after_setpoint(self) -> None:
        if self.mode is FlightMode.OFFBOARD and self._guided_takeoff_done and not self.in_air:
            # ArduCopter: a setpoint in GUIDED leaves the takeoff sub-mode (set_destination); a copter still
            # on the ground stays at ground idle instead of climbing.
            self._guided_takeoff_done = False
            self._say(Severity.WARNING, "Takeoff cancelled by a GUIDED setpoint")

    def _setpoint_usable(self, now: float, s: SensedState, sp: Setpoint) -> bool:
        if not self._guided_takeoff_done and not self.in_air:
            return False
        # Position targets persist; velocity/acceleration targets expire after GUID_TIMEOUT (brake).
        if sp.pos_enu_m is None and now - self.latest_setpoint_s > self.params.get("GUID_TIMEOUT"):
            if not self._ap_brake_stopped:
                self._ap_brake_stopped = True
                self._hold_point = self._braking_point(s.pos_enu_m, s.vel_enu_m_s)
            return False
        return True

    def _offboard_follows_setpoints(self) -> bool:
        # ArduCopter GUIDED: on the ground it idles until a take-off command, which then flies itself.
        return self.in_air and not (self._guided_takeoff_done and self.latest_setpoint is None)

    def _wants_climb_in_mode(self, now: float, s: SensedState) -> bool:
        if self.mode is FlightMode.OFFBOARD:
            return self._guided_takeoff_done
        return False

    # -- guidance ------------------------------------------------------------------------------------
    def _limits(self) -> SpeedLimits:
        p = self.params
        return SpeedLimits(p.get("WPNAV_SPEED") / 100, p.get("WPNAV_SPEED_UP") / 100, p.get("WPNAV_SPEED_DN") / 100)

    def _offboard_limits(self) -> SpeedLimits:
        return self._limits()

    def _shape(self, target: Target, s: SensedState, dt_s: float) -> Target:
        # GUIDED flies every target through AC_PosControl's input shaping (WPNAV_SPEED*, WPNAV_ACCEL*, PSC_JERK_*);
        # the other modes fly their own targets, and GUIDED restarts the reference from the vehicle.
        if self.mode is not FlightMode.OFFBOARD or not self.options.real_dynamics:
            self._shaper.pos = None
            return target
        p = self.params
        lim = ShapingLimits(p.get("WPNAV_SPEED") / 100.0, p.get("WPNAV_SPEED_UP") / 100.0,
                            p.get("WPNAV_SPEED_DN") / 100.0, max(p.get("WPNAV_ACCEL") / 100.0, 0.1),
                            max(p.get("WPNAV_ACCEL_Z") / 100.0, 0.1), max(p.get("PSC_JERK_XY"), 0.1),
                            max(p.get("PSC_JERK_Z"), 0.1))
        return self._shaper.step(target, s.pos_enu_m, s.vel_enu_m_s, lim, dt_s)

    def _tilt_time_constant_s(self) -> float:
        return max(self.params.get("ATC_INPUT_TC"), 0.0)  # AC_AttitudeControl's input shaping time constant

    def _gains(self) -> GuidanceGains:
        # AC_PosControl: P position (PSC_POSXY_P / PSC_POSZ_P), PID velocity (PSC_VELXY_*, PSC_VELZ_P);
        # the horizontal acceleration is bounded by the lean angle ANGLE_MAX (cdeg).
        p = self.params
        lean = math.radians(min(max(p.get("ANGLE_MAX") / 100.0, 10.0), 80.0))
        real = self.options.real_dynamics  # the I and D terms only with real dynamics
        return GuidanceGains(
            kp_pos_xy_1_s=p.get("PSC_POSXY_P"), kp_pos_z_1_s=p.get("PSC_POSZ_P"),
            kp_vel_xy_1_s=p.get("PSC_VELXY_P"), kp_vel_z_1_s=p.get("PSC_VELZ_P"),
            ki_vel_xy_1_s2=p.get("PSC_VELXY_I") if real else 0.0, kd_vel_xy=p.get("PSC_VELXY_D") if real else 0.0,
            # the vertical acceleration loop's integrator (PSC_ACCZ_I) leaves no steady climb-rate error
            ki_vel_z_1_s2=p.get("PSC_VELZ_P") * p.get("PSC_ACCZ_I") if real else 0.0,
            d_on_error=True,
            acc_max_xy_m_s2=_G * math.tan(lean), acc_max_z_m_s2=4.0, int_max_xy_m_s2=_G * math.tan(lean))

    def _land_speed(self, height_m: float) -> float:
        # Mode::land_run_vertical_control: a sqrt controller towards LAND_ALT_LOW, bounded between LAND_SPEED
        # and LAND_SPEED_HIGH (0: WPNAV_SPEED_DN), so the whole descent below LAND_ALT_LOW is at LAND_SPEED.
        p = self.params
        slow = abs(p.get("LAND_SPEED")) / 100.0
        if not self.options.real_dynamics:
            return slow
        high = p.get("LAND_SPEED_HIGH") / 100.0
        fast = max(slow, high if high > 0 else p.get("WPNAV_SPEED_DN") / 100.0)
        err_m = height_m - max(p.get("LAND_ALT_LOW"), 100.0) / 100.0
        if err_m <= 0.0:
            return slow
        return min(fast, max(slow, _sqrt_controller(err_m, p.get("PSC_POSZ_P"), p.get("WPNAV_ACCEL_Z") / 100.0)))

    def _manual_target(self) -> Target:
        # ArduPilot ALT_HOLD/LOITER without RC: throttle at zero -> the vehicle descends.
        return Target(vel_enu_m_s=(0.0, 0.0, -2.5))

    def _rtl_alt_m(self) -> float:
        return self.home_enu_m[2] + self.params.get("RTL_ALT") / 100.0

    def _rtl_final_above_home_m(self) -> float:
        return 2.0

    def _acceptance_radius_m(self) -> float:
        return self.params.get("WPNAV_RADIUS") / 100

    # -- failsafes -----------------------------------------------------------------------------------
    def _offboard_loss(self, now: float) -> None:
        pass  # GUIDED has no setpoint-loss failsafe: stale targets brake (see _setpoint_usable)

    def _datalink_loss_action(self) -> tuple[float, FlightMode | None]:
        action, timeout = int(self.params.get("FS_GCS_ENABLE")), self.params.get("FS_GCS_TIMEOUT")
        # 3 SmartRTL-or-RTL, 4 SmartRTL-or-Land, 6 DO_LAND_START-or-RTL: no SmartRTL or landing
        # sequence is simulated, so these take their fallbacks.
        mode = {1: FlightMode.RTL, 2: FlightMode.RTL, 3: FlightMode.RTL, 4: FlightMode.LAND,
                5: FlightMode.LAND, 6: FlightMode.RTL}.get(action)
        if action == 2 and self.mode is FlightMode.MISSION:
            mode = None
        return timeout, mode

    def _battery(self, now: float) -> None:
        soc = self.soc_frac()
        b = self._batt
        p = self.params
        remaining_mah = soc * p.get("BATT_CAPACITY")
        for threshold, act_name, attr in (("BATT_LOW_MAH", "BATT_FS_LOW_ACT", "low_done"),
                                          ("BATT_CRT_MAH", "BATT_FS_CRT_ACT", "crit_done")):
            if remaining_mah <= p.get(threshold) and not getattr(b, attr):
                setattr(b, attr, True)
                self._say(Severity.CRITICAL, f"Battery 1 is {'low' if attr == 'low_done' else 'critical'} "
                          f"{remaining_mah:.0f}mAh")
                act = int(p.get(act_name))
                # BATT_FS_*_ACT: 1 Land, 2 RTL, 3 SmartRTL-or-RTL, 4 SmartRTL-or-Land, 6 DO_LAND_START-or-RTL.
                mode = {1: FlightMode.LAND, 2: FlightMode.RTL, 3: FlightMode.RTL, 4: FlightMode.LAND,
                        6: FlightMode.RTL}.get(act)
                if self.in_air and mode is not None:
                    self._set_mode(mode, now)
