"""Scenario validation: one clear error naming the file, the key and the problem."""

from __future__ import annotations

from pathlib import Path

import pytest

from skybid.scenario import MissionKind, ScenarioError
from skybid.scenario_files import builtin_scenarios, load_scenario
from skybid.scenario_reader import scenario_from_dict

BASE = {"drones": [{"id": 1, "base": [0, 0, 0]}],
        "mission": {"waypoints": [{"id": 1, "position": [5, 5, 10]}]}}


def doc(**changes: object) -> dict:  # type: ignore[type-arg]
    import copy

    d = copy.deepcopy(BASE)
    for path, value in changes.items():
        target = d
        keys = path.split("__")
        for k in keys[:-1]:
            target = target[int(k)] if isinstance(target, list) else target.setdefault(k, {})
        target[keys[-1]] = value
    return d


@pytest.mark.parametrize(("document", "needle"), [
    (doc(wind=3), "wind: unknown key"),
    (doc(world={"gravity": 9.8}), "world.gravity: unknown key"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0], "colour": "red"}]), "drones[0].colour: unknown key"),
    (doc(drones=[{"id": 1, "base": [0, 0]}]), "drones[0].base: expected [x, y, z]"),
    (doc(drones=[{"id": 1, "base": [0, 0, -1]}]), "below ground"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0]}, {"id": 1, "base": [3, 0, 0]}]), "duplicate drone id 1"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0]}, {"id": 2, "base": [1.5, 0, 0]}]),
     "drones[1].base: drone 2's base is 1.50 m from drone 1's; pads must be at least 2 m apart"),
    (doc(drones=[{"id": "one", "base": [0, 0, 0]}]), "drones[0].id: expected an integer"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0], "mass_kg": -1}]), "mass_kg: must be > 0"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0], "flavor": "inav"}]), "flavor: expected one of"),
    (doc(mission__waypoints=[{"id": 1, "position": [1, 1, 1]}, {"id": 1, "position": [2, 2, 2]}]),
     "duplicate waypoint id(s) [1]"),
    (doc(mission__waypoints=[{"id": 1, "position": [1, 1, 0]}]), "at or below ground"),
    ({**doc(), "world": {"obstacles": [{"center": [5, 5, 10], "radius_m": 1.0}]}}, "inside world.obstacles[0]"),
    (doc(mission__allocator="greedy"), "mission.allocator: expected one of"),
    (doc(mission__cruise_speed_m_s="fast"), "mission.cruise_speed_m_s: expected a number"),
    (doc(drones=[{"id": 1, "base": [0, 0, 0], "battery_capacity_ah": 0.001}]), "cannot fly even the shortest"),
    ({"mission": {"waypoints": []}}, "needs at least one [[drones]]"),
    (doc(mission__kind="circle"), "needs a [mission.circle] table"),
    ({**doc(mission__random_waypoints={"count": 3}), "seed": -1},
     "seed: must be >= 0 to generate mission.random_waypoints, got -1"),
])
def test_invalid_scenarios_give_one_clear_error(document: dict, needle: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(document, "mine.toml")
    assert str(err.value).startswith("mine.toml: ")
    assert needle in str(err.value)


def test_builtins_all_load_and_list() -> None:
    names = [n for n, _ in builtin_scenarios()]
    assert {"circle", "circle-obstacle", "paper-multi", "paper-battery", "fleet-10x100"} <= set(names)
    for name in names:
        s = load_scenario(name)
        assert s.name == name and s.drones
    fleet = load_scenario("fleet-10x100")
    assert len(fleet.drones) == 10 and len(fleet.mission.waypoints) == 100
    assert load_scenario("circle").mission.kind is MissionKind.CIRCLE


def test_random_waypoints_are_seeded() -> None:
    a = load_scenario("fleet-10x100").mission.waypoints
    b = load_scenario("fleet-10x100").mission.waypoints
    assert a == b


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        load_scenario("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[drones]\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
