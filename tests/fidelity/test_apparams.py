"""The ArduPilot @Param documentation parser that record_params uses for ranges and units."""

from __future__ import annotations

from tests.fidelity.apparams import param_docs

TREE = {
    "ArduCopter/Parameters.cpp": """
    // @Param: RTL_ALT
    // @DisplayName: RTL Altitude
    // @Units: cm
    // @Range: 30 300000
    GSCALAR(rtl_altitude, "RTL_ALT", 1500),

    // @Param{Plane}: PLANE_ONLY
    // @Range: 0 1

    // @Group: BATT
    // @Path: ../libraries/AP_BattMonitor/AP_BattMonitor.cpp
    GOBJECT(battery, "BATT", AP_BattMonitor),
    // @Param: AFTER_CODE
    // @Values{Copter}: 0:Off,1:On,2:Both
    // @ReadOnly: True
""",
    "libraries/AP_BattMonitor/AP_BattMonitor.cpp": """
    // @Group: _
    // @Path: AP_BattMonitor_Params.cpp
    // @Group: 2_
    // @Path: AP_BattMonitor_Params.cpp, missing.cpp
""",
    "libraries/AP_BattMonitor/AP_BattMonitor_Params.cpp": """
    // @Param: CAPACITY
    // @Units: mAh
    // @Param: MONITOR
    // @Values: 0:Disabled,3:Analog
    // @RebootRequired: True
    // @Range: not a range
""",
}


def test_groups_prefix_recursively_and_vehicle_tags_filter() -> None:
    docs = param_docs(TREE.get)
    assert docs["RTL_ALT"] == {"desc": "RTL Altitude", "units": "cm", "min": 30.0, "max": 300000.0}
    assert docs["BATT_CAPACITY"] == {"units": "mAh"} and docs["BATT2_CAPACITY"] == {"units": "mAh"}
    assert docs["BATT_MONITOR"] == {"values": [0, 3], "reboot_required": True}  # the bad range is dropped
    assert "PLANE_ONLY" not in docs  # another vehicle's parameter
    assert docs["AFTER_CODE"] == {"values": [0, 1, 2], "read_only": True}


def test_missing_files_and_cycles_are_harmless() -> None:
    loop = {"ArduCopter/Parameters.cpp": "// @Group: A_\n// @Path: Parameters.cpp\n// @Param: X\n// @Units: m\n"}
    docs = param_docs(loop.get)
    assert docs == {"X": {"units": "m"}}  # the self-inclusion is skipped, not followed forever
    empty: dict[str, str] = {}
    assert param_docs(empty.get) == {}
