"""skybid's served parameters against the real tables (simvehicle/data), and, in the opt-in autopilot tier, the
packaged tables against what the real autopilots serve now.

The default tier needs no binary: it reads what a real ``skybid sim`` serves over PARAM_REQUEST_LIST and looks
every parameter up in the recorded real table (name, wire type, value as booted). Differences known today are
listed below; the test asserts the list exactly, so fixing or adding one makes it fail until the list follows.
"""

from __future__ import annotations

import asyncio
import gzip
import json
import math
from pathlib import Path
from typing import Any

import pytest

from simvehicle.autopilot.paramdata import WireType, load_table
from skybid.testing import launch_world
from tests.fidelity.mav import MavClient
from tests.fidelity.outcomes import live_recording_or_skip
from tests.fidelity.record_params import _decode, fetch_param_list

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

# Served by skybid under a name or wire type the real autopilot does not have.
KNOWN_NOT_REAL: dict[str, dict[str, str]] = {
    "px4": {},
    "ardupilot": {},
}
# Served with a value other than the real one as booted (PX4 SIH defaults; ArduCopter with copter.parm).
KNOWN_VALUE_DIFFERENCES: dict[str, dict[str, str]] = {
    "px4": {"BAT1_CAPACITY": "real -1 (unknown), skybid the pack's capacity (its --battery-ah)"},
    "ardupilot": {"FRAME_TYPE": "copter.parm sets 0 (plus); skybid flies an X frame (1)",
                  "BATT_CAPACITY": "real 3300 mAh, skybid the pack's (its --battery-ah)",
                  "BATT_LOW_MAH": "real 0, skybid 300", "BATT_CRT_MAH": "real 0, skybid 140",
                  "BATT_FS_CRT_ACT": "real 0, skybid 1"},
}


async def _served(flavor: str) -> list[dict[str, Any]]:
    async with launch_world(1, flavor, "1") as world:
        ep = world.vehicles[0]

        def go() -> list[dict[str, Any]]:
            c = MavClient(ep.pymavlink_url, target_system=ep.sysid)
            try:
                c.wait(lambda m: m.get_type() == "HEARTBEAT", 10.0)
                return fetch_param_list(c)
            finally:
                c.close()

        return await asyncio.to_thread(go)


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_served_parameters_against_the_real_table(flavor: str) -> None:
    table = load_table(flavor)
    served = asyncio.run(_served(flavor))
    not_real, values = set(), set()
    for e in served:
        rec = table.get(e["name"])
        if rec is None or rec.wire_type is not WireType(e["wire_type"]):
            not_real.add(e["name"])
            continue
        v = _decode(e, bytewise=table.encoding == "bytewise")
        if not math.isclose(rec.value, v, rel_tol=1e-6, abs_tol=1e-9):
            values.add(e["name"])
    assert not_real == set(KNOWN_NOT_REAL[flavor]), f"names/types not real: {sorted(not_real)}"
    assert values == set(KNOWN_VALUE_DIFFERENCES[flavor]), f"values unlike the real ones: {sorted(values)}"


# -- opt-in autopilot tier ---------------------------------------------------------------------------------------

@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env", "which", "filename"),
                         [("ardupilot", "SKYBID_ARDUCOPTER", "arducopter", "arducopter_params.json.gz"),
                          ("px4", "SKYBID_PX4", "px4", "px4_params.json.gz")])
def test_packaged_table_is_what_the_real_autopilot_serves(flavor: str, env: str, which: str, filename: str,
                                                          var_tmp: Path) -> None:
    live_recording_or_skip(flavor, env)
    from tests.fidelity import record_params

    assert record_params.main(["--autopilot", which, "--workdir", str(var_tmp), "--out", str(var_tmp)]) == 0
    live = json.loads(gzip.decompress((var_tmp / filename).read_bytes()))
    live_types = {p["name"]: p["wire_type"] for p in live["params"]}
    packaged = {p.name: int(p.wire_type) for p in load_table(flavor)}
    assert live_types == packaged
