"""The pieces of the dynamics calibration (issue #16): linear drag in the plant, the airframe presets and
``skybid sim --airframe/--dynamics``, position-controller gains that follow PARAM_SET, ArduPilot's input
shaping, PX4's take-off ramp and landing profile, and the calibration metrics on synthetic traces."""

from __future__ import annotations

import argparse
import math

import pytest

from simvehicle.autopilot.guidance import Target
from simvehicle.autopilot.interface import MavResult, Setpoint
from simvehicle.autopilot.shaping import Shaper, ShapingLimits, sqrt_controller
from simvehicle.cli import add_arguments, build_world
from simvehicle.world import quadrotor as quad
from simvehicle.world.params import QuadParams
from simvehicle.world.world import SimVehicle, VehicleSpec, World, WorldConfig
from skybid.flavors import Flavor, FlightMode
from tests.fidelity.dynamics import SEQUENCE, Sample, Trace, metrics, min_jerk, within_tolerance

PX4, AP = Flavor.PX4, Flavor.ARDUPILOT


def world(spec: VehicleSpec) -> World:
    return World(WorldConfig((spec,)))


def run(w: World, seconds: float) -> None:
    for _ in range(round(seconds / w.config.tick_s)):
        w.step()


def vel(v: SimVehicle) -> tuple[float, float, float]:
    assert v.telemetry is not None
    return v.telemetry.vel_enu_m_s


def alt(v: SimVehicle) -> float:
    assert v.telemetry is not None
    return v.telemetry.pos_enu_m[2] - v.spec.home_enu_m[2]


def airborne(flavor: Flavor, quad_params: QuadParams, real: bool, alt_m: float = 10.0) -> World:
    w = world(VehicleSpec(1, flavor, quad=quad_params, prearm_delay_s=0.0, real_dynamics=real))
    ap = w.vehicles[0].autopilot
    if flavor is PX4:
        ap.params.set("MIS_TAKEOFF_ALT", alt_m)
        assert ap.arm(w.t_s) is MavResult.ACCEPTED
        assert ap.takeoff(w.t_s, math.nan) is MavResult.ACCEPTED
    else:
        assert ap.set_mode(w.t_s, FlightMode.OFFBOARD) is MavResult.ACCEPTED
        assert ap.arm(w.t_s) is MavResult.ACCEPTED
        assert ap.takeoff(w.t_s, alt_m) is MavResult.ACCEPTED
    run(w, 25.0)
    assert alt(w.vehicles[0]) == pytest.approx(alt_m, abs=0.3)
    return w


def stream(w: World, seconds: float, sp: Setpoint) -> None:
    ap = w.vehicles[0].autopilot
    for _ in range(round(seconds / w.config.tick_s)):
        ap.setpoint(w.t_s, sp)
        w.step()


def offboard(w: World, sp: Setpoint) -> None:
    ap = w.vehicles[0].autopilot
    ap.setpoint(w.t_s, sp)
    assert ap.set_mode(w.t_s, FlightMode.OFFBOARD) is MavResult.ACCEPTED


# -- the plant --------------------------------------------------------------------------------------------------

def test_linear_drag_decelerates_in_proportion_to_speed() -> None:
    p = QuadParams(mass_kg=1.0, thrust_coeff_n_s2=5.0 / 1047.2**2, velocity_drag_n_s_m=1.0)
    s = quad.hover_state(p, (0.0, 0.0, 50.0))
    s[3:6] = (2.0, 0.0, 0.0)
    ds = quad.rhs(0.0, s, s[13:17], p)
    assert ds[3] == pytest.approx(-2.0, rel=1e-9)  # F = -k v with k = 1 N per m/s on 1 kg
    assert ds[5] == pytest.approx(0.0, abs=1e-9)
    assert quad.rhs(0.0, s, s[13:17], QuadParams(mass_kg=1.0, thrust_coeff_n_s2=5.0 / 1047.2**2))[3] == 0.0


def test_sih_preset_is_sihs_airframe() -> None:
    p = QuadParams.px4_sih()
    assert p.mass_kg == 1.0 and p.max_thrust_n == pytest.approx(20.0)
    assert p.arm_xy_m == pytest.approx(0.2) and p.inertia_kg_m2 == (0.025, 0.025, 0.03)
    assert p.velocity_drag_n_s_m == 1.0 and p.motor_tau_s == 0.05
    assert p.to_array()[-1] == 1.0  # the drag reaches the kernel's row
    a = QuadParams.arducopter_sitl()
    assert a.mass_kg == 3.0 and a.thrust_to_weight == pytest.approx(1 / 0.39)
    assert QuadParams().velocity_drag_n_s_m == 0.0  # the default airframe is unchanged


