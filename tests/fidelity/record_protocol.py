"""Record the real autopilots' answers to the raw-pymavlink protocol scenario as fixtures (issue #16).

    python -m tests.fidelity.record_protocol [--autopilot px4|arducopter|both] [--workdir DIR]

Writes tests/fidelity/fixtures/{arducopter,px4}_protocol.json: per step of ``protocol_scenario.scenario``, the
step itself and the real autopilot's outcome (``observed``, compared by test_protocol_alike.py, and ``info``).
ArduCopter runs at ``--speedup 5`` (answers stay immediate, rates are in vehicle time), PX4 SIH at 1x; both
are connected as soon as their MAVLink link is up, so the first phase meets a vehicle that is not ready.
Runs as root: it re-runs itself in private namespaces (see tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path
from typing import Any

from tests.fidelity import sitl
from tests.fidelity.mav import MavClient
from tests.fidelity.protocol_scenario import run_scenario

FIXTURES = Path(__file__).resolve().parent / "fixtures"


def _record(run: sitl.RunningSitl, flavor: str, conditions: str) -> dict[str, Any]:
    c = MavClient(run.url)
    try:
        steps = run_scenario(c, flavor, log=lambda line: print("  " + line, flush=True))
    finally:
        c.close()
    version = next((s["info"].get("flight_sw_version") for s in steps if s["step"]["id"] == "autopilot_version"),
                   None)
    return {"autopilot": run.autopilot, "flavor": flavor, "flight_sw_version": version, "conditions": conditions,
            "recorded": datetime.date.today().isoformat(), "unknown_message_ids": sorted(c.unknown_ids),
            "steps": steps}


def write_fixture(doc: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, sort_keys=False) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "arducopter", "both"), default="both")
    ap.add_argument("--workdir", type=Path, default=Path("/var/tmp/skybid-fidelity"))
    ap.add_argument("--out", type=Path, default=FIXTURES)
    args = ap.parse_args(argv)
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_protocol",
                                                sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    if args.autopilot in ("arducopter", "both"):
        print("ArduCopter:", flush=True)
        with sitl.arducopter(args.workdir, speedup=5.0) as run:
            doc = _record(run, "ardupilot", "ArduCopter SITL --model + --speedup 5 --defaults copter.parm -w, "
                                            "TCP 5760, connected at once")
        write_fixture(doc, args.out / "arducopter_protocol.json")
    if args.autopilot in ("px4", "both"):
        print("PX4:", flush=True)
        with sitl.px4_sih(args.workdir, wait_for="mode: Onboard") as run:
            doc = _record(run, "px4", "PX4 SIH sihsim_quadx 1x, fresh rootfs, udpin 14540, connected at the "
                                      "first heartbeat")
        write_fixture(doc, args.out / "px4_protocol.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
