"""Differential suite, raw-pymavlink side (issue #16): skybid's simulated flavour answers the protocol scenario
step by step like the real autopilot did when its fixture was recorded.

The real side is the fixture (tests/fidelity/fixtures/*_protocol.json, recorded by
``python -m tests.fidelity.record_protocol``), so this runs without an autopilot binary. The skybid side is a
real ``skybid sim`` process on free ports, driven by the same blocking pymavlink client. Steps that differ
today are listed in ``KNOWN_DIFFERENCES`` with the reason and marked xfail(strict=True): fixing one makes its
test XPASS, i.e. fail, until it is taken off the list. The opt-in autopilot tier re-runs the scenario
against the real binaries and checks that the fixture still describes them.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from skybid.testing import launch_world
from tests.fidelity.mav import MavClient
from tests.fidelity.outcomes import (
    Outcomes,
    live_recording_or_skip,
    outcomes_by_flavour,
    read_fixture,
    rerecorded_differences,
    step_cases,
)
from tests.fidelity.protocol_scenario import run_scenario, scenario

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

FIXTURE_FILES = {"px4": "px4_protocol.json", "ardupilot": "arducopter_protocol.json"}

_PX4_CAPS = ("kept on purpose: real PX4 1.17 claims MAVLink FTP (0xe8ff), which skybid does not serve, so it claims "
             "0xe8df (otherwise alike: version 1.17, reply before the ACK)")
_AP_CAPS = ("kept on purpose: real ArduCopter 4.7 claims FTP, TERRAIN and COMPASS_CALIBRATION (0xfbef), which skybid "
            "does not serve, so it claims 0xe9cf (otherwise alike: version 4.7, ACK first, no C_CAST bit)")
# Compared without these keys, each a difference kept on purpose (docs/fidelity.md); what skybid answers there
# instead is checked by test_kept_count_is_the_modes_skybid_flies.
NOT_COMPARED: dict[str, tuple[str, str]] = {
    "available_modes": ("number_modes", "skybid lists only the modes it flies (PX4 10 of the real 26, ArduPilot 10 "
                                        "of the real 24), rather than modes it would refuse or fly as something else"),
}

# (flavour, step id) -> why skybid's answer differs from the real autopilot's (recorded 2026-12-22). Every entry
# is kept on purpose; docs/fidelity.md has the table.
KNOWN_DIFFERENCES: dict[tuple[str, str], str] = {
    ("px4", "autopilot_version"): _PX4_CAPS,
    ("px4", "request_autopilot_capabilities"): _PX4_CAPS,
    ("px4", "target_component_0"): _PX4_CAPS,
    ("px4", "set_interval_attitude_default"): "kept on purpose: interval 0 restores PX4's default ATTITUDE rate on "
                                              "the onboard link (about 100 Hz); skybid's default is 10 Hz, which keeps "
                                              "many simulated vehicles cheap",
    ("ardupilot", "autopilot_version"): _AP_CAPS,
    ("ardupilot", "request_autopilot_capabilities"): _AP_CAPS,
    ("ardupilot", "target_component_0"): _AP_CAPS,
}


def _fixture(flavor: str) -> dict[str, Any]:
    return read_fixture(FIXTURE_FILES[flavor])


def _canonical(steps: list[Any]) -> str:
    return json.dumps(steps, sort_keys=True)  # NaN arguments compare equal as text


# The speed-ups the fixtures were recorded at (answers stay immediate; rates are measured in vehicle time).
SPEED = {"px4": "1", "ardupilot": "5"}


async def _run_on_skybid(flavor: str) -> list[dict[str, Any]]:
    async with launch_world(1, flavor, SPEED[flavor]) as world:
        ep = world.vehicles[0]

        def go() -> list[dict[str, Any]]:
            client = MavClient(ep.pymavlink_url, target_system=ep.sysid)
            try:
                return run_scenario(client, flavor)
            finally:
                client.close()

        return await asyncio.to_thread(go)


@pytest.fixture(scope="module")
def skybid_outcomes() -> Callable[[str], Outcomes]:
    """The scenario's outcome per step on skybid's flavour (one ``skybid sim`` run per flavour per module)."""
    return outcomes_by_flavour(_run_on_skybid)


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_fixture_is_of_this_scenario(flavor: str) -> None:
    """A changed scenario needs new fixtures (python -m tests.fidelity.record_protocol)."""
    recorded = [s["step"] for s in _fixture(flavor)["steps"]]
    assert _canonical(recorded) == _canonical([s.as_json() for s in scenario(flavor)])


@pytest.mark.parametrize(("flavor", "step_id"), step_cases(FIXTURE_FILES, KNOWN_DIFFERENCES))
def test_step_alike(flavor: str, step_id: str, skybid_outcomes: Callable[[str], dict[str, dict[str, Any]]]) -> None:
    real = next(s for s in _fixture(flavor)["steps"] if s["step"]["id"] == step_id)
    sim = skybid_outcomes(flavor)[step_id]
    skip = NOT_COMPARED.get(step_id, ("",))[0]
    differ = {k: {"real": real["observed"].get(k), "skybid": sim["observed"].get(k)}
              for k in sorted(set(real["observed"]) | set(sim["observed"]))
              if k != skip and real["observed"].get(k) != sim["observed"].get(k)}
    assert not differ, f"{flavor} {step_id}: {differ} (real info {real['info']}, skybid info {sim['info']})"


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_kept_count_is_the_modes_skybid_flies(flavor: str,
                                              skybid_outcomes: Callable[[str], dict[str, dict[str, Any]]]) -> None:
    """The key left out of ``available_modes``: skybid's AVAILABLE_MODES count is the modes its flavour flies."""
    from simvehicle.autopilot.factory import autopilot_class
    from skybid.flavors import Flavor

    observed = skybid_outcomes(flavor)["available_modes"]["observed"]
    assert observed["number_modes"] == len(autopilot_class(Flavor(flavor)).AVAILABLE_MODES)
    real = next(s for s in _fixture(flavor)["steps"] if s["step"]["id"] == "available_modes")["observed"]
    assert real["number_modes"] > observed["number_modes"]


# -- opt-in autopilot tier: the fixture still describes the real autopilot ----------------------------------------

@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env"), [("ardupilot", "SKYBID_ARDUCOPTER"), ("px4", "SKYBID_PX4")])
def test_real_autopilot_still_matches_fixture(flavor: str, env: str, var_tmp: Path) -> None:
    live_recording_or_skip(flavor, env)
    from tests.fidelity import record_protocol

    recorded = _fixture(flavor)["steps"]
    differ = rerecorded_differences(record_protocol, flavor, var_tmp, FIXTURE_FILES[flavor], recorded)
    assert not differ, f"the real {flavor} now answers differently: {differ}"
