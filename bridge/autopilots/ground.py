"""The launcher's own MAVLink link to each real autopilot (a ground station: sysid 255, compid 190), on a port
the onboard process does not use: ArduCopter's SERIAL1 (TCP), PX4's GCS link (UDP). It

* waits until the autopilot is ready (home known, pre-arm checks passing, a local position flowing),
* records telemetry for the run's results: ``trace.csv`` rows in the scenario's ENU frame (from
  GLOBAL_POSITION_INT and the scenario's geodetic origin), stamped with the vehicle's time *and* the wall
  clock, since each autopilot runs its own clock and separation is measured between drones at one moment,
* swaps the battery on the pad (ArduCopter: MAV_CMD_BATTERY_RESET to 100 % once the vehicle is disarmed on the
  ground after a flight; PX4's battery simulator refills itself on disarm, which is only counted).

Adapter: sockets. The message handling (`GroundState.handle`) has no I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from skybid.frames import GeoOrigin
from skybid.mavcodec import MavCodec, MAVLinkMessage, frame_ids, split_frames

from .sitl import AutopilotError, AutopilotKind, open_tcp_in_netns, socket_in_netns

GROUND_SYSID = 255
GROUND_COMPID = 190
MAV_CMD_BATTERY_RESET = 42651
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
_PREARM_BIT = 1 << 28  # MAV_SYS_STATUS_PREARM_CHECK
_LANDED_ON_GROUND = 1

#: Streams the ground link asks for, Hz of vehicle time.
STREAMS_HZ = {33: 20.0, 147: 2.0, 1: 2.0, 245: 4.0, 24: 1.0, 32: 2.0}
_WANTED = frozenset({0, 1, 24, 32, 33, 77, 147, 242, 245, 253})

TRACE_COLUMNS = ("t_s", "wall_s", "sysid", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "soc_frac",
                 "current_a", "armed", "on_ground", "depleted")


@dataclass(slots=True)
class GroundState:
    """What the ground link knows of one autopilot (pure: messages and wall time in)."""

    drone_id: int
    origin: GeoOrigin
    heartbeat: bool = False
    armed: bool = False
    prearm_ok: bool = False
    local_position: bool = False
    home: tuple[float, float, float] | None = None  # lat, lon, alt AMSL
    soc_frac: float | None = None
    current_a: float | None = None  # as the autopilot reports it (PX4's battery simulator reports none)
    landed_state: int | None = None
    vehicle_s: float = 0.0
    pos_enu_m: tuple[float, float, float] | None = None
    vel_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depleted: bool = False
    flew_since_swap: bool = False
    swaps: int = 0
    last_heartbeat_s: float | None = None  # vehicle time of the last HEARTBEAT
    max_heartbeat_gap_s: float = 0.0  # of vehicle time: PX4 under CPU pressure sends them late
    statustext: list[str] = field(default_factory=list)
    acks: dict[int, int] = field(default_factory=dict)

    @property
    def ready(self) -> bool:
        return (self.heartbeat and self.prearm_ok and self.local_position and self.home is not None
                and self.pos_enu_m is not None)

    @property
    def on_ground(self) -> bool:
        if self.landed_state is not None:
            return self.landed_state == _LANDED_ON_GROUND
        return not self.armed

    def handle(self, msg: MAVLinkMessage) -> bool:
        """Take one message; True when it is a new position (a trace row)."""
        kind = msg.get_type()
        if msg.get_srcComponent() != 1 and kind != "COMMAND_ACK":
            return False
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return False
            self.heartbeat = True
            if self.last_heartbeat_s is not None and self.vehicle_s > 0:
                self.max_heartbeat_gap_s = max(self.max_heartbeat_gap_s, self.vehicle_s - self.last_heartbeat_s)
            self.last_heartbeat_s = self.vehicle_s if self.vehicle_s > 0 else None
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.armed:
                self.flew_since_swap = True
        elif kind == "SYS_STATUS":
            # (an autopilot that does not report the check, as PX4, is taken as passing it: the onboard rule)
            present = msg.onboard_control_sensors_present & _PREARM_BIT
            self.prearm_ok = bool(msg.onboard_control_sensors_health & _PREARM_BIT) if present else True
        elif kind == "LOCAL_POSITION_NED":
            self.local_position = True
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "BATTERY_STATUS":
            self.current_a = msg.current_battery / 100.0 if msg.current_battery >= 0 else None
            if 0 <= msg.battery_remaining <= 100:
                self.soc_frac = msg.battery_remaining / 100.0
                if self.soc_frac <= 0.0 and self.armed:
                    self.depleted = True
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "STATUSTEXT":
            self.statustext.append(str(msg.text))
            del self.statustext[:-50]
        elif kind == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)
        elif kind == "GLOBAL_POSITION_INT":
            if self.home is None or self.soc_frac is None:
                return False  # before the estimate has an origin (lat 0, lon 0) or the battery is known
            self.vehicle_s = msg.time_boot_ms / 1000.0
            self.pos_enu_m = self.origin.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            self.vel_enu_m_s = (msg.vy / 100.0, msg.vx / 100.0, -msg.vz / 100.0)
            return True
        return False

    def trace_row(self, wall_s: float) -> tuple[Any, ...]:
        assert self.pos_enu_m is not None
        p, v = self.pos_enu_m, self.vel_enu_m_s
        soc = 1.0 if self.soc_frac is None else round(self.soc_frac, 4)
        current = "" if self.current_a is None else round(self.current_a, 2)
        return (round(self.vehicle_s, 3), round(wall_s, 4), self.drone_id, round(p[0], 3), round(p[1], 3),
                round(p[2], 3), round(v[0], 2), round(v[1], 2), round(v[2], 2), soc, current, int(self.armed),
                int(self.on_ground), int(self.depleted))

    def wants_swap(self) -> bool:
        """On the pad after a flight with a used battery: time to swap it."""
        return (self.flew_since_swap and not self.armed and self.on_ground and self.soc_frac is not None
                and self.soc_frac < 0.98)


class TraceWriter:
    """The run's ``trace.csv``, shared by every drone's ground link."""

    def __init__(self, f: IO[str]) -> None:
        self._csv = csv.writer(f)
        self._csv.writerow(TRACE_COLUMNS)
        self._f = f

    def write(self, row: tuple[Any, ...]) -> None:
        self._csv.writerow(row)


class GroundLink:
    """One autopilot's ground link (module docstring)."""

    def __init__(self, kind: AutopilotKind, drone_id: int, origin: GeoOrigin, trace: TraceWriter | None,
                 swap_battery: bool = True, wall: Callable[[], float] = time.monotonic) -> None:
        self.kind = kind
        self.state = GroundState(drone_id, origin)
        self.codec = MavCodec(GROUND_SYSID, GROUND_COMPID)
        self.trace = trace
        self.swap_battery = swap_battery
        self.wall = wall
        self.wall0 = wall()
        self._send: Callable[[bytes], None] | None = None
        self._closers: list[Callable[[], None]] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._ready = asyncio.Event()
        self.status_log: IO[str] | None = None  # the autopilot's STATUSTEXT lines, with its time

    # -- transports ---------------------------------------------------------------------------------------
    async def open_tcp(self, netns_pid: int | None, port: int, timeout_s: float = 30.0) -> None:
        """ArduCopter's SERIAL1: retried until the autopilot listens."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                reader, writer = await open_tcp_in_netns(netns_pid, port)
                break
            except OSError as err:
                if time.monotonic() > deadline:
                    raise AutopilotError(f"drone {self.state.drone_id}: no autopilot on TCP {port}: {err}") from err
                await asyncio.sleep(0.1)  # polling a port that is not open yet, bounded above
        self._send = writer.write
        self._closers.append(writer.close)

        async def pump() -> None:
            with contextlib.suppress(ConnectionError, OSError):
                while data := await reader.read(65536):
                    for msg in self.codec.receive_data(data):
                        self._handle(msg)
        self._tasks.append(asyncio.create_task(pump()))

    async def open_udp(self, netns_pid: int | None, listen_port: int, vehicle_port: int) -> None:
        """PX4's GCS link: it sends to ``listen_port`` (we bind it in its namespace), listens on
        ``vehicle_port``. Only the messages we use are decoded (its GCS link streams dozens)."""
        sock = socket_in_netns(netns_pid, socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", listen_port))
        loop = asyncio.get_running_loop()
        link = self

        class Side(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                frames, _ = split_frames(data)
                wanted = b"".join(f for f in frames if frame_ids(f)[2] in _WANTED)
                if wanted:
                    for msg in link.codec.receive_datagram(wanted):
                        link._handle(msg)

            def error_received(self, exc: Exception) -> None:
                pass

        transport, _ = await loop.create_datagram_endpoint(Side, sock=sock)
        self._send = lambda data: transport.sendto(data, ("127.0.0.1", vehicle_port))
        self._closers.append(transport.close)

    # -- behaviour ----------------------------------------------------------------------------------------
    def _handle(self, msg: MAVLinkMessage) -> None:
        s = self.state
        if msg.get_type() == "STATUSTEXT" and self.status_log is not None:
            self.status_log.write(f"{s.vehicle_s:.3f} {msg.severity} {msg.text}\n")
            self.status_log.flush()
        if s.handle(msg) and self.trace is not None:
            self.trace.write(s.trace_row(self.wall() - self.wall0))
        if s.ready:
            self._ready.set()

    def command_frame(self, command: int, *params: float) -> bytes:
        """A COMMAND_LONG to the autopilot, packed with our ids (also for other links: `switch_off_frames`)."""
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        return bytes(self.codec.encode(self.codec.mav.command_long_encode(self.state.drone_id, 1, command, 0, *p)))

    def _command(self, command: int, *params: float) -> None:
        if self._send is not None:
            self._send(self.command_frame(command, *params))

    def switch_off_frames(self, msg_ids: Sequence[int]) -> list[bytes]:
        """SET_MESSAGE_INTERVAL -1 (off) for each of ``msg_ids``."""
        return [self.command_frame(MAV_CMD_SET_MESSAGE_INTERVAL, m, -1) for m in msg_ids]

    def send(self, frame: bytes) -> None:
        if self._send is not None:
            self._send(frame)

    def request_streams(self) -> None:
        for msg_id, hz in STREAMS_HZ.items():
            self._command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        if self.state.home is None:
            self._command(MAV_CMD_REQUEST_MESSAGE, 242)
        if self._send is not None:
            self._send(self.codec.encode(self.codec.mav.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)))

    def start(self, period_s: float = 1.0) -> None:
        self._tasks.append(asyncio.create_task(self._keep(period_s)))

    async def _keep(self, period_s: float) -> None:
        # Streams are asked for again now and then (an autopilot that reboots forgets them); the battery swap.
        while True:
            self.request_streams()
            s = self.state
            if self.swap_battery and s.wants_swap():
                if self.kind is AutopilotKind.ARDUCOPTER:
                    self._command(MAV_CMD_BATTERY_RESET, 1, 100)
                s.flew_since_swap = False
                s.swaps += 1
            await asyncio.sleep(period_s)  # a ground station's 1 Hz housekeeping

    async def wait_ready(self, timeout_s: float) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                await self._ready.wait()
        except TimeoutError:
            s = self.state
            missing = [name for name, ok in (("heartbeat", s.heartbeat), ("home", s.home is not None),
                                             ("pre-arm checks", s.prearm_ok), ("local position", s.local_position),
                                             ("global position and battery", s.pos_enu_m is not None)) if not ok]
            last = f"; last status: {s.statustext[-1]!r}" if s.statustext else ""
            raise AutopilotError(f"drone {s.drone_id}: the autopilot was not ready after {timeout_s:g} s "
                                 f"(waiting for {', '.join(missing)}){last}") from None

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for close in self._closers:
            with contextlib.suppress(Exception):
                close()
        if self.status_log is not None:
            self.status_log.close()
