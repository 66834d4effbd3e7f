"""`skybid run --autopilot` without an autopilot binary: finding the binary, what each drone's autopilot is
started with (home at its base, system id, the scenario's battery and airframe), and the results measured from
telemetry (wall-time aligned separation, contacts, depletions, control timing)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.autopilots import arducopter, px4, telemetry
from bridge.autopilots.ground import GroundState
from bridge.autopilots.launch import resolve
from bridge.autopilots.plan import (
    ARDUCOPTER_PLUS_HOVER_CURRENT_A,
    auto_speedup,
    hover_current_a,
    vehicle_plans,
)
from bridge.autopilots.sitl import AutopilotError, AutopilotKind, find_binary
from skybid.mavcodec import MavCodec
from skybid.scenario_files import load_scenario
from skybid.scenario_reader import scenario_from_dict


def _executable(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#!/bin/sh\n")
    path.chmod(0o755)
    return path


def test_binary_from_option_then_environment(tmp_path: Path) -> None:
    opt = _executable(tmp_path / "a" / "arducopter")
    env = _executable(tmp_path / "b" / "arducopter")
    assert find_binary(AutopilotKind.ARDUCOPTER, opt, {"SKYBID_ARDUCOPTER": str(env)}) == opt.resolve()
    assert find_binary(AutopilotKind.ARDUCOPTER, None, {"SKYBID_ARDUCOPTER": str(env)}) == env.resolve()


def test_px4_folder_means_its_bin_px4(tmp_path: Path) -> None:
    binary = _executable(tmp_path / "px4" / "bin" / "px4")
    assert find_binary(AutopilotKind.PX4, None, {"SKYBID_PX4": str(tmp_path / "px4")}) == binary.resolve()


@pytest.mark.parametrize("kind, var", [(AutopilotKind.PX4, "SKYBID_PX4"),
                                       (AutopilotKind.ARDUCOPTER, "SKYBID_ARDUCOPTER")])
def test_missing_binary_is_one_clear_line(tmp_path: Path, kind: AutopilotKind, var: str) -> None:
    with pytest.raises(AutopilotError) as err:
        find_binary(kind, None, {}, shared_dir=tmp_path)
    text = str(err.value)
    assert "\n" not in text and var in text and "--autopilot-bin" in text and str(tmp_path) in text
    not_executable = tmp_path / "x"
    not_executable.write_text("")
    with pytest.raises(AutopilotError, match="--autopilot-bin"):
        find_binary(kind, not_executable, {})


def test_resolve_rejects_bad_speedup_and_unknown_autopilot(tmp_path: Path) -> None:
    binary = _executable(tmp_path / "arducopter")
    with pytest.raises(AutopilotError, match="speedup"):
        resolve("arducopter", str(binary), 0.0, 2)
    with pytest.raises(AutopilotError, match="unknown autopilot"):
        resolve("inav", str(binary), None, 2)
    setup = resolve("arducopter", str(binary), None, 2)
    assert setup.speedup_auto and setup.speedup >= 1


def test_auto_speedup_shares_the_cores_between_drones() -> None:
    for kind in AutopilotKind:
        assert auto_speedup(kind, 1, 2) >= auto_speedup(kind, 2, 2) >= auto_speedup(kind, 20, 2) == 1.0
        assert auto_speedup(kind, 1, 64) <= 20


_OFF_ORIGIN = {
    "name": "off-origin", "world": {"origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_amsl_m": 400.0}},
    "drones": [{"id": 3, "base": [6.0, -4.0, 1.5], "mass_kg": 1.0, "battery_capacity_ah": 0.3}],
    "mission": {"kind": "waypoints", "waypoints": [{"id": 1, "position": [10.0, 5.0, 5.0]}]},
}


@pytest.mark.parametrize("kind", list(AutopilotKind))
def test_home_is_the_drones_base_and_sysid_its_id(kind: AutopilotKind) -> None:
    sc = scenario_from_dict(_OFF_ORIGIN)
    (plan,) = vehicle_plans(kind, sc, 3.0, isolated=True)
    assert plan.drone_id == 3 and plan.instance == 0 and plan.speedup == 3.0
    back = sc.origin.to_enu(plan.home_lat_deg, plan.home_lon_deg, plan.home_alt_amsl_m)
    assert math.dist(back, (6.0, -4.0, 1.5)) < 1e-6
    params = dict(plan.params)
    if kind is AutopilotKind.PX4:
        assert params["MAV_SYS_ID"] == 3
        assert (params["SIH_LOC_LAT0"], params["SIH_LOC_LON0"], params["SIH_LOC_H0"]) == (
            plan.home_lat_deg, plan.home_lon_deg, plan.home_alt_amsl_m)
        assert params["SIH_MASS"] == 1.0 and params["MPC_THR_HOVER"] == pytest.approx(9.81 / 20, abs=1e-3)
        assert 0 < params["SIH_KDV"] < 1.0  # less than SIH's default drag, never none (SIH diverges at 0)


def test_unisolated_drones_get_instance_numbers() -> None:
    plans = vehicle_plans(AutopilotKind.ARDUCOPTER, load_scenario("paper-multi"), 3.0, isolated=False)
    assert [p.instance for p in plans] == [0, 1]
    assert [arducopter.onboard_port(p) for p in plans] == [5760, 5770]
    assert [arducopter.ground_port(p) for p in plans] == [5762, 5772]


def test_battery_is_the_scenarios_pack() -> None:
    sc = load_scenario("paper-battery")
    d1 = sc.drone(1)
    (px4_plan, _) = vehicle_plans(AutopilotKind.PX4, sc, 2.0, isolated=True)
    params = dict(px4_plan.params)
    # PX4 drains by time: full to empty in the pack's hover endurance; it may run low (min 0 %).
    endurance_s = d1.battery_capacity_ah / hover_current_a(sc, d1) * 3600.0
    assert params["SIM_BAT_DRAIN"] == pytest.approx(endurance_s, abs=0.1)
    assert params["SIM_BAT_MIN_PCT"] == 0.0 and params["COM_LOW_BAT_ACT"] == 0
    (ac_plan, _) = vehicle_plans(AutopilotKind.ARDUCOPTER, sc, 2.0, isolated=True)
    params = dict(ac_plan.params)
    # ArduCopter counts its frame's current: the capacity is scaled so that the fraction falls as the pack's would.
    ratio = ARDUCOPTER_PLUS_HOVER_CURRENT_A / hover_current_a(sc, d1)
    assert params["BATT_CAPACITY"] == pytest.approx(150.0 * ratio, abs=0.1)
    assert params["BATT_FS_LOW_ACT"] == 0 and params["BATT_FS_CRT_ACT"] == 0


def test_arducopter_command_and_parameter_file(tmp_path: Path) -> None:
    binary = _executable(tmp_path / "sitl" / "arducopter")
    (tmp_path / "sitl" / "copter.parm").write_text("FRAME_CLASS 1\n")
    (plan,) = vehicle_plans(AutopilotKind.ARDUCOPTER, scenario_from_dict(_OFF_ORIGIN), 4.0, isolated=True)
    run_dir = tmp_path / "run"
    cmd = arducopter.command(binary, plan, run_dir)
    assert cmd[0] == str(binary)
    assert cmd[cmd.index("--sysid") + 1] == "3" and cmd[cmd.index("--speedup") + 1] == "4"
    assert cmd[cmd.index("--serial0") + 1] == "tcp:0"  # boots without waiting for a client
    lat, lon, alt, yaw = (float(v) for v in cmd[cmd.index("--home") + 1].split(","))
    assert (round(lat, 7), round(lon, 7), alt, yaw) == (round(plan.home_lat_deg, 7), round(plan.home_lon_deg, 7),
                                                        round(plan.home_alt_amsl_m, 3), 0.0)
    assert cmd[cmd.index("--defaults") + 1] == f"{tmp_path / 'sitl' / 'copter.parm'},{run_dir / 'skybid.parm'}"
    lines = arducopter.param_file_text(plan).splitlines()
    assert "BATT_FS_LOW_ACT 0" in lines and any(line.startswith("BATT_CAPACITY ") for line in lines)


def test_px4_rundir_links_and_environment(tmp_path: Path) -> None:
    shared = tmp_path / "px4"
    binary = _executable(shared / "bin" / "px4")
    (shared / "bin" / "px4-commander").write_text("px4")  # a copy that lost its links, as ../shared/sitl's
    (shared / "bin" / "px4-alias.sh").write_text("")
    (shared / "etc").mkdir()
    rootfs = px4.prepare_rundir(binary, tmp_path / "run")
    assert rootfs == tmp_path / "run" / "rootfs" and (rootfs / "etc").resolve() == (shared / "etc").resolve()
    assert (tmp_path / "run" / "bin" / "px4-commander").resolve() == binary.resolve()
    assert px4.prepare_rundir(binary, tmp_path / "run") == rootfs  # again: idempotent
    assert sorted(p.name for p in shared.rglob("*")) == ["bin", "etc", "px4", "px4-alias.sh", "px4-commander"]
    (plan,) = vehicle_plans(AutopilotKind.PX4, scenario_from_dict(_OFF_ORIGIN), 2.0, isolated=True)
    env = px4.environment(plan, {"PATH": "/bin", "PX4_SIM_MODEL": "gz_x500", "PX4_PARAM_FOO": "1"})
    assert env["PATH"] == "/bin" and "PX4_PARAM_FOO" not in env
    assert env["PX4_SIM_MODEL"] == "sihsim_quadx" and env["PX4_SIMULATOR"] == "sihsim"
    assert env["PX4_SIM_SPEED_FACTOR"] == "2" and env["PX4_PARAM_MAV_SYS_ID"] == "3"  # an integer for INT32
    assert float(env["PX4_PARAM_SIH_LOC_LAT0"]) == plan.home_lat_deg
    assert px4.command(tmp_path / "run", plan) == [str(tmp_path / "run" / "bin" / "px4"), "-i", "0", "-d"]


def _decoded(codec: MavCodec, msg: object) -> object:
    sender = MavCodec(3, 1)
    (out,) = codec.receive_data(sender.encode(msg))
    return out


def test_ground_state_maps_telemetry_into_the_scenario_frame() -> None:
    sc = scenario_from_dict(_OFF_ORIGIN)
    (plan,) = vehicle_plans(AutopilotKind.ARDUCOPTER, sc, 1.0, isolated=True)
    state, codec, mav = GroundState(3, sc.origin), MavCodec(255, 190), MavCodec(3, 1).mav
    lat, lon, alt = round(plan.home_lat_deg * 1e7), round(plan.home_lon_deg * 1e7), round(plan.home_alt_amsl_m * 1e3)
    gpi = mav.global_position_int_encode(1000, lat, lon, alt, 0, 100, -200, -50, 0)
    assert not state.handle(_decoded(codec, gpi))  # no home, no battery yet: no trace row
    state.handle(_decoded(codec, mav.home_position_encode(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)))
    state.handle(_decoded(codec, mav.battery_status_encode(0, 0, 0, 0, [65535] * 10, 1250, -1, -1, 80)))
    assert state.handle(_decoded(codec, gpi))
    assert math.dist(state.pos_enu_m or (0, 0, 0), (6.0, -4.0, 1.5)) < 0.01
    assert state.vel_enu_m_s == (-2.0, 1.0, 0.5)  # NED cm/s -> ENU m/s
    row = state.trace_row(12.5)
    assert row[:3] == (1.0, 12.5, 3) and row[9:11] == (0.8, 12.5)
    assert not state.ready  # no pre-arm report yet, no local position
    hb = mav.heartbeat_encode(2, 3, 128 | 1, 4, 4)  # armed
    state.handle(_decoded(codec, hb))
    assert state.armed and state.flew_since_swap
    state.handle(_decoded(codec, mav.heartbeat_encode(2, 3, 1, 4, 3)))
    state.handle(_decoded(codec, mav.extended_sys_state_encode(0, 1)))  # on the ground, disarmed, 80 %
    assert state.wants_swap()


def _row(t: float, sysid: int, pos: tuple[float, float, float], airborne: bool = True,
         soc: float | None = 0.5) -> telemetry.Row:
    return telemetry.Row(t, t, sysid, pos, airborne, soc, True)


def test_separation_compares_drones_at_the_same_wall_time() -> None:
    # Drone 1 flies along x at 10 m per wall second; drone 2 sits at x = 5, 1 m off its line. Their rows never
    # share a wall time: drone 2's are interpolated at drone 1's.
    a = [_row(t / 100, 1, (t / 10, 0.0, 10.0)) for t in range(0, 101, 2)]
    b = [_row(t / 100 + 0.005, 2, (5.0, 1.0, 10.0)) for t in range(0, 101, 2)]
    assert telemetry.min_separation(a + b) == pytest.approx(1.0, abs=1e-9)
    far = [_row(5.0 + t / 100, 2, (5.0, 1.0, 10.0)) for t in range(0, 11)]  # never at the same time
    assert telemetry.min_separation(a + far) is None
    grounded = [_row(r.t_s, 2, r.pos_enu_m, airborne=False) for r in a]
    assert telemetry.min_separation([_row(r.t_s, 1, r.pos_enu_m, airborne=False) for r in a] + grounded) is None


def test_contacts_and_depletion_from_telemetry() -> None:
    sc = load_scenario("paper-multi")  # a 0.5 m sphere at (20, 10, 10); point-mass drones
    path = [_row(t / 10, 1, (15.0 + t / 10, 10.0, 10.0), soc=1.0 - t / 100) for t in range(0, 101)]
    (hit,) = telemetry.collisions(sc, path)
    assert hit["kind"] == "obstacle" and hit["sysid"] == 1 and hit["pos_enu_m"][0] == pytest.approx(19.6)
    other = [_row(r.t_s, 2, r.pos_enu_m) for r in path]
    assert [e["kind"] for e in telemetry.collisions(sc, path + other)] == ["obstacle", "obstacle"]  # radius 0
    (empty,) = telemetry.depletions(path)
    assert empty["sysid"] == 1 and empty["t_s"] == pytest.approx(10.0)
    assert telemetry.collisions(sc, [_row(0.0, 1, (20.0, 10.0, 10.0), airborne=False)]) == []


def test_control_timing_sums_the_drones() -> None:
    docs = {1: {"control": {"samples": 100, "answers": 90, "late_answers": 1, "missed_samples": 10,
                            "max_answer_lag_s": 0.02}},
            2: {"control": {"samples": 100, "answers": 100, "late_answers": 0, "missed_samples": 0,
                            "max_answer_lag_s": 0.01}}, 3: {}}
    c = telemetry.control_timing(docs)
    assert c["total"]["answers"] == 190 and c["total"]["missed_samples"] == 10
    assert c["total"]["missed_frac"] == pytest.approx(10 / 200) and c["total"]["max_answer_lag_s"] == 0.02
    assert sorted(c["drones"]) == ["1", "2"]
