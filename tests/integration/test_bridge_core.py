"""The bridge's cores without I/O: MAVLink keys on the bus, the fleet system (mission protocol, start, fleet
commands, identity), fleet events from gossip, the recorder's file format and the status table."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from bridge.fleet import Announce, CommandAll, FleetSystem, Frame, Staged, waypoint_position
from bridge.fleetwatch import FleetWatch
from bridge.recorder import Recorder
from bridge.status import render, rows
from onboard.allocation.epoch import AllocatorConfig, EpochInputs
from onboard.allocation.instance import Drone, Instance, Waypoint
from onboard.allocation.messages import StateMessage
from onboard.gossip import bus
from onboard.gossip.bus import (
    BusProtocolError,
    EpochReason,
    EpochRecord,
    GossipState,
    MavTopic,
    Pose,
    Progress,
    TaskAnnounce,
)
from skybid.frames import GeoOrigin
from skybid.mavcodec import MavCodec
from skybid.missionproto import MissionItem

GCS = MavCodec(255, 190)


def fleet_msgs(outputs: list[Any]) -> list[Any]:
    codec = MavCodec(255, 190)
    return [m for o in outputs if isinstance(o, Frame) for m in codec.receive_datagram(o.data)]


def decoded(msg: Any) -> Any:
    return MavCodec(251, 1).receive_datagram(GCS.encode(msg))[0]


# -- keys --------------------------------------------------------------------------------------------------

def test_mav_keys_lie_under_their_publisher_and_parse_back() -> None:
    assert bus.mav_key("m", 3, MavTopic.UP) == "skybid/m/3/@mav/up"
    assert bus.mav_key("m", 3, MavTopic.DOWN) == "skybid/m/ground/@mav/down/3"
    for topic in MavTopic:
        assert bus.parse_mav_key(bus.mav_key("m", 7, topic), "m") == (7, topic)
    for bad in ("skybid/m/3/@mav/side", "skybid/x/3/@mav/up", "skybid/m/ground/@mav/up", "skybid/m/0/@mav/up",
                "skybid/m/ground/@mav/down/01", "skybid/m/3/state"):
        with pytest.raises(BusProtocolError):
            bus.parse_mav_key(bad, "m")
    with pytest.raises(ValueError):
        bus.mav_key("m", 0, MavTopic.UP)


def test_gossip_wildcards_never_match_mavlink_keys() -> None:
    import zenoh

    gossip = zenoh.KeyExpr(bus.mission_pattern("m"))
    assert not gossip.intersects(zenoh.KeyExpr(bus.mav_key("m", 3, MavTopic.UP)))
    assert not gossip.intersects(zenoh.KeyExpr(bus.mav_key("m", 3, MavTopic.DOWN)))
    assert zenoh.KeyExpr(bus.mav_pattern("m", MavTopic.UP)).intersects(zenoh.KeyExpr(bus.mav_key("m", 3,
                                                                                                  MavTopic.UP)))


# -- fleet system ------------------------------------------------------------------------------------------

def upload(fleet: FleetSystem, points: list[tuple[int, float, float, float]], frame: int = 6) -> list[Any]:
    """Run an upload of (command, lat|x, lon|y, alt|z) items; returns every output."""
    out = fleet.handle(decoded(GCS.mav.mission_count_encode(251, 1, len(points), 0)), 0.0)
    for seq, (cmd, a, b, z) in enumerate(points):
        x, y = (round(a * 1e7), round(b * 1e7)) if frame in (5, 6) else (round(a * 1e4), round(b * 1e4))
        out += fleet.handle(decoded(GCS.mav.mission_item_int_encode(251, 1, seq, frame, cmd, int(seq == 0), 1, 0, 0,
                                                                     0, math.nan, x, y, z, 0)), 0.1)
    return out


def test_upload_stages_waypoints_and_start_announces_them_with_fresh_ids() -> None:
    origin = GeoOrigin()
    fleet = FleetSystem(origin)
    fleet.note_waypoint_ids([1, 2, 3])
    lat, lon, _ = origin.to_geodetic((10.0, 20.0, 0.0))
    out = upload(fleet, [(22, lat, lon, 5.0), (16, lat, lon, 8.0), (16, lat, lon, 0.1), (20, 0.0, 0.0, 0.0)])
    acks = [m for m in fleet_msgs(out) if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [0] and acks[0].target_system == 255
    staged = [o for o in out if isinstance(o, Staged)]
    assert len(staged) == 1 and staged[0].ignored == 3  # takeoff, a waypoint at ground level, RTL
    (w,) = staged[0].waypoints
    assert w.pos_enu_m == pytest.approx((10.0, 20.0, 8.0), abs=0.01)  # 1e-7 degree steps
    start = decoded(GCS.mav.command_long_encode(251, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0))
    out = fleet.handle(start, 1.0)
    (announce,) = [o for o in out if isinstance(o, Announce)]
    assert announce.tasks.seq == 1 and [x.waypoint_id for x in announce.tasks.waypoints] == [1001]
    assert [m.result for m in fleet_msgs(out) if m.get_type() == "COMMAND_ACK"] == [0]
    # A retried start (MAVSDK resends) is acknowledged again but announces nothing new.
    again = fleet.handle(start, 1.5)
    assert not [o for o in again if isinstance(o, Announce)]
    assert [m.result for m in fleet_msgs(again) if m.get_type() == "COMMAND_ACK"] == [0]
    # A second mission adds to the first (cumulative announce), with the next ids.
    upload(fleet, [(16, lat, lon, 9.0), (16, lat, lon, 10.0)])
    (announce,) = [o for o in fleet.handle(start, 2.0) if isinstance(o, Announce)]
    assert announce.tasks.seq == 2 and [x.waypoint_id for x in announce.tasks.waypoints] == [1001, 1002, 1003]


def test_a_restarted_fleet_system_continues_after_the_tasks_it_learns() -> None:
    fleet = FleetSystem()
    fleet.adopt_tasks(TaskAnnounce(4, (Waypoint(1001, (1.0, 1.0, 5.0)), Waypoint(1007, (2.0, 1.0, 5.0)))))
    upload(fleet, [(16, 0.0, 0.0, 5.0)], frame=4)  # LOCAL_ENU
    (announce,) = [o for o in fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 300, 0, 0, 0, 0, 0, 0, 0,
                                                                                0)), 0.0) if isinstance(o, Announce)]
    assert announce.tasks.seq == 5 and [w.waypoint_id for w in announce.tasks.waypoints] == [1001, 1007, 1008]


def test_start_without_a_mission_is_denied_and_unknown_commands_unsupported() -> None:
    fleet = FleetSystem()
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 300, 0, 0, 0, 0, 0, 0, 0, 0)), 0.0)
    assert [m.result for m in fleet_msgs(out)] == [2]
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)), 0.0)
    assert [m.result for m in fleet_msgs(out)] == [3]


def test_rtl_and_land_go_to_every_drone_and_identity_is_advertised() -> None:
    fleet = FleetSystem()
    for cmd in (20, 21):
        out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0)), 0.0)
        assert [o.command for o in out if isinstance(o, CommandAll)] == [cmd]
    msg = MavCodec(1, 1).receive_datagram(fleet.command_for(3, 20, (0.0,) * 7))[0]
    assert (msg.get_srcSystem(), msg.target_system, msg.target_component, msg.command) == (251, 3, 1, 20)
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)), 0.0)
    version = [m for m in fleet_msgs(out) if m.get_type() == "AUTOPILOT_VERSION"]
    assert version and version[0].capabilities & 4  # MISSION_INT, which MAVSDK requires
    (hb,) = [m for m in fleet_msgs(fleet.tick(0.0)) if m.get_type() == "HEARTBEAT"]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (251, 1)
    assert not fleet.tick(0.5)  # 1 Hz
    text = fleet_msgs([fleet.status_text("x" * 80)])[0]
    assert len(text.text) == 50


def _ftp(opcode: int, seq: int = 7, session: int = 3) -> Any:
    header = seq.to_bytes(2, "little") + bytes([session, opcode, 0, 0, 0, 0]) + bytes(4)
    return decoded(GCS.mav.file_transfer_protocol_encode(0, 251, 1, header.ljust(251, b"\0")))


@pytest.mark.parametrize(("opcode", "reply", "error"), [
    (4, 129, 10),  # OpenFileRO (MAVProxy's "@PARAM/param.pck"): file not found
    (3, 129, 10),  # ListDirectory
    (14, 129, 10),  # CalcFileCRC32
    (5, 129, 4),  # ReadFile without a session
    (15, 129, 4),  # BurstReadFile
    (6, 129, 9),  # CreateFile: read-only
    (2, 128, None),  # ResetSessions: ACK
    (1, 128, None),  # TerminateSession: ACK
    (99, 129, 7),  # unknown opcode
])
def test_ftp_requests_get_their_answer_at_once(opcode: int, reply: int, error: int | None) -> None:
    (msg,) = fleet_msgs(FleetSystem().handle(_ftp(opcode), 0.0))
    assert msg.get_type() == "FILE_TRANSFER_PROTOCOL"
    assert (msg.target_system, msg.target_component) == (255, 190)
    p = bytes(msg.payload)
    assert int.from_bytes(p[0:2], "little") == 8  # request seq + 1: how MAVProxy pairs reply and request
    assert (p[2], p[3], p[5]) == (3, reply, opcode)  # session, opcode, req_opcode
    assert p[4] == (0 if error is None else 1) and (error is None or p[12] == error)


def test_ftp_replies_and_short_payloads_get_nothing() -> None:
    fleet = FleetSystem()
    assert fleet.handle(_ftp(128), 0.0) == [] and fleet.handle(_ftp(129), 0.0) == []


def test_the_fleet_mode_is_named_for_mavproxy_and_follows_fleet_commands() -> None:
    fleet = FleetSystem()

    def heartbeat() -> Any:
        fleet._next_heartbeat_s = -math.inf
        (hb,) = [m for m in fleet_msgs(fleet.tick(0.0)) if m.get_type() == "HEARTBEAT"]
        return hb

    assert mavutil.mode_string_v10(heartbeat()) == "AUTO"
    fleet.idle = True
    assert mavutil.mode_string_v10(heartbeat()) == "LOITER"
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)), 0.0)
    assert [o.command for o in out if isinstance(o, CommandAll)] == [20]
    assert [m.result for m in fleet_msgs(out)] == [0]
    assert mavutil.mode_string_v10(heartbeat()) == "RTL"
    fleet.handle(decoded(GCS.mav.set_mode_encode(251, 1, 9)), 0.0)
    assert mavutil.mode_string_v10(heartbeat()) == "LAND"
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 176, 0, 1, 16, 0, 0, 0, 0, 0)), 0.0)
    assert [m.result for m in fleet_msgs(out)] == [2]  # POSHOLD: not a fleet mode, DENIED
    out = fleet.handle(decoded(GCS.mav.command_long_encode(251, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)), 0.0)
    assert [m.result for m in fleet_msgs(out)] == [0] and fleet.mode.name == "AUTO"


def test_local_ned_items_are_placed_in_enu() -> None:
    item = MissionItem(0, 1, 16, 1, 1, 0, 0, 0, 0, 50_000, 20_000, -7.0)
    assert waypoint_position(item, GeoOrigin()) == pytest.approx((2.0, 5.0, 7.0))
    assert waypoint_position(MissionItem(0, 2, 16, 1, 1, 0, 0, 0, 0, 0, 0, 0.0), GeoOrigin()) is None  # MISSION


# -- fleet events ------------------------------------------------------------------------------------------

def record(epoch: int, waypoint_ids: list[int], members: tuple[int, ...] = (1, 2),
           reason: EpochReason = EpochReason.START) -> EpochRecord:
    drones = tuple(Drone(d, (0.0, float(d), 0.0), (0.0, float(d), 0.0), 3.0) for d in members)
    inst = Instance(drones, tuple(Waypoint(w, (5.0, float(w), 5.0)) for w in waypoint_ids))
    return EpochRecord(EpochInputs(epoch, inst, AllocatorConfig()), reason)


def state(epoch: int, sender: int, digest: str) -> GossipState:
    return GossipState(StateMessage(epoch, "0" * 32, sender, hashes=((sender, digest),)), 0)


def test_events_are_derived_once_from_repeated_gossip() -> None:
    w = FleetWatch()
    assert [e.kind for e in w.alive(1, True)] == ["joined"] and not w.alive(1, True)
    assert [e.kind for e in w.message(record(0, [1, 2]))] == ["epoch"]
    assert not w.message(state(0, 1, "a" * 32))
    (agreed,) = w.message(state(0, 2, "a" * 32))
    assert agreed.kind == "agreed" and not w.message(state(0, 2, "a" * 32))
    p = Progress(1, 1, 1, (1.0, 2.0, 3.0), 1.5, visited=(1,))
    assert [e.kind for e in w.message(p)] == ["visited"]
    assert not w.message(p)  # same version again
    p2 = Progress(1, 1, 2, (1.0, 2.0, 3.0), 1.2, visited=(1,), leaving=True)
    assert [e.kind for e in w.message(p2)] == ["return"]
    kinds = [e.kind for e in w.message(Progress(2, 1, 1, visited=(2,)))]
    assert kinds == ["visited", "complete"]
    assert [e.kind for e in w.message(record(1, [1, 2, 1001], reason=EpochReason.TASKS))] == ["rebid"]
    assert [e.kind for e in w.message(Progress(2, 1, 2, visited=(2, 1001)))] == ["visited", "complete"]
    assert w.drones[1].charge_ah == 1.2 and w.drones[1].leaving


def test_the_fleet_clock_is_the_latest_vehicle_time_of_any_pose() -> None:
    w = FleetWatch()
    assert w.vehicle_time_s is None
    w.message(Pose(1, 12_500, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0)))
    w.message(Pose(2, 12_000, (4.0, 5.0, 6.0), (0.0, 0.0, 0.0)))  # a late pose does not turn the clock back
    assert w.vehicle_time_s == 12.5 and w.drones[2].pos_enu_m == (4.0, 5.0, 6.0)


def test_disagreeing_hashes_are_not_reported_as_agreed() -> None:
    w = FleetWatch()
    w.message(record(0, [1]))
    assert not w.message(state(0, 1, "a" * 32)) and not w.message(state(0, 2, "b" * 32))


def test_status_table_and_rows() -> None:
    w = FleetWatch()
    w.alive(1, True)
    w.heartbeat(1, 12, 128 | 1, (4 << 16) | (3 << 24), now_s=10.0)
    w.message(record(0, [1, 2]))
    w.message(Progress(1, 1, 1, (1.0, 2.0, 3.0), 1.5, visited=(1,), target=2))
    (row,) = rows(w, now_s=11.0)
    assert row["mode"] == "AUTO.LOITER" and row["armed"] and row["link"] == "ok" and row["target"] == 2
    assert rows(w, now_s=20.0)[0]["link"].startswith("lost")
    text = render(w, 11.0)
    assert "epoch 0" in text and "AUTO.LOITER" in text and "visited 1/2" in text


# -- recorder ----------------------------------------------------------------------------------------------

def test_recorder_writes_a_tlog_pymavlink_reads(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "fleet.tlog")
    a = MavCodec(1, 1).encode(MavCodec(1, 1).mav.heartbeat_encode(2, 12, 0, 0, 3))
    b = MavCodec(2, 1).encode(MavCodec(2, 1).mav.heartbeat_encode(2, 3, 0, 0, 3))
    rec.frame(1000.0, a)
    rec.frame(999.0, b)  # a stamp from another thread a little behind: kept in order
    from bridge.fleetwatch import FleetEvent

    rec.event(1000.5, FleetEvent("visited", "drone 1 visited waypoint 3", drone_id=1, fields=(("waypoint", 3),)))
    rec.close()
    log = mavutil.mavlink_connection(str(tmp_path / "fleet.tlog"))
    got = []
    while (m := log.recv_match()) is not None:
        got.append((m.get_srcSystem(), m._timestamp))
    log.close()
    assert got == [(1, 1000.0), (2, 1000.0)]
    assert '"waypoint": 3' in (tmp_path / "fleet.tlog.events.jsonl").read_text()


def test_split_frames_of_a_tap_sample() -> None:
    from skybid.mavcodec import SigningConfig, frame_ids, split_frames

    v2 = MavCodec(3, 1)
    signed = MavCodec(4, 1, SigningConfig(bytes(range(32))))
    frames = [v2.encode(v2.mav.heartbeat_encode(2, 12, 0, 0, 3)),
              signed.encode(signed.mav.attitude_encode(7, 0.1, 0.2, 0.3, 0, 0, 0))]
    got, left = split_frames(b"".join(frames) + b"\xfd\x20\x00")  # and the start of a frame cut short
    assert got == frames and left == 3
    assert [frame_ids(f) for f in got] == [(3, 1, 0), (4, 1, 30)]
    assert split_frames(b"junk") == ([], 4)
