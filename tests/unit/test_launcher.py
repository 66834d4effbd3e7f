"""The run launcher: settings that must agree with the onboard module's, the agreement check, its start-up."""

from __future__ import annotations

import subprocess
import sys

from bridge.launcher import LOCKSTEP_GRACE_S, disagreeing_epochs
from onboard.mission.runner import AGREE_HOLD_S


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
