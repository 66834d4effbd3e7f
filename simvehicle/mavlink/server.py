"""The MAVLink 2 face of one simulated vehicle, with no I/O: bytes in, bytes out, vehicle time passed in.

Theory of operation
-------------------
A vehicle serves any number of *channels* (a UDP port with its peers, or one TCP connection), each with its
own codec (sequence numbers, signing) and its own message intervals, as PX4's and ArduPilot's MAVLink
instances have. ``receive(channel, data, now)`` parses frames and turns each message into calls on the
`Autopilot`; replies (COMMAND_ACK, PARAM_VALUE, mission protocol) go back on the channel they came from.
``tick(now)`` emits the periodic streams that are due on every channel and the autopilot's events
(STATUSTEXT, MISSION_ITEM_REACHED, MISSION_CURRENT) on all channels. ``take_output(channel)`` hands the
adapter the bytes to send.

For lockstep the server remembers the vehicle time of the last LOCAL_POSITION_NED it published
(``position_published_ms``) and the newest ``time_boot_ms`` of any setpoint it received (``answered_ms``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

from simvehicle.autopilot.interface import CurrentItemChanged, ItemReached, LandedState, StatusText
from simvehicle.mavlink import commands, mission, parameters, setpoints, streams
from simvehicle.mavlink.base import (
    HEARTBEAT,
    LOCAL_POSITION_NED,
    MAV_STATE_POWEROFF,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    POSITION_MSGS,
    Channel,
)
from simvehicle.mavlink.commands import Commands
from simvehicle.mavlink.mission import MissionProtocol
from simvehicle.mavlink.parameters import ParamProtocol
from simvehicle.mavlink.setpoints import SETPOINT_MESSAGES, Setpoints
from simvehicle.mavlink.streams import ARDUPILOT_STREAMS_HZ, BUILDERS, PX4_STREAMS_HZ
from skybid.flavors import Flavor
from skybid.mavcodec import MavCodec, MAVLinkMessage, SigningConfig, raw_frame

_BOOT_TEXT_ARDUPILOT = b"Init Gyro***\n"


class VehicleServer(Commands, Setpoints, ParamProtocol, MissionProtocol):
    """MAVLink endpoint logic of one vehicle (sysid = vehicle id, compid 1): channels in and out, the dispatch
    of each message to its protocol part, and the periodic output."""

    # -- channels ------------------------------------------------------------------------------------
    def open_channel(self, link_id: int = 0) -> int:
        cid = self._next_channel
        self._next_channel += 1
        signing = self.signing
        if signing is not None:
            signing = SigningConfig(signing.key, link_id=link_id, initial_timestamp=signing.initial_timestamp,
                                    accept_unsigned=signing.accept_unsigned, sign_outgoing=signing.sign_outgoing)
        codec = MavCodec(self.sysid, 1, signing)
        defaults = PX4_STREAMS_HZ if self.flavor is Flavor.PX4 else ARDUPILOT_STREAMS_HZ
        self.channels[cid] = Channel(codec, {m: 1.0 / hz for m, hz in defaults.items()})
        if self._record_channel is None:
            self._record_channel = self.channels[cid]
        return cid

    def close_channel(self, cid: int) -> None:
        self.channels.pop(cid, None)

    def greeting(self, now: float) -> bytes:
        """Bytes for a newly seen client: ArduPilot prints boot text before its EKF is ready."""
        if self.flavor is Flavor.ARDUPILOT and not self.autopilot.prearm_ok(now):
            return _BOOT_TEXT_ARDUPILOT
        return b""

    def take_output(self, cid: int) -> bytes:
        ch = self.channels.get(cid)
        if ch is None or not ch.out:
            return b""
        data = bytes(ch.out)
        ch.out.clear()
        return data

    # -- receiving -----------------------------------------------------------------------------------
    def receive(self, cid: int, data: bytes, now: float, datagram: bool = True) -> None:
        ch = self.channels[cid]
        if not self.autopilot.link_up(now):
            return  # still booting (``--boot-timeline real``): nothing listens yet
        msgs = ch.codec.receive_datagram(data) if datagram else ch.codec.receive_data(data)
        self._now = now
        for msg in msgs:
            if self.recorder is not None:
                self.recorder(now, raw_frame(msg))
            if self.link_fault is not None and self._lost_in(msg, now):
                continue
            try:
                self._handle(ch, msg, now)
            except (ValueError, TypeError, OverflowError, KeyError, IndexError):
                # A well-framed message with values we cannot use: count it, never crash the world.
                ch.frames_not_for_us += 1

    def _lost_in(self, msg: MAVLinkMessage, now: float) -> bool:
        assert self.link_fault is not None
        stamp = getattr(msg, "time_boot_ms", None)
        if not self.link_fault.inbound(msg.get_msgId(), stamp if isinstance(stamp, int) else None, now):
            return False
        if msg.get_type() in SETPOINT_MESSAGES and isinstance(stamp, int):
            self.answered_ms = max(self.answered_ms, stamp)  # answered; the radio lost it: do not stall lockstep
        return True

    def _for_us(self, msg: MAVLinkMessage) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, 1)

    def _handle(self, ch: Channel, msg: MAVLinkMessage, now: float) -> None:
        mid = msg.get_msgId()
        name = msg.get_type()
        self.received_by_type[name] = self.received_by_type.get(name, 0) + 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mid == HEARTBEAT:
            if msg.type == MAV_TYPE_GCS:
                self.autopilot.gcs_heartbeat(now)
            elif msg.type == MAV_TYPE_ONBOARD_CONTROLLER and msg.system_status == MAV_STATE_POWEROFF:
                self.client_said_goodbye = True  # a companion shutting down: lockstep stops waiting for it
            return
        if not self._for_us(msg):
            ch.frames_not_for_us += 1
            return
        handler = _HANDLERS.get(name)
        if handler is not None:
            handler(self, ch, msg, src, now)

    def _on_timesync(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.tc1 == 0:
            self._send(ch, ch.codec.mav.timesync_encode(int(now * 1e9), m.ts1))

    def _on_ping(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if m.target_system == 0 and m.target_component == 0:
            self._send(ch, ch.codec.mav.ping_encode(m.time_usec, m.seq, src[0], src[1]))

    # -- periodic output -----------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Emit due streams and pending events on every channel (call once per world tick)."""
        self._now = now
        ap = self.autopilot
        if not ap.link_up(now):
            return  # still booting: silent (events wait in the queue)
        ch_up = self._mission_channel
        if ch_up is not None and ch_up in self.channels.values():
            self._mission_out(ch_up, self.mission.tick(now))
        self._download_tick(now)
        while ap.events:
            ev = ap.events.popleft()
            for ch in self.channels.values():
                if isinstance(ev, StatusText):
                    self._send(ch, ch.codec.mav.statustext_encode(int(ev.severity), ev.text.encode()[:50],
                                                                  0, 0))
                elif isinstance(ev, ItemReached):
                    self._send(ch, ch.codec.mav.mission_item_reached_encode(ev.seq))
                elif isinstance(ev, CurrentItemChanged):
                    self._send(ch, self._mission_current_msg(ch))
        if self.flavor is Flavor.ARDUPILOT and not self._home_announced and ap.origin_set(now):
            # The EKF origin is set: ArduPilot sends HOME_POSITION unasked.
            self._home_announced = True
            for ch in self.channels.values():
                self._send(ch, self._home_msg(ch, now))
        position_valid = ap.position_valid(now)
        published = False
        for ch in self.channels.values():
            self._param_stream(ch)
            for mid, interval in ch.intervals_s.items():
                due = ch.next_due_s.get(mid, 0.0)
                if now + 1e-9 < due:
                    continue
                ch.next_due_s[mid] = max(due + interval, now) if interval > 0 else now
                if mid in POSITION_MSGS:
                    if not position_valid:
                        continue
                    # Lockstep is keyed on LOCAL_POSITION_NED alone: it is what a controller answers.
                    published = published or mid == LOCAL_POSITION_NED
                self._send(ch, BUILDERS[mid](self, ch, now))
        if self.link_fault is not None:
            # Lockstep waits only for a position sample that really left: a lost one is never answered.
            published = published and self._position_left_ms == int(round(now * 1000))
            for d in self.link_fault.release(now):
                cast(Channel, d.channel).out += d.frame
                if d.msgid == LOCAL_POSITION_NED:
                    self.position_published_ms = max(self.position_published_ms, d.sent_ms)
        if published:
            self.position_published_ms = int(round(now * 1000))

    def keepalive(self, now: float) -> None:
        """A HEARTBEAT on every channel while the clock is held (lockstep): an autopilot is never silent for
        seconds of wall time, and a companion's link-loss timer counts wall time too."""
        if not self.autopilot.link_up(now):
            return
        for ch in self.channels.values():
            self._send(ch, self._heartbeat_msg(ch, now))

    def landed(self) -> bool:
        return self.autopilot.landed_state is LandedState.ON_GROUND


Handler = Callable[[VehicleServer, Channel, MAVLinkMessage, tuple[int, int], float], None]

_HANDLERS: dict[str, Handler] = {
    **commands.HANDLERS,
    **setpoints.HANDLERS,
    **parameters.HANDLERS,
    **mission.HANDLERS,
    **streams.HANDLERS,
    "TIMESYNC": VehicleServer._on_timesync,
    "PING": VehicleServer._on_ping,
}
