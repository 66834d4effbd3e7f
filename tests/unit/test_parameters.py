"""The parameter table: PX4 byte-wise and ArduPilot C-cast integer encodings, types, ranges and names."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from simvehicle.autopilot.paramdata import load_table
from simvehicle.autopilot.parameters import SKYBID_BOOT, ParamError, ParamErrorCode, ParamTable, ParamType
from skybid.flavors import Flavor


def _bits_as_float(i: int) -> float:
    return float(struct.unpack("<f", struct.pack("<i", i))[0])


def _is_signalling_nan_pattern(i: int) -> bool:
    # float32 bit patterns of signalling NaNs; a C double conversion quiets them, so they cannot round trip
    # through a Python float (pymavlink packs Python floats). No real parameter value lives there.
    u = i & 0xFFFFFFFF
    return (u & 0x7F800000) == 0x7F800000 and (u & 0x007FFFFF) != 0 and not u & 0x00400000


@pytest.fixture
def px4() -> ParamTable:
    return ParamTable(Flavor.PX4, sysid=1)


@pytest.fixture
def ap() -> ParamTable:
    return ParamTable(Flavor.ARDUPILOT, sysid=1)


def test_px4_ints_are_byte_wise(px4: ParamTable) -> None:
    pv = px4.param_value("SYS_AUTOSTART")
    assert pv.param_type is ParamType.INT32
    assert pv.wire_value == pytest.approx(1.4e-41, rel=0.01)  # what MAVSDK and QGC see on the wire
    assert struct.pack("<f", pv.wire_value) == struct.pack("<i", 10040)
    assert px4.get("SYS_AUTOSTART") == 10040.0  # engineering value unchanged


def test_px4_floats_are_plain(px4: ParamTable) -> None:
    pv = px4.param_value("MIS_TAKEOFF_ALT")
    assert (pv.wire_value, pv.param_type) == (2.5, ParamType.REAL32)


def test_px4_decodes_an_int32_set_byte_wise(px4: ParamTable) -> None:
    assert px4.decode_wire("NAV_DLL_ACT", _bits_as_float(2), ParamType.INT32) == 2.0
    assert px4.decode_wire("SYS_AUTOSTART", _bits_as_float(4001), 6) == 4001.0
    # Whatever int type the sender claims, PX4 reads the bits.
    assert px4.decode_wire("NAV_DLL_ACT", _bits_as_float(3), ParamType.UINT8) == 3.0


def test_px4_refuses_a_write_of_the_other_type_class(px4: ParamTable) -> None:
    # Real PX4 1.17 answers PARAM_ERROR TYPE_MISMATCH (tests/fidelity fixture, param_set_int_as_real32).
    for name, wire_type in (("NAV_DLL_ACT", ParamType.REAL32), ("MPC_XY_VEL_MAX", ParamType.INT32)):
        with pytest.raises(ParamError, match=name) as err:
            px4.decode_wire(name, 2.0, wire_type)
        assert err.value.code is ParamErrorCode.TYPE_MISMATCH


def test_ardupilot_ints_are_cast(ap: ParamTable) -> None:
    pv = ap.param_value("RTL_ALT")
    assert (pv.wire_value, pv.param_type) == (1500.0, ParamType.INT32)
    assert ap.param_value("DISARM_DELAY").param_type is ParamType.INT8
    assert ap.decode_wire("RTL_ALT", 2500.0, ParamType.INT32) == 2500.0
    assert ap.decode_wire("RTL_ALT", 2500.0, ParamType.REAL32) == 2500.0  # MAVProxy: name decides
    assert ap.decode_wire("FS_GCS_ENABLE", 1.0000001, ParamType.INT8) == 1.0


def test_float_params_decode_as_numbers_in_both_flavours(px4: ParamTable, ap: ParamTable) -> None:
    assert px4.decode_wire("COM_OF_LOSS_T", 0.5, 9) == 0.5
    assert ap.decode_wire("GUID_TIMEOUT", 1.25, 6) == 1.25  # ArduPilot: a wrong type claim does not reinterpret


@given(st.integers(-(2**31), 2**31 - 1).filter(lambda i: not _is_signalling_nan_pattern(i)))
def test_px4_int_round_trip(value: int) -> None:
    t = ParamTable(Flavor.PX4, sysid=1)
    t.set("SYS_AUTOSTART", value)
    pv = t.param_value("SYS_AUTOSTART")
    wire32 = struct.unpack("<f", struct.pack("<f", pv.wire_value))[0]  # as it travels in PARAM_VALUE
    assert t.decode_wire("SYS_AUTOSTART", wire32, int(pv.param_type)) == value


@given(st.integers(-128, 127))
def test_ardupilot_int_round_trip(value: int) -> None:
    t = ParamTable(Flavor.ARDUPILOT, sysid=1)
    t.set("FS_GCS_ENABLE", value)
    pv = t.param_value("FS_GCS_ENABLE")
    assert t.decode_wire("FS_GCS_ENABLE", pv.wire_value, int(pv.param_type)) == value


@pytest.mark.parametrize(("name", "value"), [
    ("DISARM_DELAY", 128),  # INT8
    ("FRAME_CLASS", -129),
    ("LAND_SPEED", 40000),  # INT16
    ("RTL_ALT", 2**31),  # INT32
    ("RTL_ALT", 1500.5),  # not a whole number
    ("GUID_TIMEOUT", math.nan),
    ("GUID_TIMEOUT", math.inf),
])
def test_range_and_type_errors(ap: ParamTable, name: str, value: float) -> None:
    before = ap.get(name)
    with pytest.raises(ParamError, match=name):
        ap.set(name, value)
    assert ap.get(name) == before


def test_int_limits_are_inclusive(ap: ParamTable, px4: ParamTable) -> None:
    ap.set("DISARM_DELAY", 127)
    ap.set("DISARM_DELAY", -128)
    ap.set("LAND_SPEED", 32767)
    px4.set("SYS_AUTOSTART", -(2**31))
    assert (ap.get("DISARM_DELAY"), ap.get("LAND_SPEED")) == (-128.0, 32767.0)


def test_ardupilot_rejects_a_non_finite_int_on_the_wire(ap: ParamTable) -> None:
    with pytest.raises(ParamError):
        ap.decode_wire("RTL_ALT", math.inf, 6)


@pytest.mark.parametrize("flavor", list(Flavor))
def test_unknown_names(flavor: Flavor) -> None:
    t = ParamTable(flavor, sysid=1)
    assert "NO_SUCH_PARAM" not in t
    with pytest.raises(ParamError, match="NO_SUCH_PARAM"):
        t.set("NO_SUCH_PARAM", 1.0)
    with pytest.raises(ParamError, match="NO_SUCH_PARAM"):
        t.decode_wire("NO_SUCH_PARAM", 1.0, 9)
    with pytest.raises(ParamError):
        ParamTable(flavor, sysid=1, overrides={"NO_SUCH_PARAM": 1.0})


@pytest.mark.parametrize(("flavor", "name"), [(Flavor.PX4, "MAV_SYS_ID"), (Flavor.ARDUPILOT, "MAV_SYSID")])
def test_sysid_and_overrides(flavor: Flavor, name: str) -> None:
    key = "MIS_TAKEOFF_ALT" if flavor is Flavor.PX4 else "GUID_TIMEOUT"
    t = ParamTable(flavor, sysid=7, overrides={key: 4.0})
    assert t.get(name) == 7.0 and t.get(key) == 4.0
    assert ParamTable(flavor, sysid=7).get(key) != 4.0  # defaults are not shared or mutated


@pytest.mark.parametrize("flavor", list(Flavor))
def test_indices_and_counts(flavor: Flavor) -> None:
    t = ParamTable(flavor, sysid=1)
    names = [t.name_at(i) for i in range(len(t))]
    assert None not in names and len(set(names)) == len(t)
    for i, name in enumerate(names):
        assert name is not None
        pv = t.param_value(name)
        assert (pv.index, pv.count, pv.name) == (i, len(t), name)
        assert t.index_of(name) == i
        assert len(name) <= 16  # PARAM_VALUE.param_id is char[16]
    assert t.name_at(-1) is None and t.name_at(len(t)) is None


def test_qgc_needs_these_px4_params(px4: ParamTable) -> None:
    for name in ("SYS_AUTOSTART", "SYS_AUTOCONFIG", "MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "NAV_DLL_ACT"):
        assert name in px4


def test_values_are_live(px4: ParamTable) -> None:
    px4.set("MIS_TAKEOFF_ALT", 7.5)
    assert px4.get("MIS_TAKEOFF_ALT") == 7.5 and px4.param_value("MIS_TAKEOFF_ALT").wire_value == 7.5


@pytest.mark.parametrize(("flavor", "table"), [(Flavor.PX4, "px4"), (Flavor.ARDUPILOT, "ardupilot")])
def test_serves_the_real_table(flavor: Flavor, table: str) -> None:
    """Every name, index and wire type of the real autopilot, with its value as booted unless SKYBID_BOOT says."""
    real = load_table(table)
    t = ParamTable(flavor, sysid=1)
    assert len(t) == len(real)
    deviations = set(SKYBID_BOOT[flavor])
    for rec in real:
        assert t.index_of(rec.name) == rec.index and int(t.type_of(rec.name)) == int(rec.wire_type)
        if rec.name not in deviations:
            assert t.get(rec.name) == rec.value, rec.name
    assert deviations <= {r.name for r in real}  # a deviation names a real parameter


def test_px4_stores_nan_but_flies_with_the_booted_value(px4: ParamTable) -> None:
    px4.set("MPC_XY_VEL_MAX", math.nan, allow_nan=True)
    assert math.isnan(px4.param_value("MPC_XY_VEL_MAX").wire_value)  # served back as the real PX4 does
    assert px4.get("MPC_XY_VEL_MAX") == 12.0
    with pytest.raises(ParamError):
        px4.set("NAV_DLL_ACT", math.nan, allow_nan=True)  # an integer has no NaN
