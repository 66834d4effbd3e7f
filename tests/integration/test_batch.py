"""`skybid batch` end to end: real `skybid run` processes of circle-obstacle variants, locally in parallel, stopped
by SIGINT, and on a Dask distributed cluster that the test starts on loopback."""

from __future__ import annotations

import csv
import io
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge import batch
from bridge.batch_report import COLUMNS, parse_seeds, summary
from bridge.cli import main

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[2]


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows == [] or list(rows[0]) == list(COLUMNS)
    return rows


@pytest.mark.parametrize(("argv", "message"), [
    (["batch", "circle-obstacle", "--seeds", "5..2"], "empty seed range '5..2'"),
    (["batch", "circle-obstacle", "--seeds", "x"], "expected a seed range"),
    (["batch", "no-such-scenario", "--seeds", "1..2"], "unknown scenario 'no-such-scenario'"),
    (["batch", "circle-obstacle", "--seeds", "1..2", "-j", "0"], "-j/--jobs expects a whole number"),
    (["batch", "circle-obstacle", "--seeds", "1..2", "-j", "two"], "-j/--jobs expects a whole number"),
])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], message: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*argv, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("skybid batch: error: ") and message in err
    assert not (tmp_path / "b" / "runs").exists()  # nothing was flown


def test_two_seeds_in_parallel_rows_and_the_failing_seeds_replay(tmp_path: Path) -> None:
    """Seed 1 is circle-obstacle's variant 1; seed 2's variant is overridden with a 1 m collision radius (the
    barriers keep 0.2 m from the sphere for a point mass), a deterministic obstacle collision."""
    req = batch.BatchRequest("circle-obstacle", parse_seeds("1..2"), tmp_path, jobs=2)
    specs = batch.plan(req)
    assert [s.seed for s in specs] == [1, 2]
    failing = specs[1].toml.replace("collision_radius_m = 0.0", "collision_radius_m = 1.0")
    assert failing != specs[1].toml
    specs[1] = batch.RunSpec(2, failing, specs[1].scenario_file, specs[1].out_dir)
    progress = io.StringIO()  # not a tty: one plain line per finished run
    outcome = batch.run_batch(req, specs, stream=progress)
    assert not outcome.interrupted and outcome.total == 2
    by_seed = {r["seed"]: r for r in outcome.rows}
    assert by_seed[1]["status"] == "ok" and by_seed[1]["completed"] and by_seed[1]["replay"] == ""
    assert by_seed[1]["collisions"] == 0 and by_seed[1]["min_obstacle_clearance_m"] >= 0.2
    assert by_seed[2]["status"] == "FAILED" and by_seed[2]["collisions"] >= 1 and not by_seed[2]["completed"]
    assert by_seed[2]["replay"] == f"skybid run {tmp_path / 'variants' / 'circle-obstacle-seed2.toml'} --speed max"
    assert "collision_radius_m = 1.0" in (tmp_path / "variants" / "circle-obstacle-seed2.toml").read_text()
    # Both runs flew at once, each with its own folder (and so its own ports.json).
    for seed in (1, 2):
        result = json.loads((tmp_path / "runs" / f"seed{seed}" / "result.json").read_text())
        assert result["scenario"] == f"circle-obstacle-seed{seed}" and result["seed"] == seed
    ports = {(tmp_path / "runs" / f"seed{s}" / "ports.json").read_text() for s in (1, 2)}
    assert len(ports) == 2
    csv_rows = _csv_rows(tmp_path / "batch.csv")
    assert sorted(r["seed"] for r in csv_rows) == ["1", "2"]
    assert {r["seed"]: r["status"] for r in csv_rows} == {"1": "ok", "2": "FAILED"}
    doc = json.loads((tmp_path / "batch.json").read_text())
    assert [r["seed"] for r in doc["rows"]] == [1, 2] and doc["scenario"] == "circle-obstacle"
    assert len((tmp_path / "batch.jsonl").read_text().splitlines()) == 2
    text = summary(outcome.rows, total=outcome.total, wall_s=outcome.wall_s)
    assert f"  replay: {by_seed[2]['replay']}" in text.splitlines() and text.count("replay:") == 1
    lines = progress.getvalue().splitlines()
    assert any("2/2 runs  1 failed" in ln for ln in lines) and all("\r" not in ln for ln in lines)


def test_sigint_keeps_the_finished_runs(tmp_path: Path) -> None:
    out = tmp_path / "b"
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "batch", "circle-obstacle", "--seeds", "1..2",
                             "-j", "1", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        assert proc.stderr is not None
        # The progress goes to stderr, a line per finished run: wait for the first.
        while True:
            ready, _, _ = select.select([proc.stderr], [], [], 300.0)
            assert ready, "no run finished in 300 s"
            line = proc.stderr.readline()
            assert line, f"the batch ended early: {proc.wait()}"
            if "1/2 runs" in line:
                break
        # Seed 2 is starting; stop the batch once its launcher runs (it writes mesh.json after starting the
        # world), so that its stop is the launcher's clean one rather than a SIGTERM during Python's start-up.
        deadline = time.monotonic() + 120.0
        while not (out / "runs" / "seed2" / "mesh.json").exists():
            assert time.monotonic() < deadline, "seed 2 did not start"
            assert proc.poll() is None, "the batch ended early"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stdout
    rows = [json.loads(ln) for ln in (out / "batch.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == [1] and rows[0]["status"] == "ok"
    assert [r["seed"] for r in _csv_rows(out / "batch.csv")] == ["1"]
    assert [r["seed"] for r in json.loads((out / "batch.json").read_text())["rows"]] == [1]
    assert "runs 1/2 (interrupted" in stdout
    # Seed 2 was starting or flying: the batch stopped it with the launcher's clean stop, which leaves none of
    # its processes (world, onboard) behind.
    assert "skybid run: stopped" in (out / "runs" / "seed2" / "batch-run.log").read_text()
    assert _processes_mentioning(str(out)) == []


def _processes_mentioning(text: str) -> list[str]:
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # ended meanwhile
        if text in args and cmdline.parent.name != str(os.getpid()):
            found.append(args)
    return found


@pytest.mark.filterwarnings("ignore::DeprecationWarning", "ignore::ResourceWarning",
                            "ignore::pytest.PytestUnraisableExceptionWarning")
def test_runs_on_a_dask_cluster(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed", reason="pip install 'skybid[batch]' for --cluster")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  scheduler_port=0, dashboard_address=None, worker_dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        req = batch.BatchRequest("circle-obstacle", parse_seeds("3..4"), tmp_path, cluster=address)
        specs = batch.plan(req)
        # Seed 4's task fails on its worker before flying (a folder it cannot write): a FAILED row, no crash.
        specs[1] = batch.RunSpec(4, specs[1].toml, "/proc/no-such-dir/x.toml", str(tmp_path / "runs" / "seed4"))
        outcome = batch.run_batch(req, specs, stream=io.StringIO())
    assert not outcome.interrupted
    by_seed = {r["seed"]: r for r in outcome.rows}
    assert by_seed[3]["status"] == "ok" and by_seed[3]["completed"], by_seed[3]
    assert by_seed[3]["host"] and json.loads((tmp_path / "runs" / "seed3" / "result.json").read_text())["seed"] == 3
    assert by_seed[4]["status"] == "FAILED" and "Dask task error" in by_seed[4]["reason"]
    assert sorted(r["seed"] for r in _csv_rows(tmp_path / "batch.csv")) == ["3", "4"]
    assert [r["seed"] for r in json.loads((tmp_path / "batch.json").read_text())["rows"]] == [3, 4]
