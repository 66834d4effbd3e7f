"""The onboard link core against an in-memory simulated vehicle (real autopilot + MAVLink server, no sockets).

Bytes are pumped between `VehicleServer` and `LinkCore` once per world tick, as the lockstep runner does;
the "wall clock" handed to the core is fake (usually 10x slower than vehicle time, as with SITL --speedup 10)
so that every timeout the tests see is measured in vehicle time.
"""

from __future__ import annotations

import ast
import itertools
import math
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.vehicle.link_config import LinkConfig, LinkConfigError, LocalProtocolError
from onboard.vehicle.link_core import LinkCore
from onboard.vehicle.link_events import (
    ActionFinished,
    ActionKind,
    CommandFinished,
    CommandOutcome,
    LinkEvent,
    LinkLost,
    ModeChanged,
    NewSample,
    OperatorTakeover,
    StreamUnavailable,
    VehicleFound,
)
from onboard.vehicle.link_setpoints import (
    MASK_ACCELERATION_YAW,
    MASK_POSITION_YAW,
    MASK_TRAJECTORY_YAW,
    MASK_VELOCITY_YAW,
)
from onboard.vehicle.telemetry import (
    AccelerationSetpoint,
    LandedState,
    PositionSetpoint,
    Sample,
    Setpoint,
    TrajectorySetpoint,
    VelocitySetpoint,
)
from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import VehicleSpec, World, WorldConfig
from skybid.flavors import Flavor, FlightMode
from skybid.frames import GeoOrigin
from skybid.mavcodec import Drop, MavCodec, MAVLinkMessage, SigningConfig, raw_frame

FLAVORS = [Flavor.PX4, Flavor.ARDUPILOT]
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def pd_to(goal: tuple[float, float, float]) -> Callable[[Sample], Setpoint]:
    """A plain PD acceleration law (ENU), enough to move the vehicle; the CLBF is tested elsewhere."""

    def control(s: Sample) -> Setpoint:
        acc = tuple(max(-3.0, min(3.0, 1.0 * (g - p) - 1.8 * v))
                    for g, p, v in zip(goal, s.pos_enu_m, s.vel_enu_m_s, strict=True))
        return AccelerationSetpoint((acc[0], acc[1], acc[2]), 0.0)

    return control


class Pair:
    """`LinkCore` <-> `VehicleServer` in memory, pumped once per world tick."""

    def __init__(self, flavor: Flavor = Flavor.PX4, *, config: LinkConfig = LinkConfig(), sysid: int = 1,
                 prearm_delay_s: float = 1.0, server_signing: SigningConfig | None = None,
                 wall_per_vehicle: float = 0.1, params: tuple[tuple[str, float], ...] = ()) -> None:
        spec = VehicleSpec(sysid, flavor, prearm_delay_s=prearm_delay_s, param_overrides=params)
        self.world = World(WorldConfig((spec,)))
        self.server = VehicleServer(self.world.vehicles[0], GeoOrigin(), signing=server_signing)
        self.cid = self.server.open_channel()
        self.core = LinkCore(config)
        self.wall_per_vehicle = wall_per_vehicle
        self.events: list[tuple[float, LinkEvent]] = []
        self.sent: list[tuple[float, MAVLinkMessage]] = []  # what the core sent, decoded, with vehicle time
        self.received: list[tuple[float, MAVLinkMessage]] = []  # what the vehicle sent (only while sniffing)
        self.sniff_vehicle = False
        self.drop_to_vehicle: Callable[[MAVLinkMessage], bool] = lambda m: False
        self.drop_to_core: Callable[[MAVLinkMessage], bool] | None = None
        self.controller: Callable[[Sample], Setpoint] | None = None
        self.unanswered_at: list[float] = []  # vehicle times of ticks a lockstep world would wait on
        self._sniffer = MavCodec(255, 0)
        self._vehicle_sniffer = MavCodec(254, 0)
        # ArduPilot prints boot text before MAVLink on a new connection.
        greeting = self.server.greeting(0.0)
        self.greeting_len = len(greeting)
        if greeting:
            self.core.receive_data(greeting, self.wall)
        self._drain()

    @property
    def t(self) -> float:
        return self.world.t_s

    @property
    def wall(self) -> float:
        return self.world.t_s * self.wall_per_vehicle

    def step(self) -> None:
        self.world.step()
        self.server.tick(self.t)
        data = self.server.take_output(self.cid)
        if data and (self.drop_to_core is not None or self.sniff_vehicle):
            msgs = self._vehicle_sniffer.receive_data(data)
            if self.sniff_vehicle:
                self.received += [(self.t, m) for m in msgs]
            drop = self.drop_to_core or (lambda m: False)
            data = b"".join(raw_frame(m) for m in msgs if not drop(m))
        if data:
            self.core.receive_datagram(data, self.wall)
        self.core.tick(self.wall)
        self._drain()
        # Lockstep property: the newest position telemetry the vehicle published has been answered.
        if self.server.position_published_ms > self.server.answered_ms and self.core.sysid is not None:
            self.unanswered_at.append(self.t)

    def _drain(self) -> None:
        for ev in self.core.take_events():
            if isinstance(ev, NewSample) and self.controller is not None:
                self.core.answer(ev.sample, self.controller(ev.sample))
                continue
            self.events.append((self.t, ev))
        for frame in self.core.take_frames():
            for msg in self._sniffer.receive_datagram(frame):
                self.sent.append((self.t, msg))
                if self.drop_to_vehicle(msg):
                    break
            else:
                self.server.receive(self.cid, frame, self.t)

    def run_for(self, vehicle_s: float) -> None:
        end = self.t + vehicle_s
        while self.t < end - 1e-9:
            self.step()

    def run_until(self, pred: Callable[[], bool], limit_s: float) -> None:
        end = self.t + limit_s
        while not pred():
            assert self.t < end, f"condition not met within {limit_s} s of vehicle time"
            self.step()

    def run_action(self, action_id: int, limit_s: float = 120.0) -> ActionFinished:
        def done() -> bool:
            return self._finished(action_id) is not None

        self.run_until(done, limit_s)
        result = self._finished(action_id)
        assert result is not None
        return result

    def _finished(self, action_id: int) -> ActionFinished | None:
        for _, ev in self.events:
            if isinstance(ev, ActionFinished) and ev.action_id == action_id:
                return ev
        return None

    def ok(self, action_id: int, limit_s: float = 120.0) -> ActionFinished:
        result = self.run_action(action_id, limit_s)
        assert result.ok, result
        return result

    def of_type(self, kind: type) -> list:  # type: ignore[type-arg]
        return [ev for _, ev in self.events if isinstance(ev, kind)]

    def sent_commands(self, command: int) -> list[tuple[float, MAVLinkMessage]]:
        return [(t, m) for t, m in self.sent if m.get_type() == "COMMAND_LONG" and m.command == command]

    def fly_to_offboard(self, alt_m: float = 10.0) -> None:
        self.ok(self.core.wait_ready())
        self.ok(self.core.arm())
        self.ok(self.core.takeoff(alt_m))
        self.ok(self.core.start_offboard())

    @property
    def truth(self) -> tuple[float, float, float]:
        tel = self.world.vehicles[0].telemetry
        assert tel is not None
        return tel.pos_enu_m


