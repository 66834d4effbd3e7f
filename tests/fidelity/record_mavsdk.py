"""Record the real autopilots' answers to the MAVSDK scenario as fixtures (issue #16).

    nice -n 10 python -m tests.fidelity.record_mavsdk [--autopilot px4|arducopter|both] [--workdir DIR]

Writes tests/fidelity/fixtures/{arducopter,px4}_mavsdk.json: per step of ``mavsdk_scenario.STEPS`` the real
autopilot's outcome (``observed``, compared by test_mavsdk_alike.py, and ``info``). ArduCopter runs at
``--speedup 5``, PX4 SIH at 1x. Runs as root: it re-runs itself in private namespaces (tests/fidelity/sitl.py).
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import sys
from pathlib import Path

from tests.fidelity import sitl
from tests.fidelity.mavsdk_scenario import connect, run_scenario

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SPEEDUP = {"ardupilot": 5.0, "px4": 1.0}


async def _record(url: str, flavor: str, conditions: str, path: Path) -> None:
    m, drone = await connect(url, flavor)
    try:
        steps = await run_scenario(drone, flavor, SPEEDUP[flavor], log=lambda line: print("  " + line, flush=True))
        doc = {"flavor": flavor, "conditions": conditions, "recorded": datetime.date.today().isoformat(),
               "steps": steps}
        path.write_text(json.dumps(doc, indent=1) + "\n")  # before MAVSDK's teardown, which may abort
    finally:
        m.destroy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("px4", "arducopter", "both"), default="both")
    ap.add_argument("--workdir", type=Path, default=Path("/var/tmp/skybid-fidelity"))
    ap.add_argument("--out", type=Path, default=FIXTURES)
    args = ap.parse_args(argv)
    sitl.outside_tmp(args.workdir, args.out)
    if not sitl.in_private_namespace():
        return sitl.reexec_in_private_namespace("tests.fidelity.record_mavsdk", sys.argv[1:] if argv is None else argv)
    sitl.setup_private_namespace()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.autopilot in ("arducopter", "both"):
        print("ArduCopter:", flush=True)
        with sitl.arducopter(args.workdir, speedup=SPEEDUP["ardupilot"]):
            asyncio.run(_record("tcpout://127.0.0.1:5760", "ardupilot",
                                "ArduCopter SITL --model + --speedup 5 --defaults copter.parm -w, MAVSDK 4.1 over "
                                "TCP 5760", args.out / "arducopter_mavsdk.json"))
    if args.autopilot in ("px4", "both"):
        print("PX4:", flush=True)
        with sitl.px4_sih(args.workdir, wait_for="mode: Onboard"):
            asyncio.run(_record("udpin://0.0.0.0:14540", "px4",
                                "PX4 SIH sihsim_quadx 1x, fresh rootfs, MAVSDK 4.1 on udpin 14540",
                                args.out / "px4_mavsdk.json"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
