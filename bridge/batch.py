"""``skybid batch``: fly many seeded variants of a scenario, each a real ``skybid run`` process in lockstep
(adapter: processes, threads, signals, files, Dask).

Variant ``s`` is `bridge.variants.variant` of the scenario; it is written to ``OUT/variants/NAME-seedS.toml``
and flown with ``skybid run FILE --out OUT/runs/seedS --speed max --quiet`` (every run picks its own free
ports, so runs never meet). Up to ``jobs`` runs fly at once on this machine, or every run goes to an existing
Dask distributed cluster (``cluster``), one task per run, each task starting its own ``skybid run`` process on
its worker. Each finished run's row is appended at once to ``OUT/batch.jsonl`` and ``OUT/batch.csv`` and
``OUT/batch.json`` is rewritten, so a batch stopped by SIGINT/SIGTERM (or killed) keeps every finished run;
runs still flying are stopped (their partial result.json stays in their folder, their row is not written).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

from bridge import batch_report
from bridge.variants import variant
from skybid.scenario_files import load_scenario

STOP_GRACE_S = 30.0  # a stopped run's launcher stops its processes and writes result.json; then SIGKILL


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run of a batch: everything a (possibly remote) worker needs, as plain data."""

    seed: int
    toml: str  # the variant's scenario text
    scenario_file: str  # where it is written (on the machine that flies it) and what the replay command names
    out_dir: str  # the run's folder


@dataclass(frozen=True, slots=True)
class BatchRequest:
    scenario_ref: str
    seeds: range
    out: Path
    jobs: int = 1
    jitter: bool = True
    cluster: str | None = None  # a Dask scheduler address: run there instead of locally


@dataclass(frozen=True, slots=True)
class BatchOutcome:
    rows: tuple[dict[str, Any], ...]
    total: int
    wall_s: float
    interrupted: bool

    @property
    def failed(self) -> int:
        return sum(1 for r in self.rows if r["status"] != "ok")


def plan(req: BatchRequest) -> list[RunSpec]:
    """The batch's runs; raises `skybid.scenario.ScenarioError` / `bridge.variants.VariantError` on bad input.
    Writes every variant under ``OUT/variants`` (the replay commands name these files)."""
    scenario = load_scenario(req.scenario_ref)
    doc = tomllib.loads(Path(scenario.source).read_text())
    out = req.out.resolve()
    (out / "variants").mkdir(parents=True, exist_ok=True)
    specs = []
    for seed in req.seeds:
        v = variant(doc, seed, jitter=req.jitter, source=scenario.source)
        path = out / "variants" / f"{v.name}.toml"
        path.write_text(v.toml)
        specs.append(RunSpec(seed, v.toml, str(path), str(out / "runs" / f"seed{seed}")))
    return specs


def fly(spec: RunSpec, on_start: Callable[[subprocess.Popen[bytes]], None] | None = None) -> dict[str, Any]:
    """Fly one run with a ``skybid run`` process and return its row (on whatever machine calls this)."""
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario_file = Path(spec.scenario_file)
    scenario_file.parent.mkdir(parents=True, exist_ok=True)
    if not scenario_file.exists() or scenario_file.read_text() != spec.toml:
        scenario_file.write_text(spec.toml)  # a worker without the batch's filesystem
    (out / "result.json").unlink(missing_ok=True)  # a reused folder must not hand us an earlier result
    cmd = [sys.executable, "-m", "bridge.cli", "run", str(scenario_file), "--out", str(out), "--speed", "max",
           "--quiet"]
    wall0 = time.monotonic()
    with open(out / "batch-run.log", "wb") as log:
        # A session of its own: a terminal's Ctrl-C reaches the batch only, which then stops the run with
        # SIGTERM (the launcher's clean stop) and can kill the run's whole process group if it hangs.
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if on_start is not None:
            on_start(proc)
        code = proc.wait()
    wall_s = time.monotonic() - wall0
    result_file = out / "result.json"
    result = json.loads(result_file.read_text()) if result_file.exists() else None
    return batch_report.make_row(spec.seed, result, exit_code=code, wall_s=wall_s, scenario_file=str(scenario_file),
                                 out_dir=str(out), host=platform.node())


def run_on_worker(spec: RunSpec) -> dict[str, Any]:
    """The Dask task: one run on the worker that executes it."""
    return fly(spec)


