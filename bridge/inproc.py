"""``skybid run --in-process``: the world and every drone's onboard module in one process and one event loop
(adapter: wires `simvehicle.memory` to `onboard`'s vehicle links and gossip; neither side imports the other).

What stays the same as the multi-process run (`bridge.launcher.run`): the scenario, the onboard module's
arguments and mission code, the MAVLink 2 frames (signed with a fresh key per vehicle, as on the wire) and the
gossip payloads and keys, the files every side writes, and `bridge.results.collect` over them. What differs:
the vehicle links are in-memory datagram links (`onboard.vehicle.transports.MemoryTransport` ↔
`simvehicle.memory.MemoryEndpoint`), gossip runs over an in-process mesh
(`onboard.gossip.memory_session.MemoryMesh`) instead of zenoh, and the world steps as soon as every answer is
in, with no grace timer (`simvehicle.memory.MemoryRunner`). Not for real autopilots, external vehicles, the
ground bridge, a fleet keystore or injected faults (those are field-like runs: the multi-process mode).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

from bridge.launcher import LOCKSTEP_FLEET_TIMEOUT_S, SIM_RESPONSE_LAG_S, RunRequest, default_out_dir
from bridge.progress import Progress
from bridge.results import collect
from onboard.vehicle.transports import LinkEnd, MemoryTransport, Transport
from skybid.scenario import MissionKind, ScenarioError
from skybid.scenario_files import load_scenario
from skybid.signing import write_run_keys

if TYPE_CHECKING:  # the world and the onboard stack are imported inside the run: their imports count in its time
    from simvehicle.memory import MemoryEndpoint

STALL_S = 60.0  # wall seconds without the answer of a partner that can answer: a bug, logged and released
# A drone holds its tick's answer while the fleet agrees an epoch: with no grace to stay under (the
# multi-process world's is 3 s), an epoch's allocation never lets vehicle time pass, however slow the machine.
AGREE_HOLD_S = STALL_S / 2


def check_request(req: RunRequest) -> None:
    """A clear error for what the in-process mode does not do."""
    unsupported = [name for name, on in (
        ("--vehicle", bool(req.external_vehicles)), ("--autopilot", req.autopilot is not None),
        ("--bridge", req.bridge), ("--secure/--fleet", req.secure or req.fleet_dir is not None),
        ("--speed other than max", req.speed != "max")) if on]
    if unsupported:
        raise ScenarioError(f"--in-process does not support {', '.join(unsupported)}: run without --in-process")


def _onboard_argv(req: RunRequest, ref: str, drone_id: int, ddir: Path, controller: str, mission_id: str,
                  key: Path | None) -> list[str]:
    """The arguments `bridge.launcher.run` gives ``python -m onboard`` (minus the sockets)."""
    args = ["--scenario", ref, "--id", str(drone_id), "--vehicle", f"memory:vehicle{drone_id}", "--out", str(ddir),
            "--controller", controller, "--mission", mission_id, "--fleet-timeout-s", str(LOCKSTEP_FLEET_TIMEOUT_S),
            "--agree-hold-s", str(AGREE_HOLD_S), "--response-lag-s", str(SIM_RESPONSE_LAG_S)]
    if req.own_control is not None:
        args += ["--own-control", req.own_control]
    if not req.bypass:
        args.append("--no-bypass")
    if not req.rebid:
        args.append("--no-rebid")
    if req.stay_s is not None:
        args += ["--idle-timeout-s", str(req.stay_s)]
    if key is not None:
        args += ["--signing-key", str(key)]
    return args


async def run_in_process(req: RunRequest) -> dict[str, Any]:
    """Run ``req`` in this process; the same ``result.json`` as `bridge.launcher.run`."""
    wall0 = time.monotonic()
    check_request(req)
    scenario = load_scenario(req.scenario_ref)
    if scenario.faults.active or scenario.bridge:
        raise ScenarioError(f"scenario {scenario.name!r} injects faults or starts the ground bridge: "
                            "run it without --in-process")
    from onboard.cli.daemon import Wiring, run_wired
    from onboard.gossip.memory_session import MemoryMesh
    from simvehicle.memory import MemoryRunner
    from simvehicle.record import RunRecorder
    from simvehicle.world.config import load_world
    from simvehicle.world.world import World
    from skybid.mavcodec import SigningConfig, signing_timestamp
    from skybid.signing import load_key

    ref = req.scenario_ref if not Path(req.scenario_ref).exists() else str(Path(req.scenario_ref).resolve())
    out = req.out_dir or default_out_dir(scenario.name)
    out.mkdir(parents=True, exist_ok=True)
    controller = req.controller or scenario.mission.controller
    ids = [d.drone_id for d in scenario.drones]
    keys = write_run_keys(out / "keys", ids) if req.signing else {}
    config = load_world(ref)
    if req.flavor is not None:
        from skybid.flavors import Flavor

        config = dataclasses.replace(config, vehicles=tuple(
            dataclasses.replace(v, flavor=Flavor(req.flavor)) for v in config.vehicles))
    world = World(config)
    epoch = time.time()
    ts = signing_timestamp(epoch)
    servers = []
    from simvehicle.mavlink.server import VehicleServer

    for v in world.vehicles:
        signing = (SigningConfig(load_key(keys[v.sysid]), initial_timestamp=ts, accept_unsigned=False)
                   if v.sysid in keys else None)
        servers.append(VehicleServer(v, config.origin, signing, epoch_unix_s=epoch))
    runner = MemoryRunner(world, servers, stall_s=STALL_S)
    recorder = RunRecorder(world, servers, epoch, tlog_dir=out, events_path=out / "sim_events.jsonl",
                           trace_path=out / "trace.csv")
    runner.on_tick = recorder.after_tick
    runner.on_event = recorder.event
    world.warm_up()
    mesh: MemoryMesh | None = None
    if scenario.mission.kind is not MissionKind.CIRCLE:  # a circle has no fleet: no gossip stack to import
        import zenoh  # the bus compares sample kinds with zenoh's enum (no session is opened)

        mesh = MemoryMesh(kinds=(zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE))
        from onboard.allocation.auction import share_finish_guard

        share_finish_guard(threading.Lock())
    mission_id = f"{scenario.name}-inproc"[:64]
    (out / "mesh.json").write_text(json.dumps({"mission": mission_id, "in_process": True}))
    codes: dict[int, int] = {}
    stopped = False
    streams: list[IO[str]] = []

    echo = None if req.quiet else Progress(scenario)

    def wiring_for(drone_id: int, stream: IO[str]) -> Wiring:
        endpoint = runner.endpoint(drone_id)

        def make(link: LinkEnd) -> Transport:
            transport = MemoryTransport(link, endpoint.send)
            endpoint.attach(transport.deliver)
            return _Closing(transport, endpoint)

        return Wiring(make, mesh.open if mesh is not None else None, stream, lambda: world.t_s)

    async def drone(drone_id: int) -> None:
        ddir = out / f"drone{drone_id}"
        ddir.mkdir(exist_ok=True)
        log_file = open(ddir / "onboard.log", "w")  # noqa: SIM115 - closed after the run
        stream = cast(IO[str], _Lines(log_file, echo))  # a text stream EventLog prints to
        streams.append(stream)
        argv = _onboard_argv(req, ref, drone_id, ddir, controller.value, mission_id, keys.get(drone_id))
        try:
            codes[drone_id] = await run_wired(argv, wiring_for(drone_id, stream))
        finally:
            runner.endpoint(drone_id).detach()

    budget_s = scenario.mission.time_limit_s + 120
    started_s = 0.0
    world_task: asyncio.Task[Any] | None = None
    try:
        async with asyncio.timeout(budget_s):
            drones = [asyncio.create_task(drone(i)) for i in ids]

            async def world_run() -> None:
                await runner.wait_for_clients()
                await runner.run()

            world_task = asyncio.create_task(world_run())
            started_s = time.monotonic() - wall0
            await asyncio.gather(*drones)
    except TimeoutError:
        pass
    except asyncio.CancelledError:
        stopped = True
        current = asyncio.current_task()
        if current is not None:
            current.uncancel()
    finally:
        runner.stop()
        if world_task is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await world_task
        recorder.event("mavlink", vehicles=_codec_stats(servers))
        recorder.event("stopped", sim_s=round(world.t_s, 3))
        recorder.close()
        for stream in streams:
            stream.close()
    for i in ids:
        codes.setdefault(i, -9)
    wall_s = time.monotonic() - wall0
    result = collect(scenario if req.rebid else scenario.with_mission(rebid=False), out, controller, codes, wall_s)
    result["stopped_by_operator"] = stopped
    result["in_process"] = True
    # Where the wall time went: set-up before the first tick (imports, kernels, files), the lockstep loop.
    result["timing"] = {"setup_s": round(started_s, 3), "loop_s": round(runner.stats.wall_s, 3),
                        "ticks": runner.stats.ticks, "held_s": round(runner.held_s, 3),
                        "loop_us_per_tick": round(1e6 * runner.stats.wall_s / max(1, runner.stats.ticks), 1)}
    (out / "result.json").write_text(json.dumps(result, indent=2))
    if stopped:
        raise asyncio.CancelledError
    return result


def _codec_stats(servers: list[Any]) -> Any:
    from simvehicle import faults as sim_faults

    return sim_faults.codec_stats(servers)


class _Closing(Transport):
    """The drone's transport; closing it tells the world the client is gone (a process that exits)."""

    def __init__(self, inner: Transport, endpoint: MemoryEndpoint) -> None:
        self.inner = inner
        self.endpoint = endpoint

    def send(self, frames: list[bytes]) -> None:
        self.inner.send(frames)

    def close(self) -> None:
        self.inner.close()
        self.endpoint.detach()


class _Lines(io.TextIOBase):
    """A drone's event lines: into its onboard.log, and each whole line to the progress display (as the
    launcher's pump does with an onboard process's stdout)."""

    def __init__(self, sink: IO[str], echo: Callable[[str], None] | None) -> None:
        self.sink = sink
        self.echo = echo
        self.partial = ""

    def write(self, text: str) -> int:
        self.sink.write(text)
        if self.echo is not None:
            self.partial += text
            *lines, self.partial = self.partial.split("\n")
            for line in lines:
                self.echo(line)
        return len(text)

    def flush(self) -> None:
        if not self.sink.closed:
            self.sink.flush()

    def close(self) -> None:
        super().close()
        self.sink.close()
