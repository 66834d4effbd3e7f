"""The autopilot state machine, flown on a point mass: arming, takeoff, land, auto-disarm, RTL, offboard /
guided setpoints, failsafes (datalink, battery), missions, and parameters changing behaviour.

The point mass follows the commanded acceleration exactly (motors off: free fall; idle: stays on the ground),
so what is tested is the autopilot's logic, not the physics kernel's tracking.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from simvehicle.autopilot.core import Autopilot
from simvehicle.autopilot.factory import autopilot_class, make_autopilot
from simvehicle.autopilot.interface import (
    CurrentItemChanged,
    ItemReached,
    LandedState,
    MavResult,
    SensedState,
    Setpoint,
    StatusText,
    VehicleOptions,
)
from simvehicle.autopilot.parameters import ParamTable
from skybid.flavors import Flavor, FlightMode
from skybid.frames import GeoOrigin
from skybid.missionproto import MissionItem

G = 9.81
DT = 0.01
ORIGIN = GeoOrigin()
PX4, AP = Flavor.PX4, Flavor.ARDUPILOT
Vec3 = tuple[float, float, float]


@dataclass
class PointMass:
    """A vehicle that does exactly what the autopilot asks; ground at the home altitude."""

    ap: Autopilot
    pos: Vec3
    vel: Vec3 = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    on_ground: bool = True
    charge_ah: float = 0.0
    t: float = 0.0
    events: list[object] = field(default_factory=list)
    trace: list[tuple[float, Vec3]] = field(default_factory=list)

    @property
    def ground_z(self) -> float:
        return self.ap.home_enu_m[2] if self.ap.home_enu_m else 0.0

    def step(self) -> None:
        s = SensedState(self.pos, self.vel, 0.0, 0.0, self.yaw, self.on_ground, self.charge_ah)
        cmd = self.ap.update(self.t, s)
        if not cmd.motors_on:
            acc: Vec3 = (0.0, 0.0, -G)
        elif cmd.idle:
            acc = (0.0, 0.0, -0.85 * G)
        elif cmd.attitude is not None:
            f = cmd.attitude.thrust_frac * self.ap.options.max_thrust_n / self.ap.options.mass_kg
            acc = (0.0, 0.0, f - G)  # level attitude targets only in these tests
        else:
            acc = cmd.acc_enu_m_s2
        self.yaw = cmd.yaw_rad
        v = tuple(self.vel[i] + acc[i] * DT for i in range(3))
        p = tuple(self.pos[i] + v[i] * DT for i in range(3))
        if p[2] <= self.ground_z:
            p, v = (p[0], p[1], self.ground_z), (0.0, 0.0, 0.0)
            self.on_ground = True
        else:
            self.on_ground = False
        self.pos, self.vel = (p[0], p[1], p[2]), (v[0], v[1], v[2])
        self.t = round(self.t + DT, 9)
        while self.ap.events:
            self.events.append(self.ap.events.popleft())
        self.trace.append((self.t, self.pos))

    def run(self, seconds: float, each: Callable[[PointMass], None] | None = None) -> None:
        for _ in range(round(seconds / DT)):
            if each is not None:
                each(self)
            self.step()

    def run_until(self, cond: Callable[[PointMass], bool], timeout_s: float,
                  each: Callable[[PointMass], None] | None = None) -> float:
        for _ in range(round(timeout_s / DT)):
            if each is not None:
                each(self)
            self.step()
            if cond(self):
                return self.t
        raise AssertionError(f"condition not met within {timeout_s} s (t={self.t}, pos={self.pos}, "
                             f"mode={self.ap.mode}, armed={self.ap.armed})")

    def texts(self) -> list[str]:
        return [e.text for e in self.events if isinstance(e, StatusText)]

    @property
    def alt(self) -> float:
        return self.pos[2] - self.ground_z


def make(flavor: Flavor, home: Vec3 = (0.0, 0.0, 0.0), prearm_s: float = 1.0, **params: float) -> PointMass:
    return build(flavor, params, home, prearm_s)


def build(flavor: Flavor, params: dict[str, float], home: Vec3 = (0.0, 0.0, 0.0),
          prearm_s: float = 1.0) -> PointMass:
    # A 2000 mAh pack, configured as the world does (the real tables boot with -1 / 3300 mAh and no thresholds).
    table = ParamTable(flavor, sysid=1, overrides=autopilot_class(flavor).battery_params(2000.0) | params)
    ap = make_autopilot(flavor, table, home, 0.0, VehicleOptions(prearm_delay_s=prearm_s), ORIGIN)
    return PointMass(ap, home)


def airborne(flavor: Flavor, alt: float = 5.0, **params: float) -> PointMass:
    """Armed and hovering at `alt` metres above home, in HOLD (PX4) or GUIDED (ArduPilot)."""
    v = build(flavor, params)
    v.run(1.0)
    if flavor is PX4:
        assert v.ap.arm(v.t) is MavResult.ACCEPTED
        assert v.ap.takeoff(v.t, ORIGIN.alt_amsl_m + alt) is MavResult.ACCEPTED
        v.run_until(lambda s: s.ap.mode is FlightMode.HOLD, 30.0)
    else:
        assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED
        assert v.ap.arm(v.t) is MavResult.ACCEPTED
        assert v.ap.takeoff(v.t, alt) is MavResult.ACCEPTED
        v.run_until(lambda s: abs(s.alt - alt) < 0.1 and abs(s.vel[2]) < 0.1, 30.0)
    v.run(2.0)
    assert v.ap.in_air and v.alt == pytest.approx(alt, abs=0.3)
    v.events.clear()
    return v


def stream(sp: Setpoint, period_s: float = 0.05) -> Callable[[PointMass], None]:
    """Send `sp` every `period_s`, as MAVSDK does (20 Hz)."""
    def each(v: PointMass) -> None:
        k = round(v.t / DT)
        if k % round(period_s / DT) == 0:
            v.ap.setpoint(v.t, sp)
    return each


def fly_to(v: PointMass, target: Vec3) -> None:
    """Reposition (PX4 Hold / ArduPilot GUIDED) and wait until there."""
    assert v.ap.reposition(v.t, target) is MavResult.ACCEPTED
    v.run_until(lambda s: math.dist(s.pos, target) < 0.2 and math.hypot(*s.vel) < 0.1, 60.0)


def mode_of(v: PointMass) -> FlightMode:
    """The current mode (a call, so that mypy does not narrow it across commands that change it)."""
    return v.ap.mode


def landed_of(v: PointMass) -> LandedState:
    return v.ap.landed_state


def hor(a: Vec3, b: Vec3 = (0.0, 0.0, 0.0)) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


# -- arming --------------------------------------------------------------------------------------------
def test_px4_arming_waits_for_the_prearm_period() -> None:
    v = make(PX4, prearm_s=2.0)
    assert not v.ap.prearm_ok(1.9)
    assert v.ap.arm(1.9) is MavResult.TEMPORARILY_REJECTED and not v.ap.armed
    assert any("not ready" in t for t in [e.text for e in v.ap.events if isinstance(e, StatusText)])
    assert v.ap.arm(2.0) is MavResult.ACCEPTED and v.ap.armed
    assert v.ap.arm(2.1) is MavResult.ACCEPTED  # idempotent: MAVSDK retries without confirmation


def test_ardupilot_arming_fails_with_need_position_estimate() -> None:
    v = make(AP, prearm_s=8.0)
    assert v.ap.arm(7.0) is MavResult.FAILED
    last = v.ap.events[-1]
    assert isinstance(last, StatusText) and last.text == "PreArm: Need Position Estimate"
    assert not v.ap.position_valid(7.0) and v.ap.position_valid(8.0)
    assert v.ap.arm(8.0) is MavResult.ACCEPTED


def test_force_arm_skips_the_checks() -> None:
    v = make(PX4, prearm_s=5.0)
    assert v.ap.arm(0.0, force=True) is MavResult.ACCEPTED


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_arming_in_air_is_denied_and_disarming_in_air_needs_force(flavor: Flavor) -> None:
    v = airborne(flavor)
    assert v.ap.disarm(v.t) is MavResult.DENIED and v.ap.armed
    assert v.ap.disarm(v.t, force=True) is MavResult.ACCEPTED and not v.ap.armed
    v.step()
    assert v.ap.in_air and v.vel[2] < 0  # motors off: it falls
    assert v.ap.arm(v.t) is MavResult.DENIED


@pytest.mark.parametrize("mode", [FlightMode.LAND, FlightMode.RTL])
def test_arming_in_land_or_rtl_is_denied(mode: FlightMode) -> None:
    v = make(PX4)
    v.run(1.0)
    v.ap.set_mode(v.t, mode)
    assert v.ap.arm(v.t) is MavResult.DENIED


def test_arming_with_an_empty_battery_is_denied() -> None:
    v = make(PX4)
    v.charge_ah = 2.0  # BAT1_CAPACITY 2000 mAh
    v.run(1.0)
    assert v.ap.soc_frac() == 0.0
    assert v.ap.arm(v.t) is MavResult.DENIED


def test_px4_arming_in_offboard_needs_a_fresh_setpoint() -> None:
    v = make(PX4)
    v.run(1.0)
    v.ap.setpoint(v.t, Setpoint(vel_enu_m_s=(0.0, 0.0, 0.0)))
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED
    assert v.ap.arm(v.t + 1.5) is MavResult.DENIED  # the stream stopped before the arm command
    v.run(1.5)
    assert v.ap.mode is FlightMode.HOLD  # and at the next tick the vehicle leaves OFFBOARD


# -- takeoff -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("takeoff_alt", "expected"), [(2.5, 2.5), (6.0, 6.0)])
def test_px4_takeoff_goes_to_hold_at_mis_takeoff_alt(takeoff_alt: float, expected: float) -> None:
    v = make(PX4, MIS_TAKEOFF_ALT=takeoff_alt)
    v.run(1.0)
    v.ap.arm(v.t)
    assert v.ap.takeoff(v.t, math.nan) is MavResult.ACCEPTED
    assert v.ap.mode is FlightMode.TAKEOFF
    v.run(0.05)
    assert v.ap.landed_state in (LandedState.TAKEOFF, LandedState.IN_AIR)
    v.run_until(lambda s: s.ap.mode is FlightMode.HOLD, 30.0)
    v.run(5.0)
    assert v.alt == pytest.approx(expected, abs=0.1) and hor(v.pos) < 0.05
    assert v.ap.landed_state is LandedState.IN_AIR and v.ap.armed
    assert "Takeoff detected" in v.texts()


def test_px4_takeoff_climbs_at_mpc_tko_speed() -> None:
    v = make(PX4, MIS_TAKEOFF_ALT=10.0, MPC_TKO_SPEED=1.0)
    v.run(1.0)
    v.ap.arm(v.t)
    v.ap.takeoff(v.t, math.nan)
    v.run(4.0)
    assert v.vel[2] == pytest.approx(1.0, abs=0.05)


def test_px4_takeoff_param7_is_amsl() -> None:
    v = make(PX4, home=(0.0, 0.0, 10.0))
    v.run(1.0)
    v.ap.arm(v.t)
    v.ap.takeoff(v.t, ORIGIN.alt_amsl_m + 10.0 + 4.0)  # 4 m above a home that is 10 m above the origin
    v.run_until(lambda s: s.ap.mode is FlightMode.HOLD, 30.0)
    v.run(3.0)
    assert v.alt == pytest.approx(4.0, abs=0.1)


def test_px4_takeoff_disarmed_is_acked_and_stays_disarmed() -> None:
    v = make(PX4)
    v.run(1.0)
    assert v.ap.takeoff(v.t, math.nan) is MavResult.ACCEPTED  # as PX4 1.17 (tests/fidelity fixture)
    assert v.ap.mode is FlightMode.HOLD and not v.ap.armed


def test_ardupilot_takeoff_needs_guided_and_armed() -> None:
    v = make(AP)
    v.run(1.0)
    assert v.ap.mode is FlightMode.STABILIZED
    v.ap.arm(v.t)
    assert v.ap.takeoff(v.t, 5.0) is MavResult.FAILED  # armed but STABILIZE
    v.ap.disarm(v.t)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    assert v.ap.takeoff(v.t, 5.0) is MavResult.FAILED  # GUIDED but disarmed
    v.ap.arm(v.t)
    assert v.ap.takeoff(v.t, 5.0) is MavResult.ACCEPTED
    assert mode_of(v) is FlightMode.OFFBOARD  # ArduPilot stays in GUIDED
    v.run(10.0)
    assert v.alt == pytest.approx(5.0, abs=0.1)


def test_ardupilot_takeoff_altitude_is_relative_to_home() -> None:
    v = make(AP, home=(3.0, 4.0, 20.0))
    v.run(1.0)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.ap.arm(v.t)
    v.ap.takeoff(v.t, 5.0)
    v.run(12.0)
    assert v.pos[2] == pytest.approx(25.0, abs=0.1)


def test_ardupilot_takeoff_climbs_at_wpnav_speed_up() -> None:
    v = make(AP, WPNAV_SPEED_UP=100.0)
    v.run(1.0)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.ap.arm(v.t)
    v.ap.takeoff(v.t, 10.0)
    v.run(4.0)
    assert v.vel[2] == pytest.approx(1.0, abs=0.05)


def test_armed_on_the_ground_without_takeoff_idles() -> None:
    for flavor in (PX4, AP):
        v = make(flavor)
        v.run(1.0)
        v.ap.arm(v.t)
        v.run(2.0)
        assert v.on_ground and v.ap.armed and v.ap.landed_state is LandedState.ON_GROUND


# -- land and auto-disarm ------------------------------------------------------------------------------
@pytest.mark.parametrize(("flavor", "params", "speed", "delay"), [
    (PX4, {}, 0.7, 2.0),
    (PX4, {"COM_DISARM_LAND": 4.0, "MPC_LAND_SPEED": 1.0}, 1.0, 4.0),
    (AP, {}, 0.5, 1.0),  # ArduCopter's LAND disarms at land_complete (its 1 s detector), not after DISARM_DELAY
    (AP, {"DISARM_DELAY": 3, "LAND_SPEED": 80}, 0.8, 1.0),
])
def test_land_then_auto_disarm_after_the_flavours_delay(flavor: Flavor, params: dict[str, float], speed: float,
                                                        delay: float) -> None:
    v = airborne(flavor, 4.0, **params)
    assert v.ap.land(v.t) is MavResult.ACCEPTED and v.ap.mode is FlightMode.LAND
    v.run(2.0)
    assert v.vel[2] == pytest.approx(-speed, abs=0.02)
    assert v.ap.landed_state is LandedState.LANDING
    t_down = v.run_until(lambda s: s.on_ground, 30.0)
    v.step()
    assert landed_of(v) is LandedState.ON_GROUND and v.ap.armed
    t_disarm = v.run_until(lambda s: not s.ap.armed, delay + 1.0)
    assert t_disarm - t_down == pytest.approx(delay, abs=0.05)
    assert "Landing detected" in v.texts()
    if flavor is PX4:
        assert mode_of(v) is FlightMode.HOLD  # PX4 leaves LAND once disarmed


@pytest.mark.parametrize(("flavor", "params", "delay"), [
    (PX4, {}, 10.0), (PX4, {"COM_DISARM_PRFLT": 4.0}, 4.0), (AP, {}, 10.0), (AP, {"DISARM_DELAY": 5}, 5.0),
])
def test_auto_disarm_before_takeoff(flavor: Flavor, params: dict[str, float], delay: float) -> None:
    v = build(flavor, params)
    v.run(3.0)
    t_arm = v.t
    v.ap.arm(v.t)
    t = v.run_until(lambda s: not s.ap.armed, delay + 1.0)
    assert t - t_arm == pytest.approx(delay, abs=0.05)
    assert any("auto preflight disarming" in x for x in v.texts())


def test_rearming_after_an_auto_disarm_starts_a_fresh_preflight_timer() -> None:
    v = make(PX4, COM_DISARM_PRFLT=2.0)
    v.run(1.0)
    v.ap.arm(v.t)
    v.run_until(lambda s: not s.ap.armed, 3.0)
    v.run(5.0)
    t_arm = v.t
    v.ap.arm(v.t)
    t = v.run_until(lambda s: not s.ap.armed, 3.0)
    assert t - t_arm == pytest.approx(2.0, abs=0.05)


# -- RTL -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("flavor", "params", "rtl_alt"), [
    (PX4, {"RTL_RETURN_ALT": 12.0, "RTL_DESCEND_ALT": 4.0}, 12.0),
    (PX4, {"RTL_RETURN_ALT": 18.0, "RTL_DESCEND_ALT": 4.0}, 18.0),
    (AP, {"RTL_ALT": 1000}, 10.0),
])
def test_rtl_climbs_returns_descends_and_lands_at_home(flavor: Flavor, params: dict[str, float],
                                                       rtl_alt: float) -> None:
    v = airborne(flavor, 3.0, **params)
    fly_to(v, (30.0, -20.0, 3.0))
    start = v.t
    assert v.ap.return_to_launch(v.t) is MavResult.ACCEPTED and v.ap.mode is FlightMode.RTL
    v.run_until(lambda s: not s.ap.armed, 200.0)
    trace = [(t, p) for t, p in v.trace if t > start]
    top = max(p[2] for _, p in trace)
    assert top == pytest.approx(rtl_alt, abs=0.6)
    # Climb first: no horizontal progress until (almost) at the return altitude.
    for _, p in trace:
        if p[2] < rtl_alt - 1.0 and hor(p) < hor((30.0, -20.0, 0.0)) - 1.0:
            raise AssertionError(f"moved towards home at {p} before reaching the RTL altitude")
        if hor(p) < 1.0:
            break
    assert hor(v.pos) < 0.5 and v.on_ground
    assert v.ap.landed_state is LandedState.ON_GROUND


def test_rtl_above_the_return_altitude_keeps_its_altitude() -> None:
    v = airborne(PX4, 3.0, RTL_RETURN_ALT=5.0, RTL_DESCEND_ALT=3.0)
    fly_to(v, (20.0, 0.0, 9.0))
    start = v.t
    v.ap.return_to_launch(v.t)
    v.run_until(lambda s: hor(s.pos) < 1.0, 60.0)
    assert max(p[2] for t, p in v.trace if t > start) == pytest.approx(9.0, abs=0.3)


# -- PX4 offboard --------------------------------------------------------------------------------------
def test_px4_offboard_needs_fresh_setpoints() -> None:
    v = airborne(PX4)
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.TEMPORARILY_REJECTED
    assert "Switching to Offboard is currently not available" in [
        e.text for e in v.ap.events if isinstance(e, StatusText)]
    v.ap.setpoint(v.t, Setpoint(pos_enu_m=(5.0, 0.0, 5.0)))
    v.run(1.1)  # older than COM_OF_LOSS_T
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.TEMPORARILY_REJECTED
    v.ap.setpoint(v.t, Setpoint(pos_enu_m=(5.0, 0.0, 5.0)))
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED


@pytest.mark.parametrize(("loss_t", "action", "fallback"), [
    (1.0, 0, FlightMode.HOLD), (0.4, 0, FlightMode.HOLD), (1.0, 4, FlightMode.LAND), (1.0, 3, FlightMode.RTL),
])
def test_px4_offboard_falls_back_after_com_of_loss_t(loss_t: float, action: int, fallback: FlightMode) -> None:
    v = airborne(PX4, COM_OF_LOSS_T=loss_t, COM_OBL_RC_ACT=action)
    target = (8.0, 4.0, 6.0)
    each = stream(Setpoint(pos_enu_m=target))
    v.run(0.2, each)
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED
    v.run(15.0, each)
    assert math.dist(v.pos, target) < 0.1 and v.ap.mode is FlightMode.OFFBOARD
    last = v.ap.latest_setpoint_s
    t = v.run_until(lambda s: s.ap.mode is not FlightMode.OFFBOARD, loss_t + 1.0)
    assert t - last == pytest.approx(loss_t, abs=3 * DT)  # run_until reports the end of the tick
    assert mode_of(v) is fallback and "Failsafe: offboard control lost" in v.texts()
    if fallback is FlightMode.HOLD:
        v.run(5.0)
        assert math.dist(v.pos, target) < 0.3


def test_px4_offboard_velocity_and_acceleration_setpoints() -> None:
    v = airborne(PX4, 10.0)
    each = stream(Setpoint(vel_enu_m_s=(2.0, -1.0, 0.5)))
    v.run(0.1, each)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.run(3.0, each)
    assert v.vel == pytest.approx((2.0, -1.0, 0.5), abs=0.05)
    each = stream(Setpoint(acc_enu_m_s2=(1.0, 0.0, 0.0)))
    v0 = v.vel[0]
    v.run(1.0, each)
    assert v.vel[0] - v0 == pytest.approx(1.0, abs=0.05)


def test_px4_offboard_yaw_setpoint() -> None:
    v = airborne(PX4)
    each = stream(Setpoint(pos_enu_m=(0.0, 0.0, 5.0), yaw_rad=1.2))
    v.run(0.1, each)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.run(0.5, each)
    assert v.yaw == pytest.approx(1.2)


def test_px4_offboard_from_the_ground_climbs() -> None:
    v = make(PX4)
    v.run(1.0)
    each = stream(Setpoint(pos_enu_m=(0.0, 0.0, 3.0)))
    v.run(0.1, each)
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED
    assert v.ap.arm(v.t) is MavResult.ACCEPTED
    v.run(8.0, each)
    assert v.alt == pytest.approx(3.0, abs=0.1)


# -- ArduPilot guided ----------------------------------------------------------------------------------
@pytest.mark.parametrize("timeout", [3.0, 1.0])
def test_ardupilot_guided_velocity_times_out_then_brakes_and_holds(timeout: float) -> None:
    v = airborne(AP, GUID_TIMEOUT=timeout)
    v.run(3.0, stream(Setpoint(vel_enu_m_s=(2.0, 0.0, 0.0)), period_s=0.1))
    v.ap.setpoint(v.t, Setpoint(vel_enu_m_s=(2.0, 0.0, 0.0)))
    x_last = v.pos[0]
    v.run(timeout - 0.05)
    assert v.vel[0] == pytest.approx(2.0, abs=0.01)  # still following the last setpoint
    v.run(0.2)
    assert v.vel[0] < 1.9  # braking
    v.run(5.0)
    held = v.pos
    v.run(10.0)
    assert math.dist(v.pos, held) < 0.05 and math.hypot(*v.vel) < 0.02
    assert v.ap.mode is FlightMode.OFFBOARD
    assert held[0] > x_last + 2.0 * (timeout - 0.1)  # it stopped ahead, not back where the setpoint began


def test_ardupilot_guided_position_setpoint_persists() -> None:
    v = airborne(AP)
    v.ap.setpoint(v.t, Setpoint(pos_enu_m=(15.0, 10.0, 8.0)))
    v.run(30.0)  # far longer than GUID_TIMEOUT
    assert math.dist(v.pos, (15.0, 10.0, 8.0)) < 0.1


def test_ardupilot_setpoints_outside_guided_are_ignored() -> None:
    v = airborne(AP)
    v.ap.set_mode(v.t, FlightMode.HOLD)  # LOITER
    v.run(2.0)
    here = v.pos
    v.ap.setpoint(v.t, Setpoint(pos_enu_m=(40.0, 0.0, 5.0)))
    v.run(3.0)
    assert math.dist(v.pos, here) < 0.1
    v.run(5.0)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)  # GUIDED holds where it is until told otherwise
    v.run(5.0)
    assert math.dist(v.pos, here) < 0.3


def test_ardupilot_guided_setpoints_before_takeoff_do_not_lift_off() -> None:
    v = make(AP)
    v.run(1.0)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.ap.arm(v.t)
    v.run(2.0, stream(Setpoint(pos_enu_m=(0.0, 0.0, 5.0))))
    assert v.on_ground  # ArduPilot needs NAV_TAKEOFF first


# -- datalink loss -------------------------------------------------------------------------------------
def _heartbeats_until(v: PointMass, t_stop: float) -> Callable[[PointMass], None]:
    def each(s: PointMass) -> None:
        if s.t <= t_stop and round(s.t / DT) % 100 == 0:
            s.ap.gcs_heartbeat(s.t)
    return each


@pytest.mark.parametrize(("flavor", "params", "expected", "after"), [
    (PX4, {"NAV_DLL_ACT": 0}, FlightMode.HOLD, None),
    (PX4, {"NAV_DLL_ACT": 1}, FlightMode.HOLD, 10.0),
    (PX4, {"NAV_DLL_ACT": 2}, FlightMode.RTL, 10.0),
    (PX4, {"NAV_DLL_ACT": 3, "COM_DL_LOSS_T": 4}, FlightMode.LAND, 4.0),
    (AP, {"FS_GCS_ENABLE": 0}, FlightMode.OFFBOARD, None),
    (AP, {"FS_GCS_ENABLE": 1}, FlightMode.RTL, 5.0),
    (AP, {"FS_GCS_ENABLE": 3, "FS_GCS_TIMEOUT": 2.0}, FlightMode.RTL, 2.0),
    (AP, {"FS_GCS_ENABLE": 4}, FlightMode.LAND, 5.0),  # SmartRTL or Land: no SmartRTL here
    (AP, {"FS_GCS_ENABLE": 5}, FlightMode.LAND, 5.0),
    (AP, {"FS_GCS_ENABLE": 6}, FlightMode.RTL, 5.0),  # DO_LAND_START or RTL: no landing sequence here
])
def test_datalink_loss_action(flavor: Flavor, params: dict[str, float], expected: FlightMode,
                              after: float | None) -> None:
    v = airborne(flavor, **params)
    each = _heartbeats_until(v, v.t + 2.0)
    v.run(2.5, each)
    last_hb = v.ap.last_gcs_heartbeat_s
    assert last_hb is not None
    if after is None:
        v.run(30.0, each)
        assert v.ap.mode is expected and not any("GCS" in t for t in v.texts())
        return
    t = v.run_until(lambda s: any("GCS" in t for t in s.texts()), after + 1.0, each)
    assert v.ap.mode is expected
    assert t - last_hb == pytest.approx(after, abs=0.05)


def test_no_datalink_failsafe_without_a_gcs_or_while_heartbeats_arrive() -> None:
    v = airborne(PX4, NAV_DLL_ACT=2)
    v.run(15.0)  # never heard a GCS
    assert v.ap.mode is FlightMode.HOLD
    v.run(30.0, _heartbeats_until(v, 1e9))
    assert v.ap.mode is FlightMode.HOLD


def test_ardupilot_gcs_failsafe_2_continues_a_mission() -> None:
    v = airborne(AP, FS_GCS_ENABLE=2)
    v.ap.replace_mission(_mission_items(AP, [(30.0, 0.0, 5.0), (30.0, 30.0, 5.0)]))
    assert v.ap.set_mode(v.t, FlightMode.MISSION) is MavResult.ACCEPTED
    v.ap.gcs_heartbeat(v.t)
    v.run(8.0)
    assert v.ap.mode is FlightMode.MISSION


# -- battery -------------------------------------------------------------------------------------------
def _drain_to(v: PointMass, soc: float) -> None:
    v.charge_ah = v.ap.battery_capacity_ah * (1.0 - soc)


@pytest.mark.parametrize(("params", "soc", "expected"), [
    ({"COM_LOW_BAT_ACT": 2}, 0.10, FlightMode.HOLD),  # low: warning only
    ({"COM_LOW_BAT_ACT": 2}, 0.06, FlightMode.LAND),  # critical: land
    ({"COM_LOW_BAT_ACT": 3}, 0.06, FlightMode.RTL),  # critical: return
    ({"COM_LOW_BAT_ACT": 3}, 0.04, FlightMode.LAND),  # emergency: land
    ({"COM_LOW_BAT_ACT": 0}, 0.04, FlightMode.HOLD),  # warnings only
    ({"COM_LOW_BAT_ACT": 2, "BAT_CRIT_THR": 0.12}, 0.10, FlightMode.LAND),
])
def test_px4_battery_failsafe(params: dict[str, float], soc: float, expected: FlightMode) -> None:
    v = airborne(PX4, **params)
    _drain_to(v, soc)
    v.run(0.5)
    assert v.ap.mode is expected
    assert any("battery level" in t for t in v.texts())


@pytest.mark.parametrize(("params", "remaining_mah", "expected"), [
    ({}, 250.0, FlightMode.OFFBOARD),  # BATT_FS_LOW_ACT 0: message only
    ({}, 100.0, FlightMode.LAND),  # BATT_FS_CRT_ACT 1: land
    ({"BATT_FS_LOW_ACT": 2}, 250.0, FlightMode.RTL),
    ({"BATT_FS_LOW_ACT": 1}, 250.0, FlightMode.LAND),
    ({"BATT_FS_CRT_ACT": 0}, 100.0, FlightMode.OFFBOARD),
    ({"BATT_FS_CRT_ACT": 4}, 100.0, FlightMode.LAND),  # SmartRTL or Land
    ({"BATT_LOW_MAH": 500.0, "BATT_FS_LOW_ACT": 2}, 450.0, FlightMode.RTL),
])
def test_ardupilot_battery_failsafe(params: dict[str, float], remaining_mah: float, expected: FlightMode) -> None:
    v = airborne(AP, **params)
    v.charge_ah = (2000.0 - remaining_mah) / 1000.0
    v.run(0.5)
    assert v.ap.mode is expected
    assert any(t.startswith("Battery 1 is") for t in v.texts())


def test_battery_messages_fire_once_and_re_arm_after_a_recharge() -> None:
    v = airborne(PX4, COM_LOW_BAT_ACT=0)
    _drain_to(v, 0.10)
    v.run(2.0)
    assert sum("Low battery" in t for t in v.texts()) == 1
    v.ap.reset_battery()
    v.run(0.1)
    assert sum("Low battery" in t for t in v.texts()) == 2


def test_battery_failsafe_on_the_ground_changes_no_mode() -> None:
    v = make(PX4)
    _drain_to(v, 0.03)
    v.run(1.0)
    assert v.ap.mode is FlightMode.HOLD


# -- missions ------------------------------------------------------------------------------------------
def _global(cmd: int, p: Vec3, param1: float = 0.0, param2: float = 0.0, seq: int = 0) -> MissionItem:
    lat, lon, _ = ORIGIN.to_geodetic(p)
    return MissionItem(seq, 6, cmd, 0, 1, param1, param2, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), p[2])


def _mission_items(flavor: Flavor, waypoints: list[Vec3], takeoff: float | None = None,
                   land: Vec3 | None = None, param1: float = 0.0, param2: float = 0.0) -> list[MissionItem]:
    items: list[MissionItem] = []
    if flavor is AP:
        items.append(_global(16, (0.0, 0.0, 0.0)))  # item 0: home
    if takeoff is not None:
        items.append(MissionItem(0, 6, 22, 0, 1, 0, 0, 0, 0, 0, 0, takeoff))
    items += [_global(16, w, param1, param2) for w in waypoints]
    if land is not None:
        items.append(_global(21, land))
    return [MissionItem(i, *(getattr(it, f) for f in MissionItem.__slots__[1:])) for i, it in enumerate(items)]


def _reached(v: PointMass) -> list[int]:
    return [e.seq for e in v.events if isinstance(e, ItemReached)]


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_mission_takeoff_waypoints_land(flavor: Flavor) -> None:
    v = make(flavor)
    wps = [(20.0, 0.0, 6.0), (20.0, 15.0, 8.0)]
    items = _mission_items(flavor, wps, takeoff=6.0, land=(5.0, 15.0, 0.0))
    v.ap.replace_mission(items)
    v.run(1.0)
    assert v.ap.set_mode(v.t, FlightMode.MISSION) is MavResult.ACCEPTED
    assert v.ap.arm(v.t) is MavResult.ACCEPTED
    positions: dict[int, Vec3] = {}

    def note(s: PointMass) -> None:
        for e in s.events:
            if isinstance(e, ItemReached) and e.seq not in positions:
                positions[e.seq] = s.pos

    def done(s: PointMass) -> bool:
        note(s)
        return not s.ap.armed

    v.run_until(done, 200.0)
    first = 1 if flavor is AP else 0
    assert _reached(v) == list(range(first, len(items)))
    radius = 2.0  # NAV_ACC_RAD 2 m / WPNAV_RADIUS 200 cm
    for k, wp in enumerate(wps):
        assert math.dist(positions[first + 1 + k], wp) <= radius + 0.1
    assert positions[first][2] == pytest.approx(6.0, abs=0.35)  # takeoff item reached at its altitude
    assert hor(v.pos, (5.0, 15.0, 0.0)) < 0.6 and v.on_ground
    assert max(p[2] for _, p in v.trace) == pytest.approx(8.0, abs=0.3)


def test_mission_acceptance_radius_and_hold_time_come_from_the_item() -> None:
    v = airborne(PX4)
    items = _mission_items(PX4, [(20.0, 0.0, 5.0), (20.0, 20.0, 5.0)], param1=2.0, param2=0.5)
    v.ap.replace_mission(items)
    v.ap.set_mode(v.t, FlightMode.MISSION)
    v.run_until(lambda s: 0 in _reached(s), 60.0)
    assert math.dist(v.pos, (20.0, 0.0, 5.0)) <= 0.5
    inside = [t for t, p in v.trace if math.dist(p, (20.0, 0.0, 5.0)) <= 0.5]
    assert v.t - inside[0] == pytest.approx(2.0, abs=0.05)  # param1: hold time


def test_ardupilot_mission_skips_item_0_even_when_restarted() -> None:
    v = airborne(AP)
    items = _mission_items(AP, [(10.0, 0.0, 5.0)])
    v.ap.replace_mission(items)
    assert v.ap.mission_current == 1
    v.ap.set_mode(v.t, FlightMode.MISSION)
    v.run_until(lambda s: 1 in _reached(s), 60.0)
    v.run(2.0)
    assert "Mission complete" in v.texts()
    v.ap.set_mode(v.t, FlightMode.HOLD)
    v.run(1.0)
    v.events.clear()
    assert v.ap.set_mode(v.t, FlightMode.MISSION) is MavResult.ACCEPTED  # restart after completion
    v.run(5.0)
    assert 0 not in _reached(v)
    assert hor(v.pos, (10.0, 0.0, 0.0)) < 2.0  # it did not fly to item 0 (home)


def test_ardupilot_mission_of_only_home_is_not_flyable() -> None:
    v = airborne(AP)
    v.ap.replace_mission(_mission_items(AP, []))
    assert v.ap.set_mode(v.t, FlightMode.MISSION) is MavResult.FAILED
    assert v.ap.mission_start(v.t) is MavResult.DENIED


def test_px4_mission_without_items_is_denied() -> None:
    v = airborne(PX4)
    assert v.ap.set_mode(v.t, FlightMode.MISSION) is MavResult.DENIED
    assert v.ap.mode is FlightMode.HOLD


def test_mission_do_items_complete_at_once_and_rtl_item_returns() -> None:
    v = airborne(PX4, RTL_RETURN_ALT=6.0, RTL_DESCEND_ALT=3.0)
    items = _mission_items(PX4, [(10.0, 0.0, 5.0)])
    do_change_speed = MissionItem(1, 2, 178, 0, 1, 1, 3.0, -1, 0, 0, 0, 0.0)
    rtl = MissionItem(2, 2, 20, 0, 1, 0, 0, 0, 0, 0, 0, 0.0)
    v.ap.replace_mission([items[0], do_change_speed, rtl])
    v.ap.set_mode(v.t, FlightMode.MISSION)
    v.run_until(lambda s: s.ap.mode is FlightMode.RTL, 60.0)
    assert _reached(v) == [0, 1, 2]
    v.run_until(lambda s: not s.ap.armed, 120.0)
    assert hor(v.pos) < 0.5


def test_mission_start_and_current_item() -> None:
    v = airborne(PX4)
    items = _mission_items(PX4, [(10.0, 0.0, 5.0), (10.0, 10.0, 5.0), (0.0, 10.0, 5.0)])
    v.ap.replace_mission(items)
    assert v.ap.set_current_item(2) and not v.ap.set_current_item(3)
    assert v.ap.mission_start(v.t, 1) is MavResult.ACCEPTED and v.ap.mode is FlightMode.MISSION
    assert v.ap.mission_current == 1
    v.run_until(lambda s: 1 in _reached(s), 60.0)
    assert 0 not in _reached(v)
    assert CurrentItemChanged(2) in v.events


def test_replacing_the_mission_in_flight_leaves_mission_mode() -> None:
    v = airborne(PX4)
    v.ap.replace_mission(_mission_items(PX4, [(30.0, 0.0, 5.0)]))
    v.ap.set_mode(v.t, FlightMode.MISSION)
    v.run(2.0)
    v.ap.replace_mission(_mission_items(PX4, [(0.0, 30.0, 5.0)]))
    assert v.ap.mode is FlightMode.HOLD


def test_mission_local_frame_item() -> None:
    v = airborne(PX4)
    item = MissionItem(0, 1, 16, 1, 1, 0, 0, 0, 0, 10, 5, -6.0)  # MAV_FRAME_LOCAL_NED: north 10, east 5, up 6
    v.ap.replace_mission([item])
    v.ap.set_mode(v.t, FlightMode.MISSION)
    v.run_until(lambda s: 0 in _reached(s), 60.0)
    v.run(8.0)
    assert math.dist(v.pos, (5.0, 10.0, 6.0)) < 2.1


# -- holding and repositioning -------------------------------------------------------------------------
def test_hold_brakes_instead_of_snapping_back() -> None:
    v = airborne(PX4, 10.0)
    each = stream(Setpoint(vel_enu_m_s=(4.0, 0.0, 0.0)))
    v.run(0.1, each)
    v.ap.set_mode(v.t, FlightMode.OFFBOARD)
    v.run(4.0, each)
    x_switch = v.pos[0]
    v.ap.set_mode(v.t, FlightMode.HOLD)
    v.run(10.0)
    assert v.pos[0] > x_switch  # stopped ahead, not dragged back
    assert v.pos[0] - x_switch < 8.0


def test_reposition_needs_to_be_flying() -> None:
    v = make(PX4)
    v.run(1.0)
    assert v.ap.reposition(v.t, (5.0, 5.0, 5.0)) is MavResult.DENIED


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_a_second_flight_after_landing(flavor: Flavor) -> None:
    v = airborne(flavor, 3.0)
    v.ap.land(v.t)
    v.run_until(lambda s: not s.ap.armed, 30.0)
    v.run(1.0)
    if flavor is PX4:
        assert v.ap.arm(v.t) is MavResult.ACCEPTED
        assert v.ap.takeoff(v.t, math.nan) is MavResult.ACCEPTED
        v.run_until(lambda s: s.ap.mode is FlightMode.HOLD, 30.0)
        expected = 2.5
    else:
        v.ap.set_mode(v.t, FlightMode.OFFBOARD)
        assert v.ap.arm(v.t) is MavResult.ACCEPTED
        assert v.ap.takeoff(v.t, 4.0) is MavResult.ACCEPTED
        expected = 4.0
    v.run(6.0)
    assert v.alt == pytest.approx(expected, abs=0.1) and v.ap.armed


def test_px4_offboard_attitude_target_sets_thrust_and_times_out() -> None:
    from simvehicle.autopilot.interface import AttitudeTarget
    v = airborne(PX4, 10.0)
    hover = v.ap.options.mass_kg * G / v.ap.options.max_thrust_n

    def each(s: PointMass) -> None:
        if round(s.t / DT) % 5 == 0:
            s.ap.attitude_target(s.t, AttitudeTarget(0.0, 0.0, 0.3, hover + 0.05))

    v.run(0.1, each)
    assert v.ap.set_mode(v.t, FlightMode.OFFBOARD) is MavResult.ACCEPTED
    v.run(1.0, each)
    assert v.vel[2] > 0.5 and v.yaw == pytest.approx(0.3)  # more than hover thrust: climbing
    v.run_until(lambda s: s.ap.mode is FlightMode.HOLD, 1.5)


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_finished_mission_on_the_ground_idles_and_disarms(flavor: Flavor) -> None:
    v = airborne(flavor, 4.0)
    v.ap.replace_mission(_mission_items(flavor, [(6.0, 0.0, 4.0)], land=(6.0, 0.0, 0.0)))
    v.ap.set_mode(v.t, FlightMode.MISSION)
    t_down = v.run_until(lambda s: s.on_ground, 60.0)
    v.run(0.1)
    s = SensedState(v.pos, v.vel, 0.0, 0.0, v.yaw, True, 0.0)
    cmd = v.ap.update(v.t, s)
    assert cmd.idle and cmd.motors_on  # not a hover command on the ground
    t = v.run_until(lambda s: not s.ap.armed, 12.0)
    delay = v.ap.params.get("COM_DISARM_LAND") if flavor is PX4 else 1.0  # AUTO's NAV_LAND: land_complete
    assert t - t_down == pytest.approx(delay, abs=0.1)


def test_flavour_branches_live_in_the_flavour_modules() -> None:
    """The shared state machine never asks which flavour it is: every difference is a `FlavorRules` hook."""
    import ast
    from pathlib import Path

    import simvehicle.autopilot.core as core

    tree = ast.parse(Path(core.__file__).read_text(encoding="utf-8"))
    # Flavor.PX4 / Flavor.ARDUPILOT, or reading self.flavor (setting it is fine).
    branches = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Attribute)
                and (n.attr in ("PX4", "ARDUPILOT") or (n.attr == "flavor" and isinstance(n.ctx, ast.Load)))]
    assert branches == []
    for flavor in (PX4, AP):
        ap = make_autopilot(flavor, ParamTable(flavor, sysid=1), (0.0, 0.0, 0.0))
        assert ap.flavor is flavor and type(ap).FLAVOR is flavor
