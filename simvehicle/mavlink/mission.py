"""The mission protocol: upload, download, clear and set-current, served by the shared state machine in
`skybid.missionproto` (retries and timeouts run from `VehicleServer.tick`); an accepted upload replaces the
autopilot's mission.
"""

from __future__ import annotations

import dataclasses

from simvehicle.autopilot.interface import Severity, StatusText
from simvehicle.mavlink.base import Channel
from simvehicle.mavlink.streams import Streams
from skybid.mavcodec import MAVLinkMessage
from skybid.missionproto import ABORT_S, Count, MissionItem, Replaced, encode_output, item_from_message
from skybid.missionproto import Output as MissionOutput


class MissionProtocol(Streams):
    """Mission protocol of `VehicleServer`."""

    def _on_mission_count(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_channel = ch
        self._mission_out(ch, self.mission.on_count(src, m.count, m.mission_type, now))

    def _on_mission_item_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_item(src, self._stored(item_from_message(m)), now, legacy=False))

    def _on_mission_item(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._mission_out(ch, self.mission.on_item(src, self._stored(item_from_message(m)), now, legacy=True))

    def _stored(self, item: MissionItem) -> MissionItem:
        """The item as the flavour stores it (ArduPilot keeps no _INT frames, nor the current flag)."""
        ap = self.autopilot
        frame = ap.MISSION_FRAMES_STORED.get(item.frame, item.frame)
        stored = item if frame == item.frame else dataclasses.replace(item, frame=frame)
        return ap.store_mission_item(stored)

    def _on_mission_request_list(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        out = self.mission.on_request_list(src, m.mission_type)
        if self.autopilot.DOWNLOAD_BUSY_UNTIL_ACK and any(isinstance(o, Count) for o in out):
            self._download_heard_s = now  # PX4: open until the client's MISSION_ACK (also for a count of 0)
        self._mission_out(ch, out)

    def _on_mission_request_int(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._download_heard(now)
        self._mission_out(ch, self.mission.on_request(src, m.seq, m.mission_type, legacy=False))

    def _on_mission_request(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._download_heard(now)
        self._mission_out(ch, self.mission.on_request(src, m.seq, m.mission_type, legacy=True))

    def _on_mission_ack(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        self._download_heard_s = None  # the client has the whole list

    def _download_heard(self, now: float) -> None:
        if self._download_heard_s is not None:
            self._download_heard_s = now

    def _download_tick(self, now: float) -> None:
        """PX4: a download the client never acknowledged ends ABORT_S after it was last heard."""
        if self._download_heard_s is not None and now - self._download_heard_s >= ABORT_S:
            self._download_heard_s = None
            self.autopilot.events.append(StatusText(Severity.CRITICAL, "Operation timeout"))

    def _on_mission_clear_all(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if self._download_heard_s is not None:
            self.autopilot.events.append(StatusText(Severity.CRITICAL, "WPM: IGN CLEAR CMD: Busy"))
            return
        self._mission_out(ch, self.mission.on_clear(src, m.mission_type))

    def _on_mission_set_current(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        if self.autopilot.set_current_item(m.seq):
            self._broadcast(self._mission_current_msg(ch))

    def _mission_out(self, ch: Channel, outputs: list[MissionOutput]) -> None:
        for out in outputs:
            msg = encode_output(ch.codec.mav, out)
            if msg is not None:
                self._send(ch, msg)
            elif isinstance(out, Replaced) and out.mission_type == 0:
                self.autopilot.replace_mission(list(self.mission.items))


HANDLERS = {
    "MISSION_COUNT": MissionProtocol._on_mission_count,
    "MISSION_ITEM_INT": MissionProtocol._on_mission_item_int,
    "MISSION_ITEM": MissionProtocol._on_mission_item,
    "MISSION_REQUEST_LIST": MissionProtocol._on_mission_request_list,
    "MISSION_REQUEST_INT": MissionProtocol._on_mission_request_int,
    "MISSION_REQUEST": MissionProtocol._on_mission_request,
    "MISSION_CLEAR_ALL": MissionProtocol._on_mission_clear_all,
    "MISSION_SET_CURRENT": MissionProtocol._on_mission_set_current,
    "MISSION_ACK": MissionProtocol._on_mission_ack,
}
