"""Dynamics calibration (issue #16, deliverable 4): skybid's flavour answers the calibration sequence
(`tests.fidelity.dynamics.SEQUENCE`) with every metric within 10 % of the real autopilot's.

The real side is the fixture (tests/fidelity/fixtures/{px4,ardupilot}_dynamics.json and the whole trace beside
it, recorded by ``python -m tests.fidelity.record_dynamics``); the metrics are recomputed from the recorded
trace, so a changed metric needs no new flight. The skybid side is a real ``skybid sim`` in lockstep on the
same airframe as the real one (``--airframe px4-sih`` / ``arducopter-sitl``) with the autopilot's own
response switched on (``--dynamics real``), flown by the same pymavlink driver. Metrics skybid does not match today are in ``KNOWN_DIFFERENCES`` with the figures and the reason, as
xfail(strict=True): one that comes within 10 % XPASSes, which fails, until it leaves the list. The opt-in
autopilot tier re-flies the real autopilot and checks the fixture still describes it.
"""

from __future__ import annotations

import asyncio
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from skybid.testing import launch_world
from tests.fidelity.dynamics import (
    TOLERANCE,
    Trace,
    metrics,
    relative_difference,
    sequence_as_json,
    within_tolerance,
)
from tests.fidelity.dynamics_flight import fly
from tests.fidelity.mav import MavClient
from tests.fidelity.outcomes import Outcomes, outcomes_by_flavour
from tests.fidelity.record_dynamics import FIXTURE_FILES, TRACE_FILES, recorded_metrics

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

FIXTURES = Path(__file__).resolve().parent / "fixtures"
AIRFRAME = {"px4": "px4-sih", "ardupilot": "arducopter-sitl"}

# (flavour, metric) -> why skybid's figure is not within 10 % of the real one. docs/fidelity.md has the table.
KNOWN_DIFFERENCES: dict[tuple[str, str], str] = {}


def _fixture(flavor: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((FIXTURES / FIXTURE_FILES[flavor]).read_text())
    return doc


_REAL: dict[str, dict[str, float | None]] = {}


def _real_metrics(flavor: str) -> dict[str, float | None]:
    """The mean over the recorded flights, recomputed from their traces."""
    if flavor not in _REAL:
        _REAL[flavor] = recorded_metrics(FIXTURES / TRACE_FILES[flavor])
    return _REAL[flavor]


def _cases() -> Iterator[Any]:
    for flavor in FIXTURE_FILES:
        for name in _real_metrics(flavor):
            reason = KNOWN_DIFFERENCES.get((flavor, name))
            marks = [pytest.mark.xfail(reason=reason, strict=True)] if reason else []
            yield pytest.param(flavor, name, marks=marks, id=f"{flavor}-{name}")


async def _fly_on_skybid(flavor: str) -> list[dict[str, Any]]:
    async with launch_world(1, flavor, "max", extra_args=["--airframe", AIRFRAME[flavor], "--dynamics", "real"]) as world:
        ep = world.vehicles[0]

        def go() -> Trace:
            client = MavClient(ep.pymavlink_url, target_system=ep.sysid)
            try:
                return fly(client, flavor)
            finally:
                client.close()

        trace = await asyncio.to_thread(go)
    return [{"step": {"id": name}, "value": value} for name, value in metrics(trace).items()]


@pytest.fixture(scope="module")
def skybid_metrics() -> Callable[[str], Outcomes]:
    """The sequence's metrics on skybid's flavour (one ``skybid sim`` flight per flavour per module)."""
    return outcomes_by_flavour(_fly_on_skybid)


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_fixture_is_of_this_sequence(flavor: str) -> None:
    """A changed sequence needs new fixtures (python -m tests.fidelity.record_dynamics)."""
    assert _fixture(flavor)["sequence"] == json.loads(json.dumps(sequence_as_json()))


@pytest.mark.parametrize("flavor", list(FIXTURE_FILES))
def test_fixture_metrics_are_of_its_trace(flavor: str) -> None:
    """The metrics the fixture shows are those of its recorded trace (docs quote them)."""
    assert _fixture(flavor)["metrics"] == _real_metrics(flavor)


@pytest.mark.parametrize(("flavor", "metric"), list(_cases()))
def test_metric_within_tolerance(flavor: str, metric: str, skybid_metrics: Callable[[str], Outcomes]) -> None:
    real = _real_metrics(flavor)[metric]
    sim = skybid_metrics(flavor)[metric]["value"]
    assert real is not None, f"the real {flavor} trace has no {metric}"
    assert sim is not None, f"skybid's {flavor} flight has no {metric}"
    assert within_tolerance(real, sim), (f"{flavor} {metric}: real {real}, skybid {sim} "
                                         f"({relative_difference(real, sim) * 100:.1f} % > {TOLERANCE * 100:.0f} %)")


# -- opt-in autopilot tier: the fixture still describes the real autopilot ----------------------------------------

@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env"), [("ardupilot", "SKYBID_ARDUCOPTER"), ("px4", "SKYBID_PX4")])
def test_real_autopilot_still_matches_fixture(flavor: str, env: str, var_tmp: Path) -> None:
    if not os.environ.get(env):
        pytest.skip(f"{env} is not set (path of the real {flavor} SITL binary)")
    if os.geteuid() != 0:
        pytest.skip("the recorder needs root (private namespaces for the autopilot's fixed ports)")
    from tests.fidelity import record_dynamics

    which = "arducopter" if flavor == "ardupilot" else "px4"
    assert record_dynamics.main(["--autopilot", which, "--workdir", str(var_tmp), "--out", str(var_tmp)]) == 0
    live = recorded_metrics(var_tmp / TRACE_FILES[flavor])
    recorded = _real_metrics(flavor)
    differ = {k: (recorded[k], live[k]) for k in recorded if not within_tolerance(recorded[k], live[k])}
    assert not differ, f"the real {flavor} now flies differently (recorded, live): {differ}"
