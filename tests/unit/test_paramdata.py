"""The packaged real parameter tables (simvehicle/data, recorded by tests/fidelity/record_params.py)."""

from __future__ import annotations

import dataclasses
import gzip
import json
import tomllib
from pathlib import Path

import pytest

from simvehicle.autopilot.paramdata import ParamDataError, ParamRecord, WireType, load_table, parse_table

REPO = Path(__file__).resolve().parents[2]


def test_px4_table_is_what_sih_serves_with_its_metadata() -> None:
    t = load_table("px4")
    assert t.autopilot == "PX4" and t.encoding == "bytewise" and t.version.startswith("1.17")
    kinds = {w: sum(1 for p in t if p.wire_type is w) for w in WireType}
    # PX4 serves only int32 and float, about 895 of the 1828 documented parameters on SIH.
    assert set(w for w, n in kinds.items() if n) == {WireType.INT32, WireType.REAL32}
    assert 880 <= len(t) <= 910 and kinds[WireType.REAL32] == 602
    auto = t["SYS_AUTOSTART"]
    assert (auto.wire_type, auto.value, auto.default, auto.reboot_required) == (WireType.INT32, 10040, 0, True)
    vel = t["MPC_XY_VEL_MAX"]
    assert (vel.wire_type, vel.value, vel.units, vel.min, vel.max) == (WireType.REAL32, 12.0, "m/s", 0.0, 20.0)
    assert t["SIH_KDV"].value == pytest.approx(1.0) and t["SIH_KDV"].units == "N/(m/s)"
    assert t["BAT1_N_CELLS"].values == tuple(range(17))
    assert "IMU_GYRO_FFT_EN" not in t  # the module left out of this build


def test_arducopter_table_is_what_sitl_serves_with_its_docs() -> None:
    t = load_table("ardupilot")
    assert t.autopilot == "ArduCopter" and t.encoding == "c_cast" and t.version.startswith("4.7")
    assert len(t) > 1300
    assert {p.wire_type for p in t} == {WireType.INT8, WireType.INT16, WireType.INT32, WireType.REAL32}
    land = t["LAND_SPEED"]
    assert (land.wire_type, land.value, land.units, land.min, land.max) == (WireType.INT16, 50, "cm/s", 30, 200)
    assert (t["WPNAV_SPEED"].wire_type, t["WPNAV_SPEED"].value) == (WireType.REAL32, 1000.0)
    assert t["BATT_MONITOR"].value == 4 and t["FRAME_CLASS"].value == 1  # set by copter.parm
    assert t["MAV_SYSID"].wire_type is WireType.INT16 and "SYSID_THISMAV" not in t  # renamed in 4.7
    assert t["STAT_BOOTCNT"].read_only and t["FORMAT_VERSION"].index == 0


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_tables_are_consistent(flavor: str) -> None:
    t = load_table(flavor)
    assert [p.index for p in t] == list(range(len(t)))
    for p in t:
        assert 0 < len(p.name) <= 16
        if p.wire_type.is_integer:
            assert p.value == int(p.value), p
        if p.min is not None and p.max is not None:
            assert p.min <= p.max, p
    assert load_table(flavor) is t  # read once


def test_record_is_frozen_and_range_checks_follow_the_type() -> None:
    rec = ParamRecord("LAND_SPEED", 0, WireType.INT16, 50, min=30, max=200)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.value = 3  # type: ignore[misc]
    assert rec.in_range(30) and rec.in_range(200)
    assert not rec.in_range(29) and not rec.in_range(50.5) and not rec.in_range(float("nan"))
    int8 = ParamRecord("X", 0, WireType.INT8, 0)
    assert int8.in_range(127) and not int8.in_range(128)
    assert ParamRecord("F", 0, WireType.REAL32, 0).in_range(1e30)


def _doc(**overrides: object) -> bytes:
    entry = {"name": "A", "index": 0, "wire_type": 9, "value": 1.5}
    doc = {"autopilot": "X", "version": "1", "encoding": "c_cast", "params": [entry], **overrides}
    return gzip.compress(json.dumps(doc).encode())


def test_parse_table_accepts_plain_and_gzip_json() -> None:
    assert parse_table(_doc())["A"].value == 1.5
    assert parse_table(gzip.decompress(_doc()))["A"].wire_type is WireType.REAL32


@pytest.mark.parametrize("raw", [
    b"", b"\x1f\x8b garbage", b"[1, 2]", b'{"params": 3}',
    _doc(encoding="zigzag"),
    _doc(params=[{"name": "", "index": 0, "wire_type": 9, "value": 1}]),
    _doc(params=[{"name": "A", "index": 0, "wire_type": 11, "value": 1}]),
    _doc(params=[{"name": "A", "index": 0, "wire_type": 9}]),
    _doc(params=[{"name": "A", "index": 0, "wire_type": 9, "value": "1"}]),
    _doc(params=[{"name": "A", "index": 1, "wire_type": 9, "value": 1}]),
    _doc(params=[{"name": "A", "index": 0, "wire_type": 9, "value": 1},
                 {"name": "A", "index": 1, "wire_type": 9, "value": 2}]),
])
def test_parse_table_rejects_bad_data_clearly(raw: bytes) -> None:
    with pytest.raises(ParamDataError):
        parse_table(raw)


def test_unknown_flavour_and_name_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="no parameter table"):
        load_table("inav")
    with pytest.raises(KeyError, match="NO_SUCH_PARAM"):
        load_table("px4")["NO_SUCH_PARAM"]


def test_pyproject_ships_the_data_files() -> None:
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())
    patterns = cfg["tool"]["setuptools"]["package-data"]["simvehicle"]
    shipped = {p.name for pat in patterns for p in (REPO / "simvehicle").glob(pat)}
    assert {"px4_params.json.gz", "arducopter_params.json.gz"} <= shipped
