"""``python -m onboard``: the per-drone onboard process (`skybid run` starts one per drone)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
import time
from pathlib import Path

from onboard.app import RunOptions, run_circle, write_json
from onboard.events import EventLog
from onboard.link import ActionError, ConnectError, LinkError, open_link, signing_from_key_file, spin_loop
from onboard.link_core import LinkConfig
from skybid.endpoints import EndpointError
from skybid.flavors import Flavor
from skybid.scenario import ControllerKind, MissionKind, ScenarioError, load_scenario
from skybid.signing import SigningKeyError

AUTO_SPIN_US = 300.0  # busy-poll of the vehicle link when every process of the run has a core (--spin-us auto)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="NAME|FILE", help="built-in scenario or TOML file")
    p.add_argument("--id", type=int, required=True, dest="drone_id", help="this drone's id (= MAVLink sysid)")
    p.add_argument("--vehicle", required=True, metavar="URL",
                   help="autopilot: udpout://host:port, udpin://host:port, tcp://host:port, serial:///dev/X:baud")
    p.add_argument("--controller", choices=[c.value for c in ControllerKind], default=None,
                   help="control law (default: the scenario's)")
    p.add_argument("--no-bypass", action="store_true", help="CLBF without bending the reference around conflicts")
    p.add_argument("--no-rebid", action="store_true",
                   help="a drone returning for charge keeps its tasks and finishes them after recharging")
    p.add_argument("--flavor", choices=[f.value for f in Flavor], default=None,
                   help="override the autopilot flavour read from HEARTBEAT")
    p.add_argument("--signing-key", type=Path, metavar="FILE", help="MAVLink 2 signing key (64 hex characters)")
    p.add_argument("--out", type=Path, metavar="DIR", help="write certificates.csv, events.jsonl, onboard.json")
    p.add_argument("--zenoh", type=Path, metavar="FILE",
                   help="zenoh config (json5) for the fleet mesh (default: a loopback peer with --zenoh-connect)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="PORT|LOCATOR",
                   help="loopback peer to dial (repeatable) when no --zenoh file is given")
    p.add_argument("--zenoh-listen", type=int, default=0, metavar="PORT", help="loopback port to listen on (0: any)")
    p.add_argument("--mission", default=None, metavar="NAME",
                   help="mission id on the bus (default: the scenario name); drones of one mission share it")
    p.add_argument("--spin-us", type=_spin, default=None, metavar="US|auto",
                   help=f"busy-poll the vehicle link this long before sleeping (default auto: {AUTO_SPIN_US:g} when "
                        "the world and every drone of the scenario can have a core each, else 0)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def _spin(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected microseconds or 'auto', got {text!r}") from None
    if not 0 <= value <= 100_000:
        raise argparse.ArgumentTypeError(f"spin must be 0..100000 us, got {text!r}")
    return value


def spin_seconds(args: argparse.Namespace) -> float:
    """``--spin-us`` in seconds; auto: spin only when the world and every drone's process have a core each
    (the world's own rule, `python -m simvehicle --spin-us`), as busy-polling on a shared core only delays
    the process that would do the work."""
    if args.spin_us is not None:
        return float(args.spin_us) * 1e-6
    try:
        processes = len(load_scenario(args.scenario).drones) + 1
    except (ScenarioError, OSError):
        return 0.0  # _main reports the error
    return AUTO_SPIN_US * 1e-6 if processes <= (os.cpu_count() or 1) else 0.0


async def _main(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario)
    if args.no_rebid:
        scenario = scenario.with_mission(rebid=False)
    drone = scenario.drone(args.drone_id)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    log = EventLog(args.drone_id, args.out / "events.jsonl" if args.out else None)
    controller = ControllerKind(args.controller) if args.controller else scenario.mission.controller
    options = RunOptions(controller, args.out, bypass=not args.no_bypass)
    signing = signing_from_key_file(args.signing_key) if args.signing_key else None
    config = LinkConfig(vehicle_sysid=args.drone_id, flavor=Flavor(args.flavor) if args.flavor else None,
                        signing=signing)
    wall0 = time.monotonic()
    try:
        async with open_link(args.vehicle, config) as link:
            log("connected", link.state.vehicle_time_s, flavor=link.flavor.value if link.flavor else "?")
            if scenario.mission.kind is MissionKind.CIRCLE:
                summary = await run_circle(link, scenario, drone, options, log)
            else:
                from onboard.fleet_app import run_fleet_mission
                from onboard.zenoh_config import load_config, loopback_config

                zcfg = (load_config(args.zenoh) if args.zenoh else
                        loopback_config(listen_port=args.zenoh_listen,
                                        connect=[int(c) if c.isdigit() else c for c in args.zenoh_connect]))
                summary = await run_fleet_mission(link, scenario, drone, options, log, zcfg,
                                                  args.mission or scenario.name)
    finally:
        log.close()
    if args.out is not None:
        write_json(args.out / "onboard.json", {**summary, "wall_s": time.monotonic() - wall0,
                                               "controller": controller.value})
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onboard", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    loop = spin_loop(spin_seconds(args))
    task = loop.create_task(_main(args))
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, task.cancel)
    try:
        return loop.run_until_complete(task)
    except asyncio.CancelledError:
        print(f"drone={args.drone_id} event=stopped reason=signal", flush=True)
        return 130
    except (ScenarioError, EndpointError, SigningKeyError, KeyError) as err:
        print(f"python -m onboard: error: {err}", file=sys.stderr)
        return 2
    except (ConnectError, ActionError, LinkError) as err:
        print(f"drone={args.drone_id} event=failed reason=\"{err}\"", flush=True)
        return 1
    finally:
        loop.close()
