"""The ``skybid`` command: one entry point, a subcommand per tool.

Subcommands import their component lazily, so ``skybid sim`` never loads zenoh and ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import sys
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def _vehicle(text: str) -> tuple[int, str]:
    head, sep, url = text.partition("=")
    if not sep or not head.isdigit():
        raise argparse.ArgumentTypeError(f"expected ID=URL (e.g. 1=udpout://127.0.0.1:14540), got {text!r}")
    from skybid.endpoints import EndpointError, parse_endpoint

    try:
        parse_endpoint(url)
    except EndpointError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return int(head), url


def _speed(text: str) -> str:
    if text == "max":
        return text
    try:
        if float(text) > 0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected a positive number or 'max', got {text!r}")


def _idle(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:  # inf is allowed: until stopped
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds or inf, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    from skybid.scenario import ControllerKind

    p.add_argument("scenario", metavar="SCENARIO", help="built-in scenario name (see `skybid scenarios`) or TOML file")
    p.add_argument("--speed", type=_speed, default="max", metavar="K|max",
                   help="lockstep ('max', default) or K x real time")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (default: a new folder under runs/)")
    p.add_argument("--vehicle", type=_vehicle, action="append", default=[], metavar="ID=URL",
                   help="fly drone ID on an external autopilot instead of the simulator (repeatable)")
    p.add_argument("--no-bypass", action="store_true", help="CLBF without bending the reference around conflicts")
    p.add_argument("--own-control", choices=["hold", "track"], default=None,
                   help="circle missions, a measurement: the autopilot's own position controller flies instead "
                        "(hold: the start point, its noise floor; track: the circle with feed-forward)")
    p.add_argument("--quiet", action="store_true", help="do not echo the drones' event lines")
    p.add_argument("--no-rebid", action="store_true",
                   help="a drone returning for charge keeps its tasks (the paper's comparison)")
    p.add_argument("--flavor", choices=["px4", "ardupilot"], default=None,
                   help="fly every simulated drone with this autopilot flavour (default: the scenario's)")
    p.add_argument("--no-signing", action="store_true",
                   help="no MAVLink 2 signing between onboard and simulated vehicles (default: a fresh key per "
                        "vehicle and run, unsigned frames rejected)")
    p.add_argument("--autopilot", choices=["px4", "arducopter"], default=None,
                   help="fly every drone on a real autopilot: one SITL process per drone (docs/autopilots.md)")
    p.add_argument("--autopilot-bin", metavar="PATH", default=None,
                   help="the autopilot's SITL binary (default: $SKYBID_PX4 / $SKYBID_ARDUCOPTER, else "
                        "../shared/sitl)")
    p.add_argument("--speedup", type=_positive_float, default=None, metavar="K",
                   help="the autopilots' speed-up (default: chosen for the machine's cores and the fleet)")
    if p.prog.endswith("run"):
        p.add_argument("--secure", action="store_true",
                       help="field security: provision a fleet keystore in OUT/fleet and run every drone and the "
                            "bridge with it (mTLS-only zenoh, access control by certificate, signing keys from it)")
        p.add_argument("--fleet", type=Path, metavar="DIR",
                       help="--secure with this keystore (skybid fleet provision) instead of a fresh one: it must "
                            "hold every drone of the scenario (and a ground station for the bridge)")
        p.add_argument("--controller", choices=[c.value for c in ControllerKind], default=None,
                       help="control law (default: the scenario's)")
        p.add_argument("--bridge", action="store_true",
                       help="start the ground bridge (skybid bridge) even if the scenario does not ask for it")
        p.add_argument("--bridge-arg", action="append", default=[], metavar="ARG",
                       help="extra argument for skybid bridge (repeatable), e.g. --bridge-arg=--gcs=tcpin://:5790")
        p.add_argument("--idle-timeout-s", type=_idle, default=None, metavar="S|inf",
                       help="drones that have visited every waypoint stay landed and take new tasks (a mission "
                            "uploaded through the bridge) until S wall seconds pass without any (default with "
                            "--bridge: until you stop the run with Ctrl-C; without: the run ends at once)")
        p.add_argument("--in-process", action="store_true",
                       help="the world and every drone in this process: the same signed MAVLink frames and gossip "
                            "messages over in-memory links, stepped as soon as every answer is in (lockstep only; "
                            "not with --vehicle, --autopilot, --bridge, --secure or injected faults)")
    else:
        p.add_argument("--controllers", action="store_true",
                       help="compare the control laws even for a scenario with charging pads")


def _cmd_run(args: argparse.Namespace) -> int:
    from bridge.launcher import RunRequest, run
    from skybid.scenario import ControllerKind, ScenarioError

    req = RunRequest(args.scenario, ControllerKind(args.controller) if args.controller else None, args.speed,
                     args.out, dict(args.vehicle), bypass=not args.no_bypass, quiet=args.quiet, flavor=args.flavor,
                     rebid=not args.no_rebid, signing=not args.no_signing, bridge=args.bridge,
                     bridge_args=tuple(args.bridge_arg), idle_timeout_s=args.idle_timeout_s,
                     secure=args.secure, fleet_dir=args.fleet,
                     autopilot=args.autopilot, autopilot_bin=args.autopilot_bin, speedup=args.speedup,
                     own_control=args.own_control)
    from bridge.autopilots.sitl import AutopilotError

    try:
        if args.in_process:
            from bridge.inproc import run_in_process

            result = asyncio.run(_cancel_on_sigterm(run_in_process(req)))
        else:
            result = asyncio.run(_cancel_on_sigterm(run(req)))
    except (ScenarioError, AutopilotError) as err:
        print(f"skybid run: error: {err}", file=sys.stderr)
        return 2
    except (asyncio.CancelledError, KeyboardInterrupt):  # SIGTERM / Ctrl-C: every child was stopped first
        print("skybid run: stopped (what was flown is in the run's result.json)", file=sys.stderr)
        return 130
    _print_summary(result)
    return 0 if result["completed"] else 1


async def _cancel_on_sigterm(coro: Coroutine[Any, Any, T]) -> T:
    """SIGTERM cancels ``coro``, whose cleanup then stops its child processes (the default action would end us
    at once and leave them running)."""
    task = asyncio.current_task()
    assert task is not None
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)
    return await coro


_SUMMARY_KEYS = ("scenario", "controller", "completed", "convergence_time_s", "tracking_rmse_m",
                 "min_obstacle_clearance_m", "avoidance_duration_s", "completion_time_s", "collisions", "depleted",
                 "sim_time_s", "wall_time_s", "real_time_factor", "out_dir")


def _print_summary(result: dict[str, Any]) -> None:
    width = max(len(k) for k in _SUMMARY_KEYS)
    for key in _SUMMARY_KEYS:
        if key in result:
            print(f"{key:<{width}}  {result[key]}")


def _cmd_compare(args: argparse.Namespace) -> int:
    from bridge.launcher import RunRequest, default_out_dir, run
    from skybid.scenario import ControllerKind, ScenarioError
    from skybid.scenario_files import load_scenario

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as err:
        print(f"skybid compare: error: {err}", file=sys.stderr)
        return 2
    out = args.out or default_out_dir(f"compare-{scenario.name}")
    # A scenario with charging pads compares re-bidding against --no-rebid (the paper's §3.3); any other
    # compares the control laws (the paper's Table 3 and Figs. 8-9).
    by_rebid = any(d.charge_time_s > 0 for d in scenario.drones) and not args.controllers
    variants: list[tuple[str, RunRequest]] = []
    autopilot: dict[str, Any] = {"autopilot": args.autopilot, "autopilot_bin": args.autopilot_bin,
                                 "speedup": args.speedup}
    if by_rebid:
        for rebid in (True, False):
            name = "rebid" if rebid else "no-rebid"
            variants.append((name, RunRequest(args.scenario, None, args.speed, out / name, dict(args.vehicle),
                                              bypass=not args.no_bypass, quiet=True, flavor=args.flavor,
                                              rebid=rebid, signing=not args.no_signing, **autopilot)))
    else:
        for kind in ControllerKind:
            variants.append((kind.value, RunRequest(args.scenario, kind, args.speed, out / kind.value,
                                                    dict(args.vehicle), bypass=not args.no_bypass, quiet=True,
                                                    flavor=args.flavor, signing=not args.no_signing, **autopilot)))
    from bridge.autopilots.sitl import AutopilotError

    rows = []
    for name, req in variants:
        print(f"running {scenario.name} ({name}) ...", flush=True)
        try:
            result = asyncio.run(run(req))
        except AutopilotError as err:
            print(f"skybid compare: error: {err}", file=sys.stderr)
            return 2
        result["variant"] = name
        rows.append(result)
    candidates = ("convergence_time_s", "tracking_rmse_m", "min_obstacle_clearance_m", "avoidance_duration_s",
                  "completion_time_s", "min_separation_m", "collisions", "completed")
    keys = [k for k in candidates if any(k in r for r in rows)]
    table = ["| variant | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    table += ["| " + r["variant"] + " | " + " | ".join(str(r.get(k)) for k in keys) + " |" for r in rows]
    if by_rebid:
        table.append("")
        table += [f"{r['variant']}: " + ", ".join(f"drone {d['id']} returns {d['returns_to_base']}, "
                                                    f"SoC at returns {d['soc_at_returns']}, min SoC {d['min_soc']}"
                                                    for d in r.get("drones", [])) for r in rows]
    text = "\n".join(table)
    print(text)
    (out / "compare.md").write_text(text + "\n")
    (out / "compare.json").write_text(json.dumps(rows, indent=2))
    return 0 if all(r["completed"] for r in rows) else 1


def _cmd_batch(args: argparse.Namespace) -> int:
    from bridge import batch, batch_report
    from bridge.variants import VariantError
    from skybid.scenario import ScenarioError

    def fail(message: str) -> int:
        print(f"skybid batch: error: {message}", file=sys.stderr)
        return 2

    try:
        seeds = batch_report.parse_seeds(args.seeds)
    except batch_report.SeedRangeError as err:
        return fail(str(err))
    jobs = int(args.jobs) if args.jobs.strip().isdigit() else 0
    if jobs < 1:
        return fail(f"-j/--jobs expects a whole number of parallel runs >= 1, got {args.jobs!r}")
    if args.cluster is not None:
        try:
            import distributed  # noqa: F401
        except ImportError:
            return fail("--cluster needs the Dask distributed package: pip install 'skybid[batch]'")
    try:
        name = Path(args.scenario).stem
        req = batch.BatchRequest(args.scenario, seeds, args.out or _default_batch_dir(name), jobs,
                                 jitter=not args.no_jitter, cluster=args.cluster)
        specs = batch.plan(req)
    except (ScenarioError, VariantError) as err:
        return fail(str(err))
    print(f"skybid batch: {len(specs)} run(s) of {args.scenario}, seeds {args.seeds}, "
          + (f"on the Dask cluster at {args.cluster}" if args.cluster else f"{jobs} at a time")
          + f"; results in {req.out}", flush=True)
    try:
        outcome = batch.run_batch(req, specs)
    except (OSError, ValueError) as err:  # no Dask scheduler at that address, or not an address
        if args.cluster is None or isinstance(err, FileNotFoundError):
            raise
        return fail(f"cannot use the Dask scheduler at {args.cluster}: {err}")
    print(batch_report.summary(outcome.rows, total=outcome.total, wall_s=outcome.wall_s,
                               interrupted=outcome.interrupted))
    print(f"rows: {req.out / 'batch.csv'}, {req.out / 'batch.json'}")
    if outcome.interrupted:
        return 130
    return 1 if outcome.failed or len(outcome.rows) < outcome.total else 0


def _default_batch_dir(name: str) -> Path:
    from bridge.launcher import default_out_dir

    return default_out_dir(f"batch-{name}")


def _cmd_onboard(args: argparse.Namespace) -> int:
    if args.dry_run:
        from onboard.cli.daemon import apply_fleet, zenoh_config
        from onboard.mission.dryrun import DryRunRequest, main_dry_run
        from onboard.vehicle.link_errors import ConnectError, LinkError
        from skybid.endpoints import EndpointError

        zcfg = None
        try:
            apply_fleet(args)  # --fleet: the keystore's config and signing key
            if not args.no_fleet:
                zcfg = zenoh_config(args)
        except ValueError as err:
            print(f"skybid onboard: error: {err}", file=sys.stderr)
            return 2
        req = DryRunRequest(args.vehicle, args.drone_id, args.mission or "skybid", zcfg, args.signing_key)
        try:
            return main_dry_run(req, need_fleet=not args.no_fleet)
        except (ConnectError, EndpointError, LinkError) as err:
            print(f"skybid onboard: error: {err}", file=sys.stderr)
            return 1 if isinstance(err, LinkError) else 2
    from onboard.cli import daemon as onboard_cli  # without --scenario: the roster and tasks come from the fleet

    return onboard_cli.run_from_args(args)


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from skybid.scenario_files import builtin_scenarios

    scenarios = builtin_scenarios()
    width = max(len(name) for name, _ in scenarios)
    for name, desc in scenarios:
        print(f"{name:<{width}}  {desc}")
    return 0


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skybid",
        description="Decentralized multi-drone monitoring missions in software-in-the-loop, over MAVLink 2 and zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    from simvehicle import cli as sim_cli

    sim = sub.add_parser("sim", help="run a world of simulated MAVLink 2 quadrotors (PX4 or ArduPilot flavour)",
                         description=sim_cli.__doc__)
    sim_cli.add_arguments(sim)
    sim.set_defaults(handler=sim_cli.run_from_args)

    from onboard.cli import allocate as allocate_cli

    alloc = sub.add_parser("allocate", help="allocate waypoints to drones (centrally, or --over-zenoh between "
                           "drone processes)", description=allocate_cli.DESCRIPTION,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    allocate_cli.add_arguments(alloc)
    alloc.set_defaults(handler=allocate_cli.run_from_args)

    run = sub.add_parser("run", help="fly a scenario: simulated world + one onboard process per drone",
                         description="Start a simulated world and one onboard process per drone, fly the "
                                     "scenario, write result.json, plots, certificate logs and .tlogs.")
    _add_run_arguments(run)
    run.set_defaults(handler=_cmd_run)

    compare = sub.add_parser("compare", help="fly a scenario with every controller (clbf, pid-bf, grid)",
                             description="Run the scenario once per control law and print a comparison table.")
    _add_run_arguments(compare)
    compare.set_defaults(handler=_cmd_compare)

    bat = sub.add_parser("batch", help="fly many seeded variants of a scenario in parallel (or on a Dask cluster)",
                         description="Fly seeded variants of a scenario (docs/batch.md), each a lockstep `skybid "
                                     "run`, up to -j at a time or on a Dask cluster; print a summary and each failing "
                                     "seed's replay command; every run's row goes to OUT/batch.csv and batch.json.")
    bat.add_argument("scenario", metavar="SCENARIO", help="built-in scenario name or TOML file")
    bat.add_argument("--seeds", required=True, metavar="A..B", help="seeds to fly, both ends included (or one seed)")
    bat.add_argument("-j", "--jobs", default="1", metavar="N", help="runs at once on this machine (default 1)")
    bat.add_argument("--out", type=Path, metavar="DIR", help="output folder (default: a new folder under runs/)")
    bat.add_argument("--cluster", metavar="ADDRESS", default=None,
                     help="submit the runs to this Dask distributed scheduler (e.g. tcp://10.0.0.5:8786) instead")
    bat.add_argument("--no-jitter", action="store_true",
                     help="variants differ only in their seed (generated waypoints, faults), nothing is moved")
    bat.set_defaults(handler=_cmd_batch)

    from onboard.cli import daemon as onboard_cli

    onb = sub.add_parser("onboard", help="the per-drone onboard process (field daemon); --dry-run checks readiness",
                         description=onboard_cli.__doc__)
    onboard_cli.add_arguments(onb)
    for action in onb._actions:
        if action.dest == "scenario":
            action.required = False
    onb.add_argument("--dry-run", action="store_true",
                     help="connect to the autopilot and the fleet, report readiness and exit without arming")
    onb.add_argument("--no-fleet", action="store_true", help="with --dry-run: do not look for the fleet")
    onb.set_defaults(handler=_cmd_onboard)

    from bridge import bridge_cli

    brg = sub.add_parser("bridge", help="the ground bridge: serve the fleet's mesh to QGC, MAVProxy, MAVSDK",
                         description=bridge_cli.BRIDGE_DESCRIPTION,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    bridge_cli.add_bridge_arguments(brg)
    brg.set_defaults(handler=bridge_cli.run_bridge_from_args)
    stat = sub.add_parser("status", help="live view of a mission's drones from the zenoh mesh",
                          description=bridge_cli.STATUS_DESCRIPTION)
    bridge_cli.add_status_arguments(stat)
    stat.set_defaults(handler=bridge_cli.run_status_from_args)

    from bridge import fleet_cli

    flt = sub.add_parser("fleet", help="fleet keystore: provision, rotate, revoke (certificates, ACL, signing keys)",
                         description=fleet_cli.DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    fleet_cli.add_arguments(flt)
    flt.set_defaults(handler=fleet_cli.run_from_args)

    scen = sub.add_parser("scenarios", help="list the built-in scenarios", description="List built-in scenarios.")
    scen.set_defaults(handler=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except BrokenPipeError:
        # The reader went away (`skybid scenarios | head`): not an error of ours. Point stdout at /dev/null so
        # the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return code


if __name__ == "__main__":
    sys.exit(main())
