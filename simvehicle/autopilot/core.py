"""The autopilot inside each simulated vehicle, as a pure state machine (no I/O, no clock).

Theory of operation
-------------------
The MAVLink server turns messages into calls on `Autopilot` (``arm``, ``takeoff``, ``set_mode``,
``setpoint`` ...), each stamped with vehicle time ``now`` and answered with a `MavResult`. Every control tick
(100 Hz) the world calls ``update(now, sensed)``, which runs failsafes and the current mode's guidance and
returns an `InnerCommand` for the attitude loop in `physics`. What the autopilot has to say (STATUSTEXT,
MISSION_ITEM_REACHED, mode changes) queues up in ``events``; the server drains it.

Modes (common names, see `skybid.flavors`): HOLD/BRAKE hold a point; TAKEOFF climbs then holds (PX4); LAND
descends and disarms on the ground; RTL climbs, returns, descends and lands; MISSION flies the uploaded items;
OFFBOARD (PX4 OFFBOARD, ArduPilot GUIDED) follows external setpoints. This module is what both flavours
share; where they differ it calls a hook of `simvehicle.autopilot.flavor.FlavorRules`, implemented in
`simvehicle.autopilot.px4` and `simvehicle.autopilot.ardupilot` (`simvehicle.autopilot.factory` picks one),
each hook named after what the real autopilot does:

* PX4: OFFBOARD needs a fresh setpoint stream (COM_OF_LOSS_T) to enter; losing it falls back per
  COM_OBL_RC_ACT (Hold by default). Takeoff goes through AUTO.TAKEOFF to MIS_TAKEOFF_ALT (param7 is AMSL).
  Auto-disarm COM_DISARM_PRFLT before takeoff, COM_DISARM_LAND after landing.
* ArduPilot: setpoints act only in GUIDED and only after a takeoff; velocity/acceleration targets older
  than GUID_TIMEOUT make it brake and hold. NAV_TAKEOFF needs GUIDED + armed, param7 is relative to home.
  A pre-arm "EKF not ready" period after boot; auto-disarm after DISARM_DELAY on the ground.
* Both: datalink loss (GCS heartbeats) per NAV_DLL_ACT / FS_GCS_ENABLE; battery low/critical per
  COM_LOW_BAT_ACT / BATT_FS_*; a depleted battery stops the motors (the world enforces that physically).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

from simvehicle.autopilot.flavor import FlavorRules
from simvehicle.autopilot.guidance import SpeedLimits, Target, TrackerState, horizontal_distance, track
from simvehicle.autopilot.interface import (
    AttitudeTarget,
    BootTimeline,
    CurrentItemChanged,
    Event,
    InnerCommand,
    ItemReached,
    LandedState,
    MavResult,
    SensedState,
    Setpoint,
    Severity,
    StatusText,
    Vec3,
    VehicleOptions,
)
from simvehicle.autopilot.parameters import ParamTable
from skybid.flavors import FlightMode
from skybid.frames import GeoOrigin, wrap_pi
from skybid.missionproto import GLOBAL_FRAMES, MissionItem, MissionResult

__all__ = ["AttitudeTarget", "Autopilot", "CurrentItemChanged", "Event", "InnerCommand", "ItemReached",
           "LandedState", "MavResult", "SensedState", "Setpoint", "Severity", "StatusText", "VehicleOptions"]


class _RtlPhase(enum.Enum):
    CLIMB = 1
    RETURN = 2
    DESCEND = 3
    LAND = 4


@dataclass(slots=True)
class _Batt:
    low_done: bool = False
    crit_done: bool = False
    emerg_done: bool = False


@dataclass(slots=True)
class _Mission:
    current: int = 0
    reached_at_s: float | None = None
    takeoff_done: bool = False
    landing: bool = False
    finished: bool = False
    started: bool = False  # flown or set current since the upload (ArduPilot reports item 0 until then)


class Autopilot(FlavorRules):
    """One vehicle's flight modes, arming, failsafes and guidance: the part both flavours share.

    A flavour (`simvehicle.autopilot.px4.Px4Autopilot`, `simvehicle.autopilot.ardupilot.ArduPilotAutopilot`)
    fills in the class constants and the hooks of `FlavorRules`; `simvehicle.autopilot.factory.make_autopilot`
    picks one by `Flavor`. Hooks are called at the points where the flavours differ and nowhere else.
    """

    def __init__(self, params: ParamTable, home_enu_m: Vec3, home_yaw_rad: float = 0.0,
                 options: VehicleOptions = VehicleOptions(), origin: GeoOrigin = GeoOrigin()) -> None:
        self.flavor = self.FLAVOR
        self.origin = origin
        self.params = params
        self.options = options
        self.boot = options.boot if options.boot is not None else BootTimeline.fast(options.prearm_delay_s)
        self.home_enu_m = home_enu_m
        self.home_yaw_rad = home_yaw_rad
        self.mode = self.INITIAL_MODE
        self.armed = False
        self.landed_state = LandedState.ON_GROUND
        self.events: deque[Event] = deque()
        self.mission_items: list[MissionItem] = []
        self.battery_capacity_ah = self._param_capacity_ah()
        self.latest_setpoint: Setpoint | None = None
        self.latest_setpoint_s = -math.inf
        self.latest_attitude: AttitudeTarget | None = None
        self.last_gcs_heartbeat_s: float | None = None
        self.target: Target = Target()
        self.target_yaw_rad = home_yaw_rad
        self._sensed: SensedState | None = None
        self._hold_point: Vec3 = home_enu_m
        self._armed_at_s = 0.0
        self._landed_at_s: float | None = 0.0
        self._has_flown = False
        self._takeoff_alt_m = 0.0
        self._guided_takeoff_done = False
        self._rtl_phase = _RtlPhase.CLIMB
        self._mission = _Mission()
        self._batt = _Batt()
        self._dll_done = False
        self._prearm_reported = False
        self._ap_brake_stopped = False
        self._yaw_rate_at_s: float | None = None  # when the yaw-rate setpoint was last integrated
        self._tracker = TrackerState()  # the velocity loop's integral and filtered derivative
        self._guided_at_s: float | None = None  # the last tick the position controller ran
        self._tilt_acc: tuple[float, float] | None = None  # the lagged horizontal acceleration (real dynamics)

    # -- status -------------------------------------------------------------------------------------
    def prearm_ok(self, now: float) -> bool:
        return now >= self.boot.armable_s

    def link_up(self, now: float) -> bool:
        """Booted far enough to speak MAVLink (before, the vehicle is silent and deaf)."""
        return now >= self.boot.link_s

    def booting(self, now: float) -> bool:
        """HEARTBEAT system_status still BOOT / UNINIT."""
        return now < self.boot.standby_s

    def origin_set(self, now: float) -> bool:
        return now >= self.boot.origin_s

    def soc_frac(self) -> float:
        used = self._sensed.charge_used_ah if self._sensed else 0.0
        cap = self._param_capacity_ah()
        return max(0.0, 1.0 - used / cap) if cap > 0 else 0.0

    def _param_capacity_ah(self) -> float:
        return self.params.get(self.CAPACITY_PARAM) / 1000.0

    @property
    def amsl_home_m(self) -> float:
        """Home altitude above mean sea level (follows DO_SET_HOME)."""
        return self.origin.alt_amsl_m + self.home_enu_m[2]

    @property
    def in_air(self) -> bool:
        return self.landed_state not in (LandedState.ON_GROUND, LandedState.UNDEFINED)

    def _say(self, severity: Severity, text: str) -> None:
        self.events.append(StatusText(severity, text))

    def _set_mode(self, mode: FlightMode, now: float) -> None:
        if mode is self.mode:
            return
        s = self._sensed
        here = s.pos_enu_m if s else self.home_enu_m
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.BRAKE, FlightMode.POSCTL, FlightMode.ALTCTL):
            self._hold_point = self._braking_point(here, s.vel_enu_m_s if s else (0.0, 0.0, 0.0))
        elif mode is FlightMode.RTL:
            self._rtl_phase = _RtlPhase.CLIMB
        elif mode is FlightMode.LAND:
            self._hold_point = here
        elif mode is FlightMode.OFFBOARD:
            self._enter_offboard(here)
        elif mode is FlightMode.MISSION:
            self._mission.reached_at_s = None
            self._mission.finished = False

    @staticmethod
    def _braking_point(p: Vec3, v: Vec3) -> Vec3:
        # Stop with ~2 m/s² deceleration instead of snapping back to where the mode was entered.
        return (p[0] + v[0] * abs(v[0]) / 4.0, p[1] + v[1] * abs(v[1]) / 4.0, p[2])

    # -- commands -----------------------------------------------------------------------------------
    def arm(self, now: float, force: bool = False) -> MavResult:
        if self.armed:
            return MavResult.ACCEPTED
        if not force:
            if not self.prearm_ok(now):
                text, result = self.PREARM_DENIED
                self._say(Severity.CRITICAL, text)
                return result
            if self.soc_frac() <= 0.0:
                self._say(Severity.CRITICAL, "Arming denied: battery empty")
                return MavResult.DENIED
            if self.in_air:
                return MavResult.DENIED
            if self.mode in (FlightMode.LAND, FlightMode.RTL, FlightMode.TAKEOFF):
                self._say(Severity.CRITICAL, f"Arming denied: not in {self.mode.name} mode")
                return MavResult.DENIED
            refused = self._arming_refused_by_mode(now)
            if refused is not None:
                return refused
        self.armed = True
        self._armed_at_s = now
        self._has_flown = False
        self._guided_takeoff_done = False
        self._say(Severity.INFO, self.ARMED_TEXT)
        return MavResult.ACCEPTED

    def disarm(self, now: float, force: bool = False) -> MavResult:
        if not self.armed:
            return MavResult.ACCEPTED
        if self.in_air and not force:
            self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return MavResult.DENIED
        self._disarm("Disarmed by external command" if not force else "Disarmed by kill switch")
        return MavResult.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._say(Severity.INFO, why)
        self._after_disarm()

    def takeoff(self, now: float, alt_param_m: float) -> MavResult:
        """NAV_TAKEOFF. param7 is AMSL on PX4 (NaN -> MIS_TAKEOFF_ALT) and relative to home on ArduPilot."""
        if not self.armed:
            self._say(Severity.CRITICAL, "Takeoff denied: disarmed")
            return self.TAKEOFF_DISARMED_RESULT
        here = self._sensed.pos_enu_m if self._sensed else self.home_enu_m
        return self._takeoff(now, alt_param_m, here)

    @property
    def following_setpoints(self) -> bool:
        """Armed and flown by the companion's setpoints (OFFBOARD / GUIDED), not by the autopilot itself (an
        ArduPilot in GUIDED idles on the ground and flies its take-off itself until the first setpoint)."""
        if not self.armed or self.mode is not FlightMode.OFFBOARD:
            return False
        return self._offboard_follows_setpoints()

    def land(self, now: float) -> MavResult:
        if not self.armed and not self.in_air:
            self._set_mode(FlightMode.LAND, now)
            return MavResult.ACCEPTED
        self._set_mode(FlightMode.LAND, now)
        return MavResult.ACCEPTED

    def return_to_launch(self, now: float) -> MavResult:
        self._set_mode(FlightMode.RTL, now)
        return MavResult.ACCEPTED

    def set_mode(self, now: float, mode: FlightMode) -> MavResult:
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(now, math.nan) if self.armed else MavResult.DENIED
        refused = self._refuse_mode(now, mode)
        if refused is not None:
            return refused
        if mode is FlightMode.MISSION and not self._flyable_items():
            self._say(Severity.CRITICAL, "Mission rejected: no mission available")
            return self.NO_MISSION_RESULT
        if mode is FlightMode.MISSION and self.mode is not FlightMode.MISSION:
            restart = self._first_flown_seq()  # a finished mission starts over (ArduPilot: at item 1)
            self._mission = _Mission(current=self._mission.current if not self._mission.finished else restart,
                                     started=True)
        self._set_mode(mode, now)
        return MavResult.ACCEPTED

    def reposition(self, now: float, pos_enu_m: Vec3) -> MavResult:
        """DO_REPOSITION: PX4 flies there in Hold, ArduPilot in GUIDED."""
        if not self.armed or not self.in_air:
            return MavResult.DENIED
        self._enter_reposition(now)
        self._hold_point = pos_enu_m
        return MavResult.ACCEPTED

    def mission_start(self, now: float, first: int = 0) -> MavResult:
        if not self._flyable_items():
            return MavResult.DENIED
        self._mission = _Mission(current=max(first, self._first_flown_seq()), started=True)
        self.events.append(CurrentItemChanged(self._mission.current))
        self._set_mode(FlightMode.MISSION, now)
        self.mode = FlightMode.MISSION
        return MavResult.ACCEPTED

    def set_current_item(self, seq: int) -> bool:
        if not 0 <= seq < len(self.mission_items):
            return False
        self._mission = _Mission(current=seq, started=True)
        self.events.append(CurrentItemChanged(seq))
        return True

    def validate_mission(self, items: list[MissionItem]) -> MissionResult | None:
        """A complete upload as the real one checks it: an unknown command is UNSUPPORTED, and (ArduPilot) a
        latitude off the Earth INVALID_PARAM5_X; None accepts it."""
        for item in items:
            if item.command not in self.MISSION_COMMANDS:
                return MissionResult.UNSUPPORTED
            if self.VALIDATES_LATITUDE and item.frame in GLOBAL_FRAMES and abs(item.x) > 900_000_000:
                return MissionResult.INVALID_PARAM5_X
        return None

    def replace_mission(self, items: list[MissionItem]) -> None:
        self.mission_items = items
        self._mission = _Mission(current=self._first_flown_seq())
        if self.mode is FlightMode.MISSION:
            self._set_mode(FlightMode.HOLD, 0.0)

    def _first_flown_seq(self) -> int:
        # ArduPilot keeps home in item 0 and starts AUTO at item 1; a mission of only item 0 is no mission
        # (MAVSDK's clear_mission() uploads exactly that).
        return self.FIRST_MISSION_SEQ

    def _flyable_items(self) -> bool:
        return len(self.mission_items) > self._first_flown_seq()

    def setpoint(self, now: float, sp: Setpoint) -> None:
        """SET_POSITION_TARGET_*: stored in any mode (PX4 needs the stream before OFFBOARD)."""
        self.latest_setpoint = sp
        self.latest_setpoint_s = now
        self.latest_attitude = None
        self._ap_brake_stopped = False
        self._after_setpoint()

    def attitude_target(self, now: float, att: AttitudeTarget) -> None:
        self.latest_attitude = att
        self.latest_setpoint_s = now

    def gcs_heartbeat(self, now: float) -> None:
        self.last_gcs_heartbeat_s = now
        self._dll_done = False

    # -- the control tick ---------------------------------------------------------------------------
    def update(self, now: float, s: SensedState) -> InnerCommand:
        self._sensed = s
        self._update_landed(now, s)
        self._failsafes(now, s)
        if not self.armed:
            self._reset_tracker()
            return InnerCommand(motors_on=False, yaw_rad=s.yaw_rad)
        if self.landed_state is LandedState.ON_GROUND and not self._wants_climb(now, s):
            self._reset_tracker()  # no integral wind-up on the ground (both autopilots reset it there)
            return InnerCommand(motors_on=True, idle=True, yaw_rad=s.yaw_rad)
        return self._guide(now, s)

    def _reset_tracker(self) -> None:
        self._tracker.reset()
        self._guided_at_s = None
        self._tilt_acc = None

    def _tilt_response(self, acc: Vec3, dt_s: float) -> Vec3:
        """Real dynamics: the horizontal acceleration follows the demand with the attitude loop's time constant
        (skybid's own attitude loop, in the physics, is much faster than the real autopilots')."""
        tau = self._tilt_time_constant_s() if self.options.real_dynamics else 0.0
        if tau <= 0.0:
            return acc
        prev = self._tilt_acc if self._tilt_acc is not None else (0.0, 0.0)
        k = min(1.0, dt_s / tau) if dt_s > 0 else 0.0
        ax, ay = prev[0] + k * (acc[0] - prev[0]), prev[1] + k * (acc[1] - prev[1])
        self._tilt_acc = (ax, ay)
        return (ax, ay, acc[2])

    def _update_landed(self, now: float, s: SensedState) -> None:
        if s.on_ground:
            if self.landed_state is not LandedState.ON_GROUND:
                if self._landed_at_s is None:
                    self._landed_at_s = now
                self.landed_state = LandedState.ON_GROUND
                if self._has_flown:
                    self._say(Severity.INFO, "Landing detected")
            if self._landed_at_s is None:
                self._landed_at_s = now
            if self.armed:
                delay = self._disarm_delay_s()
                since = now - (self._landed_at_s if self._has_flown else max(self._armed_at_s, self._landed_at_s))
                if delay > 0 and since >= delay:
                    self._disarm("Disarmed by landing" if self._has_flown else "Disarmed by auto preflight disarming")
                    self._has_flown = False
        else:
            self._landed_at_s = None
            self._has_flown = True
            if self.mode is FlightMode.LAND or (self.mode is FlightMode.RTL and self._rtl_phase is _RtlPhase.LAND):
                self.landed_state = LandedState.LANDING
            elif self.mode is FlightMode.TAKEOFF or (
                    s.pos_enu_m[2] - self.home_enu_m[2] < 0.5 and s.vel_enu_m_s[2] > 0.2):
                self.landed_state = LandedState.TAKEOFF
            else:
                self.landed_state = LandedState.IN_AIR

    def _wants_climb(self, now: float, s: SensedState) -> bool:
        """Does the current mode ask an armed vehicle on the ground to lift off?"""
        if self.mode is FlightMode.TAKEOFF:
            return True
        if self.mode is FlightMode.MISSION:
            # A mission that has ended (its LAND item done) does not lift off again: the vehicle idles on the
            # ground and auto-disarms, as both autopilots do.
            return not self._mission.finished
        return self._wants_climb_in_mode(now, s)

    @staticmethod
    def _offboard_climbs(t: Target, s: SensedState) -> bool:
        if t.acc_enu_m_s2 is not None and t.pos_enu_m is None and t.vel_enu_m_s is None:
            return t.acc_enu_m_s2[2] > 0.05
        if t.vel_enu_m_s is not None and t.vel_enu_m_s[2] > 0.05:
            return True
        return t.pos_enu_m is not None and t.pos_enu_m[2] > s.pos_enu_m[2] + 0.1

    def _guide(self, now: float, s: SensedState) -> InnerCommand:
        limits = self._limits()
        yaw = self.target_yaw_rad
        mode = self.mode
        target: Target
        if mode is FlightMode.OFFBOARD:
            if self.latest_attitude is not None and self._attitude_fresh(now):
                att = self.latest_attitude
                return InnerCommand(motors_on=True, attitude=att, yaw_rad=att.yaw_rad)
            off = self._offboard_target(now, s)
            if off is None:
                target = Target(pos_enu_m=self._hold_point)
            else:
                target = off
                limits = self._offboard_limits()
            yaw = self.target_yaw_rad
        elif mode is FlightMode.TAKEOFF:  # only PX4 has a TAKEOFF mode (ArduPilot takes off in GUIDED)
            limits = SpeedLimits(limits.xy_m_s, self._takeoff_climb_limit(now), limits.down_m_s)
            target = Target(pos_enu_m=self._hold_point)
            if s.pos_enu_m[2] >= self._takeoff_alt_m - 0.2:
                self._say(Severity.INFO, "Takeoff detected")
                self._set_mode(FlightMode.HOLD, now)
                self._hold_point = (s.pos_enu_m[0], s.pos_enu_m[1], self._takeoff_alt_m)
        elif mode is FlightMode.LAND:
            target = self._land_target(s)
        elif mode is FlightMode.RTL:
            target = self._rtl_target(now, s)
        elif mode is FlightMode.MISSION:
            target = self._mission_target(now, s)
        else:  # HOLD, BRAKE, POSCTL, ALTCTL, STABILIZED, MANUAL: hold a point (no RC in the simulator)
            manual = mode in (FlightMode.ALTCTL, FlightMode.STABILIZED, FlightMode.MANUAL)
            target = self._manual_target() if manual else Target(pos_enu_m=self._hold_point)
        self.target = target
        dt_s = 0.0 if self._guided_at_s is None else min(max(now - self._guided_at_s, 0.0), 0.1)
        self._guided_at_s = now
        acc = track(s.pos_enu_m, s.vel_enu_m_s, self._shape(target, s, dt_s), limits, self._gains(), self._tracker,
                    dt_s)
        acc = self._tilt_response(acc, dt_s)
        return InnerCommand(acc_enu_m_s2=acc, yaw_rad=yaw, motors_on=True)

    def _attitude_fresh(self, now: float) -> bool:
        return now - self.latest_setpoint_s <= self._offboard_timeout_s()

    def _offboard_timeout_s(self) -> float:
        return self.params.get(self.OFFBOARD_TIMEOUT_PARAM)

    def _offboard_target(self, now: float, s: SensedState) -> Target | None:
        """The target a fresh external setpoint asks for, or None."""
        sp = self.latest_setpoint
        if sp is None:
            return None
        if not self._setpoint_usable(now, s, sp):
            return None
        if sp.yaw_rad is not None:
            self.target_yaw_rad = sp.yaw_rad
            self._yaw_rate_at_s = None
        elif sp.yaw_rate_rad_s is not None:
            # Integrate the rate into the heading target. (A fixed lead ahead of the current heading would make
            # the achieved rate depend on the yaw loop's gain.) The target stays within 0.5 rad of the heading so
            # that a rate the vehicle cannot follow does not wind up.
            dt = 0.0 if self._yaw_rate_at_s is None else min(max(now - self._yaw_rate_at_s, 0.0), 0.1)
            self._yaw_rate_at_s = now
            lead = wrap_pi(self.target_yaw_rad + sp.yaw_rate_rad_s * dt - s.yaw_rad)
            self.target_yaw_rad = s.yaw_rad + max(-0.5, min(0.5, lead))
        else:
            self._yaw_rate_at_s = None
        return Target(sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2)

    def _land_target(self, s: SensedState) -> Target:
        p = self._hold_point
        speed = self._land_speed(s.pos_enu_m[2] - self.home_enu_m[2])  # the ground is at home's height
        return Target(pos_enu_m=(p[0], p[1], s.pos_enu_m[2]), vel_enu_m_s=(0.0, 0.0, -speed))

    def _rtl_target(self, now: float, s: SensedState) -> Target:
        home = self.home_enu_m
        if self._rtl_phase is _RtlPhase.CLIMB:
            cruise_alt = max(self._rtl_alt_m(), s.pos_enu_m[2])
        else:
            cruise_alt = self._hold_point[2]
        if self._rtl_phase is _RtlPhase.CLIMB:
            self._hold_point = (s.pos_enu_m[0], s.pos_enu_m[1], cruise_alt)
            if horizontal_distance(s.pos_enu_m, home) < 1.0 and not self.in_air:
                self._rtl_phase = _RtlPhase.LAND
            elif s.pos_enu_m[2] >= cruise_alt - 0.5:
                self._rtl_phase = _RtlPhase.RETURN
                self._hold_point = (home[0], home[1], cruise_alt)
            else:
                return Target(pos_enu_m=self._hold_point)
        if self._rtl_phase is _RtlPhase.RETURN:
            target = (home[0], home[1], self._hold_point[2])
            if horizontal_distance(s.pos_enu_m, home) < 0.5 and math.hypot(s.vel_enu_m_s[0], s.vel_enu_m_s[1]) < 0.5:
                self._rtl_phase = _RtlPhase.DESCEND
            return Target(pos_enu_m=target)
        if self._rtl_phase is _RtlPhase.DESCEND:
            final = home[2] + self._rtl_final_above_home_m()
            if s.pos_enu_m[2] <= final + 0.3:
                self._rtl_phase = _RtlPhase.LAND
            return Target(pos_enu_m=(home[0], home[1], min(final, s.pos_enu_m[2])))
        self._hold_point = (home[0], home[1], s.pos_enu_m[2])
        return self._land_target(s)

    # -- missions -----------------------------------------------------------------------------------
    def _item_position(self, item: MissionItem, s: SensedState) -> Vec3:
        """Mission item position in ENU; a zero lat/lon means 'here'."""
        if item.frame == 1:  # MAV_FRAME_LOCAL_NED: x north, y east in metres
            return (float(item.y), float(item.x), -item.z)
        if item.x == 0 and item.y == 0:
            xy = (s.pos_enu_m[0], s.pos_enu_m[1])
        else:
            e, n, _ = self.origin.to_enu(item.x * 1e-7, item.y * 1e-7, 0.0)
            xy = (e, n)
        if item.frame in (0, 5):  # global, AMSL
            z = item.z - self.origin.alt_amsl_m
        else:  # relative to home (3, 6) and anything else
            z = self.home_enu_m[2] + item.z
        return (xy[0], xy[1], z)

    def _mission_target(self, now: float, s: SensedState) -> Target:
        m = self._mission
        items = self.mission_items
        while m.current < len(items) and items[m.current].command not in (16, 20, 21, 22):
            self._reach(m.current, now)  # DO_* and unsupported items: done at once
        if m.current >= len(items):
            if not m.finished:
                m.finished = True
                self._say(Severity.INFO, self.MISSION_DONE_TEXT)
                self._hold_point = s.pos_enu_m
            return Target(pos_enu_m=self._hold_point)
        item = items[m.current]
        if item.command == 20:  # NAV_RETURN_TO_LAUNCH
            self._reach(m.current, now)
            self._set_mode(FlightMode.RTL, now)
            return Target(pos_enu_m=s.pos_enu_m)
        if item.command == 22:  # NAV_TAKEOFF
            alt = self._item_position(item, s)[2]
            if not m.takeoff_done:
                self._takeoff_alt_m = alt
                self._hold_point = (s.pos_enu_m[0], s.pos_enu_m[1], alt)
                m.takeoff_done = True
            if s.pos_enu_m[2] >= alt - 0.3:
                self._reach(m.current, now)
            return Target(pos_enu_m=self._hold_point)
        if item.command == 21:  # NAV_LAND
            if not m.landing:
                dest = self._item_position(item, s)
                self._hold_point = (dest[0], dest[1], s.pos_enu_m[2])
                m.landing = True
            if horizontal_distance(s.pos_enu_m, self._hold_point) > 0.5 and self.in_air:
                return Target(pos_enu_m=self._hold_point)
            if not self.in_air:
                self._reach(m.current, now)
                return Target(vel_enu_m_s=(0.0, 0.0, -self._land_speed(0.0)))
            return self._land_target(s)
        # NAV_WAYPOINT: fly to it, wait param1 seconds inside the acceptance radius.
        dest = self._item_position(item, s)
        radius = item.param2 if item.param2 > 0 else self._acceptance_radius_m()
        if math.dist(s.pos_enu_m, dest) <= radius:
            if m.reached_at_s is None:
                m.reached_at_s = now
            if now - m.reached_at_s >= max(0.0, item.param1):
                self._reach(m.current, now)
        return Target(pos_enu_m=dest)

    def _reach(self, seq: int, now: float) -> None:
        m = self._mission
        self.events.append(ItemReached(seq))
        m.current = seq + 1
        m.reached_at_s = None
        m.takeoff_done = False
        m.landing = False
        if m.current < len(self.mission_items):
            self.events.append(CurrentItemChanged(m.current))

    @property
    def mission_current(self) -> int:
        return self._mission.current

    @property
    def mission_current_reported(self) -> int:
        """MISSION_CURRENT's seq: ArduPilot has no current nav command (reports 0) until the mission is flown or
        an item is set current; PX4 reports the item it would fly."""
        return self._mission.current if self._mission.started or self.FIRST_MISSION_SEQ == 0 else 0

    # -- failsafes ----------------------------------------------------------------------------------
    def _failsafes(self, now: float, s: SensedState) -> None:
        self._offboard_loss(now)
        self._datalink_loss(now)
        self._battery(now)

    def _datalink_loss(self, now: float) -> None:
        if self.last_gcs_heartbeat_s is None or self._dll_done or not self.armed or not self.in_air:
            return
        timeout, mode = self._datalink_loss_action()
        if now - self.last_gcs_heartbeat_s < timeout:
            return
        self._dll_done = True
        if mode is None:
            return
        self._say(Severity.CRITICAL, self.GCS_LOST_TEXT)
        self._set_mode(mode, now)

    def reset_battery(self) -> None:
        """After a recharge or battery swap: the failsafe levels re-arm."""
        self._batt = _Batt()