# -- a whole flight ------------------------------------------------------------------------------------------

def setpoint_times(pair: Pair) -> list[float]:
    return [t for t, m in pair.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


@pytest.mark.parametrize("flavor", FLAVORS)
def test_full_flight_connect_takeoff_offboard_acceleration_land(flavor: Flavor) -> None:
    pair = Pair(flavor, sysid=3, prearm_delay_s=2.0)
    core = pair.core
    pair.run_until(lambda: core.sysid is not None, 2.0)
    found = pair.of_type(VehicleFound)
    assert found == [VehicleFound(3, flavor, flavor.mav_autopilot, 2)]

    pair.ok(core.wait_ready(), 30.0)
    assert pair.t >= 2.0, "ready before the vehicle's pre-arm checks passed"
    # Every stream we asked for runs at our rate on the vehicle (ArduPilot sends nothing unasked).
    intervals = pair.server.channels[pair.cid].intervals_s
    assert intervals[32] == pytest.approx(0.01) and intervals[30] == pytest.approx(0.05)
    assert {1, 33, 147, 245} <= set(intervals)
    state = core.state()
    assert state.home is not None and state.home.alt_amsl_m == pytest.approx(488.0)
    assert state.battery is not None and state.battery.soc_frac == pytest.approx(1.0)

    pair.ok(core.arm())
    takeoff = core.takeoff(10.0)
    pair.ok(takeoff)
    climb = (pair.sent_commands(22)[0][0], pair.t)
    assert pair.truth[2] >= 9.5
    if flavor is Flavor.PX4:  # param7 is AMSL on PX4, relative on ArduPilot
        assert pair.sent_commands(22)[0][1].param7 == pytest.approx(498.0)
    else:
        assert pair.sent_commands(22)[0][1].param7 == pytest.approx(10.0)
        guided = [m for _, m in pair.sent_commands(176)]
        assert guided and (guided[0].param1, guided[0].param2) == (1.0, 4.0)
    pair.ok(core.start_offboard())
    assert core.mode is FlightMode.OFFBOARD
    if flavor is Flavor.PX4:
        setpoints_before = [t for t, m in pair.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        first_mode_cmd = next(t for t, m in pair.sent_commands(176) if m.param2 == 6.0)
        assert setpoints_before[0] < first_mode_cmd - 0.3, "OFFBOARD requested before setpoints streamed"

    # Acceleration setpoints fly it 10 m east, each answering the sample it was computed from.
    core.take_control()
    pair.controller = pd_to((10.0, 0.0, 10.0))
    pair.run_until(lambda: math.dist(pair.truth, (10.0, 0.0, 10.0)) < 0.2, 20.0)
    core.release_control()
    pair.controller = None
    acc_msgs = [m for _, m in pair.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                and m.type_mask == MASK_ACCELERATION_YAW]
    assert len(acc_msgs) > 300
    assert all(m.coordinate_frame == 1 and m.target_system == 3 and m.target_component == 1 for m in acc_msgs)
    stamps = [m.time_boot_ms for m in acc_msgs]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert all(s % 10 == 0 for s in stamps)  # stamps of the 100 Hz samples they answer

    pair.ok(core.land(wait_disarmed=True), 120.0)
    assert pair.truth[2] == pytest.approx(0.0, abs=0.05) and not core.armed
    assert core.state().landed_state is LandedState.ON_GROUND
    assert pair.of_type(OperatorTakeover) == [], "our own mode changes were taken for a takeover"
    if flavor is Flavor.PX4:
        assert pair.unanswered_at == [], "a lockstep world would have waited on its grace period"
    else:
        # ArduPilot climbs in GUIDED, where a setpoint would cancel the takeoff: the link is quiet exactly then.
        assert [t for t in setpoint_times(pair) if climb[0] <= t < climb[1]] == []
        assert pair.unanswered_at and all(climb[0] <= t <= climb[1] + 0.011 for t in pair.unanswered_at)
    assert core.stats.bad_values == 0 and core.stats.not_from_vehicle == 0
    assert core.stats.codec.dropped[Drop.GARBAGE] == pair.greeting_len  # ArduPilot's boot text, skipped
    assert pair.server.received_by_type["SET_POSITION_TARGET_LOCAL_NED"] == core.stats.auto_answers + \
        core.stats.app_answers + core.stats.refresh_answers


@pytest.mark.parametrize("flavor", FLAVORS)
def test_return_to_launch_lands_at_home(flavor: Flavor) -> None:
    params = (("RTL_RETURN_ALT", 10.0),) if flavor is Flavor.PX4 else (("RTL_ALT", 1000.0),)
    pair = Pair(flavor, params=params)
    pair.fly_to_offboard(5.0)
    pair.core.take_control()
    pair.controller = pd_to((6.0, 4.0, 6.0))
    pair.run_for(8.0)
    pair.core.release_control()
    pair.controller = None
    pair.ok(pair.core.return_to_launch(), 120.0)
    assert math.hypot(pair.truth[0], pair.truth[1]) < 1.0 and pair.truth[2] < 0.05
    assert pair.of_type(OperatorTakeover) == []
    if flavor is Flavor.PX4:  # ArduPilot's GUIDED takeoff is flown quietly (see the test below)
        assert pair.unanswered_at == []


def test_ardupilot_setpoint_during_guided_takeoff_keeps_the_copter_on_the_ground() -> None:
    # As on ArduCopter, a GUIDED setpoint leaves the takeoff sub-mode; a copter still on the ground stays at
    # ground idle. That is why the link stays quiet during an ArduPilot takeoff by default.
    pair = Pair(Flavor.ARDUPILOT, config=LinkConfig(guided_takeoff_hold=True))
    pair.ok(pair.core.wait_ready())
    pair.ok(pair.core.arm())
    result = pair.run_action(pair.core.takeoff(6.0), 150.0)
    assert not result.ok
    assert pair.truth[2] < 0.1


def test_identity_heartbeat_one_hz_of_vehicle_time() -> None:
    pair = Pair(Flavor.PX4, sysid=7, wall_per_vehicle=0.01)  # wall clock 100x slower: only vehicle time counts
    pair.run_for(10.0)
    hbs = [(t, m) for t, m in pair.sent if m.get_type() == "HEARTBEAT"]
    assert 9 <= len(hbs) <= 12
    _, hb = hbs[-1]
    assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type, hb.autopilot) == (7, 191, 18, 8)


def test_flavor_override_and_fixed_vehicle_sysid() -> None:
    pair = Pair(Flavor.PX4, config=LinkConfig(flavor=Flavor.ARDUPILOT, vehicle_sysid=2, own_compid=195))
    pair.run_for(2.0)
    assert pair.core.sysid is None, "talked to a vehicle that is not the configured one"
    pair = Pair(Flavor.PX4, sysid=2, config=LinkConfig(flavor=Flavor.ARDUPILOT, vehicle_sysid=2, own_compid=195))
    pair.run_for(2.0)
    assert pair.core.flavor is Flavor.ARDUPILOT
    assert pair.sent[-1][1].get_srcComponent() == 195


# -- streams and readiness --------------------------------------------------------------------------------------

def test_ardupilot_position_stream_rerequested_until_it_starts() -> None:
    pair = Pair(Flavor.ARDUPILOT, prearm_delay_s=10.0)
    ready = pair.core.wait_ready()
    pair.ok(ready, 60.0)
    assert pair.t >= 10.0
    lpn_requests = [t for t, m in pair.sent_commands(511) if m.param1 == 32.0]
    assert len(lpn_requests) >= 3 and lpn_requests[-1] < 10.5, lpn_requests
    assert all(b - a >= 2.9 for a, b in itertools.pairwise(lpn_requests)), lpn_requests
    count = len(lpn_requests)
    pair.run_for(10.0)
    assert len([t for t, m in pair.sent_commands(511) if m.param1 == 32.0]) == count, "re-requested a live stream"


def test_stream_the_vehicle_cannot_produce_is_given_up_others_rerequested() -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat()
    requested: list[float] = []
    for _ in range(6):  # one SET_MESSAGE_INTERVAL in flight at a time; BATTERY_STATUS is unsupported
        (cmd,) = sent_commands(core, 511)
        requested.append(cmd.param1)
        fake.ack(511, 3 if cmd.param1 == 147.0 else 0)
    assert sorted(requested) == [1.0, 30.0, 32.0, 33.0, 147.0, 245.0]
    assert [ev.msg_id for ev in core.take_events() if isinstance(ev, StreamUnavailable)] == [147]
    fake.advance(3.5)  # only ATTITUDE arrives: the others did not start and are asked for again
    again: list[float] = []
    while cmds := sent_commands(core, 511):
        again.append(cmds[0].param1)
        fake.ack(511, 0)
    assert sorted(again) == [1.0, 32.0, 33.0, 245.0]


@pytest.mark.parametrize("flavor", FLAVORS)
def test_arm_retried_while_not_ready(flavor: Flavor) -> None:
    pair = Pair(flavor, prearm_delay_s=5.0)
    pair.run_until(lambda: pair.core.sysid is not None, 2.0)
    pair.sniff_vehicle = True
    pair.ok(pair.core.arm(), 30.0)
    arms = pair.sent_commands(400)
    assert len(arms) >= 3 and arms[-1][0] >= 5.0
    results = [m.result for _, m in pair.received if m.get_type() == "COMMAND_ACK" and m.command == 400]
    rejected = 4 if flavor is Flavor.ARDUPILOT else 1  # ArduPilot FAILED, PX4 TEMPORARILY_REJECTED
    assert results[0] == rejected and results[-1] == 0
    assert pair.core.armed


def test_wait_ready_times_out_in_vehicle_time() -> None:
    pair = Pair(Flavor.ARDUPILOT, prearm_delay_s=1000.0, config=LinkConfig(ready_timeout_s=5.0),
                wall_per_vehicle=0.0)
    result = pair.run_action(pair.core.wait_ready(), 10.0)
    assert not result.ok and "pre-arm" in result.detail and "position" in result.detail
    assert 5.0 <= pair.t <= 5.1


def test_wait_ready_goes_on_across_a_link_drop() -> None:
    """A lockstep world waiting its grace for a slow drone silences the others at start-up: that is no reason
    to give up waiting for readiness (ready needs the link, and the action has its own deadline)."""
    pair = Pair(Flavor.PX4, prearm_delay_s=2.0, wall_per_vehicle=1.0)
    ready = pair.core.wait_ready()
    pair.run_for(0.5)
    pair.drop_to_core = lambda m: True  # nothing reaches the companion for 3.5 s of wall time
    pair.run_for(3.5)
    assert pair.of_type(LinkLost) and pair._finished(ready) is None
    pair.drop_to_core = None
    assert pair.run_action(ready, 30.0).ok


# -- commands --------------------------------------------------------------------------------------------------

def test_lost_commands_are_retried_with_increasing_confirmation() -> None:
    pair = Pair(Flavor.PX4)
    pair.ok(pair.core.wait_ready())
    lost = [0]

    def drop(m: MAVLinkMessage) -> bool:
        if m.get_type() == "COMMAND_LONG" and m.command == 400 and lost[0] < 2:
            lost[0] += 1
            return True
        return False

    pair.drop_to_vehicle = drop
    pair.ok(pair.core.arm())
    arms = pair.sent_commands(400)
    assert [m.confirmation for _, m in arms] == [0, 1, 2]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(arms)]
    assert gaps == [pytest.approx(1.5, abs=0.011)] * 2
    assert pair.core.stats.command_retries == 2


