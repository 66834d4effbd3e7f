"""PX4's flavour of the autopilot: what PX4 does where ArduPilot differs.

* OFFBOARD needs a fresh setpoint stream (COM_OF_LOSS_T) to arm in or switch to; losing it falls back per
  COM_OBL_RC_ACT (Hold by default).
* Take-off goes through AUTO.TAKEOFF to MIS_TAKEOFF_ALT (NAV_TAKEOFF param7 is AMSL); a HOLD/POSCTL hold point
  above the vehicle lifts it off; DO_REPOSITION flies in Hold.
* Auto-disarm COM_DISARM_PRFLT before take-off, COM_DISARM_LAND after landing; disarming leaves LAND, RTL and
  TAKEOFF for Hold.
* Speeds MPC_*, RTL_RETURN_ALT / RTL_DESCEND_ALT, NAV_ACC_RAD; datalink loss NAV_DLL_ACT after COM_DL_LOSS_T;
  battery BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR with COM_LOW_BAT_ACT.
"""

from __future__ import annotations

import math
from typing import ClassVar

from simvehicle.autopilot.core import Autopilot
from simvehicle.autopilot.guidance import GuidanceGains, SpeedLimits, Target
from simvehicle.autopilot.interface import BootTimeline, MavResult, SensedState, Setpoint, Severity, Vec3
from skybid import flavors
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import (
    MODE_PROPERTY_ADVANCED,
    STANDARD_MODE_ALTITUDE_HOLD,
    STANDARD_MODE_LAND,
    STANDARD_MODE_MISSION,
    STANDARD_MODE_NON_STANDARD,
    STANDARD_MODE_POSITION_HOLD,
    STANDARD_MODE_SAFE_RECOVERY,
    STANDARD_MODE_TAKEOFF,
)
from skybid.missionproto import MissionItem

_G = 9.81
LAND_DETECTOR_S = 1.0  # MulticopterLandDetector: three hysteresis stages of land_detection_time / 3


