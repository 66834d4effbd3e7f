"""``skybid bridge`` and ``skybid status``: arguments and entry points (adapters)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.cli_common import add_zenoh_arguments, link_guard_of, run_until_stopped, zenoh_config_of

if TYPE_CHECKING:
    from skybid.scenario import BridgeFault

BRIDGE_DESCRIPTION = """\
Join a mission's zenoh mesh as a peer and serve it to ground stations over MAVLink 2: every drone appears with
its own sysid, its real telemetry and modes; what a ground station sends to a drone's sysid reaches that drone
(unchanged, signatures included). The fleet itself is MAVLink system --sysid (default 251): upload a mission of
NAV_WAYPOINT items to it and send MAV_CMD_MISSION_START, and the drones bid for the waypoints; RTL and LAND
addressed to it go to every drone; fleet events arrive as STATUSTEXT. Default ground-station link:
udpout://127.0.0.1:14550 (QGroundControl); --gcs replaces it (repeatable).

Ground-station links are signed-only: commands (anything but heartbeats and read-only requests) are forwarded
only if MAVLink 2 signed with the key of the system they address (--signing-key ID=FILE; the fleet's own sysid
takes the fleet key). Open a link with --gcs-allow-unsigned URL instead for ground stations that cannot sign
(MAVSDK 4.1, QGroundControl without signing); telemetry reaches every link either way.
"""

STATUS_DESCRIPTION = """\
Show the drones of a mission's zenoh mesh: alive, mode, armed, charge, target, position, MAVLink link health.
Refreshes once a second; --once prints one snapshot and exits.
"""


def add_bridge_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="the mission's scenario: geodetic origin for mission items, waypoint ids in use")
    p.add_argument("--gcs", action="append", default=[], metavar="URL",
                   help="ground-station link: udpout://host:port, udpin://host:port, tcpin://host:port, "
                        "tcp://host:port (repeatable; replaces the default udpout://127.0.0.1:14550). Signed-only: "
                        "commands must be signed with the key of the system they address")
    p.add_argument("--gcs-allow-unsigned", action="append", default=[], metavar="URL",
                   help="a ground-station link whose commands are forwarded unsigned too, for ground stations that "
                        "cannot sign (MAVSDK 4.1, QGC without signing); the vehicle's own signing policy still "
                        "applies (repeatable; also replaces the default link)")
    p.add_argument("--port-per-drone", type=int, default=None, metavar="BASE",
                   help="also serve drone N alone on udpin://127.0.0.1:BASE+N-1 (one system per connection)")
    p.add_argument("--port-per-drone-allow-unsigned", action="store_true",
                   help="the --port-per-drone links forward unsigned commands too (as --gcs-allow-unsigned)")
    p.add_argument("--sysid", type=int, default=251, help="the fleet system's MAVLink sysid (default 251)")
    p.add_argument("--compid", type=int, default=1, help="the fleet system's MAVLink compid (default 1)")
    p.add_argument("--tlog", type=Path, metavar="FILE",
                   help="record every vehicle's and ground station's frames (and FILE.events.jsonl)")
    p.add_argument("--ports-file", type=Path, metavar="FILE", help="write the bound ground-station ports here")
    p.add_argument("--stats-file", type=Path, metavar="FILE", help="write counters here every second and at exit")
    p.add_argument("--signing-key", action="append", default=[], metavar="ID=FILE",
                   help="the key of system ID (repeatable): the fleet system signs its own commands to drone ID "
                        "with it, and signed-only links forward commands to ID only if signed with it; "
                        "ID = the fleet's --sysid (251) gives the fleet key for commands to the fleet itself. "
                        "Frames from ground stations are forwarded as they are, never re-signed")
    p.add_argument("--quiet", action="store_true", help="do not print fleet events")
    p.add_argument("--inject-faults", action="store_true",
                   help="apply the scenario's [faults.bridge]: SIGKILL this bridge at that vehicle time "
                        "(skybid run passes it; docs/scenarios.md)")


def run_bridge_from_args(args: argparse.Namespace) -> int:
    from onboard.gossip.zenoh_config import ZenohConfigError
    from skybid.endpoints import EndpointError
    from skybid.scenario import ScenarioError

    try:
        return run_until_stopped(_bridge_main, args)
    except (EndpointError, ScenarioError, ZenohConfigError, ValueError) as err:
        print(f"skybid bridge: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        print(f"skybid bridge: error: {err}", file=sys.stderr)
        return 1


async def _bridge_main(args: argparse.Namespace, stop: asyncio.Event) -> int:
    from bridge.app import DEFAULT_GCS, Bridge, BridgeOptions
    from onboard.gossip.bus import validate_mission_id
    from skybid.frames import GeoOrigin
    from skybid.scenario_files import load_scenario
    from skybid.signing import load_key

    validate_mission_id(args.mission)
    # Vehicle frames are forwarded from zenoh's receive thread, which must take the GIL from the event loop
    # for each sample: hand it over within 0.5 ms instead of Python's default 5 ms.
    sys.setswitchinterval(0.0005)
    origin, known = GeoOrigin(), tuple[int, ...]()
    bridge_fault: BridgeFault | None = None
    if args.scenario:
        scenario = load_scenario(args.scenario)
        origin, known = scenario.origin, tuple(w.waypoint_id for w in scenario.mission.waypoints)
        if args.inject_faults:
            bridge_fault = scenario.faults.bridge
    if not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid must be 1..255, got {args.sysid}")
    keys: dict[int, bytes] = {}
    for spec in args.signing_key:
        head, sep, path = spec.partition("=")
        if not sep or not head.isdigit():
            raise ValueError(f"--signing-key: expected ID=FILE, got {spec!r}")
        keys[int(head)] = load_key(Path(path))
    if args.fleet is not None:  # every vehicle's key and the fleet system's, unless given on the command line
        from skybid.keystore import FLEET_SYSID, load_fleet

        for sysid, path in load_fleet(args.fleet).signing_keys().items():
            keys.setdefault(args.sysid if sysid == FLEET_SYSID else sysid, load_key(path))
    # The implicit QGC link is signed-only like any other: udpout accepts replies from any local process.
    gcs = tuple(args.gcs) or (() if args.gcs_allow_unsigned else (DEFAULT_GCS,))
    opts = BridgeOptions(args.mission, zenoh_config_of(args), gcs,
                         args.port_per_drone, args.sysid, args.compid, origin, known, args.tlog, args.ports_file,
                         print_events=not args.quiet, signing_keys=keys,
                         gcs_allow_unsigned=tuple(args.gcs_allow_unsigned),
                         per_drone_allow_unsigned=args.port_per_drone_allow_unsigned, link_guard=link_guard_of(args))
    bridge = Bridge(opts)

    async def write_stats() -> None:
        while True:
            _write_stats(args.stats_file, bridge)
            await asyncio.sleep(1.0)

    stats_task = asyncio.create_task(write_stats()) if args.stats_file else None
    kill_task = _start_fault(bridge_fault, bridge)
    try:
        await bridge.run(stop)
    finally:
        if kill_task is not None:
            kill_task.cancel()
        if stats_task is not None:
            stats_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await stats_task
            _write_stats(args.stats_file, bridge)
    return 0


def _start_fault(fault: BridgeFault | None, bridge: Any) -> asyncio.Task[None] | None:
    """The scenario's bridge crash: SIGKILL at the fleet's vehicle time (the drones' poses carry it)."""
    from onboard.mission.faults import kill_at

    if fault is None:
        return None
    at_s = fault.kill_at_s

    def announce(t_s: float) -> None:
        print(f"bridge event=fault_kill t={t_s:.3f} at_s={at_s:g}", flush=True)

    return asyncio.create_task(kill_at(lambda: bridge.watch.vehicle_time_s, at_s, announce))


def _write_stats(path: Path | None, bridge: Any) -> None:
    if path is None:
        return
    doc = {"bridge": bridge.stats.as_dict(), "gcs": bridge.gcs_stats(),
           "mesh": {k: getattr(bridge.mesh.stats, k) for k in bridge.mesh.stats.__slots__}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(path)


def add_status_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p)
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--wait", type=float, default=2.0, metavar="S",
                   help="with --once: listen this long before printing (default 2 s)")
    p.add_argument("--json", action="store_true", help="with --once: print JSON instead of a table")
    p.add_argument("--bridge-stats", type=Path, metavar="FILE",
                   help="a bridge's --stats-file (skybid run: OUT/bridge_stats.json): also show its ground-station "
                        "command counters (signed, dropped unsigned / bad signature / no key)")


def run_status_from_args(args: argparse.Namespace) -> int:
    from bridge.status import status_main
    from onboard.gossip.zenoh_config import ZenohConfigError

    try:
        return run_until_stopped(status_main, args)
    except (ZenohConfigError, ValueError, RuntimeError) as err:
        print(f"skybid status: error: {err}", file=sys.stderr)
        return 2
