"""Record the real autopilots' response to the dynamics calibration sequence as fixtures (issue #16, deliverable 4).

    python -m tests.fidelity.record_dynamics [--autopilot px4|arducopter|both] [--workdir DIR]

Flies `tests.fidelity.dynamics.SEQUENCE` (tests/fidelity/dynamics_flight.py) against PX4 SIH (1x) and
ArduCopter SITL (``--model +``, speed-up 3) and writes tests/fidelity/fixtures/{px4,ardupilot}_dynamics.json:
the metrics (compared by test_dynamics_alike.py), the conditions and a 10 Hz summary of the trace. Runs as
root: it re-runs itself in private namespaces (see tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any

from tests.fidelity import sitl
from tests.fidelity.dynamics import Trace, metrics, summary
from tests.fidelity.dynamics_flight import fly
from tests.fidelity.mav import MavClient

FIXTURES = Path(__file__).resolve().parent / "fixtures"
FIXTURE_FILES = {"px4": "px4_dynamics.json", "ardupilot": "ardupilot_dynamics.json"}
ARDUCOPTER_SPEEDUP = 3.0


def document(trace: Trace, flavor: str, conditions: str, airframe: str) -> dict[str, Any]:
    return {"flavor": flavor, "conditions": conditions, "airframe": airframe,
            "recorded": datetime.date.today().isoformat(), "metrics": metrics(trace),
            "phase_start_ms": trace.phase_start_ms, "disarmed_ms": trace.disarmed_ms,
            "ground_down_m": round(trace.ground_down_m, 3),
            "trace_columns": ["t_ms", "phase", "x", "y", "z", "vx", "vy", "vz"], "trace": summary(trace)}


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
    args = ap.parse_args(argv)
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_dynamics",
                                                sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    if args.autopilot in ("px4", "both"):
        print("PX4:", flush=True)
        with sitl.px4_sih(args.workdir) as run:
            trace = _fly(run, "px4")
        doc = document(trace, "px4", "PX4 1.17-dev SIH sihsim_quadx 1x, fresh rootfs, udpin 14540",
                       "SIH defaults: SIH_MASS 1 kg, SIH_T_MAX 5 N x 4, SIH_KDV 1 N/(m/s), SIH_L_ROLL 0.2 m, "
                       "SIH_IXX/IYY/IZZ 0.025/0.025/0.03 kg m2, SIH_T_TAU 0.05 s")
        write_fixture(doc, args.out / FIXTURE_FILES["px4"])
        print(json.dumps(doc["metrics"], indent=1), flush=True)
    if args.autopilot in ("arducopter", "both"):
        print("ArduCopter:", flush=True)
        with sitl.arducopter(args.workdir, speedup=ARDUCOPTER_SPEEDUP) as run:
            trace = _fly(run, "ardupilot")
        doc = document(trace, "ardupilot", f"ArduCopter V4.7.0-dev SITL --model + --speedup {ARDUCOPTER_SPEEDUP:g} "
                                           "--defaults copter.parm -w, TCP 5760",
                       "SITL built-in multicopter frame '+': mass 3 kg, hover throttle 0.39, momentum drag 0.2 and "
                       "body drag fitted to 15.08 m/s at 45 deg")
        write_fixture(doc, args.out / FIXTURE_FILES["ardupilot"])
        print(json.dumps(doc["metrics"], indent=1), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
