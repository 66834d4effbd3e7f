"""What `skybid batch` reports (bridge/batch_report.py): seed ranges, rows, progress, summary, replay lines."""

from __future__ import annotations

import shlex
from typing import Any

import pytest

from bridge.batch_report import (
    COLUMNS,
    SeedRangeError,
    make_row,
    parse_seeds,
    progress_line,
    replay_command,
    summary,
)


@pytest.mark.parametrize(("text", "seeds"), [("1..3", range(1, 4)), ("7", range(7, 8)), (" 0 .. 0 ", range(0, 1)),
                                             ("10..12", range(10, 13))])
def test_seed_ranges(text: str, seeds: range) -> None:
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(("text", "message"), [
    ("3..1", "empty seed range"), ("a..b", "expected a seed range"), ("-1..2", "expected a seed range"),
    ("1..", "expected a seed range"), ("", "expected a seed range"), ("1-5", "expected a seed range"),
    ("0..100000", "at most 100000"), (f"{2**63}", "too large")])
def test_bad_seed_ranges_say_why(text: str, message: str) -> None:
    with pytest.raises(SeedRangeError, match=message):
        parse_seeds(text)


def _result(**over: Any) -> dict[str, Any]:
    r = {"completed": True, "collisions": 0, "depleted": 0, "all_landed_s": 80.5, "min_separation_m": 3.2,
         "min_obstacle_clearance_m": 1.4, "real_time_factor": 12.0, "sim_time_s": 85.0, "waypoints": []}
    return r | over


def test_rows_pass_and_fail_with_a_reason_and_a_replay_command() -> None:
    ok = make_row(1, _result(), exit_code=0, wall_s=7.04, scenario_file="/b/v/x-seed1.toml", out_dir="/b/r/1")
    assert ok["status"] == "ok" and ok["reason"] == "" and ok["replay"] == "" and ok["makespan_s"] == 80.5
    assert set(ok) == set(COLUMNS)
    bad = make_row(2, _result(completed=False, collisions=2), exit_code=1, wall_s=9.0,
                   scenario_file="/b/my dir/x-seed2.toml", out_dir="/b/r/2")
    assert bad["status"] == "FAILED" and "2 collision(s)" in bad["reason"] and "not completed" in bad["reason"]
    assert shlex.split(bad["replay"]) == ["skybid", "run", "/b/my dir/x-seed2.toml", "--speed", "max"]
    none = make_row(3, None, exit_code=-9, wall_s=1.0, scenario_file="f.toml", out_dir="o")
    assert none["status"] == "FAILED" and "no result.json" in none["reason"] and not none["completed"]
    # A circle has no landing time: its makespan is the flown time.
    circle = make_row(4, {"completed": True, "collisions": 0, "depleted": 0, "mission_completed": True,
                          "sim_time_s": 54.0, "real_time_factor": 9.0}, exit_code=0, wall_s=6.0,
                      scenario_file="c.toml", out_dir="o")
    assert circle["makespan_s"] == 54.0 and circle["status"] == "ok"


def test_summary_lists_totals_and_each_failure_with_its_replay() -> None:
    rows = [make_row(s, _result(real_time_factor=10.0 + s), exit_code=0, wall_s=5.0, scenario_file=f"v{s}.toml",
                     out_dir=f"r{s}") for s in (3, 1)]
    rows.append(make_row(2, _result(depleted=1, completed=False, min_separation_m=0.8), exit_code=1, wall_s=5.0,
                         scenario_file="v2.toml", out_dir="r2"))
    text = summary(rows, total=4, wall_s=36.0, interrupted=True)
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["seed", "status", "completed"]
    assert [ln.split()[0] for ln in lines[1:4]] == ["1", "2", "3"]  # by seed
    assert "runs 3/4 (interrupted" in text and "completed 2, failed 1" in text and "depletions 1" in text
    assert "closest approach: drones 0.80 m, obstacles 1.40 m" in text
    assert "300 missions/hour" in text  # 3 runs in 36 s
    assert "FAILED seed 2: 1 depleted battery(ies), mission not completed" in text
    assert "  replay: skybid run v2.toml --speed max" in lines
    assert text.count("replay:") == 1


def test_long_batches_show_only_the_failures_in_the_table() -> None:
    rows = [make_row(s, _result(completed=s != 7), exit_code=0, wall_s=1.0, scenario_file=f"v{s}.toml",
                     out_dir="o") for s in range(60)]
    text = summary(rows, total=60, wall_s=60.0)
    assert "(59 passing runs not shown" in text
    assert [ln.split()[0] for ln in text.splitlines()[1:2]] == ["7"]


def test_progress_line_is_plain_text() -> None:
    line = progress_line(8, 3, 1, 2, 41.0, width=16)
    assert line == "[######..........] 3/8 runs  1 failed  2 running  41 s  ETA 68 s"
    assert progress_line(2, 2, 0, 0, 10.0, width=4) == "[####] 2/2 runs  0 failed  0 running  10 s"
    assert replay_command("a.toml") == "skybid run a.toml --speed max"