def test_lost_acks_are_retried_and_duplicates_are_harmless() -> None:
    pair = Pair(Flavor.PX4)
    pair.ok(pair.core.wait_ready())
    lost = [0]

    def drop(m: MAVLinkMessage) -> bool:
        if m.get_type() == "COMMAND_ACK" and m.command == 400 and lost[0] < 2:
            lost[0] += 1
            return True
        return False

    pair.drop_to_core = drop
    pair.ok(pair.core.arm())
    assert len(pair.sent_commands(400)) == 3 and pair.core.armed


def test_command_timeout_is_measured_in_vehicle_time() -> None:
    # The wall clock never moves: only vehicle time can expire the command.
    pair = Pair(Flavor.PX4, wall_per_vehicle=0.0)
    pair.run_until(lambda: pair.core.sysid is not None, 2.0)
    pair.drop_to_vehicle = lambda m: m.get_type() == "COMMAND_LONG" and m.command == 400
    start = pair.t
    result = pair.run_action(pair.core.arm(), 30.0)
    sends = [t - start for t, _ in pair.sent_commands(400)]
    assert sends == pytest.approx([0.0, 1.5, 3.0, 4.5], abs=0.011)
    assert not result.ok and "TIMEOUT" in result.detail
    assert pair.t - start == pytest.approx(6.0, abs=0.011)


