"""The parameter protocol: PARAM_REQUEST_READ / _LIST and PARAM_SET, answered with PARAM_VALUE in the flavour's
wire encoding (`simvehicle.autopilot.parameters.ParamTable` holds the values and the encodings).

As the real ones do:

* PX4 answers an unknown name or index, and a write of the wrong type class, with PARAM_ERROR at once
  (DOES_NOT_EXIST / TYPE_MISMATCH), and stores a NaN float. ArduPilot stays silent for unknown names and
  ignores a NaN or infinite write without an answer.
* PARAM_REQUEST_LIST is streamed over the world ticks (`PARAM_LIST_PER_TICK` per channel and tick, a full
  ArduCopter table in about 0.45 s of vehicle time, as the real ones take 0.5-0.9 s), so a list request never
  stalls the world for the 1354 encodings.
"""

from __future__ import annotations

import math

from simvehicle.autopilot.interface import Severity, StatusText
from simvehicle.autopilot.parameters import ParamError, ParamErrorCode
from simvehicle.mavlink.base import Channel, ServerBase
from skybid.flavors import Flavor
from skybid.mavcodec import MAVLinkMessage

PARAM_LIST_PER_TICK = 30


class ParamProtocol(ServerBase):
    """Parameter protocol of `VehicleServer`."""

    def _param_msg(self, ch: Channel, name: str) -> MAVLinkMessage:
        pv = self.vehicle.params.param_value(name)
        return ch.codec.mav.param_value_encode(name.encode(), pv.wire_value, int(pv.param_type), pv.count, pv.index)

    def _param_error(self, ch: Channel, src: tuple[int, int], name: str, index: int, code: ParamErrorCode) -> None:
        if self.flavor is Flavor.PX4:  # ArduPilot 4.7 sends no PARAM_ERROR: the client times out
            self._send(ch, ch.codec.mav.param_error_encode(src[0], src[1], name.encode()[:16], index, int(code)))

    def _on_param_request_read(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        name = params.name_at(m.param_index) if m.param_index >= 0 else _param_id(m.param_id)
        if name is not None and name in params:
            self._send(ch, self._param_msg(ch, name))
        else:
            self._param_error(ch, src, _param_id(m.param_id), m.param_index, ParamErrorCode.DOES_NOT_EXIST)

    def _on_param_request_list(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        ch.param_list_next = 0  # a new request restarts the list, as on both autopilots

    def _param_stream(self, ch: Channel) -> None:
        """The next part of a PARAM_REQUEST_LIST answer on ``ch`` (called every tick)."""
        if ch.param_list_next < 0:
            return
        params = self.vehicle.params
        end = min(len(params), ch.param_list_next + PARAM_LIST_PER_TICK)
        for i in range(ch.param_list_next, end):
            name = params.name_at(i)
            assert name is not None
            self._send(ch, self._param_msg(ch, name))
        ch.param_list_next = end if end < len(params) else -1

    def _on_param_set(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        name = _param_id(m.param_id)
        if name not in params:
            self._param_error(ch, src, name, -1, ParamErrorCode.DOES_NOT_EXIST)
            return
        if self.flavor is Flavor.ARDUPILOT and not math.isfinite(m.param_value):
            ch.frames_not_for_us += 1  # ArduPilot's set_float ignores NaN and inf, and says nothing
            return
        try:
            value = params.decode_wire(name, m.param_value, m.param_type)
            params.set(name, value, allow_nan=self.flavor is Flavor.PX4)
        except ParamError as err:
            if err.code is ParamErrorCode.TYPE_MISMATCH:
                self._param_error(ch, src, name, params.index_of(name), err.code)
                return
            self.autopilot.events.append(StatusText(Severity.WARNING, str(err)[:50]))
        self._broadcast_param(name)

    def _broadcast_param(self, name: str) -> None:
        for ch in self.channels.values():
            self._send(ch, self._param_msg(ch, name))


def _param_id(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.rstrip("\x00")


HANDLERS = {
    "PARAM_REQUEST_READ": ParamProtocol._on_param_request_read,
    "PARAM_REQUEST_LIST": ParamProtocol._on_param_request_list,
    "PARAM_SET": ParamProtocol._on_param_set,
}
