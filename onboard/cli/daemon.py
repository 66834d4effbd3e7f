"""``python -m onboard`` / ``skybid onboard``: the per-drone onboard process (`skybid run` starts one per drone).

SIGTERM or SIGINT while flying hands the vehicle back to its autopilot (``--on-exit``), gives the remaining
tasks to the fleet, closes zenoh and exits 0; a second signal exits at once. An operator taking the vehicle
makes it yield (docs/field.md). It never arms unless the vehicle reports healthy and the fleet is reachable.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from onboard.mission.circle import OwnControl, RunOptions, run_circle, write_json
from onboard.mission.events import EventLog
from onboard.mission.faults import log_link_events
from onboard.mission.options import ExitAction, FleetOptions, FleetUnreachableError, frame_offset, route_fence
from onboard.mission.supervisor import Outcome, supervise
from onboard.vehicle.link import VehicleLink, open_link, signing_from_key_file
from onboard.vehicle.link_config import LinkConfig
from onboard.vehicle.link_errors import ActionError, ConnectError, LinkError
from onboard.vehicle.link_events import LinkStats
from onboard.vehicle.spinloop import spin_loop
from onboard.vehicle.transports import LinkEnd, Transport
from skybid.endpoints import EndpointError
from skybid.flavors import Flavor
from skybid.frames import GeoOrigin
from skybid.portsfile import resolve_ports_url
from skybid.scenario import ControllerKind, MissionKind, MissionSpec, Scenario, ScenarioError
from skybid.scenario_files import load_scenario
from skybid.signing import SigningKeyError

AUTO_SPIN_US = 300.0  # busy-poll of the vehicle link when every process of the run has a core (--spin-us auto)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="built-in scenario or TOML file (default: none; the fleet roster is exchanged over zenoh and "
                        "the waypoints come from the fleet, see docs/field.md)")
    p.add_argument("--id", type=int, required=True, dest="drone_id", help="this drone's id (= MAVLink sysid)")
    p.add_argument("--vehicle", required=True, metavar="URL",
                   help="autopilot: udpout://host:port, udpin://host:port, tcp://host:port, serial:///dev/X:baud, "
                        "or ports:FILE (this id's entry of a `skybid sim --ports-file`, waited for)")
    p.add_argument("--controller", choices=[c.value for c in ControllerKind], default=None,
                   help="control law (default: the scenario's)")
    p.add_argument("--no-bypass", action="store_true", help="CLBF without bending the reference around conflicts")
    p.add_argument("--response-lag-s", type=float, default=None, metavar="S",
                   help="the vehicle's acceleration response lag, which the controller predicts over (default: "
                        "the autopilot flavour's measured one, 0.1 s)")
    p.add_argument("--own-control", choices=[c.value for c in OwnControl], default=None,
                   help="circle missions, a measurement: the autopilot's own position controller flies "
                        "(hold: the start point; track: the circle as position + velocity + acceleration)")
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
    p.add_argument("--zenoh-listen", type=int, default=None, metavar="PORT",
                   help="loopback port to listen on (0: any; default 0, with --fleet the keystore's listen endpoints)")
    p.add_argument("--fleet", type=Path, metavar="DIR",
                   help="fleet keystore (skybid fleet provision): this drone's certificate and MAVLink signing key; "
                        "the mesh is mTLS-only with the fleet's access control, anything unauthenticated is refused "
                        "(docs/security.md). Not with --zenoh")
    p.add_argument("--mission", default=None, metavar="NAME",
                   help="mission id on the bus (default: the scenario name); drones of one mission share it")
    p.add_argument("--spin-us", type=_spin, default=None, metavar="US|auto",
                   help=f"busy-poll the vehicle link this long before sleeping (default auto: {AUTO_SPIN_US:g} when "
                        "the world and every drone of the scenario can have a core each, else 0)")
    p.add_argument("--on-exit", choices=[a.value for a in ExitAction], default=ExitAction.HOLD.value,
                   help="what the autopilot is asked to do when this process stops or crashes in flight: hold "
                        "(PX4 Hold, ArduPilot LOITER; default), brake (ArduPilot BRAKE, PX4 Hold), rtl or land")
    p.add_argument("--require-peers", type=_count, default=None, metavar="N",
                   help="other drones of the mission that must be alive on zenoh before arming "
                        "(default: every other drone of the mission)")
    p.add_argument("--fleet-timeout-s", type=_positive, default=60.0, metavar="S",
                   help="wall seconds to wait for those peers; then exit 1 without arming (default 60)")
    p.add_argument("--agree-hold-s", type=_positive, default=None, metavar="S",
                   help="lockstep: wall seconds a tick's answer may be held while the fleet agrees an epoch (default "
                        "2, below the world's grace; skybid run --in-process, which has no grace, passes more)")
    p.add_argument("--idle-timeout-s", type=_idle, default=None, metavar="S|inf",
                   help="when every waypoint is visited, stay landed and take new tasks (a mission uploaded "
                        "through skybid bridge) until S wall seconds pass without any (inf: until stopped); "
                        "default: the mission ends then")
    p.add_argument("--max-alt-m", type=_positive, default=None, metavar="M",
                   help="geofence ceiling, metres above the base (a barrier row of the controller)")
    p.add_argument("--fence-radius-m", type=_positive, default=None, metavar="M",
                   help="geofence radius, metres horizontally from the base (a barrier row of the controller)")
    p.add_argument("--inject-faults", action="store_true",
                   help="apply this drone's share of the scenario's [faults] (gossip loss/latency, partitions, kill); "
                        "skybid run passes it")
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON,ALT|scenario",
                   help="geodetic origin of the fleet's ENU frame (scenario: the scenario's world.origin); each "
                        "vehicle's local frame is translated into it through its HOME_POSITION (default: fly in "
                        "the vehicle's local frame, which every vehicle of the fleet must then share)")
    p.add_argument("--base", type=_vec3, default=None, metavar="X,Y,Z",
                   help="without --scenario: this drone's base in the fleet frame (ENU m; default: the vehicle's "
                        "HOME_POSITION in its local frame)")
    p.add_argument("--battery-capacity-ah", type=_positive, default=2.0, metavar="AH",
                   help="without --scenario: battery capacity (default 2.0; the charge comes from BATTERY_STATUS)")
    p.add_argument("--battery-reserve-frac", type=float, default=0.1, metavar="F",
                   help="without --scenario: charge kept in reserve, fraction of capacity (default 0.1)")
    p.add_argument("--takeoff-alt-m", type=_positive, default=10.0, metavar="M",
                   help="without --scenario: take-off and cruise altitude above the base (default 10)")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def _origin(text: str) -> GeoOrigin | str:
    if text == "scenario":
        return text
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (degrees, degrees, m AMSL) or 'scenario', "
                                         f"got {text!r}") from None
    if not (abs(lat) <= 90 and abs(lon) <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"origin out of range: {text!r}")
    return GeoOrigin(lat, lon, alt)


async def with_frame(link: VehicleLink, fleet: FleetOptions, origin: GeoOrigin | None, log: EventLog
                     ) -> FleetOptions:
    """``fleet`` with the vehicle-to-fleet frame offset for ``origin`` (none: the vehicle's own frame)."""
    if origin is None:
        return fleet
    await link.wait_ready()  # HOME_POSITION
    home = link.state.home
    assert home is not None
    offset = frame_offset(origin, home.lat_deg, home.lon_deg, home.alt_amsl_m, home.pos_enu_m)
    log("frame", link.state.vehicle_time_s, origin=f"{origin.lat_deg:.7f},{origin.lon_deg:.7f},{origin.alt_amsl_m:g}",
        offset_m=[round(v, 3) for v in offset])
    return dataclasses.replace(fleet, frame_offset_m=offset)


def control_timing(stats: LinkStats) -> dict[str, Any]:
    """How the application kept up with the vehicle's samples (late / missed answers; `LinkStats`)."""
    return {"samples": stats.samples, "answers": stats.app_answers, "late_answers": stats.late_answers,
            "missed_samples": stats.missed_samples, "max_answer_lag_s": round(stats.max_answer_lag_s, 4)}


def _vec3(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return (x, y, z)


def _count(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a count >= 0, got {text!r}")
    return int(text)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _idle(text: str) -> float:
    return math.inf if text.strip().lower() == "inf" else _positive(text)


@dataclass(slots=True)
class Shutdown:
    """Signal state shared by the handlers and the mission (`supervise` waits on ``stop``)."""

    stop: asyncio.Event = field(default_factory=asyncio.Event)
    supervised: bool = False  # False: a signal cancels the start-up (nothing is flying yet)
    signal_name: str = ""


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
    if args.scenario is None:
        return 0.0
    try:
        processes = len(load_scenario(args.scenario).drones) + 1
    except (ScenarioError, OSError):
        return 0.0  # _main reports the error
    return AUTO_SPIN_US * 1e-6 if processes <= (os.cpu_count() or 1) else 0.0


def fault_bus_options(scenario: Scenario, args: argparse.Namespace, link: VehicleLink) -> dict[str, Any]:
    """Keyword arguments of `onboard.gossip.zenoh_bus.open_bus` for the scenario's gossip faults and partitions."""
    from onboard.mission import faults

    return faults.bus_options(scenario.faults, args.drone_id, lambda: link.state.vehicle_time_s)


def start_kill(scenario: Scenario, args: argparse.Namespace, link: VehicleLink,
               log: EventLog) -> asyncio.Task[None] | None:
    """The scenario's ``kill`` failure of this drone: SIGKILL at its vehicle time (the task is kept alive by
    the caller's reference)."""
    from onboard.mission import faults

    at_s = faults.kill_time_s(scenario.faults, args.drone_id)
    if at_s is None:
        return None
    return asyncio.get_running_loop().create_task(
        faults.kill_at(lambda: link.state.vehicle_time_s, at_s, lambda t: log("fault_kill", t, at_s=at_s)))


def fleet_options(args: argparse.Namespace) -> FleetOptions:
    no_fleet = bool(getattr(args, "no_fleet", False))
    return FleetOptions(require_peers=0 if no_fleet else args.require_peers, fleet_timeout_s=args.fleet_timeout_s,
                        max_alt_m=args.max_alt_m, fence_radius_m=args.fence_radius_m, on_exit=ExitAction(args.on_exit),
                        idle_timeout_s=args.idle_timeout_s, agree_hold_s=getattr(args, "agree_hold_s", None))


def zenoh_config(args: argparse.Namespace) -> Any:
    from onboard.gossip.zenoh_config import load_config, loopback_config

    connect = [int(c) if c.isdigit() else c for c in args.zenoh_connect]
    if args.fleet is not None:
        from onboard.gossip.zenoh_tls import node_config
        from skybid.keystore import drone_cn, load_fleet

        return node_config(load_fleet(args.fleet), drone_cn(args.drone_id), listen_port=args.zenoh_listen,
                           connect=connect)
    return (load_config(args.zenoh) if args.zenoh else
            loopback_config(listen_port=args.zenoh_listen or 0, connect=connect))


def apply_fleet(args: argparse.Namespace) -> None:
    """``--fleet``: check the keystore holds this drone, and take its signing key unless one is given."""
    if args.fleet is None:
        return
    from skybid.keystore import drone_cn, load_fleet

    if args.zenoh is not None:
        raise ValueError("--fleet and --zenoh: the keystore makes the zenoh config, give one or the other")
    fleet = load_fleet(args.fleet)
    fleet.node(drone_cn(args.drone_id))  # a member, files present and owner-only
    if args.signing_key is None:
        args.signing_key = fleet.vehicle_key(args.drone_id)


def link_guard_options(args: argparse.Namespace) -> dict[str, Any]:
    """``open_bus`` keyword arguments for ``--fleet``: count (and log) links from non-members."""
    if args.fleet is None:
        return {}
    from onboard.gossip.zenoh_tls import LinkGuard
    from skybid.keystore import drone_cn, load_fleet

    return {"link_guard": LinkGuard.for_fleet(load_fleet(args.fleet), drone_cn(args.drone_id))}


async def _main_roster(args: argparse.Namespace, shutdown: Shutdown) -> int:
    """Fly without a scenario file: base from HOME_POSITION (or --base), the fleet from the roster exchanged
    over zenoh, the waypoints from the fleet (TaskAnnounce)."""
    from onboard.gossip.roster import RosterEntry, exchange, roster_scenario
    from onboard.mission.runner import run_mission

    if not 0 <= args.battery_reserve_frac < 1:
        raise ValueError(f"--battery-reserve-frac must be in [0, 1), got {args.battery_reserve_frac}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    log = EventLog(args.drone_id, args.out / "events.jsonl" if args.out else None)
    controller = ControllerKind(args.controller) if args.controller else ControllerKind.CLBF
    options = RunOptions(controller, args.out, bypass=not args.no_bypass, response_lag_s=args.response_lag_s)
    signing = signing_from_key_file(args.signing_key) if args.signing_key else None
    config = LinkConfig(vehicle_sysid=args.drone_id, flavor=Flavor(args.flavor) if args.flavor else None,
                        signing=signing)
    fleet = fleet_options(args)
    mission_id = args.mission or "skybid"
    mission_spec = MissionSpec(takeoff_alt_m=args.takeoff_alt_m, rebid=not args.no_rebid, controller=controller)
    try:
        async with open_link(await resolve_ports_url(args.vehicle, args.drone_id), config) as link:
            log("connected", link.state.vehicle_time_s, flavor=link.flavor.value if link.flavor else "?")
            await link.wait_ready()  # HOME_POSITION, battery and a healthy vehicle before anything else
            if args.origin == "scenario":
                raise ValueError("--origin scenario needs --scenario")
            fleet = await with_frame(link, fleet, args.origin, log)
            state = link.state
            assert state.home is not None
            off = fleet.frame_offset_m
            home = state.home.pos_enu_m
            base = args.base if args.base is not None else (home[0] + off[0], home[1] + off[1], home[2] + off[2])
            soc = state.battery.soc_frac if state.battery is not None and state.battery.soc_frac is not None else 1.0
            route_fence(base, args.takeoff_alt_m, fleet.max_alt_m, fleet.fence_radius_m)  # check the options
            me = RosterEntry(args.drone_id, base, args.battery_capacity_ah, args.battery_reserve_frac, soc)
            log("base", state.vehicle_time_s, base_enu_m=list(base), source="option" if args.base else "home",
                soc=round(soc, 3))
            need = 1 if fleet.require_peers is None else fleet.require_peers
            zcfg = zenoh_config(args)
            # The roster session closes before the bus opens (a loopback seed drone listens on one port). A
            # signal until then cancels the start-up: nothing is armed yet.
            async with exchange(zcfg, mission_id, me, need, fleet.fleet_timeout_s) as roster:
                entries = list(roster.entries.values())
            shutdown.supervised = True
            peers = roster.peers(args.drone_id)
            log("roster", link.state.vehicle_time_s, drones=sorted(roster.entries), malformed=roster.malformed)
            if len(peers) < need:
                log("not_armed", link.state.vehicle_time_s, reason="fleet unreachable", peers=peers, needed=need)
                raise FleetUnreachableError(f"{len(peers)} of the {need} peers needed are reachable")
            scenario = roster_scenario(mission_id, entries, mission_spec)
            drone = scenario.drone(args.drone_id)
            summary, done = await run_mission(link, scenario, drone, options, log, zcfg, mission_id,
                                                    fleet, shutdown.stop, bus_options=link_guard_options(args))
            if done.outcome is not Outcome.COMPLETED:
                log("stopped", link.state.vehicle_time_s, reason=done.outcome.value,
                    **({"signal": shutdown.signal_name} if shutdown.signal_name else {}))
    finally:
        log.close()
    if args.out is not None:
        write_json(args.out / "onboard.json", {**summary, "controller": controller.value})
    return 0


@dataclass(frozen=True, slots=True)
class Wiring:
    """A drone that shares its process with the world and the fleet (``skybid run --in-process``): its vehicle
    link's transport, its gossip session and where its event lines go, instead of sockets, zenoh and stdout."""

    transport: Callable[[LinkEnd], Transport]
    session: Callable[[], Any] | None = None
    stream: IO[str] | None = None
    pose_clock: Callable[[], float] | None = None  # the world's clock: neighbours' poses age in vehicle time


async def _main(args: argparse.Namespace, shutdown: Shutdown, wiring: Wiring | None = None) -> int:
    apply_fleet(args)
    if args.scenario is None:
        return await _main_roster(args, shutdown)
    scenario = load_scenario(args.scenario)
    if args.no_rebid:
        scenario = scenario.with_mission(rebid=False)
    drone = scenario.drone(args.drone_id)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    log = EventLog(args.drone_id, args.out / "events.jsonl" if args.out else None,
                   wiring.stream if wiring is not None else None)
    controller = ControllerKind(args.controller) if args.controller else scenario.mission.controller
    options = RunOptions(controller, args.out, bypass=not args.no_bypass,
                         own_control=OwnControl(args.own_control) if args.own_control else None,
                         response_lag_s=args.response_lag_s)
    signing = signing_from_key_file(args.signing_key) if args.signing_key else None
    config = LinkConfig(vehicle_sysid=args.drone_id, flavor=Flavor(args.flavor) if args.flavor else None,
                        signing=signing)
    fleet = fleet_options(args)
    route_fence(drone.base_enu_m, scenario.mission.takeoff_alt_m, fleet.max_alt_m, fleet.fence_radius_m)  # check
    wall0 = time.monotonic()
    url = args.vehicle if wiring is not None else await resolve_ports_url(args.vehicle, args.drone_id)
    try:
        async with open_link(url, config, transport=wiring.transport if wiring is not None else None) as link:
            log("connected", link.state.vehicle_time_s, flavor=link.flavor.value if link.flavor else "?")
            kill_task = start_kill(scenario, args, link, log) if args.inject_faults else None  # noqa: F841
            link_log = asyncio.get_running_loop().create_task(log_link_events(link, log))  # noqa: F841
            shutdown.supervised = True
            fleet = await with_frame(link, fleet, scenario.origin if args.origin == "scenario" else args.origin, log)
            if scenario.mission.kind is MissionKind.CIRCLE:
                done = await supervise(run_circle(link, scenario, drone, options, log), link, None, shutdown.stop,
                                       fleet.on_exit, log)
                summary = done.result if isinstance(done.result, dict) else {}
                outcome = done.outcome
            else:
                from onboard.mission.runner import run_mission

                zcfg = zenoh_config(args)
                bus_options = fault_bus_options(scenario, args, link) if args.inject_faults else {}
                bus_options |= link_guard_options(args)
                if wiring is not None and wiring.session is not None:
                    bus_options["session_factory"] = wiring.session
                if wiring is not None and wiring.pose_clock is not None:
                    bus_options["pose_clock"] = wiring.pose_clock
                summary, done = await run_mission(link, scenario, drone, options, log, zcfg,
                                                        args.mission or scenario.name, fleet, shutdown.stop,
                                                        bus_options=bus_options)
                outcome = done.outcome
            if outcome is not Outcome.COMPLETED:
                log("stopped", link.state.vehicle_time_s, reason=outcome.value,
                    **({"signal": shutdown.signal_name} if shutdown.signal_name else {}))
            control = control_timing(link.stats)
    finally:
        log.close()
    if args.out is not None:
        write_json(args.out / "onboard.json", {**summary, "wall_s": time.monotonic() - wall0,
                                               "controller": controller.value, "control": control})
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
    shutdown = Shutdown()
    task = loop.create_task(_main(args, shutdown))

    def on_signal(sig: signal.Signals) -> None:
        if shutdown.stop.is_set():  # a second signal while shutting down: go now
            print(f"drone={args.drone_id} event=stopped reason=second_signal signal={sig.name}", flush=True)
            os._exit(128 + sig.value)
        print(f"drone={args.drone_id} event=signal signal={sig.name}", flush=True)
        shutdown.signal_name = sig.name
        shutdown.stop.set()
        if not shutdown.supervised:
            task.cancel()  # still starting: nothing to hand back

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, on_signal, sig)
    try:
        return loop.run_until_complete(task)
    except asyncio.CancelledError:
        print(f"drone={args.drone_id} event=stopped reason=signal", flush=True)
        return 0
    except (ScenarioError, EndpointError, SigningKeyError, KeyError, ValueError) as err:
        print(f"python -m onboard: error: {err}", file=sys.stderr)
        return 2
    except (ConnectError, ActionError, LinkError, FleetUnreachableError) as err:
        print(f"drone={args.drone_id} event=failed reason=\"{err}\"", flush=True)
        return 1
    except Exception as err:  # a crash of the mission logic: the vehicle was handed back first (daemon)
        logging.getLogger("onboard").exception("mission crashed")
        print(f"drone={args.drone_id} event=failed reason=\"{type(err).__name__}: {err}\"", flush=True)
        return 1
    finally:
        loop.close()


async def run_wired(argv: list[str], wiring: Wiring, shutdown: Shutdown | None = None) -> int:
    """One drone of an in-process fleet: ``python -m onboard ARGV``'s mission and exit code, in the caller's
    event loop, over ``wiring`` (no signal handlers, no loop of its own; event lines go to ``wiring.stream``)."""
    parser = argparse.ArgumentParser(prog="python -m onboard", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    shutdown = shutdown or Shutdown()
    out = wiring.stream or sys.stdout
    try:
        return await _main(args, shutdown, wiring)
    except (ScenarioError, EndpointError, SigningKeyError, KeyError, ValueError) as err:
        print(f"python -m onboard: error: {err}", file=out, flush=True)
        return 2
    except (ConnectError, ActionError, LinkError, FleetUnreachableError) as err:
        print(f"drone={args.drone_id} event=failed reason=\"{err}\"", file=out, flush=True)
        return 1
    except Exception as err:  # a crash of the mission logic: the vehicle was handed back first (daemon)
        logging.getLogger("onboard").exception("mission crashed")
        print(f"drone={args.drone_id} event=failed reason=\"{type(err).__name__}: {err}\"", file=out, flush=True)
        return 1