class Px4Autopilot(Autopilot):
    FLAVOR = Flavor.PX4
    INITIAL_MODE = FlightMode.HOLD
    CAPACITY_PARAM = "BAT1_CAPACITY"
    OFFBOARD_TIMEOUT_PARAM = "COM_OF_LOSS_T"
    PREARM_DENIED = ("Arming denied: system not ready", MavResult.TEMPORARILY_REJECTED)
    ARMED_TEXT = "Armed by external command"
    TAKEOFF_DISARMED_RESULT = MavResult.ACCEPTED  # PX4 1.17 ACKs it and stays disarmed
    NO_MISSION_RESULT = MavResult.DENIED
    FIRST_MISSION_SEQ = 0
    MISSION_DONE_TEXT = "Mission finished, loitering"
    GCS_LOST_TEXT = "Failsafe: GCS connection lost"
    DEFAULT_PREARM_S = 2.0
    # PX4 1.17 SIH at 1x, in its own time_boot_ms (tests/fidelity, docs/fidelity.md): streams (and the GPS fix)
    # from 0.5 s, home at 1.2 s, pre-flight checks pass (STANDBY, armable) at 4.2 s.
    REAL_BOOT = BootTimeline(link_s=0.5, standby_s=4.2, origin_s=1.2, armable_s=4.2, position_s=0.5)
    BOOT_SYSTEM_STATUS = 0  # UNINIT until the pre-flight checks pass
    UNKNOWN_MESSAGE_RESULT = MavResult.DENIED
    UNKNOWN_INTERVAL_RESULT = MavResult.FAILED
    PROTOCOL_VERSION_RESULT = MavResult.ACCEPTED
    REPLY_BEFORE_ACK = frozenset({410, 512, 520})  # GET_HOME_POSITION, REQUEST_MESSAGE, capabilities
    # Downloads (MISSION_REQUEST_INT) serve the _INT frames whatever frame the item was uploaded in.
    MISSION_FRAMES_STORED: ClassVar[dict[int, int]] = {0: 5, 3: 6, 10: 11}
    # DO_SET_MODE: PX4's MAVLink receiver ACKs ACCEPTED as it hands the command on, then commander answers with
    # its result (mavlink_receiver.cpp handle_message_command_both): two COMMAND_ACKs.
    ACKED_ON_RECEIPT = frozenset({176})
    # The mission manager stays in SENDLIST after the last item until the client's MISSION_ACK or its 5 s
    # timeout ("Operation timeout"); meanwhile MISSION_CLEAR_ALL is ignored ("WPM: IGN CLEAR CMD: Busy").
    DOWNLOAD_BUSY_UNTIL_ACK = True
    # In nav-state order; a standard mode goes without a name, every mode but Altitude and Position is
    # "advanced" (PX4 AVAILABLE_MODES.hpp, lib/modes/ui.hpp). The real one lists 26; these are the ones skybid flies.
    AVAILABLE_MODES = (
        (FlightMode.MANUAL, STANDARD_MODE_NON_STANDARD, "Manual", MODE_PROPERTY_ADVANCED),
        (FlightMode.ALTCTL, STANDARD_MODE_ALTITUDE_HOLD, "", 0),
        (FlightMode.POSCTL, STANDARD_MODE_POSITION_HOLD, "", 0),
        (FlightMode.MISSION, STANDARD_MODE_MISSION, "", MODE_PROPERTY_ADVANCED),
        (FlightMode.HOLD, STANDARD_MODE_NON_STANDARD, "Hold", MODE_PROPERTY_ADVANCED),
        (FlightMode.RTL, STANDARD_MODE_SAFE_RECOVERY, "", MODE_PROPERTY_ADVANCED),
        (FlightMode.OFFBOARD, STANDARD_MODE_NON_STANDARD, "Offboard", MODE_PROPERTY_ADVANCED),
        (FlightMode.STABILIZED, STANDARD_MODE_NON_STANDARD, "Stabilized", MODE_PROPERTY_ADVANCED),
        (FlightMode.TAKEOFF, STANDARD_MODE_TAKEOFF, "", MODE_PROPERTY_ADVANCED),
        (FlightMode.LAND, STANDARD_MODE_LAND, "", MODE_PROPERTY_ADVANCED),
    )
    VALIDATES_LATITUDE = False  # PX4 1.17 accepts latitude 123 in an upload
    HOME_IS_MISSION_ITEM_0 = False
    # NAV_WAYPOINT..NAV_TAKEOFF, LOITER_TO_ALT, DELAY, VTOL_TAKEOFF/LAND, DO_JUMP..DO_SET_ROI, DO_DIGICAM_*,
    # DO_MOUNT_*, DO_SET_CAM_TRIGG_DIST, DO_VTOL_TRANSITION, DO_SET_ROI_*, IMAGE/VIDEO, SET_CAMERA_*, GIMBAL.
    MISSION_COMMANDS = frozenset({16, 17, 18, 19, 20, 21, 22, 31, 84, 85, 93, 95, 112, 177, 178, 179, 183, 184, 189,
                                  195, 196, 197, 201, 202, 203, 204, 205, 206, 211, 214, 3000, 2000, 2001, 2003,
                                  2004, 2500, 2501, 530, 531, 532, 1000, 1001, 4000, 4001})

    @staticmethod
    def store_mission_item(item: MissionItem) -> MissionItem:
        return item

    @classmethod
    def battery_params(cls, capacity_mah: float) -> dict[str, float]:
        return {"BAT1_CAPACITY": round(capacity_mah)}  # the thresholds are fractions already

    # -- command acceptance --------------------------------------------------------------------------
    def do_set_mode(self, now: float, custom_mode: int, custom_sub_mode: float) -> MavResult:
        sub = int(custom_sub_mode) if math.isfinite(custom_sub_mode) else 0
        mode = flavors.decode_px4_command(custom_mode, sub)
        if mode is None:
            return MavResult.DENIED
        return self.set_mode(now, mode)

    def change_speed(self, speed_m_s: float) -> None:
        self.params.set("MPC_XY_CRUISE", speed_m_s)

    # -- status and arming ---------------------------------------------------------------------------
    def position_valid(self, now: float) -> bool:
        return True

    def _arming_refused_by_mode(self, now: float) -> MavResult | None:
        if self.mode is FlightMode.OFFBOARD and not self._setpoint_fresh(now):
            return MavResult.DENIED
        return None

    def _after_disarm(self) -> None:
        if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
            self.mode = FlightMode.HOLD
            self._hold_point = self._sensed.pos_enu_m if self._sensed else self.home_enu_m

    def _disarm_delay_s(self) -> float:
        if self._has_flown:  # real dynamics: the land detector's ground contact, maybe landed, landed (1/3 s each)
            return self.params.get("COM_DISARM_LAND") + (LAND_DETECTOR_S if self.options.real_dynamics else 0.0)
        return self.params.get("COM_DISARM_PRFLT")

    # -- modes and take-off --------------------------------------------------------------------------
    def _refuse_mode(self, now: float, mode: FlightMode) -> MavResult | None:
        if mode is FlightMode.OFFBOARD and not self._setpoint_fresh(now):
            self._say(Severity.CRITICAL, "Switching to Offboard is currently not available")
            return MavResult.TEMPORARILY_REJECTED
        return None

    def _enter_offboard(self, here: Vec3) -> None:
        pass  # OFFBOARD flies the setpoint stream it was entered with

    def _enter_reposition(self, now: float) -> None:
        self._set_mode(FlightMode.HOLD, now)

    def _takeoff(self, now: float, alt_param_m: float, here: Vec3) -> MavResult:
        if math.isfinite(alt_param_m) and alt_param_m != 0.0:
            alt_rel = alt_param_m - self.amsl_home_m
        else:
            alt_rel = self.params.get("MIS_TAKEOFF_ALT")
        self._takeoff_alt_m = self.home_enu_m[2] + max(1.0, alt_rel)
        self._takeoff_cmd_s = now
        self._hold_point = (here[0], here[1], self._takeoff_alt_m)
        self._set_mode(FlightMode.TAKEOFF, now)
        self.mode = FlightMode.TAKEOFF
        return MavResult.ACCEPTED

    @property
    def flying_own_takeoff(self) -> bool:
        return False

    def _tilt_time_constant_s(self) -> float:
        # mc_att_control: a P loop on the attitude error (MC_ROLL_P / MC_PITCH_P, 1/s) over a fast rate loop.
        p = min(self.params.get("MC_ROLL_P"), self.params.get("MC_PITCH_P"))
        return 1.0 / p if p > 0 else 0.0

    def _takeoff_climb_limit(self, now: float) -> float:
        if not self.options.real_dynamics:
            return self.params.get("MPC_TKO_SPEED")
        # mc_pos_control's TakeoffHandling: no climb until COM_SPOOLUP_TIME after arming, then the upward
        # speed limit ramps from -g / MPC_Z_VEL_P_ACC to MPC_TKO_SPEED over MPC_TKO_RAMP_T.
        p = self.params
        speed = p.get("MPC_TKO_SPEED")
        start = max(self._armed_at_s + p.get("COM_SPOOLUP_TIME"), getattr(self, "_takeoff_cmd_s", now))
        if now < start:
            return 0.0
        ramp_s = p.get("MPC_TKO_RAMP_T")
        if ramp_s <= 0.0 or now - start >= ramp_s:
            return speed
        v0 = -_G / max(p.get("MPC_Z_VEL_P_ACC"), 0.01)
        return v0 + (now - start) / ramp_s * (speed - v0)

    # -- external setpoints (OFFBOARD) ---------------------------------------------------------------
    def _after_setpoint(self) -> None:
        pass

    def _setpoint_usable(self, now: float, s: SensedState, sp: Setpoint) -> bool:
        return not now - self.latest_setpoint_s > self.params.get("COM_OF_LOSS_T")

    def _offboard_follows_setpoints(self) -> bool:
        return True  # PX4 OFFBOARD flies the setpoints from the ground up

    def _wants_climb_in_mode(self, now: float, s: SensedState) -> bool:
        if self.mode is FlightMode.OFFBOARD:
            target = self._offboard_target(now, s)
            return target is not None and self._offboard_climbs(target, s)
        if self.mode in (FlightMode.HOLD, FlightMode.POSCTL):
            return self._hold_point[2] > s.pos_enu_m[2] + 0.3
        return False

    def _setpoint_fresh(self, now: float) -> bool:
        return now - self.latest_setpoint_s <= self.params.get("COM_OF_LOSS_T")

    # -- guidance ------------------------------------------------------------------------------------
    def _limits(self) -> SpeedLimits:
        p = self.params
        return SpeedLimits(p.get("MPC_XY_CRUISE"), p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN"))

    def _offboard_limits(self) -> SpeedLimits:
        p = self.params
        return SpeedLimits(p.get("MPC_XY_VEL_MAX"), p.get("MPC_Z_VEL_MAX_UP"), p.get("MPC_Z_VEL_MAX_DN"))

    def _shape(self, target: Target, s: SensedState, dt_s: float) -> Target:
        return target  # OFFBOARD setpoints go straight to PositionControl; Hold's own targets are points

    def _gains(self) -> GuidanceGains:
        # mc_pos_control's PositionControl: P position, PID velocity (D on the MPC_VELD_LP-filtered velocity
        # derivative); the horizontal acceleration is bounded by the tilt limit MPC_TILTMAX_AIR only.
        p = self.params
        tilt = math.radians(min(max(p.get("MPC_TILTMAX_AIR"), 1.0), 89.0))
        real = self.options.real_dynamics  # the I and D terms only with real dynamics
        return GuidanceGains(
            kp_pos_xy_1_s=p.get("MPC_XY_P"), kp_pos_z_1_s=p.get("MPC_Z_P"),
            kp_vel_xy_1_s=p.get("MPC_XY_VEL_P_ACC"), kp_vel_z_1_s=p.get("MPC_Z_VEL_P_ACC"),
            ki_vel_xy_1_s2=p.get("MPC_XY_VEL_I_ACC") if real else 0.0,
            ki_vel_z_1_s2=p.get("MPC_Z_VEL_I_ACC") if real else 0.0,
            kd_vel_xy=p.get("MPC_XY_VEL_D_ACC") if real else 0.0, kd_vel_z=p.get("MPC_Z_VEL_D_ACC") if real else 0.0,
            vel_deriv_lp_hz=p.get("MPC_VELD_LP"), acc_max_xy_m_s2=_G * math.tan(tilt), acc_max_z_m_s2=4.0,
            int_max_xy_m_s2=_G * math.tan(tilt), int_max_z_m_s2=_G)

    def _land_speed(self, height_m: float) -> float:
        # FlightTaskAuto: MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below MPC_LAND_ALT2, linear in
        # between. (MPC_LAND_CRWL below MPC_LAND_ALT3 needs a distance sensor, which SIH's quadx lacks.)
        p = self.params
        if not self.options.real_dynamics:
            return p.get("MPC_LAND_SPEED")
        alt1, alt2 = p.get("MPC_LAND_ALT1"), p.get("MPC_LAND_ALT2")
        slow, fast = p.get("MPC_LAND_SPEED"), p.get("MPC_Z_VEL_MAX_DN")
        if height_m <= alt2 or alt1 <= alt2:
            return slow if height_m <= alt2 else fast
        if height_m >= alt1:
            return fast
        return slow + (fast - slow) * (height_m - alt2) / (alt1 - alt2)

    def _manual_target(self) -> Target:
        return Target(pos_enu_m=self._hold_point)

    def _rtl_alt_m(self) -> float:
        return self.home_enu_m[2] + self.params.get("RTL_RETURN_ALT")

    def _rtl_final_above_home_m(self) -> float:
        return self.params.get("RTL_DESCEND_ALT")

    def _acceptance_radius_m(self) -> float:
        return self.params.get("NAV_ACC_RAD")

    # -- failsafes -----------------------------------------------------------------------------------
    def _offboard_loss(self, now: float) -> None:
        if self.mode is not FlightMode.OFFBOARD:
            return
        if now - self.latest_setpoint_s <= self.params.get("COM_OF_LOSS_T"):
            return
        self._say(Severity.WARNING, "Failsafe: offboard control lost")
        action = int(self.params.get("COM_OBL_RC_ACT"))
        if not self.armed or not self.in_air:
            self._set_mode(FlightMode.HOLD, now)
        elif action == 3:
            self._set_mode(FlightMode.RTL, now)
        elif action == 4:
            self._set_mode(FlightMode.LAND, now)
        else:
            self._set_mode(FlightMode.HOLD, now)

    def _datalink_loss_action(self) -> tuple[float, FlightMode | None]:
        action, timeout = int(self.params.get("NAV_DLL_ACT")), self.params.get("COM_DL_LOSS_T")
        mode = {1: FlightMode.HOLD, 2: FlightMode.RTL, 3: FlightMode.LAND}.get(action)
        return timeout, mode

    def _battery(self, now: float) -> None:
        soc = self.soc_frac()
        b = self._batt
        p = self.params
        low, crit, emerg = p.get("BAT_LOW_THR"), p.get("BAT_CRIT_THR"), p.get("BAT_EMERGEN_THR")
        action = int(p.get("COM_LOW_BAT_ACT"))
        if soc <= low and not b.low_done:
            b.low_done = True
            self._say(Severity.WARNING, f"Low battery level! ({soc * 100:.0f}% remaining)")
        if soc <= crit and not b.crit_done:
            b.crit_done = True
            self._say(Severity.CRITICAL, "Critical battery level!")
            if self.in_air and action == 2:
                self._set_mode(FlightMode.LAND, now)
            elif self.in_air and action == 3:
                self._set_mode(FlightMode.RTL, now)
        if soc <= emerg and not b.emerg_done:
            b.emerg_done = True
            self._say(Severity.EMERGENCY, "Emergency battery level! Landing")
            if self.in_air and action >= 2:
                self._set_mode(FlightMode.LAND, now)
