"""The state every part of a vehicle's MAVLink server shares, and its one send path (no I/O).

`ServerBase` holds the vehicle, its channels (`Channel`: codec, stream intervals, pending output), the
lockstep marks and the recorder and link-fault hooks; ``_send`` encodes a message for one channel, records it
and passes it through the injected link faults. The protocol parts (`streams`, `commands`, `setpoints`,
`parameters`, `mission`) extend it; `simvehicle.mavlink.server.VehicleServer` assembles them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from simvehicle.autopilot.core import Autopilot
from simvehicle.mavlink.link_faults import LinkFaultInjector
from simvehicle.world.world import SimVehicle, Telemetry
from skybid.frames import GeoOrigin
from skybid.mavcodec import MavCodec, MAVLinkMessage, SigningConfig
from skybid.missionproto import MissionItem, MissionServer

# Message ids the server uses (MAVLink common).
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, PING = 0, 1, 2, 4
GPS_RAW_INT, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 24, 30, 31, 32, 33
MISSION_CURRENT, VFR_HUD, POSITION_TARGET_LOCAL_NED, TIMESYNC = 42, 74, 85, 111
BATTERY_STATUS, AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 147, 148, 242, 245
EKF_STATUS_REPORT = 193  # ArduPilot dialect
PROTOCOL_VERSION = 300  # in no pymavlink dialect: `skybid.mavcodec.protocol_version_message`
AVAILABLE_MODES = 435  # not in ardupilotmega: `skybid.mavcodec.available_modes_message`
POSITION_MSGS = frozenset({LOCAL_POSITION_NED, GLOBAL_POSITION_INT})

MAV_TYPE_QUADROTOR, MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 2, 6, 18
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY, MAV_STATE_POWEROFF = 3, 4, 5, 6, 7


@dataclass(slots=True, eq=False)
class Channel:
    """One MAVLink instance of the vehicle: codec, stream intervals and pending output."""

    codec: MavCodec
    intervals_s: dict[int, float]
    next_due_s: dict[int, float] = field(default_factory=dict)
    out: bytearray = field(default_factory=bytearray)
    frames_not_for_us: int = 0
    param_list_next: int = -1  # next index of a PARAM_REQUEST_LIST answer in progress (-1: none)


class ServerBase:
    """What the protocol parts of `VehicleServer` share: the vehicle, its channels and the send path."""

    def __init__(self, vehicle: SimVehicle, origin: GeoOrigin, signing: SigningConfig | None = None,
                 epoch_unix_s: float = 1.7e9) -> None:
        self.vehicle = vehicle
        self.flavor = vehicle.spec.flavor
        self.sysid = vehicle.sysid
        self.origin = origin
        self.signing = signing
        self.epoch_unix_s = epoch_unix_s
        ap = vehicle.autopilot
        self.mission = MissionServer(validate=ap.validate_mission, legacy_requests=ap.HOME_IS_MISSION_ITEM_0)
        if ap.HOME_IS_MISSION_ITEM_0:
            # ArduPilot keeps home in item 0: a fresh vehicle serves a one-item mission (cleared: none).
            lat, lon, alt = origin.to_geodetic(ap.home_enu_m)
            self.mission.missions[0] = [MissionItem(0, 0, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, round(lat * 1e7),
                                                    round(lon * 1e7), alt, 0)]
        self.channels: dict[int, Channel] = {}
        self._next_channel = 0
        self.answered_ms = -1
        self.client_said_goodbye = False  # set by a companion's POWEROFF heartbeat, cleared by its next setpoint
        self.position_published_ms = -1
        self._statustext_id = 0
        self._home_announced = False
        self._mission_channel: Channel | None = None
        self._download_heard_s: float | None = None  # PX4: a download is open, last heard from its client then
        #: Called with (vehicle time, frame bytes) for every frame received and every frame sent on the first
        #: channel (a tlog records each message once; other channels carry the same messages).
        self.recorder: Callable[[float, bytes], None] | None = None
        self._record_channel: Channel | None = None
        self._now = 0.0
        self.received_by_type: dict[str, int] = {}
        #: Injected link faults (``skybid sim --inject-faults``): loss, latency and outages on every channel.
        self.link_fault: LinkFaultInjector | None = None
        self._position_left_ms = -1

    @property
    def autopilot(self) -> Autopilot:
        return self.vehicle.autopilot


    def _send(self, ch: Channel, msg: MAVLinkMessage) -> None:
        frame = ch.codec.encode(msg)
        if self.recorder is not None and ch is self._record_channel:
            self.recorder(self._now, frame)
        if self.link_fault is not None:
            mid = msg.get_msgId()
            if self.link_fault.outbound(ch, mid, self._now, frame) is None:
                return  # lost, or delayed (sent by tick() when due)
            if mid == LOCAL_POSITION_NED:
                self._position_left_ms = int(round(self._now * 1000))
        ch.out += frame

    def _broadcast(self, msg: MAVLinkMessage) -> None:
        for ch in self.channels.values():
            self._send(ch, msg)

    def _tel(self) -> Telemetry:
        tel = self.vehicle.telemetry
        assert tel is not None
        return tel
