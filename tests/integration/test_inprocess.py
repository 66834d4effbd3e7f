"""``skybid run --in-process`` against the multi-process run: the same scenario and seed must give the same
result (`bridge.resultcompare`: decisions exactly, event times to a few ticks), over the same signed MAVLink."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.inproc import run_in_process
from bridge.launcher import RunRequest, run
from bridge.resultcheck import inconsistencies
from bridge.resultcompare import differences
from skybid.scenario import ScenarioError

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def _signed_only(result: dict[str, object]) -> None:
    mav = result["mavlink"]
    assert isinstance(mav, dict) and mav
    for counts in mav.values():  # the vehicles accept signed frames only, and got the companions' setpoints
        assert counts["frames_ok"] > 1000 and counts["unsigned"] == 0 and counts["bad_signature"] == 0


async def test_circle_in_process_matches_multi_process(tmp_path: Path) -> None:
    multi = await run(RunRequest("circle", out_dir=tmp_path / "multi", quiet=True))
    single = await run_in_process(RunRequest("circle", out_dir=tmp_path / "inproc", quiet=True))
    assert multi["completed"] and single["completed"], (multi, single)
    assert inconsistencies(single) == []
    assert differences(multi, single) == []
    _signed_only(single)
    assert (tmp_path / "inproc" / "vehicle1.tlog").stat().st_size > 0
    assert json.loads((tmp_path / "inproc" / "result.json").read_text())["in_process"] is True


@pytest.mark.slow  # ~25 s idle, both modes
async def test_fleet_with_battery_returns_in_process_matches_multi_process(tmp_path: Path) -> None:
    multi = await run(RunRequest("paper-battery", out_dir=tmp_path / "multi", quiet=True))
    single = await run_in_process(RunRequest("paper-battery", out_dir=tmp_path / "inproc", quiet=True))
    assert multi["completed"] and single["completed"], (multi, single)
    assert single["assignment_agreed"] and single["drones"][0]["returns_to_base"] == 1  # a battery return
    assert differences(multi, single) == []
    _signed_only(single)


async def test_in_process_refuses_field_like_runs(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="--in-process"):
        await run_in_process(RunRequest("circle", out_dir=tmp_path, external_vehicles={1: "udpout://127.0.0.1:1"}))
    with pytest.raises(ScenarioError, match="faults"):
        await run_in_process(RunRequest("faults-demo", out_dir=tmp_path, quiet=True))
