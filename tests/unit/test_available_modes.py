"""AVAILABLE_MODES (435) on REQUEST_MESSAGE: each flavour lists the modes skybid flies, one message per mode,
in the order the real one answers (PX4 before its ACK, ArduPilot after it), decodable by pymavlink's
development dialect (skybid's codec speaks ardupilotmega, which lacks the message)."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import all as dev

from simvehicle.autopilot.factory import autopilot_class
from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import VehicleSpec, World, WorldConfig
from skybid import flavors
from skybid.flavors import Flavor
from skybid.mavcodec import MavCodec

REQUEST_MESSAGE = 512


def _request(flavor: Flavor, index: float) -> list[Any]:
    world = World(WorldConfig((VehicleSpec(1, flavor, prearm_delay_s=0.0),)))
    server = VehicleServer(world.vehicles[0], world.config.origin)
    cid = server.open_channel()
    server.tick(world.t_s)
    server.take_output(cid)
    gcs = MavCodec(245, 190)
    server.receive(cid, gcs.encode(gcs.mav.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 435, index, 0, 0, 0, 0, 0)),
                   world.t_s)
    parser = dev.MAVLink(None)
    parser.robust_parsing = True
    out = parser.parse_buffer(server.take_output(cid)) or []
    return [m for m in out if m.get_type() in ("AVAILABLE_MODES", "COMMAND_ACK")]


@pytest.mark.parametrize("flavor", [Flavor.PX4, Flavor.ARDUPILOT])
def test_every_mode_skybid_flies_is_listed_in_the_flavours_order(flavor: Flavor) -> None:
    msgs = _request(flavor, 0)
    kinds = [m.get_type() for m in msgs]
    modes = autopilot_class(flavor).AVAILABLE_MODES
    n = len(modes)
    expected_kinds = ["AVAILABLE_MODES"] * n + ["COMMAND_ACK"] if flavor is Flavor.PX4 else \
        ["COMMAND_ACK"] + ["AVAILABLE_MODES"] * n
    assert kinds == expected_kinds
    listed = [m for m in msgs if m.get_type() == "AVAILABLE_MODES"]
    assert [m.mode_index for m in listed] == list(range(1, n + 1))
    assert {m.number_modes for m in listed} == {n}
    decoded = [flavors.decode_mode(flavor, m.custom_mode) for m in listed]
    assert decoded == [mode for mode, *_ in modes]  # each custom_mode is the one DO_SET_MODE takes
    ack = next(m for m in msgs if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result) == (REQUEST_MESSAGE, 0)


def test_px4_names_only_its_non_standard_modes_and_ardupilot_names_all() -> None:
    px4 = [m for m in _request(Flavor.PX4, 0) if m.get_type() == "AVAILABLE_MODES"]
    assert all((m.mode_name == "") == (m.standard_mode != 0) for m in px4)
    assert "Hold" in [m.mode_name for m in px4]
    ap = [m for m in _request(Flavor.ARDUPILOT, 0) if m.get_type() == "AVAILABLE_MODES"]
    assert [m.mode_name for m in ap][:5] == ["STABILIZE", "ACRO", "ALT_HOLD", "AUTO", "GUIDED"]


@pytest.mark.parametrize("flavor", [Flavor.PX4, Flavor.ARDUPILOT])
def test_one_mode_by_index_and_an_index_past_the_list_is_denied(flavor: Flavor) -> None:
    one = [m for m in _request(flavor, 2) if m.get_type() == "AVAILABLE_MODES"]
    assert [m.mode_index for m in one] == [2]
    n = len(autopilot_class(flavor).AVAILABLE_MODES)
    (ack,) = _request(flavor, n + 1)
    assert ack.get_type() == "COMMAND_ACK" and ack.result == 2  # DENIED
