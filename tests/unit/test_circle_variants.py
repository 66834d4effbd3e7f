"""The seeded S1/S2 variant family (bridge/circle_variants.py): pure, in range, valid scenario files."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from bridge.circle_variants import misses, scenario_toml, variant
from skybid.scenario import MissionKind
from skybid.scenario_files import load_scenario

SEEDS = range(40)


@pytest.mark.parametrize("with_obstacle", [False, True])
def test_variants_are_a_pure_function_of_the_seed(with_obstacle: bool) -> None:
    assert [variant(s, with_obstacle) for s in SEEDS] == [variant(s, with_obstacle) for s in SEEDS]
    assert len({variant(s, with_obstacle) for s in SEEDS}) == len(SEEDS)


@pytest.mark.parametrize("with_obstacle", [False, True])
def test_variants_stay_in_the_family(with_obstacle: bool) -> None:
    for s in SEEDS:
        v = variant(s, with_obstacle)
        assert 3.0 <= v.radius_m <= 6.0 and 12.0 <= v.period_s <= 24.0 and 5.0 <= v.center_enu_m[2] <= 12.0
        p0 = (v.center_enu_m[0] + v.radius_m, v.center_enu_m[1], v.center_enu_m[2])
        assert math.dist(v.start_enu_m, p0) <= 7.0 + 1e-2
        assert v.base_enu_m[:2] == v.start_enu_m[:2] and v.start_enu_m[2] - v.base_enu_m[2] >= 2.5
        if with_obstacle:
            assert v.obstacle_center_enu_m is not None and v.obstacle_time_s is not None
            assert 0.3 <= v.obstacle_radius_m <= 0.6 and 0.2 <= v.margin_m <= 0.3
            c = v.obstacle_center_enu_m
            assert math.dist(c[:2], v.center_enu_m[:2]) == pytest.approx(v.radius_m, abs=2e-3)
            assert c[2] == v.center_enu_m[2] and v.obstacle_time_s >= 10.0
            assert math.dist(v.start_enu_m, c) > v.obstacle_radius_m + 1.0
        else:
            assert v.obstacle_center_enu_m is None


@pytest.mark.parametrize("with_obstacle", [False, True])
def test_variants_are_valid_scenario_files(tmp_path: Path, with_obstacle: bool) -> None:
    for s in range(8):
        v = variant(s, with_obstacle)
        path = tmp_path / f"{v.name}.toml"
        path.write_text(scenario_toml(v))
        sc = load_scenario(path)
        assert sc.mission.kind is MissionKind.CIRCLE and sc.mission.circle is not None
        assert sc.mission.circle.radius_m == v.radius_m and sc.mission.circle.start_enu_m == v.start_enu_m
        assert sc.drones[0].base_enu_m == v.base_enu_m
        assert len(sc.obstacles) == (1 if with_obstacle else 0)
        assert sc.mission.safety_margin_m == v.margin_m


def test_misses_names_each_target() -> None:
    v1 = variant(0, False)
    t = [k * 0.1 for k in range(181)]
    good = [max(0.005, 1.0 - x / 5.0) for x in t]
    assert misses(v1, {"completed": True}, t, good) == []
    late = [max(0.005, 1.0 - x / 9.0) for x in t]
    assert any("first below" in m for m in misses(v1, {"completed": True}, t, late))
    bump = [0.05 if 12.0 < x < 12.5 else e for x, e in zip(t, good, strict=True)]
    assert any("max error" in m for m in misses(v1, {"completed": True}, t, bump))
    v2 = variant(0, True)
    ok2 = {"completed": True, "min_obstacle_clearance_m": 0.3, "avoidance_duration_s": 2.5, "collisions": 0}
    assert misses(v2, ok2, t, good) == []
    assert any("clearance" in m for m in misses(v2, {**ok2, "min_obstacle_clearance_m": 0.1}, t, good))
    assert any("back below" in m for m in misses(v2, {**ok2, "avoidance_duration_s": None}, t, good))
