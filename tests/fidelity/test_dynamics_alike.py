"""Dynamics calibration (issue #16, deliverable 4): skybid's flavour answers the calibration sequence
(`tests.fidelity.dynamics.SEQUENCE`) with every metric within 10 % of the real autopilot's.

The real side is the fixture (tests/fidelity/fixtures/{px4,ardupilot}_dynamics.json and the whole trace beside
it, recorded by ``python -m tests.fidelity.record_dynamics``); the metrics are recomputed from the recorded
trace, so a changed metric needs no new flight. The skybid side is a real ``skybid sim`` in lockstep on the
same airframe as the real one (``--airframe px4-sih`` / ``arducopter-sitl``) with the autopilot's own
response switched on (``--dynamics real``), flown by the same pymavlink driver. Metrics skybid does not match
today are in ``KNOWN_DIFFERENCES`` with the figures and the reason, as xfail(strict=True): one that comes
within 10 % XPASSes, which fails, until it leaves the list. The opt-in autopilot tier re-flies the real
autopilot and checks the fixture still describes it.
"""

from __future__ import annotations

import asyncio
import json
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
from tests.fidelity.outcomes import Outcomes, live_recording_or_skip, outcomes_by_flavour
from tests.fidelity.record_dynamics import FIXTURE_FILES, TRACE_FILES, recorded_metrics

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

FIXTURES = Path(__file__).resolve().parent / "fixtures"
AIRFRAME = {"px4": "px4-sih", "ardupilot": "arducopter-sitl"}

# (flavour, metric) -> why skybid's figure is not within 10 % of the real one (recorded 2026-12-22; real = the mean
# of 3 flights, with their spread). docs/fidelity.md has the whole table. None of these is kept on purpose: each
# is a part of the real autopilot skybid does not model (yet), or, where the real one's own flights differ by
# more than 10 %, its noise.
_PX4_ATT = ("skybid's attitude response is one first-order lag of 1/MC_ROLL_P (0.25 s) on the tilt; PX4's attitude "
            "and rate cascade on SIH responds more softly")
KNOWN_DIFFERENCES: dict[tuple[str, str], str] = {
    ("px4", "takeoff_climb_time_s"):
        "real 7.4 s (spread 18 %), skybid 6.3 s: AUTO.TAKEOFF leaves the ground more slowly than the "
        "MPC_TKO_RAMP_T ramp skybid models explains",
    ("px4", "pos_step_rise_time_s"):
        f"real 2.01 s, skybid 1.77 s: {_PX4_ATT}",
    ("px4", "pos_step_time_to_90pct_s"):
        f"real 2.66 s, skybid 2.36 s: {_PX4_ATT}",
    ("px4", "pos_step_peak_accel_m_s2"):
        f"real 4.4 m/s², skybid 5.0: {_PX4_ATT}",
    ("px4", "acc_lag_s"):
        f"real 0.318 s, skybid 0.286 s (10.1 %): {_PX4_ATT}",
    ("px4", "vel_step_peak_jerk_m_s3"):
        "real 8.2 m/s³, skybid 9.7: a second derivative of PX4's velocity estimate; the real one's own flights "
        "differ by 24 % (SIH's GPS noise through EKF2)",
    ("px4", "full_move_max_error_m"):
        "real 0.57 m, skybid 0.72 m: skybid falls further behind the moving full setpoint against SIH's drag than"
        " PX4 does; not explained yet",
    ("px4", "land_descent_speed_high_m_s"):
        "real 1.13 m/s, skybid 1.00 (MPC_LAND_ALT1/ALT2 interpolation): PX4's jerk-limited land trajectory slows "
        "down from 1.5 m/s later than the interpolation",
    ("px4", "land_descent_speed_mid_m_s"):
        "real 0.60 m/s by its height estimate (0.79 by its velocity estimate: EKF2's height and vertical velocity"
        " disagree while it descends), skybid MPC_LAND_SPEED 0.70",
    ("px4", "land_touchdown_to_disarm_s"):
        "real 5.8 s (spread 40 %), skybid 3.1 s = the land detector's 1 s + COM_DISARM_LAND: the real detector "
        "first waits for minimum thrust and a still, noisy vertical-velocity estimate",
    ("ardupilot", "takeoff_liftoff_delay_s"):
        "real 4.1 s, skybid 0.9 s: ArduCopter spools up (MOT_SPOOL_TIME) and slews its throttle (TKOFF_SLEW_TIME)"
        " until it detects the lift-off; skybid's guidance has no throttle, its GUIDED take-off climbs at once",
    ("ardupilot", "pos_step_overshoot_pct"):
        "real 4.9 %, skybid 3.4 % (rise time, speed and acceleration are alike)",
    ("ardupilot", "vel_step_overshoot_pct"):
        "real 0.4 % (0.2-0.6 % in its own flights), skybid 2.3 %: skybid's velocity integral and the shaped "
        "reference's position loop overshoot against the airframe's drag",
    ("ardupilot", "full_move_max_error_m"):
        "real 0.152 m, skybid 0.095 m: the real one falls behind at the start of the move by more than the "
        "ATC_INPUT_TC lag skybid models",
    ("ardupilot", "land_touchdown_to_disarm_s"):
        "real 2.25 s, skybid 1.7 s = the land detector's 1 s + spool-down (MOT_SPOOL_TIME): the real one also "
        "waits for its throttle to reach the lower limit after touch-down",
}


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
    args = ["--airframe", AIRFRAME[flavor], "--dynamics", "real"]
    async with launch_world(1, flavor, "max", extra_args=args) as world:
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
    if real is None:  # e.g. PX4 SIH never reaches 90 % of the velocity step: neither may skybid
        assert sim is None, f"{flavor} {metric}: the real autopilot never got there, skybid did ({sim})"
        return
    assert sim is not None, f"skybid's {flavor} flight has no {metric} (real {real})"
    assert within_tolerance(real, sim), (f"{flavor} {metric}: real {real}, skybid {sim} "
                                         f"({relative_difference(real, sim) * 100:.1f} % > {TOLERANCE * 100:.0f} %)")


