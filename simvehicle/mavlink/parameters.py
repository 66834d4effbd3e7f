"""The parameter protocol: PARAM_REQUEST_READ / _LIST and PARAM_SET, answered with PARAM_VALUE in the flavour's
wire encoding (`simvehicle.autopilot.parameters.ParamTable` holds the values and the encodings).
"""

from __future__ import annotations

from simvehicle.autopilot.interface import Severity, StatusText
from simvehicle.autopilot.parameters import ParamError
from simvehicle.mavlink.base import Channel, ServerBase
from skybid.mavcodec import MAVLinkMessage


class ParamProtocol(ServerBase):
    """Parameter protocol of `VehicleServer`."""

    def _param_msg(self, ch: Channel, name: str) -> MAVLinkMessage:
        pv = self.vehicle.params.param_value(name)
        return ch.codec.mav.param_value_encode(name.encode(), pv.wire_value, int(pv.param_type), pv.count, pv.index)

    def _on_param_request_read(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        if m.param_index >= 0:
            name = params.name_at(m.param_index)
        else:
            name = _param_id(m.param_id)
        if name is not None and name in params:
            self._send(ch, self._param_msg(ch, name))
        # Unknown names get no answer, as on PX4; the client times out.

    def _on_param_request_list(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        for i in range(len(params)):
            name = params.name_at(i)
            assert name is not None
            self._send(ch, self._param_msg(ch, name))

    def _on_param_set(self, ch: Channel, m: MAVLinkMessage, src: tuple[int, int], now: float) -> None:
        params = self.vehicle.params
        name = _param_id(m.param_id)
        if name not in params:
            return
        try:
            params.set(name, params.decode_wire(name, m.param_value, m.param_type))
        except ParamError as err:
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
