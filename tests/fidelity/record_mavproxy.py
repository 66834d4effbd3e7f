"""Record what MAVProxy prints for the scripted session against the real autopilots, as fixtures (issue #16).

    nice -n 10 python -m tests.fidelity.record_mavproxy [--autopilot px4|arducopter|both] [--workdir DIR]

Writes tests/fidelity/fixtures/{arducopter,px4}_mavproxy.json: per step of ``mavproxy_scenario.scenario`` the
step and what MAVProxy printed (``observed``, compared by test_mavproxy_alike.py, and ``info``). ArduCopter runs
at ``--speedup 5`` (TCP 5760), PX4 SIH at 1x (udpin 14540); MAVProxy connects as soon as the link is up, so
the first steps meet a vehicle that is not ready. Runs as root: it re-runs itself in private namespaces
(tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from tests.fidelity import sitl
from tests.fidelity.mavproxy_scenario import run_scenario

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SPEEDUP = {"ardupilot": 5.0, "px4": 1.0}


def _record(run: sitl.RunningSitl, flavor: str, workdir: Path, conditions: str, path: Path) -> None:
    steps = run_scenario(run.url, flavor, 1, SPEEDUP[flavor], workdir / "mavproxy",
                         log=lambda line: print("  " + line, flush=True))
    doc = {"flavor": flavor, "conditions": conditions, "recorded": datetime.date.today().isoformat(),
           "steps": steps}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "arducopter", "both"), default="both")
    ap.add_argument("--workdir", type=Path, default=Path("/var/tmp/skybid-fidelity"))
    ap.add_argument("--out", type=Path, default=FIXTURES)
    args = ap.parse_args(argv)
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_mavproxy",
                                                sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    if args.autopilot in ("arducopter", "both"):
        print("ArduCopter:", flush=True)
        with sitl.arducopter(args.workdir, speedup=SPEEDUP["ardupilot"]) as run:
            _record(run, "ardupilot", args.workdir, "ArduCopter SITL --model + --speedup 5 --defaults copter.parm -w, "
                    "MAVProxy 1.8.75 on TCP 5760, connected at once", args.out / "arducopter_mavproxy.json")
    if args.autopilot in ("px4", "both"):
        print("PX4:", flush=True)
        with sitl.px4_sih(args.workdir, wait_for="mode: Onboard") as run:
            _record(run, "px4", args.workdir, "PX4 SIH sihsim_quadx 1x, fresh rootfs, MAVProxy 1.8.75 on udpin 14540",
                    args.out / "px4_mavproxy.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