# -- opt-in autopilot tier: the fixture still describes the real autopilot ----------------------------------------

#: Percentages (overshoots) this close in absolute terms are alike however small they are (0.4 % vs 0.0 %).
ABS_SLACK_PCT = 1.0


@pytest.mark.autopilot
@pytest.mark.slow
@pytest.mark.parametrize(("flavor", "env"), [
    ("ardupilot", "SKYBID_ARDUCOPTER"),
    pytest.param("px4", "SKYBID_PX4", marks=pytest.mark.xfail(strict=False, reason=(
        "PX4 SIH's single flights differ by up to 40 % (its simulated GPS noise): a live flight on 2026-12-22, "
        "on a loaded machine, fell outside the three recorded flights on 12 of 23 metrics by 15-30 %; one flight "
        "cannot say the autopilot changed (issue 16 open: compare distributions of several flights)"))),
])
def test_real_autopilot_still_matches_fixture(flavor: str, env: str, var_tmp: Path) -> None:
    live_recording_or_skip(flavor, env)
    from tests.fidelity import record_dynamics

    which = "arducopter" if flavor == "ardupilot" else "px4"
    # One flight (the fixture holds three): the tier checks the real autopilot still flies like its fixture.
    assert record_dynamics.main(["--autopilot", which, "--workdir", str(var_tmp), "--out", str(var_tmp),
                                 "--runs", "1"]) == 0
    live = recorded_metrics(var_tmp / TRACE_FILES[flavor])
    recorded = _real_metrics(flavor)
    runs = _fixture(flavor)["runs"]

    def still(name: str) -> bool:  # within 10 % of the recorded mean, or inside the recorded flights' range
        values = [r[name] for r in runs if r[name] is not None]
        inside = bool(values) and live[name] is not None and min(values) <= live[name] <= max(values)
        close = (name.endswith("_pct") and live[name] is not None and recorded[name] is not None
                 and abs(live[name] - recorded[name]) <= ABS_SLACK_PCT)
        return within_tolerance(recorded[name], live[name]) or inside or close

    differ = {k: (recorded[k], live[k]) for k in recorded if not still(k)}
    assert not differ, f"the real {flavor} now flies differently (recorded, live): {differ}"