def test_terminal_speed_under_a_constant_tilt_is_thrust_over_drag() -> None:
    """A vehicle accelerating at a fixed 2 m/s² demand against SIH's drag settles at a = k v / m: 2 m/s."""
    w = world(VehicleSpec(1, PX4, quad=QuadParams.px4_sih(), prearm_delay_s=0.0))
    w.vehicles[0].autopilot.params.set("MIS_TAKEOFF_ALT", 30.0)
    w.vehicles[0].autopilot.arm(0.0)
    w.vehicles[0].autopilot.takeoff(0.0, math.nan)
    run(w, 25.0)
    offboard(w, Setpoint(acc_enu_m_s2=(0.0, 2.0, 0.0)))
    stream(w, 8.0, Setpoint(acc_enu_m_s2=(0.0, 2.0, 0.0)))
    assert vel(w.vehicles[0])[1] == pytest.approx(2.0, abs=0.05)


# -- skybid sim options ----------------------------------------------------------------------------------------

def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_sim_airframe_and_dynamics_options() -> None:
    default = build_world(_args("--vehicles", "2"))
    assert all(v.quad == QuadParams.paper() and not v.real_dynamics for v in default.vehicles)
    cal = build_world(_args("--vehicles", "2", "--airframe", "px4-sih", "--dynamics", "real"))
    assert all(v.quad == QuadParams.px4_sih() and v.real_dynamics for v in cal.vehicles)
    assert build_world(_args("--airframe", "arducopter-sitl")).vehicles[0].quad == QuadParams.arducopter_sitl()
    with pytest.raises(SystemExit):
        _args("--airframe", "no-such-frame")


# -- parameters take effect ------------------------------------------------------------------------------------

@pytest.mark.parametrize(("flavor", "name", "low", "high"), [(PX4, "MPC_XY_P", 0.3, 1.5),
                                                             (AP, "PSC_POSXY_P", 0.5, 1.5)])
def test_position_gain_param_set_changes_the_step_response(flavor: Flavor, name: str, low: float,
                                                           high: float) -> None:
    reached = []
    for gain in (low, high):
        w = airborne(flavor, QuadParams.paper(), real=False)
        ap = w.vehicles[0].autopilot
        ap.params.set(name, gain)
        assert w.vehicles[0].telemetry is not None
        x0, y0, z0 = w.vehicles[0].telemetry.pos_enu_m
        offboard(w, Setpoint(pos_enu_m=(x0, y0 + 5.0, z0)))
        stream(w, 2.0, Setpoint(pos_enu_m=(x0, y0 + 5.0, z0)))
        assert w.vehicles[0].telemetry is not None
        reached.append(w.vehicles[0].telemetry.pos_enu_m[1] - y0)
    assert reached[1] > reached[0] + 0.5, reached  # the stiffer gain gets further in 2 s


def test_px4_velocity_integral_only_with_real_dynamics() -> None:
    """On SIH's drag a P velocity loop settles below the setpoint; MPC_XY_VEL_I_ACC (real dynamics) closes it."""
    speeds = []
    for real in (False, True):
        w = airborne(PX4, QuadParams.px4_sih(), real)
        offboard(w, Setpoint(vel_enu_m_s=(0.0, 2.0, 0.0)))
        stream(w, 15.0, Setpoint(vel_enu_m_s=(0.0, 2.0, 0.0)))
        speeds.append(vel(w.vehicles[0])[1])
    assert speeds[0] == pytest.approx(2.0 * 1.8 / (1.8 + 1.0), abs=0.05)  # P (MPC_XY_VEL_P_ACC) against k/m
    assert speeds[1] == pytest.approx(2.0, abs=0.1)


def test_ardupilot_guided_shaping_bounds_acceleration_by_wpnav_accel() -> None:
    peaks = []
    for accel_cm in (100.0, 250.0):
        w = airborne(AP, QuadParams.paper(), real=True)
        w.vehicles[0].autopilot.params.set("WPNAV_ACCEL", accel_cm)
        prev = vel(w.vehicles[0])[1]
        peak = 0.0
        for _ in range(300):
            w.vehicles[0].autopilot.setpoint(w.t_s, Setpoint(vel_enu_m_s=(0.0, 3.0, 0.0)))
            w.step()
            v = vel(w.vehicles[0])[1]
            peak = max(peak, (v - prev) / w.config.tick_s)
            prev = v
        peaks.append(peak)
    assert peaks[0] < 1.0 * 1.25 and peaks[1] > 2.0, peaks


def test_px4_takeoff_ramp_and_landing_profile_with_real_dynamics() -> None:
    w = world(VehicleSpec(1, PX4, prearm_delay_s=0.0, real_dynamics=True))
    ap = w.vehicles[0].autopilot
    ap.params.set("MIS_TAKEOFF_ALT", 12.0)
    ap.arm(0.0)
    ap.takeoff(0.0, math.nan)
    run(w, ap.params.get("COM_SPOOLUP_TIME") - 0.1)
    assert alt(w.vehicles[0]) < 0.01  # spooling up
    run(w, 20.0)
    assert ap.land(w.t_s) is MavResult.ACCEPTED
    run(w, 1.0)
    assert -vel(w.vehicles[0])[2] == pytest.approx(ap.params.get("MPC_Z_VEL_MAX_DN"), abs=0.1)  # above ALT1
    while alt(w.vehicles[0]) > 3.0:
        run(w, 0.1)
    assert -vel(w.vehicles[0])[2] == pytest.approx(ap.params.get("MPC_LAND_SPEED"), abs=0.05)  # below ALT2


