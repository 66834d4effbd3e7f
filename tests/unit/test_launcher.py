"""The run launcher: settings that must agree with the onboard module's, the agreement check, its start-up."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bridge.launcher import LOCKSTEP_GRACE_S
from bridge.progress import Progress
from bridge.results import disagreeing_epochs
from onboard.mission.runner import AGREE_HOLD_S
from skybid.scenario_files import load_scenario


def test_the_world_waits_longer_than_a_drone_holds_an_answer() -> None:
    # Otherwise the world gives up on a drone that holds its answer while the fleet agrees an epoch, and the
    # allocation takes vehicle time (the run is no longer deterministic).
    assert LOCKSTEP_GRACE_S > AGREE_HOLD_S


def test_an_epoch_is_agreed_only_if_every_drone_logged_the_same_assignment() -> None:
    def assignment(drone: int, epoch: int, digest: str) -> dict[str, object]:
        return {"t_s": 1.0, "drone": drone, "event": "assignment", "epoch": epoch, "route": [], "hash": digest}

    same = [assignment(1, 0, "aa"), assignment(2, 0, "aa"), assignment(1, 1, "bb"), assignment(2, 1, "bb")]
    assert disagreeing_epochs(same) == []
    split = [*same, assignment(3, 1, "cc"), {"drone": 3, "event": "visited", "waypoint": 4}]
    assert disagreeing_epochs(split) == [1]


def test_starting_a_run_does_not_wait_for_matplotlib() -> None:
    # matplotlib is 0.6 s of the launcher's 0.7 s import: every drone and the world started that much later.
    code = "import sys, bridge.cli, bridge.launcher; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_the_progress_line_shows_each_drones_newest_state_and_charge(capsys: pytest.CaptureFixture[str]) -> None:
    """The operator saw `landed 49%` and then `charging 12%` for one drone: the charge came from the drone's
    last event that carried one. The 1 Hz status lines keep state and charge current, without a line each."""
    progress = Progress(load_scenario("paper-battery"))
    progress("t=30.000 drone=1 event=return reason=battery soc=0.4900")
    progress("t=40.000 drone=1 event=status phase=returning soc=0.2300")
    progress("t=55.000 drone=1 event=status phase=landing soc=0.1200")
    assert capsys.readouterr().out.count("\n") == 1  # status lines print nothing by themselves
    progress("t=56.000 drone=2 event=visited waypoint=5")
    line = capsys.readouterr().out
    assert "drone 1: landing 12%" in line, line
    progress("t=60.000 drone=1 event=status phase=charging soc=0.1300")
    progress("t=61.000 drone=1 event=idle timeout_s=inf")
    assert "drone 1: idle 13%" in capsys.readouterr().out


def test_status_lines_of_an_unknown_phase_keep_the_last_known_state(capsys: pytest.CaptureFixture[str]) -> None:
    progress = Progress(load_scenario("paper-multi"))
    progress("t=1.000 drone=1 event=takeoff_done")
    progress("t=2.000 drone=1 event=status phase=bogus soc=x")  # malformed: counted as nothing, no crash
    progress("t=3.000 drone=1 event=visited waypoint=1")
    assert "drone 1: flying" in capsys.readouterr().out.splitlines()[-1]
