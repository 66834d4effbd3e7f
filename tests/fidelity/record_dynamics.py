"""Record the real autopilots' response to the dynamics calibration sequence as fixtures (issue #16, deliverable 4).

    python -m tests.fidelity.record_dynamics [--autopilot px4|arducopter|both] [--workdir DIR]

Flies `tests.fidelity.dynamics.SEQUENCE` (tests/fidelity/dynamics_flight.py) ``--runs`` times (default 3, each
from a fresh boot: PX4's simulated GPS noise makes single flights differ) against PX4 SIH (1x) and ArduCopter
SITL (``--model +``, speed-up 3) and writes tests/fidelity/fixtures/{px4,ardupilot}_dynamics.json:
the mean metrics over the flights (compared by test_dynamics_alike.py), each flight's and their spread, the
conditions and a 10 Hz summary of the first flight, and the flights' whole 50 Hz traces beside it
(``*_dynamics_trace.json.gz``, so a changed metric needs no new flight: ``--refresh``). Runs as
root: it re-runs itself in private namespaces (see tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import datetime
import gzip
import json
import sys
from pathlib import Path
from typing import Any

from tests.fidelity import sitl
from tests.fidelity.dynamics import (
    Trace,
    mean_metrics,
    metrics,
    sequence_as_json,
    spread_metrics,
    summary,
    trace_from_json,
    trace_to_json,
)
from tests.fidelity.dynamics_flight import fly
from tests.fidelity.mav import MavClient

FIXTURES = Path(__file__).resolve().parent / "fixtures"
FIXTURE_FILES = {"px4": "px4_dynamics.json", "ardupilot": "ardupilot_dynamics.json"}
TRACE_FILES = {"px4": "px4_dynamics_trace.json.gz", "ardupilot": "ardupilot_dynamics_trace.json.gz"}
ARDUCOPTER_SPEEDUP = 3.0


def document(traces: list[Trace], flavor: str, conditions: str, airframe: str) -> dict[str, Any]:
    """The fixture: the mean metrics over the flights (compared), each flight's and their spread (how alike the
    real autopilot is to itself), and a 10 Hz summary of the first flight."""
    runs = [metrics(t) for t in traces]
    first = traces[0]
    return {"flavor": flavor, "conditions": conditions, "airframe": airframe,
            "recorded": datetime.date.today().isoformat(), "sequence": sequence_as_json(),
            "metrics": mean_metrics(runs), "spread": spread_metrics(runs), "runs": runs,
            "phase_start_ms": first.phase_start_ms, "disarmed_ms": first.disarmed_ms,
            "ground_down_m": round(first.ground_down_m, 3),
            "trace_columns": ["t_ms", "phase", "x", "y", "z", "vx", "vy", "vz"], "trace": summary(first)}


def write_traces(traces: list[Trace], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump([trace_to_json(t) for t in traces], f, separators=(",", ":"))


def read_traces(path: Path) -> list[Trace]:
    with gzip.open(path, "rt") as f:
        return [trace_from_json(doc) for doc in json.load(f)]


def recorded_metrics(path: Path) -> dict[str, float | None]:
    """The mean metrics of the flights in a trace file (what a fixture's ``metrics`` are)."""
    return mean_metrics([metrics(t) for t in read_traces(path)])


def refresh(out: Path, flavor: str) -> None:
    """Rewrite a fixture's metrics, spread and runs from its trace file, keeping what was recorded with it."""
    old = json.loads((out / FIXTURE_FILES[flavor]).read_text())
    doc = document(read_traces(out / TRACE_FILES[flavor]), flavor, old["conditions"], old["airframe"])
    doc["recorded"] = old["recorded"]
    write_fixture(doc, out / FIXTURE_FILES[flavor])


def write_fixture(doc: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = json.dumps({k: v for k, v in doc.items() if k != "trace"}, indent=1)[:-2]
    rows = ",\n  ".join(json.dumps(r) for r in doc["trace"])
    path.write_text(f'{lines},\n "trace": [\n  {rows}\n ]\n}}\n')


def _fly(run: sitl.RunningSitl, flavor: str) -> Trace:
    c = MavClient(run.url)
    try:
        return fly(c, flavor, log=lambda line: print(line, flush=True))
    finally:
        c.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "arducopter", "both"), default="both")
    ap.add_argument("--workdir", type=Path, default=Path("/var/tmp/skybid-fidelity"))
    ap.add_argument("--out", type=Path, default=FIXTURES)
    ap.add_argument("--runs", type=int, default=3, help="flights per autopilot, each from a fresh boot (default 3)")
    ap.add_argument("--refresh", action="store_true",
                    help="no flight: recompute the fixtures' metrics from their recorded traces (a metric changed)")
    args = ap.parse_args(argv)
    if args.refresh:
        for flavor in FIXTURE_FILES:
            refresh(args.out, flavor)
        return 0
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_dynamics",
                                                sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    if args.autopilot in ("px4", "both"):
        print("PX4:", flush=True)
        traces = []
        for i in range(args.runs):
            print(f" flight {i + 1}/{args.runs}", flush=True)
            with sitl.px4_sih(args.workdir) as run:
                traces.append(_fly(run, "px4"))
        doc = document(traces, "px4", "PX4 1.17-dev SIH sihsim_quadx 1x, fresh rootfs, udpin 14540",
                       "SIH defaults: SIH_MASS 1 kg, SIH_T_MAX 5 N x 4, SIH_KDV 1 N/(m/s), SIH_L_ROLL 0.2 m, "
                       "SIH_IXX/IYY/IZZ 0.025/0.025/0.03 kg m2, SIH_T_TAU 0.05 s")
        write_fixture(doc, args.out / FIXTURE_FILES["px4"])
        write_traces(traces, args.out / TRACE_FILES["px4"])
        print(json.dumps({k: (v, doc["spread"][k]) for k, v in doc["metrics"].items()}), flush=True)
    if args.autopilot in ("arducopter", "both"):
        print("ArduCopter:", flush=True)
        traces = []
        for i in range(args.runs):
            print(f" flight {i + 1}/{args.runs}", flush=True)
            with sitl.arducopter(args.workdir, speedup=ARDUCOPTER_SPEEDUP) as run:
                traces.append(_fly(run, "ardupilot"))
        doc = document(traces, "ardupilot", f"ArduCopter V4.7.0-dev SITL --model + --speedup {ARDUCOPTER_SPEEDUP:g} "
                                           "--defaults copter.parm -w, TCP 5760",
                       "SITL built-in multicopter frame '+': mass 3 kg, hover throttle 0.39, momentum drag 0.2 and "
                       "body drag fitted to 15.08 m/s at 45 deg")
        write_fixture(doc, args.out / FIXTURE_FILES["ardupilot"])
        write_traces(traces, args.out / TRACE_FILES["ardupilot"])
        print(json.dumps({k: (v, doc["spread"][k]) for k, v in doc["metrics"].items()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
