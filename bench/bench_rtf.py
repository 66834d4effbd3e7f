"""Whole-run real-time factor, side by side in one run (issue 18): skybid in-process, skybid multi-process and the
real ArduCopter SITL flying the same ``circle`` with the same onboard code.

Each row is a real ``skybid run SCENARIO`` (a fresh process, as a user runs it) and reports the run's own
``real_time_factor`` (vehicle time / wall time from the launcher's start to the result, lockstep). Modes of
one scenario run interleaved (in-process, multi-process, in-process, ...) so that a change of machine load
hits both. The in-process rows also show the set-up / loop split of the wall time (``result.json`` timing),
and each pair is compared with `bridge.resultcompare` (decisions exactly, times to a few ticks).

    python -m bench.bench_rtf [--scenario circle ...] [--repeat 2] [--modes inproc,multi] [--no-arducopter]
        [--write-docs]

``--write-docs`` replaces the "Whole-run real-time factor" table of docs/benchmarks.md with this run's.
The ArduCopter row needs ``$SKYBID_ARDUCOPTER`` or ../shared/sitl/arducopter/arducopter (skipped otherwise).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bridge.resultcompare import differences

SCENARIOS = ("circle", "paper-battery", "fleet-10x100", "fleet-20x200")
TARGETS = {"circle": "≥ 2× ArduCopter", "paper-battery": "≥ 50×", "fleet-10x100": "≥ 10×", "fleet-20x200": "≥ 5×"}
ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "benchmarks.md"
SECTION = "## Whole-run real-time factor (`bench/bench_rtf.py`)"


def arducopter_binary() -> str | None:
    env = os.environ.get("SKYBID_ARDUCOPTER")
    if env and Path(env).exists():
        return env
    default = ROOT.parent / "shared" / "sitl" / "arducopter" / "arducopter"
    return str(default) if default.exists() else None


def run_once(scenario: str, mode: str, out: Path, speedup: float | None = None) -> tuple[dict[str, Any], float]:
    cmd = [sys.executable, "-m", "bridge.cli", "run", scenario, "--out", str(out), "--quiet"]
    if mode == "inproc":
        cmd.append("--in-process")
    elif mode == "arducopter":
        cmd += ["--autopilot", "arducopter", *(["--speedup", f"{speedup:g}"] if speedup else [])]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    process_s = time.monotonic() - t0
    result_file = out / "result.json"
    if not result_file.exists():
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    doc: dict[str, Any] = json.loads(result_file.read_text())
    return doc, process_s


def lockstep_timeouts(out: Path) -> int:
    """The world's lockstep grace expiries (multi-process runs): each let vehicle time pass without an answer,
    which makes a run's timings depend on the machine's load."""
    events = out / "sim_events.jsonl"
    if not events.exists():
        return 0
    return sum('"lockstep_timeout"' in line for line in events.read_text().splitlines())


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", action="append", default=None, choices=SCENARIOS)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--modes", default="inproc,multi", help="comma-separated: inproc, multi")
    ap.add_argument("--no-arducopter", action="store_true")
    ap.add_argument("--arducopter-speedup", type=float, default=50.0,
                    help="ArduCopter's --speedup (default 50: the 37-38x of /work/shared/sitl/README.md; 0: skybid's "
                         "default for the machine)")
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep every run's folder under DIR")
    args = ap.parse_args()
    scenarios = args.scenario or list(SCENARIOS)
    modes = [m for m in args.modes.split(",") if m]
    header = (f"{datetime.date.today().isoformat()}, `{platform.node()}` {platform.machine()}, {os.cpu_count()} CPUs, "
              f"Python {platform.python_version()}; load average at the start {_load()}")
    lines = [header, "",
             "| scenario | mode | completed | sim s | wall s | process s | real-time factor | set-up s | loop µs/tick "
             "| lockstep timeouts | load | same result as multi-process | target |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    print(header, flush=True)
    print("\n".join(lines[2:]), flush=True)
    ardu = not args.no_arducopter and arducopter_binary() is not None
    jobs: list[tuple[str, str]] = []
    for scenario in scenarios:
        for _ in range(args.repeat):  # interleaved: a change of load hits every mode
            jobs += [(scenario, m) for m in modes]
            if ardu and scenario == "circle":
                jobs.append((scenario, "arducopter"))
    rows: dict[tuple[str, str], list[tuple[dict[str, Any], float, str]]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        tmp = str(args.keep) if args.keep is not None else scratch
        for k, (scenario, mode) in enumerate(jobs):
            load = _load().split()[0]
            out = Path(tmp) / f"{k}-{scenario}-{mode}"
            doc, process_s = run_once(scenario, mode, out, args.arducopter_speedup or None)
            timeouts = lockstep_timeouts(out)
            rows.setdefault((scenario, mode), []).append((doc, process_s, load))
            multi = rows.get((scenario, "multi"), [])
            same = "—"
            if mode == "inproc" and multi:
                diff = differences(multi[-1][0], doc)
                same = "yes" if not diff else f"NO ({len(diff)}): " + "; ".join(diff[:3])
            elif mode == "multi" and rows.get((scenario, "inproc")):
                diff = differences(doc, rows[(scenario, "inproc")][-1][0])
                same = "yes" if not diff else f"NO ({len(diff)}): " + "; ".join(diff[:3])
            timing = doc.get("timing") or {}
            line = (f"| {scenario} | {mode} | {doc.get('completed')} | {doc.get('sim_time_s')} | "
                    f"{doc.get('wall_time_s')} | {process_s:.2f} | **{doc.get('real_time_factor')}×** | "
                    f"{timing.get('setup_s', '—')} | {timing.get('loop_us_per_tick', '—')} | {timeouts} | {load} | "
                    f"{same} | "
                    f"{TARGETS.get(scenario, '') if mode != 'arducopter' else 'reference'} |")
            lines.append(line)
            print(line, flush=True)
    summary = ["", "Median real-time factor per scenario and mode:", "",
               "| scenario | " + " | ".join([*modes, "arducopter"]) + " |", "|---|" + "---|" * (len(modes) + 1)]
    for scenario in scenarios:
        cells = []
        for mode in [*modes, "arducopter"]:
            got = [float(d.get("real_time_factor") or 0.0) for d, _, _ in rows.get((scenario, mode), [])]
            cells.append(f"{statistics.median(got):.1f}×" if got else "—")
        summary.append(f"| {scenario} | " + " | ".join(cells) + " |")
    print("\n".join(summary))
    lines += summary
    if args.write_docs:
        write_docs(lines)


def write_docs(lines: list[str]) -> None:
    text = DOCS.read_text()
    block = SECTION + "\n\n" + "\n".join(lines) + "\n"
    if SECTION in text:
        head, _, rest = text.partition(SECTION)
        nxt = rest.find("\n## ")
        text = head + block + (rest[nxt:] if nxt >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + block
    DOCS.write_text(text)


if __name__ == "__main__":
    main()