def test_dead_link_wall_clock_safety_net() -> None:
    pair = Pair(Flavor.PX4)
    pair.run_for(1.0)
    core = pair.core
    ticket = core.command_long(400, (1.0, 0.0, math.nan, math.nan, math.nan, math.nan, math.nan))
    frames_before = len(core.take_frames())
    assert frames_before >= 1
    # The vehicle is gone: no bytes, no vehicle time. Only the wall-clock net (4 x 1.5 s per try) is left.
    wall0 = pair.wall
    events: list[LinkEvent] = []
    resends: list[float] = []
    for i in range(1, 260):
        now = wall0 + i * 0.1
        core.tick(now)
        resends += [now - wall0 for _ in sent_commands(core, 400)]
        events += core.take_events()
    lost = [ev for ev in events if isinstance(ev, LinkLost)]
    assert len(lost) == 1 and "nothing received" in lost[0].reason
    assert resends == pytest.approx([6.0, 12.0, 18.0], abs=0.11)
    finished = [ev for ev in events if isinstance(ev, CommandFinished)]
    assert finished == [CommandFinished(ticket, 400, CommandOutcome.TIMEOUT)]


class FakeVehicle:
    """A scripted autopilot (sysid 1, compid 1) for protocol details the simulator does not exercise."""

    def __init__(self, core: LinkCore, flavor: Flavor = Flavor.PX4) -> None:
        self.core = core
        self.codec = MavCodec(1, 1)
        self.flavor = flavor
        self.t_ms = 1000

    def feed(self, msg: MAVLinkMessage) -> None:
        self.core.receive_datagram(self.codec.encode(msg), wall_s=0.0)

    def heartbeat(self, custom_mode: int = 0x03040000, armed: bool = False) -> None:
        self.feed(self.codec.mav.heartbeat_encode(2, self.flavor.mav_autopilot, 1 | (128 if armed else 0),
                                                  custom_mode, 3, 3))

    def advance(self, vehicle_s: float) -> None:
        """Vehicle time passes (ATTITUDE at 10 Hz carries time_boot_ms)."""
        for _ in range(round(vehicle_s * 10)):
            self.t_ms += 100
            self.feed(self.codec.mav.attitude_encode(self.t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def ack(self, command: int, result: int, target: tuple[int, int] = (1, 191)) -> None:
        self.feed(self.codec.mav.command_ack_encode(command, result, 0, 0, *target))


def sent_commands(core: LinkCore, command: int) -> list[MAVLinkMessage]:
    sniffer = MavCodec(255, 0)
    return [m for f in core.take_frames() for m in sniffer.receive_datagram(f)
            if m.get_type() == "COMMAND_LONG" and m.command == command]


def test_in_progress_extends_the_wait_and_foreign_acks_are_ignored() -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat()
    fake.advance(0.1)
    core.take_frames()
    ticket = core.command_long(300, (0.0,) * 7)
    assert len(sent_commands(core, 300)) == 1
    fake.ack(300, 0, target=(255, 190))  # the answer to a GCS on the same link
    assert core.stats.acks_not_for_us == 1
    fake.advance(1.0)
    fake.ack(300, 5)  # IN_PROGRESS: no retry for in_progress_timeout_s (3 s)
    fake.advance(2.8)
    assert sent_commands(core, 300) == []
    fake.ack(300, 0)
    assert [ev for ev in core.take_events() if isinstance(ev, CommandFinished)] == [
        CommandFinished(ticket, 300, CommandOutcome.ACCEPTED)]


def test_commands_with_one_id_are_serialised() -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat()
    first = sent_commands(core, 511)  # the stream requests: one in flight at a time
    assert len(first) == 1
    fake.ack(511, 0)
    assert len(sent_commands(core, 511)) == 1
    fake.ack(511, 99)  # an unknown MAV_RESULT is a failure, not a crash
    assert len(sent_commands(core, 511)) == 1


# -- operator takeover -----------------------------------------------------------------------------------------

def gcs_set_mode(pair: Pair, mode: FlightMode) -> None:
    """A ground station (255/190) on the same link commands a mode."""
    gcs = MavCodec(255, 190)
    if pair.server.flavor is Flavor.PX4:
        custom = {FlightMode.HOLD: (4, 3), FlightMode.RTL: (4, 5), FlightMode.LAND: (4, 6)}[mode]
        params = (1.0, float(custom[0]), float(custom[1]), 0.0, 0.0, 0.0, 0.0)
    else:
        number = {FlightMode.HOLD: 5, FlightMode.BRAKE: 17, FlightMode.RTL: 6, FlightMode.LAND: 9}[mode]
        params = (1.0, float(number), 0.0, 0.0, 0.0, 0.0, 0.0)
    frame = gcs.encode(gcs.mav.command_long_encode(pair.core.sysid, 1, 176, 0, *params))
    pair.server.receive(pair.cid, frame, pair.t)


@pytest.mark.parametrize(("flavor", "mode"), [(Flavor.PX4, FlightMode.HOLD), (Flavor.ARDUPILOT, FlightMode.BRAKE),
                                              (Flavor.PX4, FlightMode.RTL), (Flavor.ARDUPILOT, FlightMode.LAND)])
def test_operator_takeover_in_offboard_is_reported(flavor: Flavor, mode: FlightMode) -> None:
    pair = Pair(flavor)
    pair.fly_to_offboard(5.0)
    pair.core.take_control()
    pair.controller = pd_to((10.0, 0.0, 5.0))
    pair.run_for(1.0)
    gcs_set_mode(pair, mode)
    pair.run_until(lambda: bool(pair.of_type(OperatorTakeover)), 2.0)
    (takeover,) = pair.of_type(OperatorTakeover)
    assert takeover.mode is mode and takeover.armed and mode.value in takeover.reason
    assert pair.core.monitoring is None
    assert pair.core.stats.acks_not_for_us >= 1  # the GCS's ACK came back on our link too
    pair.run_for(3.0)
    assert len(pair.of_type(OperatorTakeover)) == 1
    assert pair.core.mode is mode


def test_operator_takeover_during_takeoff_cancels_it() -> None:
    pair = Pair(Flavor.PX4)
    pair.ok(pair.core.wait_ready())
    pair.ok(pair.core.arm())
    takeoff = pair.core.takeoff(10.0)
    pair.run_until(lambda: pair.truth[2] > 3.0, 10.0)
    gcs_set_mode(pair, FlightMode.LAND)
    result = pair.run_action(takeoff, 3.0)
    assert not result.ok and "operator took over" in result.detail
    assert pair.of_type(OperatorTakeover)[0].mode is FlightMode.LAND


def test_px4_offboard_loss_is_reported_as_takeover() -> None:
    pair = Pair(Flavor.PX4)
    pair.fly_to_offboard(5.0)
    pair.core.take_control()  # ... and then the application stops answering: PX4 falls back to Hold
    pair.run_until(lambda: bool(pair.of_type(OperatorTakeover)), 3.0)
    assert pair.of_type(OperatorTakeover)[0].mode is FlightMode.HOLD


# -- hostile input ---------------------------------------------------------------------------------------------

def test_garbage_wrong_sysid_and_malformed_values_are_counted_and_dropped() -> None:
    stranger = MavCodec(9, 1)  # another vehicle on the same link
    camera = MavCodec(1, 100)  # another component of our vehicle
    gcs = MavCodec(1, 190)
    bad = MavCodec(1, 1)
    pair = Pair(Flavor.PX4)
    core = pair.core
    # Before the vehicle is known: a GCS heartbeat and text do not make a vehicle.
    core.receive_data(b"Init Gyro***\n\xfd\x09garbage\xfe\x00\x00", 0.0)
    core.receive_datagram(gcs.encode(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4, 3)), 0.0)
    assert core.sysid is None and core.stats.before_vehicle == 1
    pair.run_for(1.5)
    assert core.sysid == 1
    before = core.stats.not_from_vehicle
    for codec in (stranger, camera):
        core.receive_datagram(codec.encode(codec.mav.local_position_ned_encode(1500, 99.0, 0, 0, 0, 0, 0)), 0.0)
        core.receive_datagram(codec.encode(codec.mav.heartbeat_encode(2, 12, 129, 0x00060000, 4, 3)), 0.0)
    assert core.stats.not_from_vehicle == before + 4
    assert not core.armed and core.sample is not None and core.sample.pos_enu_m[1] != 99.0
    core.receive_datagram(bad.encode(bad.mav.local_position_ned_encode(1500, math.nan, 0, 0, 0, 0, 0)), 0.0)
    core.receive_datagram(bad.encode(bad.mav.heartbeat_encode(2, 12, 1, 0x7F7F0000, 3, 3)), 0.0)  # unknown mode
    core.receive_datagram(b"\xfd\x40\x00\x00" + bytes(300), 0.0)
    assert core.stats.bad_values >= 1 and core.mode is None
    assert core.stats.codec.dropped[Drop.GARBAGE] > 0 or core.stats.codec.frames_dropped > 0
    pair.run_for(1.5)  # and the link carries on
    assert core.mode is FlightMode.HOLD and core.connected


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), max_size=8), st.booleans())
def test_arbitrary_bytes_never_crash_the_core(chunks: list[bytes], datagram: bool) -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat()
    for chunk in chunks:
        # Also splice real frame headers in, so that the parser goes past the marker search.
        data = chunk + b"\xfd" + chunk[:20] if chunk else chunk
        (core.receive_datagram if datagram else core.receive_data)(data, 1.0)
        core.tick(2.0)
    core.take_frames()
    core.take_events()