# -- ArduPilot's shaping, on its own ---------------------------------------------------------------------------

def test_sqrt_controller_is_linear_near_zero_and_sqrt_beyond() -> None:
    assert sqrt_controller(0.1, 2.0, 5.0, 0.0) == pytest.approx(0.2)
    assert sqrt_controller(10.0, 2.0, 5.0, 0.0) == pytest.approx(math.sqrt(2 * 5.0 * (10.0 - 5.0 / 8.0)))
    assert sqrt_controller(-10.0, 2.0, 5.0, 0.0) < 0
    assert sqrt_controller(0.001, 1000.0, 0.0, 0.01) == pytest.approx(0.1)  # never past the target in a step


def test_shaper_respects_speed_acceleration_and_jerk() -> None:
    lim = ShapingLimits(3.0, 2.5, 1.5, 2.5, 1.0, 5.0, 5.0)
    sh, dt = Shaper(), 0.01
    acc, prev_acc, speed = [], 0.0, 0.0
    for _ in range(1500):
        t = sh.step(Target(pos_enu_m=(20.0, 0.0, 0.0)), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), lim, dt)
        assert t.acc_enu_m_s2 is not None and t.vel_enu_m_s is not None and t.pos_enu_m is not None
        a = t.acc_enu_m_s2[0]
        assert abs(a) <= 2.5 + 1e-9 and abs(a - prev_acc) <= 5.0 * dt + 1e-9
        prev_acc = a
        speed = max(speed, t.vel_enu_m_s[0])
        acc.append(a)
    assert speed == pytest.approx(3.0, abs=0.02) and t.pos_enu_m[0] == pytest.approx(20.0, abs=0.02)


# -- the calibration metrics -----------------------------------------------------------------------------------

def _synthetic_trace(tau_s: float) -> Trace:
    """A first-order vehicle (time constant tau_s) flying SEQUENCE's position and velocity steps."""
    samples, starts, anchors = [], {}, {}
    t_ms, x, v = 0, 0.0, 0.0
    for ph in SEQUENCE:
        starts[ph.id] = t_ms
        anchors[ph.id] = (x, 0.0, -10.0)
        x0 = x
        for _ in range(int(ph.duration_s * 50)):
            if ph.kind.value == "position":
                v_cmd = min(2.0, 1.0 * (x0 + ph.value_ned[0] - x))
            elif ph.kind.value == "velocity":
                v_cmd = ph.value_ned[0]
            elif ph.kind.value == "full":
                v_cmd = min_jerk(ph.value_ned, ph.move_s, (t_ms - starts[ph.id]) / 1000)[1][0]
            else:
                v_cmd = 0.0 if ph.kind.value == "hold" else v + ph.value_ned[0] * tau_s  # dv/dt = the command
            v += (v_cmd - v) * 0.02 / tau_s
            x += v * 0.02
            samples.append(Sample(t_ms, ph.id, (x, 0.0, -10.0), (v, 0.0, 0.0)))
            t_ms += 20
    return Trace(tuple(samples), starts, anchors, None, 0.0)


def test_metrics_of_a_first_order_vehicle() -> None:
    m = metrics(_synthetic_trace(0.2))
    # 90 % after n Euler steps of 0.02 s with (1 - 0.02 / tau)^n = 0.1; each sample is one step ahead
    assert m["vel_step_time_to_90pct_s"] == pytest.approx((math.log(0.1) / math.log(0.9) - 1) * 0.02, abs=0.005)
    assert m["vel_step_steady_speed_m_s"] == pytest.approx(2.0, abs=0.01)
    # a 0.2-s slope cannot exceed the true peak 2 / tau, and is at least the mean over the first 0.2 s
    assert 2.0 * (1 - math.exp(-1.0)) / 0.2 < m["vel_step_peak_accel_m_s2"] < 2.0 / 0.2  # type: ignore[operator]
    assert m["pos_step_peak_speed_m_s"] == pytest.approx(2.0, abs=0.05)
    assert m["acc_fwd_measured_m_s2"] == pytest.approx(2.0, abs=0.05)
    assert m["takeoff_climb_time_s"] is None and m["land_touchdown_to_disarm_s"] is None  # not flown here
    slower = metrics(_synthetic_trace(0.4))
    assert slower["vel_step_time_to_90pct_s"] == pytest.approx(  # twice the time constant, twice the time
        (math.log(0.1) / math.log(0.95) - 1) * 0.02, abs=0.005)


def test_tolerance() -> None:
    assert within_tolerance(1.0, 1.09) and within_tolerance(-2.0, -1.81) and not within_tolerance(1.0, 1.11)
    assert within_tolerance(None, None) and not within_tolerance(1.0, None)
