"""``skybid sim``: run a world of simulated MAVLink 2 quadrotors on loopback."""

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
from pathlib import Path

from simvehicle import faults as sim_faults
from simvehicle.mavlink.server import VehicleServer
from simvehicle.record import RunRecorder
from simvehicle.run import SimRunner
from simvehicle.world.config import ConfigError, load_world
from simvehicle.world.params import QuadParams
from simvehicle.world.world import VehicleSpec, World, WorldConfig
from skybid.flavors import Flavor
from skybid.frames import GeoOrigin
from skybid.mavcodec import SigningConfig, signing_timestamp
from skybid.scenario_files import load_scenario
from skybid.signing import SigningKeyError, load_key

log = logging.getLogger("skybid.sim")


def _speed(text: str) -> float | None:
    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'max', got {text!r}") from None
    if not value > 0 or not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"speed must be positive, got {text!r}")
    return value


def _flavors(text: str) -> list[Flavor]:
    try:
        return [Flavor(part.strip()) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"flavours are px4 or ardupilot (comma-separated per vehicle), got {text!r}"
                                         ) from None


def _origin(text: str) -> GeoOrigin:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT_AMSL, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")
    return GeoOrigin(lat, lon, alt)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}") from None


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


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--vehicles", type=int, default=None, metavar="N", help="number of vehicles (default 1)")
    src.add_argument("--scenario", metavar="NAME|FILE",
                     help="built-in scenario or TOML file: its [world] and [[drones]]")
    p.add_argument("--flavor", type=_flavors, default=None, metavar="px4|ardupilot[,...]",
                   help="autopilot flavour, one for all or one per vehicle (default px4, or the scenario's)")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="K|max",
                   help="K x real time, or 'max' for lockstep with the setpoint streams (default 1)")
    p.add_argument("--port", type=_port, default=14540, metavar="BASE",
                   help="UDP port of vehicle 1; vehicle i uses BASE+i-1; 0 picks free ports (default 14540)")
    p.add_argument("--tcp", action="store_true", help="also serve TCP on 5760+10(i-1), as ArduPilot SITL does")
    p.add_argument("--tcp-port", type=_port, default=5760, metavar="BASE", help="TCP base port (0: free ports)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--ports-file", type=Path, metavar="FILE", help="write each vehicle's endpoints as JSON")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds of sim time")
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON,ALT", help="geodetic origin")
    p.add_argument("--spacing", type=float, default=3.0, metavar="M", help="vehicle spacing along x (default 3 m)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter on every vehicle (repeatable)")
    p.add_argument("--airframe", choices=sorted(AIRFRAMES), default=None,
                   help="the vehicles' airframe: paper (default, or the scenario's), px4-sih (PX4 SIH's quadx: 1 kg, "
                        "4 x 5 N, linear drag 1 N/(m/s)) or arducopter-sitl (ArduPilot SITL's built-in frame: 3 kg, "
                        "its drag); see docs/fidelity.md")
    p.add_argument("--dynamics", choices=("fast", "real"), default="fast",
                   help="fast (default): take-off, landing and setpoints act at once; real: the autopilot's own "
                        "response as the real one's (take-off ramp, land detector, ArduPilot's input shaping, "
                        "PID velocity loop); see docs/fidelity.md")
    p.add_argument("--battery-ah", type=float, default=2.0, metavar="AH", help="battery capacity (default 2.0)")
    p.add_argument("--prearm-delay", type=float, default=None, metavar="S",
                   help="seconds after boot before the vehicle is armable (default: px4 2, ardupilot 8)")
    p.add_argument("--boot-timeline", choices=("fast", "real"), default="fast",
                   help="fast (default): MAVLink at once, ready after --prearm-delay. real: the real autopilots' "
                        "boot in vehicle time, as measured on their SITL at 1x: PX4 streams from 0.5 s, armable "
                        "at 4.2 s; ArduCopter HEARTBEAT at 0.9 s, EKF origin and home at 19.8 s, armable at 23.4 s "
                        "in modes that need no position, position (LOCAL_POSITION_NED, arming in GUIDED/LOITER/"
                        "AUTO/RTL) at 41.4 s (docs/fidelity.md)")
    p.add_argument("--signing-key", type=Path, action="append", default=[], metavar="[SYSID=]FILE",
                   help="MAVLink 2 signing key file (for all vehicles, or SYSID=FILE per vehicle)")
    p.add_argument("--require-signing", action="store_true",
                   help="drop (and count) unsigned and wrongly signed frames")
    p.add_argument("--grace", type=float, default=0.5, metavar="S",
                   help="lockstep: wall seconds to wait for a setpoint answer (default 0.5)")
    p.add_argument("--spin-us", type=_spin, default=None, metavar="US|auto",
                   help="lockstep: busy-poll this long for an answer before sleeping (default auto: 300 when "
                        "there are spare cores for the clients, else 0)")
    p.add_argument("--wait-for-clients", action="store_true",
                   help="keep the clock at 0 until every vehicle has heard from a client")
    p.add_argument("--tlog-dir", type=Path, metavar="DIR", help="write vehicle<ID>.tlog for every vehicle")
    p.add_argument("--events-file", type=Path, metavar="FILE", help="write collisions/depletions as JSON lines")
    p.add_argument("--trace-file", type=Path, metavar="FILE", help="write a ground-truth trace CSV")
    p.add_argument("--trace-hz", type=float, default=20.0, metavar="HZ", help="trace rate (default 20)")
    p.add_argument("--inject-faults", action="store_true",
                   help="apply the scenario's [faults]: MAVLink link loss/latency/outages, motors_off failures")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


