"""The result.json invariants (bridge/resultcheck.py) catch what they are for, on crafted results."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from bridge.resultcheck import inconsistencies

GOOD: dict[str, Any] = {
    "sim_time_s": 74.0, "wall_time_s": 7.4, "real_time_factor": 10.0, "collisions": 0, "collision_events": [],
    "depleted": 0, "mission_completed": True, "completed": True, "completion_time_s": 38.6, "all_landed_s": 64.2,
    "waypoints": [
        {"id": 1, "visited_by": 1, "visited_at_s": 10.0, "visitors": [1]},
        {"id": 5, "visited_by": 2, "visited_at_s": 38.6, "visitors": [2]},
    ],
    "drones": [
        {"id": 1, "visited": [1], "returns_to_base": 1, "soc_at_returns": [0.49],
         "returns": [{"at_s": 26.0, "soc": 0.49, "reason": "battery"}], "min_soc": 0.12, "final_soc": 1.0,
         "depleted": False},
        {"id": 2, "visited": [5], "returns_to_base": 0, "soc_at_returns": [],
         "returns": [{"at_s": 24.4, "soc": 0.63, "reason": "route_done"},
                     {"at_s": 38.6, "soc": 0.47, "reason": "route_done"}],
         "min_soc": 0.19, "final_soc": 0.85, "depleted": False},
    ],
}


def test_a_consistent_result_has_none() -> None:
    assert inconsistencies(GOOD) == []


def _broken(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    doc = copy.deepcopy(GOOD)
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


@pytest.mark.parametrize(("path", "value", "words"), [
    # The case the operator reported: no return to recharge, but a charge listed for two returns.
    (("drones", 1, "soc_at_returns"), [0.63, 0.47], "soc_at_returns"),
    (("drones", 0, "returns_to_base"), 0, "returns_to_base"),
    (("drones", 1, "returns"), [{"at_s": 38.6, "soc": 0.47, "reason": "route_done"},
                                {"at_s": 24.4, "soc": 0.63, "reason": "route_done"}], "time order"),
    (("drones", 0, "returns"), [{"at_s": 80.0, "soc": 0.49, "reason": "battery"}], "after every drone"),
    (("drones", 0, "returns"), [{"at_s": 26.0, "soc": 49.0, "reason": "battery"}], "not a fraction"),
    (("drones", 0, "final_soc"), 0.05, "below min_soc"),
    (("drones", 0, "visited"), [], "does not list it"),
    (("waypoints", 0, "visitors"), [2], "not among its visitors"),
    (("waypoints", 1, "visited_at_s"), None, "disagree"),
    (("completion_time_s",), 30.0, "last visit"),
    (("all_landed_s",), 20.0, "before completion_time_s"),
    (("real_time_factor",), 20.0, "real_time_factor"),
    (("collisions",), 1, "collision_events"),
    (("depleted",), 1, "depleted"),
])
def test_each_invariant_catches_its_contradiction(path: tuple[Any, ...], value: Any, words: str) -> None:
    found = inconsistencies(_broken(path, value))
    assert any(words in f for f in found), found


def test_an_unvisited_waypoint_contradicts_a_completed_mission() -> None:
    doc = _broken(("waypoints", 1, "visited_by"), None)
    doc["waypoints"][1]["visited_at_s"] = None
    assert any("mission_completed" in f for f in inconsistencies(doc))
