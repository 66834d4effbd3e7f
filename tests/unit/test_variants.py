"""Seeded scenario variants for `skybid batch` (bridge/variants.py): deterministic, different per seed, valid."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from bridge.variants import (
    BASE_JITTER_M,
    OBSTACLE_CLEARANCE_M,
    PACK_JITTER_FRAC,
    WAYPOINT_JITTER_M,
    VariantError,
    dumps,
    variant,
)
from skybid.scenario import MissionKind
from skybid.scenario_files import SCENARIO_DIR, load_scenario
from skybid.scenario_reader import scenario_from_dict

SHIPPED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _doc(name: str) -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", SHIPPED)
def test_toml_text_round_trips(name: str) -> None:
    doc = _doc(name)
    assert tomllib.loads(dumps(doc)) == doc


@pytest.mark.parametrize("name", SHIPPED)
def test_same_seed_same_variant_and_every_variant_validates(name: str, tmp_path: Path) -> None:
    doc = _doc(name)
    for seed in range(4):
        a, b = variant(doc, seed), variant(doc, seed)
        assert a.toml == b.toml
        assert a.scenario == b.scenario
        path = tmp_path / f"{a.name}.toml"
        path.write_text(a.toml)
        loaded = load_scenario(path)  # what `skybid run FILE` (the replay) reads
        assert loaded.seed == seed and loaded.name == f"{name}-seed{seed}"
        assert loaded.drones == a.scenario.drones and loaded.mission == a.scenario.mission
    assert tomllib.loads(variant(doc, 0).toml) != doc  # the original is not modified in place either
    assert doc == _doc(name)


@pytest.mark.parametrize("name", SHIPPED)
def test_different_seeds_differ(name: str) -> None:
    doc = _doc(name)
    texts = {variant(doc, seed).toml for seed in range(6)}
    assert len(texts) == 6
    # Bases (and, where listed, waypoints or the circle's start) move, not only the seed line.
    bases = {tuple(d.base_enu_m for d in variant(doc, seed).scenario.drones) for seed in range(6)}
    assert len(bases) == 6


def test_jitter_stays_within_the_documented_bounds() -> None:
    doc = _doc("paper-battery")
    original = scenario_from_dict(doc)
    for seed in range(20):
        v = variant(doc, seed).scenario
        for d0, d in zip(original.drones, v.drones, strict=True):
            assert abs(d.base_enu_m[0] - d0.base_enu_m[0]) <= BASE_JITTER_M + 1e-3
            assert abs(d.base_enu_m[1] - d0.base_enu_m[1]) <= BASE_JITTER_M + 1e-3
            assert d.base_enu_m[2] == d0.base_enu_m[2]
            ratio = d.battery_capacity_ah / d0.battery_capacity_ah
            assert 1 - PACK_JITTER_FRAC - 1e-3 <= ratio <= 1 + PACK_JITTER_FRAC + 1e-3
        for w0, w in zip(original.mission.waypoints, v.mission.waypoints, strict=True):
            assert w.waypoint_id == w0.waypoint_id
            assert math.hypot(w.pos_enu_m[0] - w0.pos_enu_m[0], w.pos_enu_m[1] - w0.pos_enu_m[1]) \
                <= WAYPOINT_JITTER_M * math.sqrt(2) + 1e-3
            for ob in v.obstacles:  # clearances kept as for generated waypoints
                assert math.dist(w.pos_enu_m, ob.center_enu_m) >= ob.radius_m + OBSTACLE_CLEARANCE_M
        assert v.obstacles == original.obstacles


def test_circle_keeps_its_circle_and_obstacle_and_moves_its_start() -> None:
    doc = _doc("circle-obstacle")
    original = scenario_from_dict(doc)
    starts = set()
    for seed in range(6):
        v = variant(doc, seed).scenario
        assert v.mission.kind is MissionKind.CIRCLE and v.obstacles == original.obstacles
        assert v.mission.circle is not None and original.mission.circle is not None
        assert v.mission.circle.center_enu_m == original.mission.circle.center_enu_m
        assert v.mission.circle.radius_m == original.mission.circle.radius_m
        starts.add(v.mission.circle.start_enu_m)
    assert len(starts) == 6


def test_seed_drives_generated_waypoints_and_faults() -> None:
    fleet = _doc("fleet-10x100")
    a, b = variant(fleet, 1, jitter=False).scenario, variant(fleet, 2, jitter=False).scenario
    assert a.mission.waypoints != b.mission.waypoints
    assert a.drones == b.drones == scenario_from_dict(fleet).drones  # no jitter: nothing else moves
    faults = _doc("faults-demo")
    faults.setdefault("faults", {})["seed"] = 99  # an explicit fault seed follows the variant's seed too
    assert variant(faults, 5, jitter=False).scenario.faults.seed == 5


def test_no_valid_variant_is_an_error_not_a_crash() -> None:
    doc = _doc("paper-multi")
    # paper-multi's pads are 4 m apart; with a 10 m separation (pads 11 m apart) no jitter of 1 m can succeed.
    doc["mission"]["separation_m"] = 10.0
    with pytest.raises(VariantError, match="no valid variant 3 of paper-multi"):
        variant(doc, 3)
    with pytest.raises(VariantError, match="non-negative"):
        variant(_doc("circle"), -1)