# -- setpoints -------------------------------------------------------------------------------------------------

def test_setpoint_encoding_masks_frames_and_stamps() -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat()
    fake.advance(0.2)
    core.take_frames()
    sample = Sample(1234, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), 0.0)
    core.answer(sample, AccelerationSetpoint((1.0, 2.0, 3.0), yaw_rad=0.0))
    core.answer(sample, VelocitySetpoint((1.0, 2.0, 3.0), yaw_rad=math.pi / 2))
    core.answer(sample, PositionSetpoint((1.0, 2.0, 3.0)))
    core.answer(sample, AccelerationSetpoint((0.0, 0.0, 0.5)))
    core.answer(sample, TrajectorySetpoint((1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0), yaw_rad=0.0))
    sniffer = MavCodec(255, 0)
    msgs = [m for f in core.take_frames() for m in sniffer.receive_datagram(f)
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert [m.type_mask for m in msgs] == [MASK_ACCELERATION_YAW, MASK_VELOCITY_YAW, MASK_POSITION_YAW | 0x400,
                                           MASK_ACCELERATION_YAW | 0x400, MASK_TRAJECTORY_YAW]
    assert (MASK_ACCELERATION_YAW, MASK_VELOCITY_YAW, MASK_POSITION_YAW) == (0x083F, 0x09C7, 0x09F8)
    assert MASK_TRAJECTORY_YAW == 0x0800  # position, velocity, acceleration and yaw all used
    assert (msgs[4].x, msgs[4].vx, msgs[4].afx, msgs[4].afz) == pytest.approx((2.0, 5.0, 8.0, -9.0))
    assert all(m.time_boot_ms == 1234 and m.coordinate_frame == 1 for m in msgs)
    assert (msgs[0].afx, msgs[0].afy, msgs[0].afz) == pytest.approx((2.0, 1.0, -3.0))  # ENU -> NED
    assert msgs[0].yaw == pytest.approx(math.pi / 2)  # east in ENU = 90 deg from north
    assert msgs[1].yaw == pytest.approx(0.0, abs=1e-12)  # north
    assert (msgs[2].x, msgs[2].y, msgs[2].z) == pytest.approx((2.0, 1.0, -3.0))
    with pytest.raises(ValueError, match="non-finite"):
        core.answer(sample, AccelerationSetpoint((math.nan, 0.0, 0.0)))
    with pytest.raises(ValueError, match="non-finite"):
        core.answer(sample, TrajectorySetpoint((0.0, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, 0.0)))
    with pytest.raises(LocalProtocolError):
        LinkCore().answer(sample, PositionSetpoint((0.0, 0.0, 0.0)))


def test_lower_control_rate_still_answers_every_position_tick() -> None:
    # 50 Hz samples from a 100 Hz world: GLOBAL_POSITION_INT on the ticks between samples gets the last
    # setpoint re-stamped, so a lockstep world never has to wait.
    pair = Pair(Flavor.PX4, config=LinkConfig(control_rate_hz=50.0, global_position_rate_hz=10.0))
    pair.fly_to_offboard(3.0)
    pair.core.take_control()
    pair.controller = pd_to((3.0, 3.0, 3.0))
    pair.run_for(3.0)
    assert pair.unanswered_at == []
    assert pair.core.stats.refresh_answers > 0


def test_a_held_clock_leaves_the_samples_unanswered_until_released() -> None:
    # The onboard module holds a lockstep world's clock while it opens zenoh and forms the fleet (wall time).
    pair = Pair(Flavor.PX4)
    pair.ok(pair.core.wait_ready())
    pair.run_for(0.5)
    assert pair.unanswered_at == []  # the link answers the samples itself
    pair.core.hold_clock(True)
    pair.run_for(0.5)
    held = len(pair.unanswered_at)
    assert held >= 45  # every tick of the half second would have made a lockstep world wait
    pair.core.hold_clock(False)  # the newest sample is answered at once ...
    pair._drain()
    assert pair.server.answered_ms >= pair.server.position_published_ms
    pair.run_for(0.5)
    assert len(pair.unanswered_at) == held  # ... and every one after it


def test_app_control_hands_back_to_holding() -> None:
    pair = Pair(Flavor.ARDUPILOT)
    pair.fly_to_offboard(4.0)
    pair.core.take_control()
    pair.controller = pd_to((5.0, 0.0, 4.0))
    pair.run_for(2.0)
    pair.controller = None
    pair.run_for(0.05)  # samples nobody answered ...
    pair.core.release_control()  # ... the newest is answered at once with a hold here
    held = pair.truth
    pair.run_for(6.0)
    assert math.dist(pair.truth, held) < 1.5
    assert pair.of_type(OperatorTakeover) == []


# -- signing ---------------------------------------------------------------------------------------------------

def test_signing_with_the_right_key() -> None:
    pair = Pair(Flavor.PX4, server_signing=SigningConfig(KEY, accept_unsigned=False),
                config=LinkConfig(signing=SigningConfig(KEY, accept_unsigned=False)))
    pair.ok(pair.core.wait_ready())
    pair.ok(pair.core.arm())
    server_codec = pair.server.channels[pair.cid].codec
    assert server_codec.stats.dropped[Drop.UNSIGNED] == server_codec.stats.dropped[Drop.BAD_SIGNATURE] == 0
    assert pair.core.stats.codec.dropped[Drop.BAD_SIGNATURE] == 0


def test_signing_with_a_wrong_key_or_unsigned_peer_is_dropped_both_ways() -> None:
    # No vehicle clock is ever learnt here, so our heartbeats run on the wall clock: make it real time.
    pair = Pair(Flavor.PX4, server_signing=SigningConfig(KEY, accept_unsigned=False),
                config=LinkConfig(signing=SigningConfig(OTHER_KEY, accept_unsigned=False)), wall_per_vehicle=1.0)
    pair.run_for(3.0)
    assert pair.core.sysid is None
    assert pair.core.stats.codec.dropped[Drop.BAD_SIGNATURE] > 10
    assert pair.server.channels[pair.cid].codec.stats.dropped[Drop.BAD_SIGNATURE] >= 3
    # A link that requires signing ignores an unsigned vehicle.
    pair = Pair(Flavor.PX4, config=LinkConfig(signing=SigningConfig(KEY, accept_unsigned=False)))
    pair.run_for(2.0)
    assert pair.core.sysid is None and pair.core.stats.codec.dropped[Drop.UNSIGNED] > 10


# -- config and architecture -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs", [{"attitude_rate_hz": 5.0}, {"control_rate_hz": 0.0}, {"command_attempts": 0},
                                    {"own_compid": 0}, {"wall_timeout_factor": 0.5}, {"land_timeout_s": math.nan}])
