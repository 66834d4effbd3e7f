"""Launcher settings that must agree with the onboard module's."""

from __future__ import annotations

from bridge.launcher import LOCKSTEP_GRACE_S
from onboard.fleet_app import AGREE_HOLD_S


def test_the_world_waits_longer_than_a_drone_holds_an_answer() -> None:
    # Otherwise the world gives up on a drone that holds its answer while the fleet agrees an epoch, and the
    # allocation takes vehicle time (the run is no longer deterministic).
    assert LOCKSTEP_GRACE_S > AGREE_HOLD_S