#: ``--airframe``: the quadrotor model a run's vehicles fly (the calibration runs compare like with like).
AIRFRAMES = {"paper": QuadParams.paper, "px4-sih": QuadParams.px4_sih, "arducopter-sitl": QuadParams.arducopter_sitl}


def build_world(args: argparse.Namespace) -> WorldConfig:
    real_boot = getattr(args, "boot_timeline", "fast") == "real"
    if real_boot and args.prearm_delay is not None:
        raise ConfigError("--prearm-delay and --boot-timeline real both set the boot delays; give one")
    world = _build_world(args)
    airframe = getattr(args, "airframe", None)
    real = getattr(args, "dynamics", "fast") == "real"
    if airframe is None and not real and not real_boot:
        return world
    specs = []
    for v in world.vehicles:
        if airframe is not None:
            v = dataclasses.replace(v, quad=AIRFRAMES[airframe]())
        specs.append(dataclasses.replace(v, real_dynamics=real or v.real_dynamics, real_boot=real_boot or v.real_boot))
    return dataclasses.replace(world, vehicles=tuple(specs))


def _build_world(args: argparse.Namespace) -> WorldConfig:
    flavors = args.flavor or [Flavor.PX4]
    if args.scenario is not None:
        world = load_world(args.scenario)
        if args.flavor is None:
            return world
        n = len(world.vehicles)
        if len(flavors) not in (1, n):
            raise ConfigError(f"--flavor lists {len(flavors)} flavours for {n} vehicles")
        specs = tuple(dataclasses.replace(v, flavor=flavors[i if len(flavors) > 1 else 0])
                      for i, v in enumerate(world.vehicles))
        return dataclasses.replace(world, vehicles=specs)
    n = args.vehicles if args.vehicles is not None else 1
    if not 1 <= n <= 250:
        raise ConfigError(f"--vehicles must be 1..250, got {n}")
    if len(flavors) not in (1, n):
        raise ConfigError(f"--flavor lists {len(flavors)} flavours for {n} vehicles")
    if not args.battery_ah > 0:
        raise ConfigError(f"--battery-ah must be positive, got {args.battery_ah}")
    specs = tuple(
        VehicleSpec(sysid=i + 1, flavor=flavors[i if len(flavors) > 1 else 0],
                    home_enu_m=(args.spacing * i, 0.0, 0.0), quad=QuadParams.paper(),
                    battery_capacity_ah=args.battery_ah, prearm_delay_s=args.prearm_delay,
                    param_overrides=tuple(args.param))
        for i in range(n))
    return WorldConfig(specs, origin=args.origin or GeoOrigin())