def test_bad_config_is_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(LinkConfigError):
        LinkConfig(**kwargs)  # type: ignore[arg-type]


def test_actions_without_a_vehicle_fail_cleanly() -> None:
    core = LinkCore()
    core.arm()
    core.takeoff(5.0)
    results = [ev for ev in core.take_events() if isinstance(ev, ActionFinished)]
    assert [(r.kind, r.ok) for r in results] == [(ActionKind.ARM, False), (ActionKind.TAKEOFF, False)]
    with pytest.raises(ValueError):
        core.takeoff(-1.0)
    with pytest.raises(LocalProtocolError):
        core.command_long(400, (1.0,) * 7)


def test_link_core_has_no_io_imports() -> None:
    root = Path(__file__).resolve().parents[2] / "onboard" / "vehicle"
    for name in ("link_config.py", "link_events.py", "link_state.py", "link_commands.py", "link_setpoints.py",
                 "link_actions.py", "link_supervision.py", "link_receive.py", "link_core.py", "telemetry.py"):
        tree = ast.parse((root / name).read_text())
        imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                    for alias in node.names}
        imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                     if isinstance(node, ast.ImportFrom) and node.module}
        assert not imported & {"asyncio", "socket", "time", "threading", "pymavlink", "simvehicle", "bridge"}, name


def test_mode_events_follow_the_heartbeat() -> None:
    core = LinkCore()
    fake = FakeVehicle(core)
    fake.heartbeat(0x03040000)
    fake.heartbeat(0x00060000, armed=True)
    changes = [ev for ev in core.take_events() if isinstance(ev, ModeChanged)]
    assert [(c.mode, c.armed) for c in changes] == [(FlightMode.HOLD, False), (FlightMode.OFFBOARD, True)]
