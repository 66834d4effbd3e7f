"""The paper's control scenarios end to end: `skybid run` starts a lockstep world and an onboard process that
talk MAVLink over loopback UDP; the result must meet the issue's targets, in both autopilot flavours."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.launcher import RunRequest, run
from bridge.resultcheck import inconsistencies
from skybid.scenario import ControllerKind

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
async def test_circle_obstacle_clbf_meets_targets(tmp_path: Path, flavor: str) -> None:
    result = await run(RunRequest("circle-obstacle", ControllerKind.CLBF, out_dir=tmp_path, quiet=True,
                                  flavor=flavor))
    assert result["completed"], result
    assert result["collisions"] == 0
    assert inconsistencies(result) == []
    # S2 targets: clearance >= 0.2 m (never negative), back on track within 3 s.
    assert result["min_obstacle_clearance_m"] >= 0.2
    assert result["avoidance_duration_s"] is not None and result["avoidance_duration_s"] <= 3.0
    # It converges from the 7.07 m start well within 8 s (first below 2 cm) before meeting the sphere.
    assert result["first_below_s"]["0.02"] < 8.0
    for name in ("result.json", "certificates.csv", "trajectory_3d.png", "trajectory_top.png", "tracking_error.png",
                 "obstacle_distance.png", "lyapunov.png", "vehicle1.tlog"):
        assert list(tmp_path.rglob(name)), f"missing {name}"
    assert json.loads((tmp_path / "result.json").read_text())["scenario"] == "circle-obstacle"


async def test_circle_s1_converges_and_tracks(tmp_path: Path) -> None:
    result = await run(RunRequest("circle", ControllerKind.CLBF, out_dir=tmp_path, quiet=True))
    assert result["completed"], result
    assert inconsistencies(result) == []
    assert result["convergence_time_s"] < 8.0
    assert result["tracking_rmse_m"] < 0.01


@pytest.mark.slow  # (default suite time; `-m slow` runs it)
async def test_pid_bf_recovers_slower_than_clbf(tmp_path: Path) -> None:
    clbf = await run(RunRequest("circle-obstacle", ControllerKind.CLBF, out_dir=tmp_path / "clbf", quiet=True))
    pid = await run(RunRequest("circle-obstacle", ControllerKind.PID_BF, out_dir=tmp_path / "pid", quiet=True))
    assert clbf["completed"] and pid["completed"]
    assert pid["min_obstacle_clearance_m"] >= 0.0
    assert pid["avoidance_duration_s"] > clbf["avoidance_duration_s"] + 0.5


def test_tlog_is_readable_by_mavlogdump(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "circle", "--out", str(tmp_path), "--quiet"],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "LOCAL_POSITION_NED",
                           str(tmp_path / "vehicle1.tlog")], capture_output=True, text=True, timeout=120)
    lines = [line for line in dump.stdout.splitlines() if "LOCAL_POSITION_NED" in line]
    assert len(lines) > 1000, dump.stdout[-500:] + dump.stderr[-500:]


def test_run_bad_scenario_is_a_clear_error(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "no-such-scenario"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "unknown scenario 'no-such-scenario'" in proc.stderr, proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[[drones]]\nid = 1\nbase = [0, 0, 0]\n[mission]\nkind = "waypoints"\nwaypoints = '
                   '[{ id = 1, position = [5, 5, -1] }]\n')
    proc = subprocess.run([sys.executable, "-m", "bridge.cli", "run", str(bad)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "below ground" in proc.stderr and str(bad) in proc.stderr, proc.stderr