def _signing(args: argparse.Namespace, sysids: list[int]) -> dict[int, SigningConfig]:
    keys: dict[int, bytes] = {}
    for item in args.signing_key:
        text = str(item)
        head, sep, tail = text.partition("=")
        if sep and head.isdigit():
            keys[int(head)] = load_key(Path(tail))
        else:
            key = load_key(item)
            for s in sysids:
                keys.setdefault(s, key)
    if args.require_signing and set(keys) != set(sysids):
        raise ConfigError("--require-signing needs a --signing-key for every vehicle")
    ts = signing_timestamp(time.time())
    return {s: SigningConfig(k, initial_timestamp=ts, accept_unsigned=not args.require_signing)
            for s, k in keys.items()}


async def _run(args: argparse.Namespace, config: WorldConfig, signing: dict[int, SigningConfig]) -> int:
    world = World(config)
    epoch = time.time()
    servers = [VehicleServer(v, config.origin, signing.get(v.sysid), epoch_unix_s=epoch) for v in world.vehicles]
    tcp = args.tcp_port if args.tcp else None
    spin_us = args.spin_us
    if spin_us is None:
        # Spinning only pays when every client process can have a core of its own while the world spins.
        spin_us = 300.0 if len(servers) + 1 <= (os.cpu_count() or 1) else 0.0
    runner = SimRunner(world, servers, args.speed, host=args.host, udp_base_port=args.port, tcp_base_port=tcp,
                       grace_s=args.grace, spin_s=spin_us * 1e-6)
    try:
        await runner.open()
    except OSError as err:
        log.error("cannot open endpoints: %s", err)
        return 1
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, runner.stop)
    recorder = None
    if args.tlog_dir or args.events_file or args.trace_file:
        recorder = RunRecorder(world, servers, epoch, tlog_dir=args.tlog_dir, events_path=args.events_file,
                               trace_path=args.trace_file, trace_hz=args.trace_hz)
        runner.on_tick = recorder.after_tick
        runner.on_event = recorder.event
    if args.inject_faults:
        runner.on_tick = sim_faults.install(load_scenario(args.scenario).faults, world, servers, recorder,
                                            runner.on_tick)
    world.warm_up()  # before the ports are announced: a client that connects finds a world that ticks
    if args.ports_file is not None:
        runner.write_ports_file(args.ports_file)
    for ep in runner.endpoints:
        log.info("vehicle %s (%s): udp %s%s", ep["sysid"], ep["flavor"], ep["udp"],
                 f", tcp {ep['tcp']}" if "tcp" in ep else "")
    mode = "lockstep" if args.speed is None else f"{args.speed:g}x real time"
    log.info("world running, %d vehicle(s), %s", len(servers), mode)
    try:
        if args.wait_for_clients:
            await runner.wait_for_clients()
        stats = await runner.run(args.duration)
    finally:
        await runner.close()
        if recorder is not None:
            if args.inject_faults:
                recorder.event("link_faults", vehicles=sim_faults.link_stats(servers))
            recorder.event("mavlink", vehicles=sim_faults.codec_stats(servers))  # what was rejected, by cause
            recorder.event("stopped", sim_s=round(world.t_s, 3))
            recorder.close()
    dropped = sum(ch.codec.stats.frames_dropped for s in servers for ch in s.channels.values())
    log.info("stopped at t=%.2f s after %.2f s wall (%.1fx real time), %d collision(s), %d bad frame(s) dropped",
             stats.sim_s, stats.wall_s, stats.real_time_factor, len(stats.collisions), dropped)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skybid sim", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    try:
        config = build_world(args)
        signing = _signing(args, [v.sysid for v in config.vehicles])
        if args.inject_faults and args.scenario is None:
            raise ConfigError("--inject-faults needs --scenario (the faults are its [faults] section)")
    except (ConfigError, SigningKeyError, ValueError) as err:
        print(f"skybid sim: error: {err}", file=sys.stderr)
        return 2
    return asyncio.run(_run(args, config, signing))