def stop_run(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (the launcher stops its children and keeps result.json), SIGKILL of the group if it hangs."""
    if proc.poll() is not None:
        return
    try:
        proc.terminate()
        proc.wait(STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


class Recorder:
    """Every finished row to batch.jsonl and batch.csv at once, and batch.json rewritten (atomically)."""

    def __init__(self, out: Path, header: dict[str, Any]) -> None:
        self.out = out
        self.header = header
        self.rows: list[dict[str, Any]] = []
        for name in ("batch.jsonl", "batch.csv", "batch.json"):
            (out / name).unlink(missing_ok=True)
        with open(out / "batch.csv", "w", newline="") as f:
            csv.writer(f).writerow(batch_report.COLUMNS)
        self._write_json()

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        with open(self.out / "batch.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
        with open(self.out / "batch.csv", "a", newline="") as f:
            csv.writer(f).writerow(["" if row.get(k) is None else row.get(k) for k in batch_report.COLUMNS])
        self._write_json()

    def _write_json(self) -> None:
        tmp = self.out / "batch.json.tmp"
        rows = sorted(self.rows, key=lambda r: int(r["seed"]))
        tmp.write_text(json.dumps({**self.header, "rows": rows}, indent=2))
        tmp.replace(self.out / "batch.json")


class Progress:
    """One line: rewritten in place on a terminal, a new line per finished run otherwise (logs, CI)."""

    def __init__(self, total: int, stream: TextIO) -> None:
        self.total, self.stream = total, stream
        self.tty = stream.isatty()
        self.t0 = time.monotonic()
        self.done = self.failed = self.running = 0
        self._width = 0

    def update(self, note: str = "", *, final: bool = False) -> None:
        line = batch_report.progress_line(self.total, self.done, self.failed, self.running,
                                          time.monotonic() - self.t0) + (f"  {note}" if note else "")
        if self.tty:
            self.stream.write("\r" + line.ljust(self._width) + ("\n" if final else ""))
            self._width = len(line)
        elif note or final:
            self.stream.write(line + "\n")
        self.stream.flush()


class _Stopper:
    """SIGINT/SIGTERM stop the batch: no new runs start, running ones are stopped."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._procs: set[subprocess.Popen[bytes]] = set()
        self._lock = threading.Lock()
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _Stopper:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.event.set()
        with self._lock:
            procs = list(self._procs)
        for p in procs:  # in threads: the handler must return at once, and stopping takes seconds
            threading.Thread(target=stop_run, args=(p,), daemon=True).start()

    def started(self, proc: subprocess.Popen[bytes]) -> None:
        with self._lock:
            self._procs.add(proc)
        if self.event.is_set():
            threading.Thread(target=stop_run, args=(proc,), daemon=True).start()


def _local(specs: Sequence[RunSpec], jobs: int, stopper: _Stopper, progress: Progress,
           on_row: Callable[[dict[str, Any]], None]) -> None:
    lock = threading.Lock()

    def task(spec: RunSpec) -> dict[str, Any] | None:
        if stopper.event.is_set():
            return None
        with lock:
            progress.running += 1
        try:
            row = fly(spec, on_start=stopper.started)
        finally:
            with lock:
                progress.running -= 1
        # A run stopped by us has not finished: no row (its partial result.json stays in its folder).
        return None if stopper.event.is_set() and row["exit_code"] not in (0, 1) else row

    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="skybid-batch") as pool:
        pending: set[Future[dict[str, Any] | None]] = {pool.submit(task, s) for s in specs}
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for fut in done:
                row = fut.result()
                if row is not None:
                    on_row(row)
            progress.update()


def _cluster(address: str, specs: Sequence[RunSpec], stopper: _Stopper, progress: Progress,
             on_row: Callable[[dict[str, Any]], None]) -> None:
    from distributed import Client  # the optional `batch` extra

    with Client(address, timeout="30s") as client:  # type: ignore[no-untyped-call]
        spec_of = {client.submit(run_on_worker, s, key=f"skybid-batch-{Path(s.scenario_file).stem}-{os.getpid()}",
                                 pure=False): s for s in specs}
        pending = set(spec_of)
        progress.running = min(len(pending), sum(client.nthreads().values()) or 1)
        while pending and not stopper.event.is_set():
            for fut in [f for f in pending if f.done()]:
                pending.discard(fut)
                spec = spec_of[fut]
                if fut.status == "finished":
                    on_row(fut.result())
                else:  # the task itself failed (a worker lost, skybid not importable there, ...)
                    row = batch_report.make_row(spec.seed, None, exit_code=-1, wall_s=0.0,
                                                scenario_file=spec.scenario_file, out_dir=spec.out_dir)
                    row["reason"] = f"Dask task {fut.status}: {fut.exception()!r}"[:500]
                    on_row(row)
            progress.running = min(len(pending), progress.running)
            progress.update()
            stopper.event.wait(0.25)
        if pending:  # stopped: tasks already running finish on their workers, their rows are not written
            client.cancel(list(pending))


def run_batch(req: BatchRequest, specs: Sequence[RunSpec], stream: TextIO = sys.stderr) -> BatchOutcome:
    out = req.out.resolve()
    header = {"scenario": req.scenario_ref, "seeds": f"{req.seeds.start}..{req.seeds.stop - 1}",
              "jobs": req.jobs, "jitter": req.jitter, "cluster": req.cluster, "host": platform.node(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "runs": [asdict(s) | {"toml": None} for s in specs]}
    recorder = Recorder(out, header)
    progress = Progress(len(specs), stream)
    t0 = time.monotonic()

    def on_row(row: dict[str, Any]) -> None:
        recorder.add(row)
        progress.done += 1
        progress.failed += row["status"] != "ok"
        progress.update(f"seed {row['seed']} {row['status']}")

    progress.update()
    with _Stopper() as stopper:
        if req.cluster:
            _cluster(req.cluster, specs, stopper, progress, on_row)
        else:
            _local(specs, req.jobs, stopper, progress, on_row)
        interrupted = stopper.event.is_set()
    progress.update(final=True)
    return BatchOutcome(tuple(recorder.rows), len(specs), time.monotonic() - t0, interrupted)


def read_rows(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """Rows of batch.jsonl files (a line cut by a kill is skipped)."""
    rows = []
    for path in paths:
        for line in path.read_text().splitlines() if path.exists() else []:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows
