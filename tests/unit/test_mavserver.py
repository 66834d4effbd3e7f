"""The vehicle's MAVLink server, fed bytes from an in-memory GCS codec while a `World` steps.

Pair fixture after h11's ConnectionPair: `Link` = one `VehicleServer` channel <-> one client `MavCodec`.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from simvehicle.autopilot.interface import AttitudeTarget, LandedState, Setpoint
from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import VehicleSpec, World, WorldConfig
from skybid import flavors
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import Drop, MavCodec, SigningConfig, signing_timestamp

PX4, AP = Flavor.PX4, Flavor.ARDUPILOT
GCS_ID = (255, 190)
KEY = bytes(range(32))
Msg = Any


class Link:
    """One vehicle in a one-vehicle world, one channel, one client codec; every message kept in `inbox`."""

    def __init__(self, flavor: Flavor = PX4, *, sysid: int = 1, prearm_s: float = 0.0, yaw_rad: float = 0.0,
                 signing: SigningConfig | None = None, client_signing: SigningConfig | None = None,
                 client_ids: tuple[int, int] = GCS_ID, params: dict[str, float] | None = None) -> None:
        spec = VehicleSpec(sysid, flavor, yaw_rad=yaw_rad, prearm_delay_s=prearm_s,
                           param_overrides=tuple((params or {}).items()))
        self.world = World(WorldConfig((spec,)))
        self.vehicle = self.world.vehicles[0]
        self.ap = self.vehicle.autopilot
        self.server = VehicleServer(self.vehicle, self.world.config.origin, signing)
        self.cid = self.server.open_channel(link_id=0)
        self.gcs = MavCodec(*client_ids, client_signing)
        self.mav = self.gcs.mav
        self.inbox: list[Msg] = []
        self.server.tick(self.world.t_s)
        self._collect()

    @property
    def now(self) -> float:
        return self.world.t_s

    def _collect(self) -> list[Msg]:
        msgs = self.gcs.receive_data(self.server.take_output(self.cid))
        self.inbox += msgs
        return msgs

    def send(self, msg: Msg) -> list[Msg]:
        """Send one message; return what the vehicle answered at once."""
        self.server.receive(self.cid, self.gcs.encode(msg), self.now)
        return self._collect()

    def send_bytes(self, data: bytes) -> list[Msg]:
        self.server.receive(self.cid, data, self.now)
        return self._collect()

    def step(self, seconds: float = 0.01) -> list[Msg]:
        out: list[Msg] = []
        for _ in range(round(seconds / self.world.config.tick_s)):
            self.world.step()
            self.server.tick(self.now)
            out += self._collect()
        return out

    def command(self, command: int, *params: float, target: tuple[int, int] | None = None) -> list[Msg]:
        p = [*params, *[math.nan] * (7 - len(params))]
        ts, tc = target or (self.vehicle.sysid, 1)
        return self.send(self.mav.command_long_encode(ts, tc, command, 0, *p))

    def command_int(self, command: int, frame: int, p1: float = math.nan, p2: float = math.nan,
                    p3: float = math.nan, p4: float = math.nan, x: int = 0, y: int = 0, z: float = math.nan,
                    target: tuple[int, int] = (1, 1)) -> list[Msg]:
        return self.send(self.mav.command_int_encode(target[0], target[1], frame, command, 0, 0, p1, p2, p3, p4,
                                                     x, y, z))

    def ack(self, command: int, *params: float) -> Msg:
        """The command's result ACK (PX4's DO_SET_MODE is ACKed ACCEPTED on receipt first)."""
        acks = [m for m in self.command(command, *params) if m.get_type() == "COMMAND_ACK"]
        receipt = self.ap.FLAVOR is Flavor.PX4 and command == 176
        assert len(acks) == 1 + receipt and (not receipt or acks[0].result == 0), acks
        return acks[-1]

    def setpoint_local(self, mask: int, frame: int = 1, pos: tuple[float, float, float] = (0, 0, 0),
                       vel: tuple[float, float, float] = (0, 0, 0), acc: tuple[float, float, float] = (0, 0, 0),
                       yaw: float = 0.0, yaw_rate: float = 0.0, time_boot_ms: int = 0,
                       target: int = 1) -> list[Msg]:
        return self.send(self.mav.set_position_target_local_ned_encode(time_boot_ms, target, 1, frame, mask, *pos,
                                                                       *vel, *acc, yaw, yaw_rate))

    def heartbeat(self) -> Msg:
        self.inbox.clear()
        self.step(1.0)
        hbs = of(self.inbox, "HEARTBEAT")
        assert hbs
        return hbs[-1]

    def ready(self, seconds: float = 0.1) -> Link:
        self.step(seconds)
        self.inbox.clear()
        return self


def of(msgs: list[Msg], name: str) -> list[Msg]:
    return [m for m in msgs if m.get_type() == name]


def names(msgs: list[Msg]) -> Counter[str]:
    return Counter(m.get_type() for m in msgs)


def fly(link: Link, alt: float = 5.0) -> None:
    """Arm and take off through MAVLink; hover in HOLD (PX4) or GUIDED (ArduPilot)."""
    if link.ap.flavor is PX4:
        link.send(link.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", alt, 9))
        assert link.ack(400, 1.0).result == 0
        assert link.ack(22).result == 0
    else:
        assert link.ack(176, 1.0, 4.0, 0, 0, 0, 0, 0).result == 0
        assert link.ack(400, 1.0, 0, 0, 0, 0, 0, 0).result == 0
        assert link.ack(22, 0, 0, 0, 0, 0, 0, alt).result == 0
    link.step(alt / 1.0 + 4.0)
    assert link.ap.in_air
    link.inbox.clear()


# -- HEARTBEAT -----------------------------------------------------------------------------------------
def test_px4_heartbeat_fields() -> None:
    link = Link(PX4, sysid=7)
    hb = link.heartbeat()
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (7, 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
    assert hb.base_mode == 29  # CUSTOM 1 | AUTO 4 | GUIDED 8 | STABILIZE 16, as observed on a landed PX4 in Hold
    assert hb.custom_mode == 0x03040000 == flavors.encode_mode(PX4, FlightMode.HOLD)
    assert hb.system_status == 3  # STANDBY
    link.ack(400, 1.0)
    hb = link.heartbeat()
    assert hb.base_mode & 128 and hb.system_status == 4  # ARMED, ACTIVE


def test_ardupilot_heartbeat_fields() -> None:
    link = Link(AP)
    hb = link.heartbeat()
    assert (hb.type, hb.autopilot) == (2, 3)
    assert hb.custom_mode == 0 and hb.base_mode == 1 | 16 | 64  # STABILIZE, disarmed
    link.ack(176, 1.0, 4.0, 0, 0, 0, 0, 0)
    link.ack(400, 1.0, 0, 0, 0, 0, 0, 0)
    hb = link.heartbeat()
    assert hb.custom_mode == 4 and hb.base_mode == 1 | 8 | 16 | 64 | 128  # GUIDED, armed
    assert hb.system_status == 3  # ArduCopter: STANDBY while land_complete, armed or not (ACTIVE in the air)


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_heartbeat_custom_mode_follows_every_mode(flavor: Flavor) -> None:
    link = Link(flavor)
    for mode in (FlightMode.HOLD, FlightMode.LAND, FlightMode.RTL):
        link.ap.set_mode(link.now, mode)
        hb = link.heartbeat()
        assert flavors.decode_mode(flavor, hb.custom_mode) is mode
        assert hb.base_mode & 1
        assert hb.base_mode == flavors.base_mode(flavor, mode, False)


def test_heartbeat_is_1_hz() -> None:
    link = Link(PX4)
    link.inbox.clear()
    link.step(5.0)
    assert len(of(link.inbox, "HEARTBEAT")) == 5


def test_depleted_battery_heartbeat_is_emergency() -> None:
    link = Link(PX4)
    link.vehicle.charge_used_ah = link.vehicle.spec.battery_capacity_ah
    assert link.heartbeat().system_status == 6


# -- COMMAND_LONG / COMMAND_INT ------------------------------------------------------------------------
def test_unknown_command_is_unsupported_and_acked_to_the_sender() -> None:
    link = Link(PX4, client_ids=(42, 17))
    ack = link.ack(31999)
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (31999, 3, 42, 17)
    (ack,) = of(link.command_int(31999, 0), "COMMAND_ACK")
    assert (ack.result, ack.target_system, ack.target_component) == (3, 42, 17)


KNOWN_COMMANDS = [16, 20, 21, 22, 176, 178, 179, 185, 192, 224, 300, 400, 410, 510, 511, 512, 520]


@pytest.mark.parametrize("command", KNOWN_COMMANDS)
@pytest.mark.parametrize("flavor", [PX4, AP])
def test_every_command_with_nan_params_gets_exactly_one_ack(flavor: Flavor, command: int) -> None:
    link = Link(flavor, client_ids=(42, 17)).ready()
    replies = link.command(command)  # all seven params NaN
    acks = of(replies, "COMMAND_ACK")
    # PX4's MAVLink receiver ACKs DO_SET_MODE ACCEPTED on receipt, then commander answers: two ACKs.
    n = 2 if flavor is PX4 and command == 176 else 1
    assert len(acks) == n and all(a.command == command for a in acks)
    assert n == 1 or acks[0].result == 0
    assert all((a.target_system, a.target_component) == (42, 17) for a in acks)
    acks = of(link.command_int(command, 0), "COMMAND_ACK")
    assert len(acks) == n and all(a.command == command for a in acks)
    link.step(0.1)  # and the world goes on


finite_or_not = st.one_of(st.floats(width=32), st.sampled_from([0.0, 1.0, -1.0, 1e30, 21196.0]))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([PX4, AP]), st.one_of(st.sampled_from(KNOWN_COMMANDS), st.integers(0, 65535)),
       st.lists(finite_or_not, min_size=7, max_size=7), st.booleans())
def test_any_command_is_acked_once_and_never_crashes(flavor: Flavor, command: int, params: list[float],
                                                     as_int: bool) -> None:
    link = Link(flavor)
    if as_int:
        ints = [int(v) if math.isfinite(v) and abs(v) < 2**31 else 0 for v in params[4:6]]
        replies = link.command_int(command, 6, params[0], params[1], params[2], params[3], x=ints[0], y=ints[1],
                                   z=params[6])
    else:
        replies = link.command(command, *params)
    acks = of(replies, "COMMAND_ACK")
    assert [a.command for a in acks] == [command] * (2 if flavor is PX4 and command == 176 else 1)  # see above
    assert (acks[0].target_system, acks[0].target_component) == GCS_ID
    link.step(0.05)


@pytest.mark.parametrize("params", [
    (0.0, 0, 0, 0, 0.0, 0.0, 2147484.0),  # an altitude whose difference overflows int32 millimetres
    (0.0, 0, 0, 0, 91.0, 8.5, 488.0),  # no such latitude
    (0.0, 0, 0, 0, 47.4, 181.0, 488.0),
])
def test_do_set_home_rejects_impossible_homes(params: tuple[float, ...]) -> None:
    link = Link(PX4).ready()
    assert link.ack(179, *params).result == 2
    link.step(2.0)  # telemetry (GLOBAL_POSITION_INT.relative_alt, HOME_POSITION) still packs
    assert link.ap.home_enu_m == (0.0, 0.0, 0.0)


def test_do_set_home_to_a_place_nearby() -> None:
    link = Link(PX4).ready()
    lat, lon, _ = link.world.config.origin.to_geodetic((30.0, 40.0, 0.0))
    assert link.ack(179, 0.0, 0, 0, 0, lat, lon, link.world.config.origin.alt_amsl_m + 2.0).result == 0
    assert link.ap.home_enu_m == pytest.approx((30.0, 40.0, 2.0), abs=0.5)  # float32 degrees: ~0.4 m
    (ack,) = of(link.command_int(179, 0, 0.0, x=round(lat * 1e7), y=round(lon * 1e7),
                                 z=link.world.config.origin.alt_amsl_m + 2.0), "COMMAND_ACK")
    assert ack.result == 0
    assert link.ap.home_enu_m == pytest.approx((30.0, 40.0, 2.0), abs=0.01)  # 1e-7 degrees: ~1 cm
    (home,) = of(link.command(512, 242.0), "HOME_POSITION")
    assert home.altitude == round((link.world.config.origin.alt_amsl_m + 2.0) * 1000)


@pytest.mark.parametrize("mid", [65536.0, -1.0, 1e12])
def test_get_message_interval_of_an_impossible_id_is_denied(mid: float) -> None:
    link = Link(PX4).ready()
    assert link.ack(510, mid).result == 2


def test_command_for_another_vehicle_or_component_is_ignored() -> None:
    link = Link(PX4, sysid=3).ready()
    assert link.command(400, 1.0, target=(4, 1)) == []
    assert link.command(400, 1.0, target=(3, 2)) == []
    assert not link.ap.armed and link.server.channels[link.cid].frames_not_for_us == 2
    assert of(link.command(400, 1.0, target=(0, 0)), "COMMAND_ACK")[0].result == 0  # broadcast accepted


def test_arm_disarm_and_force() -> None:
    link = Link(PX4, prearm_s=1.0)
    assert link.ack(400, 1.0).result == 1  # TEMPORARILY_REJECTED before the prearm period
    link.step(1.0)
    assert link.ack(400, 1.0).result == 0 and link.ap.armed
    assert link.ack(400, 1.0).result == 0  # a retry is idempotent
    fly(link)
    assert link.ack(400, 0.0).result == 2  # DENIED in air
    assert link.ack(400, 0.0, 21196.0).result == 0 and not link.ap.armed  # forced


def test_ardupilot_arm_before_ekf_is_failed_with_prearm_text() -> None:
    link = Link(AP, prearm_s=5.0)
    assert link.ack(400, 1.0, 0, 0, 0, 0, 0, 0).result == 4
    link.step(0.02)
    texts = [m.text for m in of(link.inbox, "STATUSTEXT")]
    assert "PreArm: Need Position Estimate" in texts


@pytest.mark.parametrize(("params", "mode", "result"), [
    ((1.0, 4.0, 3.0), FlightMode.HOLD, 0),
    ((129.0, 4.0, 6.0), FlightMode.LAND, 0),
    ((1.0, 4.0, 5.0), FlightMode.RTL, 0),
    ((1.0, 6.0, 0.0), FlightMode.HOLD, 1),  # OFFBOARD without setpoints: TEMPORARILY_REJECTED
    ((1.0, 99.0, 0.0), FlightMode.HOLD, 2),
])
def test_px4_do_set_mode(params: tuple[float, ...], mode: FlightMode, result: int) -> None:
    link = Link(PX4).ready()
    assert link.ack(176, *params).result == result
    assert link.ap.mode is mode


@pytest.mark.parametrize(("number", "mode", "result"), [
    (4, FlightMode.OFFBOARD, 0), (9, FlightMode.LAND, 0), (5, FlightMode.HOLD, 0), (6, FlightMode.RTL, 0),
    (17, FlightMode.STABILIZED, 2),  # BRAKE needs to be flying
    (12, FlightMode.STABILIZED, 2),  # a number we do not simulate
])
def test_ardupilot_do_set_mode(number: int, mode: FlightMode, result: int) -> None:
    link = Link(AP).ready()
    assert link.ack(176, 1.0, float(number), 0, 0, 0, 0, 0).result == result
    assert link.ap.mode is mode


def test_legacy_set_mode_is_acked_as_command_11() -> None:
    link = Link(AP).ready()
    (ack,) = of(link.send(link.mav.set_mode_encode(1, 1, 9)), "COMMAND_ACK")
    assert (ack.command, ack.result) == (11, 0) and link.ap.mode is FlightMode.LAND
    assert link.send(link.mav.set_mode_encode(2, 1, 4)) == [] and link.ap.mode is FlightMode.LAND


def test_px4_takeoff_uses_mis_takeoff_alt_set_over_mavlink() -> None:
    link = Link(PX4).ready()
    fly(link, 4.0)
    link.step(3.0)
    assert link.ap.mode is FlightMode.HOLD
    assert link.vehicle.telemetry is not None and link.vehicle.telemetry.pos_enu_m[2] == pytest.approx(4.0, abs=0.2)


def test_reposition_by_command_int() -> None:
    link = Link(PX4).ready()
    fly(link, 3.0)
    origin = link.world.config.origin
    lat, lon, _ = origin.to_geodetic((10.0, -5.0, 0.0))
    (ack,) = of(link.command_int(192, 6, -1, 1, 0, math.nan, round(lat * 1e7), round(lon * 1e7), 6.0), "COMMAND_ACK")
    assert ack.result == 0
    link.step(15.0)
    tel = link.vehicle.telemetry
    assert tel is not None and math.dist(tel.pos_enu_m, (10.0, -5.0, 6.0)) < 0.3


# -- message intervals and requests --------------------------------------------------------------------
def test_set_message_interval_sets_a_rate_and_minus_one_stops_it() -> None:
    link = Link(PX4).ready()
    assert link.ack(511, 30.0, 20_000.0).result == 0  # ATTITUDE at 50 Hz
    link.inbox.clear()
    link.step(1.0)
    assert len(of(link.inbox, "ATTITUDE")) == pytest.approx(50, abs=1)
    assert link.ack(511, 30.0, -1.0).result == 0
    link.inbox.clear()
    link.step(1.0)
    assert of(link.inbox, "ATTITUDE") == []
    assert link.ack(511, 30.0, 0.0).result == 0  # back to the default 10 Hz
    link.inbox.clear()
    link.step(1.0)
    assert len(of(link.inbox, "ATTITUDE")) == pytest.approx(10, abs=1)


def test_get_message_interval() -> None:
    link = Link(PX4).ready()
    replies = link.command(510, 33.0)
    (mi,) = of(replies, "MESSAGE_INTERVAL")
    assert (mi.message_id, mi.interval_us) == (33, 100_000)
    (mi,) = of(link.command(510, 245.0 + 1000), "MESSAGE_INTERVAL")
    assert mi.interval_us == -1


@pytest.mark.parametrize(("flavor", "mid", "result"),  # FAILED / DENIED, as the real ones
                         [(PX4, 9999, 4), (PX4, 193, 4), (AP, 193, 0), (AP, 9999, 2)])
def test_set_message_interval_for_messages_we_do_not_make(flavor: Flavor, mid: int, result: int) -> None:
    assert Link(flavor).ready().ack(511, float(mid), 1e6).result == result


@pytest.mark.parametrize(("flavor", "caps", "version"), [(PX4, 0xE8DF, 0x01110000), (AP, 0xE9CF, 0x04070000)])
def test_request_autopilot_version(flavor: Flavor, caps: int, version: int) -> None:
    link = Link(flavor, client_ids=(42, 17)).ready()
    replies = link.command(512, 148.0)
    order = ["AUTOPILOT_VERSION", "COMMAND_ACK"] if flavor is PX4 else ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert [m.get_type() for m in replies] == order  # as the real ones (tests/fidelity fixtures)
    ack, av = replies if flavor is AP else replies[::-1]
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (512, 0, 42, 17)
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    bytewise = bool(av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    c_cast = bool(av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    assert (bytewise, c_cast) == ((True, False) if flavor is PX4 else (False, False))  # 4.7 claims no C_CAST
    for name in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT", "MAVLINK2"):
        assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{name}"), name
    for name in ("TERRAIN", "FTP"):  # not implemented, so never claimed
        assert not av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{name}"), name
    assert (av.capabilities, av.flight_sw_version) == (caps, version)
    (av2,) = of(link.command(520, 1.0), "AUTOPILOT_VERSION")
    assert av2.capabilities == caps


def test_request_home_position_both_ways() -> None:
    link = Link(PX4).ready()
    (home,) = of(link.command(512, 242.0), "HOME_POSITION")
    origin = link.world.config.origin
    assert (home.latitude, home.longitude, home.altitude) == (
        round(origin.lat_deg * 1e7), round(origin.lon_deg * 1e7), round(origin.alt_amsl_m * 1000))
    replies = link.command(410)  # MAVProxy's GET_HOME_POSITION
    assert [m.get_type() for m in replies] == ["HOME_POSITION", "COMMAND_ACK"]  # reply first, as PX4 1.17


@pytest.mark.parametrize(("flavor", "result"), [(PX4, 2), (AP, 4)])  # DENIED / FAILED, as the real ones
def test_request_message_unknown(flavor: Flavor, result: int) -> None:
    assert Link(flavor).ready().ack(512, 9999.0).result == result


def test_protocol_version_px4_only() -> None:
    link = Link(PX4).ready()
    before = link.gcs.stats.dropped[Drop.UNKNOWN_MESSAGE]
    assert link.ack(512, 300.0).result == 0
    # PROTOCOL_VERSION is in no pymavlink dialect: the client's codec counts one well-framed unknown message.
    assert link.gcs.stats.dropped[Drop.UNKNOWN_MESSAGE] == before + 1
    assert Link(AP).ready().ack(512, 300.0).result == 4


# -- default streams -----------------------------------------------------------------------------------
def test_px4_streams_by_default() -> None:
    link = Link(PX4).ready()
    link.step(2.0)
    got = names(link.inbox)
    for name, hz in [("HEARTBEAT", 1), ("SYS_STATUS", 2), ("EXTENDED_SYS_STATE", 1), ("BATTERY_STATUS", 1),
                     ("GLOBAL_POSITION_INT", 10), ("LOCAL_POSITION_NED", 10), ("ATTITUDE", 10),
                     ("ATTITUDE_QUATERNION", 10), ("VFR_HUD", 4), ("GPS_RAW_INT", 2), ("SYSTEM_TIME", 1)]:
        assert got[name] == pytest.approx(2 * hz, abs=1), name
    sys_status = of(link.inbox, "SYS_STATUS")[-1]
    assert sys_status.onboard_control_sensors_health & 0x10000000  # PREARM_CHECK: armable
    assert sys_status.onboard_control_sensors_health & 0x100000  # GEOFENCE healthy: no "fence breach"


def test_ardupilot_streams_only_heartbeat_unasked_and_no_position_before_its_ekf() -> None:
    link = Link(AP, prearm_s=3.0)
    assert link.server.greeting(link.now) == b"Init Gyro***\n"
    link.step(2.5)
    assert set(names(link.inbox)) == {"HEARTBEAT"}
    assert link.ack(511, 32.0, 100_000.0).result == 0  # accepted, but no LOCAL_POSITION_NED yet
    assert link.ack(512, 32.0).result == 1  # TEMPORARILY_REJECTED
    link.step(0.4)
    assert of(link.inbox, "LOCAL_POSITION_NED") == []
    assert link.server.position_published_ms == -1
    link.inbox.clear()
    link.step(0.3)  # the EKF is ready at 3.0 s
    got = names(link.inbox)
    assert got["HOME_POSITION"] == 1  # sent unasked once the EKF origin is set
    assert got["LOCAL_POSITION_NED"] == pytest.approx(2, abs=1)
    assert link.server.greeting(link.now) == b""


def test_px4_has_no_boot_text() -> None:
    assert Link(PX4, prearm_s=5.0).server.greeting(0.0) == b""


def test_ardupilot_request_data_stream_groups() -> None:
    link = Link(AP).ready()
    link.send(link.mav.request_data_stream_encode(1, 1, 0, 4, 1))  # ALL at 4 Hz, as MAVProxy asks
    link.inbox.clear()
    link.step(2.0)
    got = names(link.inbox)
    for name in ("SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD", "BATTERY_STATUS",
                 "EXTENDED_SYS_STATE", "SYSTEM_TIME", "EKF_STATUS_REPORT", "MISSION_CURRENT"):
        assert got[name] == pytest.approx(8, abs=1), name
    assert got["LOCAL_POSITION_NED"] == 0  # not in ArduPilot's POSITION group
    link.send(link.mav.request_data_stream_encode(1, 1, 10, 4, 0))  # stop EXTRA1
    link.inbox.clear()
    link.step(1.0)
    assert names(link.inbox)["ATTITUDE"] == 0 and names(link.inbox)["VFR_HUD"] > 0


def test_intervals_are_per_channel() -> None:
    link = Link(PX4).ready()
    other = link.server.open_channel(link_id=1)
    link.ack(511, 30.0, -1.0)
    link.step(1.0)
    assert of(link.inbox, "ATTITUDE") == []
    theirs = link.gcs.receive_data(link.server.take_output(other))  # a fresh client codec would do as well
    assert len(of(theirs, "ATTITUDE")) == pytest.approx(10, abs=1)


# -- setpoints -----------------------------------------------------------------------------------------
def _sp(link: Link) -> Setpoint:
    sp = link.ap.latest_setpoint
    assert sp is not None
    return sp


def test_setpoint_position_and_yaw_ned_to_enu() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0x9F8, pos=(1.0, 2.0, -3.0), yaw=math.radians(90), time_boot_ms=1234)
    sp = _sp(link)
    assert sp.pos_enu_m == (2.0, 1.0, 3.0) and sp.vel_enu_m_s is None and sp.acc_enu_m_s2 is None
    assert sp.yaw_rad == pytest.approx(0.0, abs=1e-6)  # NED yaw 90 deg (east) = ENU yaw 0
    assert sp.yaw_rate_rad_s is None and sp.type_mask == 0x9F8
    assert link.server.answered_ms == 1234


def test_setpoint_velocity() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0x9C7, vel=(1.0, 2.0, -0.5), yaw=0.0)
    sp = _sp(link)
    assert sp.pos_enu_m is None and sp.vel_enu_m_s == (2.0, 1.0, 0.5)
    assert sp.yaw_rad == pytest.approx(math.pi / 2)  # NED yaw 0 (north) = ENU yaw 90 deg


def test_setpoint_acceleration_ignores_yaw_and_yaw_rate() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0xC3F, acc=(0.5, -0.25, 1.0), yaw=1.0, yaw_rate=1.0)
    sp = _sp(link)
    assert (sp.pos_enu_m, sp.vel_enu_m_s) == (None, None) and sp.acc_enu_m_s2 == (-0.25, 0.5, -1.0)
    assert sp.yaw_rad is None and sp.yaw_rate_rad_s is None


def test_setpoint_position_velocity_acceleration() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0x800, pos=(1, 2, -3), vel=(4, 5, -6), acc=(7, 8, -9), yaw=0.0)
    sp = _sp(link)
    assert (sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2) == ((2, 1, 3), (5, 4, 6), (8, 7, 9))


def test_setpoint_yaw_rate_only() -> None:
    link = Link(AP).ready()
    link.setpoint_local(0x5FF, yaw_rate=0.3)
    sp = _sp(link)
    assert sp.yaw_rate_rad_s == pytest.approx(-0.3)  # NED clockwise -> ENU counter-clockwise
    assert sp.yaw_rad is None and sp.pos_enu_m is None and sp.vel_enu_m_s is None


def test_setpoint_yaw_only() -> None:
    link = Link(AP).ready()
    link.setpoint_local(0x9FF, yaw=math.pi)
    assert _sp(link).yaw_rad == pytest.approx(-math.pi / 2)  # facing south


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_body_ned_velocity_is_rotated_by_the_heading(flavor: Flavor) -> None:
    link = Link(flavor, yaw_rad=0.0).ready()  # facing east
    link.setpoint_local(0x5C7, frame=8, vel=(1.0, 0.0, 0.0))
    assert _sp(link).vel_enu_m_s == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)  # forward = east
    link.setpoint_local(0x5C7, frame=8, vel=(0.0, 1.0, 0.5))
    assert _sp(link).vel_enu_m_s == pytest.approx((0.0, -1.0, -0.5), abs=1e-6)  # right = south, down


def test_body_ned_position_is_relative_on_ardupilot_and_ignored_on_px4() -> None:
    link = Link(AP, yaw_rad=math.pi / 2).ready()  # facing north
    link.setpoint_local(0xDF8, frame=8, pos=(3.0, 1.0, -2.0))  # 3 m ahead, 1 m right, 2 m up
    assert _sp(link).pos_enu_m == pytest.approx((1.0, 3.0, 2.0), abs=1e-6)
    link.setpoint_local(0xDF8, frame=9, pos=(3.0, 1.0, -2.0))
    assert _sp(link).pos_enu_m == pytest.approx((1.0, 3.0, 2.0), abs=1e-6)
    px4 = Link(PX4, yaw_rad=math.pi / 2).ready()
    px4.setpoint_local(0x9C0, frame=8, pos=(3.0, 1.0, -2.0), vel=(1.0, 0.0, 0.0))
    sp = _sp(px4)
    assert sp.pos_enu_m is None and sp.vel_enu_m_s == pytest.approx((0.0, 1.0, 0.0), abs=1e-6)


def test_ardupilot_local_offset_ned_position_is_relative_to_the_vehicle() -> None:
    link = Link(AP, yaw_rad=0.7).ready()
    link.setpoint_local(0xDF8, frame=7, pos=(3.0, 1.0, -2.0))
    assert _sp(link).pos_enu_m == pytest.approx((1.0, 3.0, 2.0), abs=1e-6)  # not rotated


def test_ardupilot_body_offset_ned_yaw_is_relative_to_the_heading() -> None:
    link = Link(AP, yaw_rad=math.pi / 2).ready()  # NED heading 0
    link.setpoint_local(0x9FF, frame=9, yaw=0.5)
    assert _sp(link).yaw_rad == pytest.approx(math.pi / 2 - 0.5)
    link = Link(AP, yaw_rad=0.0).ready()  # NED heading 90 deg
    link.setpoint_local(0x9FF, frame=9, yaw=0.5)
    assert _sp(link).yaw_rad == pytest.approx(-0.5)
    link.setpoint_local(0x9FF, frame=1, yaw=0.5)  # LOCAL_NED yaw stays absolute
    assert _sp(link).yaw_rad == pytest.approx(math.pi / 2 - 0.5)


def test_px4_rejects_force_setpoints_and_offset_frames() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0xC3F | 0x200, acc=(1.0, 0.0, 0.0))
    assert link.ap.latest_setpoint is None
    link.setpoint_local(0xDF8, frame=7, pos=(1.0, 0.0, 0.0))
    link.setpoint_local(0xDF8, frame=9, pos=(1.0, 0.0, 0.0))
    assert link.ap.latest_setpoint is None


@pytest.mark.parametrize("frame", [0, 2, 12, 21])
def test_unsupported_local_frames_are_ignored(frame: int) -> None:
    link = Link(AP).ready()
    link.setpoint_local(0xDF8, frame=frame, pos=(1.0, 0.0, 0.0))
    assert link.ap.latest_setpoint is None and link.server.channels[link.cid].frames_not_for_us == 1


def test_non_finite_setpoints_and_other_targets_are_ignored() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0x9C7, vel=(math.nan, 0.0, 0.0))
    link.setpoint_local(0x9C7, vel=(1.0, 0.0, 0.0), target=2)
    assert link.ap.latest_setpoint is None and link.server.answered_ms == -1
    link.setpoint_local(0x9F8, pos=(1.0, 0.0, 0.0), vel=(math.nan,) * 3)  # unused fields may be anything
    assert _sp(link).pos_enu_m == (0.0, 1.0, -0.0)


def test_offboard_through_mavlink_flies_the_setpoint() -> None:
    link = Link(PX4).ready()
    fly(link, 3.0)
    for k in range(600):
        if k % 5 == 0:
            link.setpoint_local(0x9F8, pos=(4.0, 2.0, -6.0), yaw=0.0, time_boot_ms=link.world.time_boot_ms)
        if k == 1:
            assert link.ack(176, 1.0, 6.0).result == 0
        link.step()
    assert link.ap.mode is FlightMode.OFFBOARD
    tel = link.vehicle.telemetry
    assert tel is not None and math.dist(tel.pos_enu_m, (2.0, 4.0, 6.0)) < 0.2
    link.step(1.5)  # the stream stopped: after COM_OF_LOSS_T the vehicle is back in Hold
    hb = link.heartbeat()
    assert flavors.decode_mode(PX4, hb.custom_mode) is FlightMode.HOLD


def test_set_position_target_global_int() -> None:
    link = Link(AP).ready()
    origin = link.world.config.origin
    lat, lon, _ = origin.to_geodetic((10.0, 20.0, 0.0))
    msg = link.mav.set_position_target_global_int_encode(5, 1, 1, 6, 0xDF8, round(lat * 1e7), round(lon * 1e7), 5.0,
                                                         0, 0, 0, 0, 0, 0, 0, 0)
    link.send(msg)
    assert _sp(link).pos_enu_m == pytest.approx((10.0, 20.0, 5.0), abs=0.02)
    assert link.server.answered_ms == 5
    msg = link.mav.set_position_target_global_int_encode(6, 1, 1, 5, 0xDF8, round(lat * 1e7), round(lon * 1e7),
                                                         origin.alt_amsl_m + 7.0, 0, 0, 0, 0, 0, 0, 0, 0)
    link.send(msg)
    assert _sp(link).pos_enu_m == pytest.approx((10.0, 20.0, 7.0), abs=0.02)  # AMSL frame
    msg = link.mav.set_position_target_global_int_encode(7, 1, 1, 6, 0xDC7, 0, 0, 0, 1.0, -2.0, 0.5, 0, 0, 0, 0, 0)
    link.send(msg)
    assert _sp(link).vel_enu_m_s == (-2.0, 1.0, -0.5)
    link.send(link.mav.set_position_target_global_int_encode(8, 1, 1, 1, 0xDF8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert _sp(link).vel_enu_m_s == (-2.0, 1.0, -0.5)  # frame 1 is not a global frame: ignored


def test_set_attitude_target_ned_quaternion_to_enu() -> None:
    link = Link(PX4).ready()
    q = mavlink_quat(0.1, 0.2, 0.3)
    link.send(link.mav.set_attitude_target_encode(77, 1, 1, 0x07, q, 0, 0, 0, 0.6))
    att = link.ap.latest_attitude
    assert isinstance(att, AttitudeTarget)
    assert (att.roll_rad, att.pitch_rad, att.yaw_rad) == pytest.approx((0.1, -0.2, math.pi / 2 - 0.3))
    assert att.thrust_frac == pytest.approx(0.6) and link.server.answered_ms == 77
    link.ap.latest_attitude = None
    link.send(link.mav.set_attitude_target_encode(78, 1, 1, 0x80, q, 0, 0, 0, 0.6))  # attitude ignored
    link.send(link.mav.set_attitude_target_encode(79, 1, 1, 0x07, [0, 0, 0, 0], 0, 0, 0, 0.6))  # no rotation
    assert link.ap.latest_attitude is None


def mavlink_quat(roll: float, pitch: float, yaw: float) -> list[float]:
    from skybid.frames import quat_from_euler
    return list(quat_from_euler(roll, pitch, yaw))


# -- missions ------------------------------------------------------------------------------------------
def _item_int(link: Link, seq: int, cmd: int, enu: tuple[float, float, float], mission_type: int = 0,
              frame: int = 6) -> Msg:
    lat, lon, _ = link.world.config.origin.to_geodetic(enu)
    return link.mav.mission_item_int_encode(1, 1, seq, frame, cmd, int(seq == 0), 1, 0, 0, 0, math.nan,
                                            round(lat * 1e7), round(lon * 1e7), enu[2], mission_type)


def _upload(link: Link, items: list[Msg], mission_type: int = 0) -> Msg:
    replies = link.send(link.mav.mission_count_encode(1, 1, len(items), mission_type))
    for _ in range(len(items)):
        (req,) = replies
        assert req.get_type() == "MISSION_REQUEST_INT" and req.mission_type == mission_type
        assert (req.target_system, req.target_component) == GCS_ID
        replies = link.send(items[req.seq])
    (ack,) = replies
    assert ack.get_type() == "MISSION_ACK"
    return ack


def test_mission_upload_download_clear_through_bytes() -> None:
    link = Link(PX4).ready()
    items = [_item_int(link, 0, 22, (0, 0, 5)), _item_int(link, 1, 16, (20, 0, 5)), _item_int(link, 2, 21, (20, 0, 0))]
    ack = _upload(link, items)
    assert (ack.type, ack.mission_type, ack.target_system) == (0, 0, 255)
    assert [it.command for it in link.ap.mission_items] == [22, 16, 21]
    (count,) = link.send(link.mav.mission_request_list_encode(1, 1, 0))
    assert (count.get_type(), count.count) == ("MISSION_COUNT", 3)
    for seq, sent in enumerate(items):
        (got,) = link.send(link.mav.mission_request_int_encode(1, 1, seq, 0))
        assert got.get_type() == "MISSION_ITEM_INT"
        assert (got.seq, got.command, got.x, got.y, got.z) == (sent.seq, sent.command, sent.x, sent.y, sent.z)
    assert link.send(link.mav.mission_ack_encode(1, 1, 0, 0)) == []  # the download is complete
    (ack,) = link.send(link.mav.mission_clear_all_encode(1, 1, 0))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", 0) and link.ap.mission_items == []
    (ack,) = link.send(link.mav.mission_count_encode(1, 1, 0, 0))
    assert ack.type == 0  # count 0: accepted at once


def test_px4_ignores_a_clear_while_a_download_waits_for_its_ack() -> None:
    """PX4's mission manager stays in SENDLIST until the client's MISSION_ACK (MAVProxy's ``wp list`` sends
    none) or 5 s of silence ("Operation timeout"); a CLEAR_ALL meanwhile gets a STATUSTEXT and no ACK."""
    link = Link(PX4).ready()
    _upload(link, [_item_int(link, 0, 16, (0, 0, 5)), _item_int(link, 1, 16, (20, 0, 5))])
    link.send(link.mav.mission_request_list_encode(1, 1, 0))
    for seq in (0, 1):
        link.send(link.mav.mission_request_int_encode(1, 1, seq, 0))
    assert link.send(link.mav.mission_clear_all_encode(1, 1, 0)) == []
    link.step(0.02)
    assert "WPM: IGN CLEAR CMD: Busy" in [m.text for m in of(link.inbox, "STATUSTEXT")]
    assert len(link.ap.mission_items) == 2
    link.step(5.1)
    assert "Operation timeout" in [m.text for m in of(link.inbox, "STATUSTEXT")]
    (ack,) = link.send(link.mav.mission_clear_all_encode(1, 1, 0))
    assert ack.type == 0 and link.ap.mission_items == []


def test_ardupilot_clears_after_a_download_without_ack() -> None:
    link = Link(AP).ready()
    link.send(link.mav.mission_request_list_encode(1, 1, 0))
    (ack,) = link.send(link.mav.mission_clear_all_encode(1, 1, 0))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", 0)


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_mission_with_an_unknown_command_is_unsupported_and_keeps_the_old_one(flavor: Flavor) -> None:
    link = Link(flavor).ready()
    good = [_item_int(link, 0, 16, (0, 0, 5)), _item_int(link, 1, 16, (20, 0, 5))]
    bad = [good[0], _item_int(link, 1, 31999, (20, 0, 5))]
    for items, result in ((good, 0), (bad, 3)):
        replies = link.send(link.mav.mission_count_encode(1, 1, len(items), 0))
        for _ in items:
            (req,) = replies
            replies = link.send(items[req.seq])
        (ack,) = replies
        assert ack.type == result
    assert [it.command for it in link.ap.mission_items] == [16, 16]


def test_ardupilot_mission_latitude_home_item_frames_and_legacy_requests() -> None:
    link = Link(AP).ready()
    (count,) = link.send(link.mav.mission_request_list_encode(1, 1, 0))
    assert count.count == 1  # home at seq 0, as ArduCopter serves a fresh vehicle's mission
    (home,) = link.send(link.mav.mission_request_int_encode(1, 1, 0, 0))
    assert (home.command, home.frame) == (16, 0)
    items = [_item_int(link, 0, 16, (0, 0, 0), frame=0), _item_int(link, 1, 16, (20, 0, 5))]
    replies = link.send(link.mav.mission_count_encode(1, 1, 2, 0))
    for _ in items:
        (req,) = replies
        assert req.get_type() == "MISSION_REQUEST"  # legacy requests for MISSION_ITEM_INT uploads too
        replies = link.send(items[req.seq])
    (ack,) = replies
    assert ack.type == 0
    (got,) = link.send(link.mav.mission_request_int_encode(1, 1, 1, 0))
    assert got.frame == 3  # GLOBAL_RELATIVE_ALT_INT stored as GLOBAL_RELATIVE_ALT
    off_earth = link.mav.mission_item_int_encode(1, 1, 1, 6, 16, 0, 1, 0, 0, 0, 0, 1_230_000_000, 0, 5.0, 0)
    link.send(link.mav.mission_count_encode(1, 1, 2, 0))
    link.send(items[0])
    (ack,) = link.send(off_earth)
    assert ack.type == 10  # MAV_MISSION_INVALID_PARAM5_X


def test_mission_types_are_kept_apart_through_bytes() -> None:
    link = Link(PX4).ready()
    _upload(link, [_item_int(link, 0, 16, (5, 5, 5))])
    _upload(link, [_item_int(link, 0, 5001, (1, 1, 0), mission_type=1)], mission_type=1)
    assert [it.command for it in link.ap.mission_items] == [16]  # the fence did not replace the mission
    (count,) = link.send(link.mav.mission_request_list_encode(1, 1, 1))
    assert (count.count, count.mission_type) == (1, 1)


def test_mission_upload_is_re_requested_when_the_client_stalls() -> None:
    link = Link(PX4).ready()
    link.send(link.mav.mission_count_encode(1, 1, 2, 0))
    link.step(0.3)
    reqs = of(link.inbox, "MISSION_REQUEST_INT")
    assert [r.seq for r in reqs] == [0, 0]  # the first request and one retry after 250 ms
    link.step(6.0)
    acks = of(link.inbox, "MISSION_ACK")
    assert [a.type for a in acks] == [15]  # OPERATION_CANCELLED after 5 s of silence


def test_out_of_order_item_is_re_requested() -> None:
    link = Link(PX4).ready()
    items = [_item_int(link, i, 16, (i, 0, 5)) for i in range(3)]
    link.send(link.mav.mission_count_encode(1, 1, 3, 0))
    (req,) = link.send(items[2])
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)


def test_legacy_mission_item_upload_and_download() -> None:
    link = Link(AP).ready()
    origin = link.world.config.origin
    lat, lon, _ = origin.to_geodetic((10.0, 20.0, 0.0))

    def legacy(seq: int, frame: int) -> Msg:
        return link.mav.mission_item_encode(1, 1, seq, frame, 16, 0, 1, 0, 0, 0, 0, lat, lon, 5.0, 0)

    replies = link.send(link.mav.mission_count_encode(1, 1, 2, 0))
    replies = link.send(legacy(0, 3))
    assert [m.get_type() for m in replies] == ["MISSION_REQUEST"]  # a legacy client gets legacy requests
    (ack,) = link.send(legacy(1, 6))
    assert ack.type == 0
    stored = link.ap.mission_items
    for it in stored:  # float32 degrees on the wire: ~0.4 m resolution
        assert (it.x, it.y) == pytest.approx((lat * 1e7, lon * 1e7), abs=50), it.frame
    for seq in (0, 1):
        (got,) = link.send(link.mav.mission_request_encode(1, 1, seq, 0))
        assert got.get_type() == "MISSION_ITEM"
        assert (got.x, got.y) == pytest.approx((lat, lon), abs=5e-6), got.frame


def test_mission_int_item_downloaded_by_a_legacy_client_is_in_degrees() -> None:
    link = Link(PX4).ready()
    item = _item_int(link, 0, 16, (10.0, 20.0, 5.0), frame=6)  # what MAVSDK uploads
    _upload(link, [item])
    (got,) = link.send(link.mav.mission_request_encode(1, 1, 0, 0))
    assert (got.x, got.y) == pytest.approx((item.x * 1e-7, item.y * 1e-7), abs=5e-6)


def test_mission_progress_is_reported() -> None:
    link = Link(PX4).ready()
    _upload(link, [_item_int(link, 0, 22, (0, 0, 3)), _item_int(link, 1, 16, (6, 0, 3))])
    link.ack(400, 1.0)
    assert link.ack(300, 0.0).result == 0 and link.ap.mode is FlightMode.MISSION
    link.step(15.0)
    reached = [m.seq for m in of(link.inbox, "MISSION_ITEM_REACHED")]
    assert reached == [0, 1]
    currents = of(link.inbox, "MISSION_CURRENT")
    assert currents and currents[-1].seq == 1 and currents[-1].total == 2


# -- parameters ----------------------------------------------------------------------------------------
def _param(replies: list[Msg]) -> Msg:
    (pv,) = of(replies, "PARAM_VALUE")
    return pv


def test_param_read_by_name_and_index() -> None:
    link = Link(PX4).ready()
    pv = _param(link.send(link.mav.param_request_read_encode(1, 1, b"SYS_AUTOSTART", -1)))
    assert pv.param_id == "SYS_AUTOSTART" and pv.param_type == 6
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", 10040)  # byte-wise
    count = pv.param_count
    pv0 = _param(link.send(link.mav.param_request_read_encode(1, 1, b"", 0)))
    assert pv0.param_index == 0 and pv0.param_count == count


def test_px4_answers_an_unknown_param_with_param_error_at_once() -> None:
    link = Link(PX4).ready()
    for msg in (link.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1),
                link.mav.param_request_read_encode(1, 1, b"", 9999),
                link.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9)):
        (err,) = link.send(msg)
        assert err.get_type() == "PARAM_ERROR" and err.error == 1  # MAV_PARAM_ERROR_DOES_NOT_EXIST


def test_ardupilot_is_silent_on_unknown_params_and_nan() -> None:
    link = Link(AP).ready()
    assert link.send(link.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1)) == []
    assert link.send(link.mav.param_request_read_encode(1, 1, b"", 9999)) == []
    assert link.send(link.mav.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, 9)) == []
    assert link.send(link.mav.param_set_encode(1, 1, b"WPNAV_SPEED", math.nan, 9)) == []
    assert link.vehicle.params.get("WPNAV_SPEED") == 1000.0


@pytest.mark.parametrize("flavor", [PX4, AP])
def test_param_list_serves_every_index(flavor: Flavor) -> None:
    link = Link(flavor).ready()
    assert of(link.send(link.mav.param_request_list_encode(1, 1)), "PARAM_VALUE") == []  # streamed over ticks
    pvs = of(link.step(0.6), "PARAM_VALUE")
    assert len(link.vehicle.params) > 800
    assert [p.param_index for p in pvs] == list(range(len(link.vehicle.params)))
    assert {p.param_count for p in pvs} == {len(link.vehicle.params)}


def test_px4_param_set_int_byte_wise_and_real32_is_a_type_mismatch() -> None:
    link = Link(PX4).ready()
    wire = struct.unpack("<f", struct.pack("<i", 2))[0]
    pv = _param(link.send(link.mav.param_set_encode(1, 1, b"NAV_DLL_ACT", wire, 6)))
    assert link.vehicle.params.get("NAV_DLL_ACT") == 2.0
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", 2) and pv.param_type == 6
    (err,) = link.send(link.mav.param_set_encode(1, 1, b"NAV_DLL_ACT", 3.0, 9))  # as the real PX4 1.17
    assert err.get_type() == "PARAM_ERROR" and err.error == 7 and link.vehicle.params.get("NAV_DLL_ACT") == 2.0


def test_ardupilot_param_set_is_cast() -> None:
    link = Link(AP).ready()
    pv = _param(link.send(link.mav.param_set_encode(1, 1, b"RTL_ALT", 2500.0, 6)))
    assert pv.param_value == 2500.0 and link.vehicle.params.get("RTL_ALT") == 2500.0


def test_param_set_out_of_range_echoes_the_old_value_and_says_why() -> None:
    link = Link(AP).ready()
    pv = _param(link.send(link.mav.param_set_encode(1, 1, b"DISARM_DELAY", 1000.0, 2)))
    assert pv.param_value == 10.0
    link.step(0.02)
    assert any("DISARM_DELAY" in m.text for m in of(link.inbox, "STATUSTEXT"))


def test_param_set_is_echoed_on_every_channel() -> None:
    link = Link(PX4).ready()
    other = link.server.open_channel(link_id=1)
    link.server.take_output(other)
    link.send(link.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 7.0, 9))
    theirs = MavCodec(245, 190).receive_data(link.server.take_output(other))
    assert [(m.param_id, m.param_value) for m in of(theirs, "PARAM_VALUE")] == [("MIS_TAKEOFF_ALT", 7.0)]


# -- misc ----------------------------------------------------------------------------------------------
def test_timesync_reply() -> None:
    link = Link(PX4).ready(0.5)
    (ts,) = link.send(link.mav.timesync_encode(0, 123456789))
    assert ts.get_type() == "TIMESYNC" and ts.ts1 == 123456789
    assert ts.tc1 == round(link.now * 1e9)
    assert link.send(link.mav.timesync_encode(5, 123)) == []  # a reply to someone, not a request


def test_ping_reply() -> None:
    link = Link(PX4, client_ids=(245, 190)).ready()
    (ping,) = link.send(link.mav.ping_encode(999, 7, 0, 0))
    assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (999, 7, 245, 190)
    assert link.send(link.mav.ping_encode(999, 7, 1, 1)) == []  # an answer to our own ping


def test_gcs_heartbeat_feeds_the_datalink_failsafe_and_companion_heartbeat_does_not() -> None:
    link = Link(PX4).ready()
    link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 0, 3))  # onboard controller
    assert link.ap.last_gcs_heartbeat_s is None
    link.send(link.mav.heartbeat_encode(6, 8, 0, 0, 0, 3))  # GCS
    assert link.ap.last_gcs_heartbeat_s == link.now


def test_statustext_goes_to_every_channel() -> None:
    link = Link(PX4).ready()
    other = link.server.open_channel(link_id=1)
    link.server.take_output(other)
    link.ack(400, 1.0)
    link.step(0.02)
    theirs = MavCodec(245, 190).receive_data(link.server.take_output(other))
    assert "Armed by external command" in [m.text for m in of(theirs, "STATUSTEXT")]
    assert "Armed by external command" in [m.text for m in of(link.inbox, "STATUSTEXT")]


def test_garbage_between_frames_is_survived() -> None:
    link = Link(PX4).ready()
    frame = link.gcs.encode(link.mav.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
    replies = link.send_bytes(b"\xfd\x05\x00garbage" + frame)
    assert [m.get_type() for m in replies] == ["COMMAND_ACK"]


def test_extended_sys_state_reports_landed_state() -> None:
    link = Link(PX4).ready()
    link.step(1.0)
    assert of(link.inbox, "EXTENDED_SYS_STATE")[-1].landed_state == LandedState.ON_GROUND
    fly(link, 3.0)
    link.step(1.0)
    assert of(link.inbox, "EXTENDED_SYS_STATE")[-1].landed_state == LandedState.IN_AIR


def test_telemetry_is_ned_and_geodetic() -> None:
    link = Link(PX4, yaw_rad=0.0).ready()
    fly(link, 4.0)
    link.step(1.0)
    lp = of(link.inbox, "LOCAL_POSITION_NED")[-1]
    gp = of(link.inbox, "GLOBAL_POSITION_INT")[-1]
    att = of(link.inbox, "ATTITUDE")[-1]
    assert lp.z == pytest.approx(-4.0, abs=0.2) and abs(lp.x) < 0.1 and abs(lp.y) < 0.1
    assert gp.relative_alt == pytest.approx(4000, abs=200)
    assert gp.alt == pytest.approx((link.world.config.origin.alt_amsl_m + 4.0) * 1000, abs=200)
    assert gp.hdg == pytest.approx(9000, abs=50)  # facing east
    assert att.yaw == pytest.approx(math.pi / 2, abs=0.01)


# -- lockstep bookkeeping ------------------------------------------------------------------------------
def test_position_published_ms_tracks_position_telemetry() -> None:
    link = Link(PX4)
    assert link.server.position_published_ms == 0  # published at t = 0 by the first tick
    link.step(0.05)
    assert link.server.position_published_ms == 0  # 10 Hz: next due at 100 ms
    link.step(0.05)
    assert link.server.position_published_ms == 100
    link.ack(511, 32.0, -1.0)
    link.ack(511, 33.0, -1.0)
    link.step(0.5)
    assert link.server.position_published_ms == 100  # no position stream, nothing published


def test_answered_ms_is_the_newest_setpoint_time() -> None:
    link = Link(PX4).ready()
    link.setpoint_local(0x9C7, time_boot_ms=500)
    link.setpoint_local(0x9C7, time_boot_ms=400)  # a late, reordered datagram
    assert link.server.answered_ms == 500
    link.send(link.mav.set_attitude_target_encode(650, 1, 1, 0x07, [1, 0, 0, 0], 0, 0, 0, 0.5))
    assert link.server.answered_ms == 650


# -- signing -------------------------------------------------------------------------------------------
T0 = signing_timestamp(1.7e9)


def _signed_link(accept_unsigned: bool = False, client_key: bytes | None = KEY) -> Link:
    client = SigningConfig(client_key, link_id=5, initial_timestamp=T0) if client_key else None
    return Link(PX4, signing=SigningConfig(KEY, initial_timestamp=T0, accept_unsigned=accept_unsigned),
                client_signing=client).ready()


def test_require_signing_accepts_signed_commands_and_signs_replies() -> None:
    link = _signed_link()
    frame = link.gcs.encode(link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    link.server.receive(link.cid, frame, link.now)
    out = link.server.take_output(link.cid)
    assert out[2] & 0x01  # the reply is signed
    (ack,) = of(link.gcs.receive_data(out), "COMMAND_ACK")
    assert ack.result == 0 and ack._signed


def test_require_signing_drops_unsigned_commands() -> None:
    link = _signed_link(client_key=None)
    assert of(link.command(400, 1.0), "COMMAND_ACK") == []
    assert not link.ap.armed
    assert link.server.channels[link.cid].codec.stats.dropped[Drop.UNSIGNED] == 1


def test_allow_unsigned_accepts_unsigned_but_not_wrongly_signed() -> None:
    link = _signed_link(accept_unsigned=True, client_key=None)
    assert of(link.command(400, 1.0), "COMMAND_ACK")[0].result == 0
    forger = MavCodec(255, 190, SigningConfig(bytes(32), link_id=5, initial_timestamp=T0))
    link.server.receive(link.cid, forger.encode(link.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)),
                        link.now)
    assert link.ap.armed  # the forged disarm was dropped
    assert link.server.channels[link.cid].codec.stats.dropped[Drop.BAD_SIGNATURE] == 1


def test_each_channel_signs_with_its_link_id() -> None:
    link = _signed_link()
    other = link.server.open_channel(link_id=9)
    link.server.take_output(other)
    link.step(1.0)
    out = link.server.take_output(other)
    assert out and out[0] == 0xFD and out[2] & 0x01
    length = out[1]
    assert out[10 + length + 2] == 9  # the link id byte of the first frame's signature


# -- fuzz: every handled message type with arbitrary field values ---------------------------------------
HANDLED = ["COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
           "SET_ATTITUDE_TARGET", "SET_MODE", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET",
           "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT",
           "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "REQUEST_DATA_STREAM", "TIMESYNC", "PING",
           "HEARTBEAT"]
_CLASSES = {cls.msgname: cls for cls in mavlink.mavlink_map.values() if cls.msgname in HANDLED}


@st.composite
def hostile_messages(draw: st.DrawFn) -> Msg:
    cls = _CLASSES[draw(st.sampled_from(HANDLED))]
    payload = draw(st.binary(min_size=cls.unpacker.size, max_size=cls.unpacker.size))
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, cls.id & 0xFFFF, cls.id >> 16)
    crc = mavlink.x25crc(header[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    msg = mavlink.MAVLink(None).decode(bytearray(header + payload + struct.pack("<H", crc.crc)))
    if hasattr(msg, "target_system") and draw(st.booleans()):
        msg.target_system, msg.target_component = 1, draw(st.sampled_from([0, 1]))
    for name in msg.get_fieldnames():
        if isinstance(getattr(msg, name), bytes):  # strings: keep them packable
            setattr(msg, name, getattr(msg, name).replace(b"\x00", b""))
    return msg


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([PX4, AP]), st.lists(hostile_messages(), min_size=1, max_size=6))
def test_arbitrary_field_values_never_crash_the_server(flavor: Flavor, msgs: list[Msg]) -> None:
    link = Link(flavor).ready(0.02)
    for msg in msgs:
        link.send(msg)
        link.step(0.02)
    link.step(0.3)
    assert link.ack(31999).result == 3  # still answering
