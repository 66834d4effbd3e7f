"""``skybid run``, the launcher that runs a fleet: start a simulated world (or real SITL autopilots) and one
onboard process per drone, and the bridge if asked, stop them all on every exit path, and hand the run folder to
`bridge.results` for ``result.json`` and plots (adapter: processes and files).

Processes: ``python -m simvehicle`` (lockstep by default) and ``python -m onboard`` per drone, talking
MAVLink over loopback UDP on free ports. With ``--vehicle ID=URL`` a drone flies an external autopilot
instead (a real PX4/ArduPilot SITL or a vehicle); then no simulator is started for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import functools
import json
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.progress import Progress
from bridge.results import collect
from skybid.portsfile import PORTS_PREFIX
from skybid.scenario import ControllerKind, ScenarioError
from skybid.scenario_files import load_scenario
from skybid.signing import write_key, write_run_keys
from skybid.testing import stop_process

if TYPE_CHECKING:
    pass

FLEET_SYSID = 251  # the bridge's fleet system (skybid bridge --sysid default)

STARTUP_TIMEOUT_S = 60.0
#: skybid's simulated vehicles' acceleration response lag (attitude loop and rotors), measured from the executed
#: against the commanded acceleration over S1: 40 ms (the real autopilots' is the onboard module's default).
SIM_RESPONSE_LAG_S = 0.04


@dataclass(frozen=True, slots=True)
class RunRequest:
    scenario_ref: str  # built-in name or path, passed on to the child processes
    controller: ControllerKind | None = None
    speed: str = "max"
    out_dir: Path | None = None
    external_vehicles: dict[int, str] = field(default_factory=dict)
    bypass: bool = True
    quiet: bool = False
    flavor: str | None = None  # override every simulated drone's autopilot flavour
    rebid: bool = True  # False: --no-rebid, a returning drone keeps its tasks
    signing: bool = True  # MAVLink 2 signing onboard <-> simulated vehicle, a fresh key per vehicle and run
    bridge: bool = False  # start the ground bridge even if the scenario does not ask for it
    bridge_args: tuple[str, ...] = ()  # extra `skybid bridge` arguments (e.g. more --gcs links)
    secure: bool = False  # a fleet keystore in OUT/fleet: mTLS zenoh, ACL by certificate, its signing keys
    fleet_dir: Path | None = None  # --secure with this keystore (skybid fleet provision) instead of a fresh one
    autopilot: str | None = None  # px4 | arducopter: one real SITL process per drone (docs/autopilots.md)
    autopilot_bin: str | None = None  # default: $SKYBID_PX4 / $SKYBID_ARDUCOPTER, else ../shared/sitl
    speedup: float | None = None  # the autopilots' speed-up (default: chosen for the machine)
    idle_timeout_s: float | None = None  # finished drones wait this long for new tasks (default: see stay_s)
    own_control: str | None = None  # circle missions: hold | track, the autopilot's own controller flies (noise floor)

    @property
    def stay_s(self) -> float | None:
        """How long finished drones stay for new tasks (wall seconds idle): ``idle_timeout_s`` if given, else
        until the operator stops the run when they attached a bridge (``--bridge``), else not at all."""
        if self.idle_timeout_s is not None:
            return self.idle_timeout_s
        return math.inf if self.bridge else None


LOCKSTEP_GRACE_S = 3.0  # > onboard.mission.runner.AGREE_HOLD_S (2 s)
LOCKSTEP_FLEET_TIMEOUT_S = 900.0  # wall seconds a lockstep drone waits for the mesh and epoch 0 (default 60 s)


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def distinct_free_tcp_ports(n: int) -> list[int]:
    """``n`` different free loopback ports (at least one)."""
    ports: list[int] = []
    while len(ports) < max(1, n):
        port = free_tcp_port()
        if port not in ports:
            ports.append(port)
    return ports


def default_out_dir(name: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{name}-{stamp}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


async def _wait_file(path: Path, proc: asyncio.subprocess.Process, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while not path.exists():
            if proc.returncode is not None:
                raise RuntimeError(f"simulator exited with {proc.returncode}; see {path.parent / 'sim.log'}")
            await asyncio.sleep(0.02)  # waiting for a condition, bounded above


async def _pump_lines(stream: asyncio.StreamReader, sink: Path, echo: Callable[[str], None] | None) -> None:
    with open(sink, "w") as f:
        while line := await stream.readline():
            text = line.decode(errors="replace").rstrip("\n")
            f.write(text + "\n")
            f.flush()
            if echo is not None:
                echo(text)


async def run(req: RunRequest) -> dict[str, Any]:
    scenario = load_scenario(req.scenario_ref)
    autopilot = None
    if req.autopilot is not None:  # before anything starts: a missing binary is a one-line error
        from bridge.autopilots.launch import resolve

        autopilot = resolve(req.autopilot, req.autopilot_bin, req.speedup, len(scenario.drones))
    ref = req.scenario_ref if not Path(req.scenario_ref).exists() else str(Path(req.scenario_ref).resolve())
    out = req.out_dir or default_out_dir(scenario.name)
    out.mkdir(parents=True, exist_ok=True)
    controller = req.controller or scenario.mission.controller
    wall0 = time.monotonic()
    codes: dict[int, int] = {}
    stopped = False  # by the operator
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    echo: Callable[[str], None] | None = None if req.quiet else Progress(scenario)
    sim: asyncio.subprocess.Process | None = None
    urls: dict[int, str] = dict(req.external_vehicles)
    simulated = [d.drone_id for d in scenario.drones if d.drone_id not in urls and autopilot is None]
    onboards: dict[int, asyncio.subprocess.Process] = {}
    pumps: list[asyncio.Task[None]] = []
    bridges: list[asyncio.subprocess.Process] = []  # the run's bridge, and the one restarted after a crash
    supervisor: asyncio.Task[None] | None = None
    fleet = None
    if req.secure or req.fleet_dir:
        from bridge.provision import run_keystore  # cryptography: imported only for secure runs

        fleet = run_keystore([d.drone_id for d in scenario.drones], out / "fleet", req.fleet_dir)
    if fleet is not None and not req.signing:
        raise ScenarioError("--secure signs every MAVLink link: it cannot be combined with --no-signing")
    if fleet is not None:
        keys = {d: fleet.vehicle_key(d) for d in simulated}
    else:
        keys = write_run_keys(out / "keys", simulated) if req.signing and simulated else {}
    fleet_args = ["--fleet", str(fleet.root)] if fleet is not None else []
    ground_args = ["--ground-name", fleet.ground[0]] if fleet is not None and fleet.ground else []
    sim_signing = [a for s, f in keys.items() for a in ("--signing-key", f"{s}={f}")]
    fault_args = ["--inject-faults"] if scenario.faults.active else []
    autopilots = contextlib.AsyncExitStack()  # the real autopilots: stopped last, after the onboard processes
    try:
        if autopilot is not None:
            from bridge.autopilots.fleet import autopilot_fleet

            urls.update((await autopilots.enter_async_context(autopilot_fleet(
                autopilot.kind, scenario, out, autopilot.binary, autopilot.speedup))).urls)
        if simulated:
            ports = out / "ports.json"
            ports.unlink(missing_ok=True)  # a reused --out folder must not hand us a previous run's ports
            with open(out / "sim.log", "wb") as log:
                sim = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "simvehicle", "--scenario", ref, "--port", "0", "--ports-file", str(ports),
                    "--speed", req.speed, "--tlog-dir", str(out), "--events-file", str(out / "sim_events.jsonl"),
                    "--trace-file", str(out / "trace.csv"), "--log-level", "WARNING", "--wait-for-clients",
                    # A drone holds a tick's answer up to AGREE_HOLD_S while the fleet agrees an epoch: the
                    # world must wait longer than that, or allocation would take vehicle time.
                    "--grace", str(LOCKSTEP_GRACE_S),
                    *(["--flavor", req.flavor] if req.flavor else []),
                    *sim_signing, *(["--require-signing"] if keys else []), *fault_args,
                    stdin=asyncio.subprocess.DEVNULL, stdout=log, stderr=log, env=env)
            # The drones start now and take their vehicle's URL from the ports file once the world writes it:
            # their imports and zenoh start-up overlap the world's (≈ 0.4 s of every run).
            for sysid in simulated:
                urls[sysid] = f"{PORTS_PREFIX}{ports}"
        mesh_ports = distinct_free_tcp_ports(len(scenario.drones))  # the first drone's is the mesh's seed
        mission_id = f"{scenario.name}-{os.getpid()}"[:64]
        # Where the mesh is, for `skybid bridge` / `skybid status` started by hand.
        (out / "mesh.json").write_text(json.dumps({"mission": mission_id, "zenoh_connect": mesh_ports,
                                                   **({"fleet": str(fleet.root)} if fleet is not None else {})}))
        bridge_fault = scenario.faults.bridge
        if scenario.bridge or req.bridge or bridge_fault is not None:
            # The fleet system (sysid 251) gets a key of its own: what ground stations sign commands to it with.
            fleet_key: dict[int, Path] = {}
            if fleet is not None:
                fleet_key[FLEET_SYSID] = fleet.fleet_key()
            elif req.signing:
                write_run_keys(out / "keys", [])  # the owner-only folder
                fleet_key[FLEET_SYSID] = out / "keys" / f"fleet{FLEET_SYSID}.key"
                fleet_key[FLEET_SYSID].unlink(missing_ok=True)  # a read-only key file of an earlier run
                write_key(fleet_key[FLEET_SYSID])
            bridge_args = [*(a for s, f in {**keys, **fleet_key}.items() for a in ("--signing-key", f"{s}={f}")),
                           *(fleet_args and [*fleet_args, *ground_args, "--zenoh-listen", "0"]), *req.bridge_args]
            bridges.append(await start_bridge(ref, mission_id, mesh_ports, out, env,
                                              [*bridge_args, *(["--inject-faults"] if bridge_fault else [])],
                                              allow_unsigned=not req.signing))
            if bridge_fault is not None and bridge_fault.restart:
                supervisor = asyncio.create_task(_supervise_bridge(bridges[0], functools.partial(
                    start_bridge, ref, mission_id, mesh_ports, out, env, bridge_args,
                    allow_unsigned=not req.signing, instance=2), bridges))
        for k, d in enumerate(scenario.drones):
            ddir = out / f"drone{d.drone_id}"
            ddir.mkdir(exist_ok=True)
            args = [sys.executable, "-m", "onboard", "--scenario", ref, "--id", str(d.drone_id),
                    "--vehicle", urls[d.drone_id], "--out", str(ddir), "--controller", controller.value,
                    "--mission", mission_id]
            # Zenoh peer mode on loopback, multicast off (parallel runs never meet): every drone listens on a
            # port of its own and dials every drone before it, so each pair has a configured endpoint that
            # zenoh retries until it connects. (Gossip scouting alone, from one seed, left some pairs of a
            # 20-drone fleet starting on 2 cores unconnected for good: the fleet never agreed.)
            args += ["--zenoh-listen", str(mesh_ports[k])]
            for port in mesh_ports[:k]:
                args += ["--zenoh-connect", str(port)]
            if autopilot is not None:
                from bridge.autopilots.launch import onboard_args

                args += onboard_args(autopilot)
            if d.drone_id in simulated:
                args += ["--response-lag-s", str(SIM_RESPONSE_LAG_S)]
            if autopilot is None and req.speed == "max":
                # Lockstep holds the vehicles' clock while the fleet agrees, so waiting costs no mission time;
                # a 20-drone epoch 0 takes minutes of wall time on 2 cores (docs/benchmarks.md, "Scale").
                args += ["--fleet-timeout-s", str(LOCKSTEP_FLEET_TIMEOUT_S)]
            if not req.bypass:
                args.append("--no-bypass")
            if req.own_control is not None:
                args += ["--own-control", req.own_control]
            if not req.rebid:
                args.append("--no-rebid")
            if req.stay_s is not None:
                args += ["--idle-timeout-s", str(req.stay_s)]
            if d.drone_id in keys:
                args += ["--signing-key", str(keys[d.drone_id])]
            args += fault_args + fleet_args
            proc = await asyncio.create_subprocess_exec(*args, stdin=asyncio.subprocess.DEVNULL,
                                                        stdout=asyncio.subprocess.PIPE,
                                                        stderr=asyncio.subprocess.STDOUT, env=env)
            assert proc.stdout is not None
            onboards[d.drone_id] = proc
            pumps.append(asyncio.create_task(_pump_lines(proc.stdout, ddir / "onboard.log", echo)))
        if sim is not None:
            await _wait_file(out / "ports.json", sim, STARTUP_TIMEOUT_S)  # a world that fails to start ends the run
        budget_s = scenario.mission.time_limit_s * (1.0 if req.speed == "max" else 1.0 / float(req.speed)) + 120
        if autopilot is not None:
            from bridge.autopilots.launch import budget_s as autopilot_budget_s

            budget_s = autopilot_budget_s(autopilot, scenario.mission.time_limit_s)
        budget_s += req.stay_s or 0.0  # inf: until the operator stops the run
        try:
            async with asyncio.timeout(None if math.isinf(budget_s) else budget_s):
                for drone_id, proc in onboards.items():
                    codes[drone_id] = await proc.wait()
        except TimeoutError:
            for drone_id, proc in onboards.items():
                codes.setdefault(drone_id, await stop_process(proc))
        for task in pumps:
            with contextlib.suppress(Exception):
                await task
    except asyncio.CancelledError:
        # The operator stopped the run (Ctrl-C, SIGTERM), in flight or still starting: stop every process as on
        # any exit, then keep what was flown (result.json) before passing the cancellation on.
        stopped = True
        current = asyncio.current_task()
        if current is not None:
            current.uncancel()
    finally:
        for drone_id, proc in onboards.items():
            codes.setdefault(drone_id, await stop_process(proc))
        if supervisor is not None:
            supervisor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await supervisor
        for bridge in bridges:
            await stop_process(bridge)
        if sim is not None:
            await stop_process(sim)
        await autopilots.aclose()
    wall_s = time.monotonic() - wall0
    result = collect(scenario if req.rebid else scenario.with_mission(rebid=False), out, controller, codes, wall_s,
                     autopilot)
    result["stopped_by_operator"] = stopped
    (out / "result.json").write_text(json.dumps(result, indent=2))
    if stopped:
        raise asyncio.CancelledError
    return result


async def start_bridge(scenario_ref: str, mission_id: str, mesh_ports: Sequence[int], out: Path,
                       env: Mapping[str, str],
                       extra: Sequence[str] = (), allow_unsigned: bool = False,
                       instance: int = 1) -> asyncio.subprocess.Process:
    """`skybid bridge` for this run: QGroundControl's udpout 14550 and a udpin on a free port (both written to
    bridge_ports.json), the fleet-wide recording in fleet.tlog; it dials the mesh like a drone. Its links are
    signed-only unless the run does not sign (``allow_unsigned``); any ``--gcs*`` link in ``extra`` replaces them.
    A bridge restarted after a crash (``instance`` 2, 3, ...) writes its own files (bridge-2.log, fleet-2.tlog,
    ...): the crashed one's recording is kept. It dials every drone's port (``mesh_ports``)."""
    kind = "--gcs-allow-unsigned" if allow_unsigned else "--gcs"
    own_links = any(a.split("=", 1)[0] in ("--gcs", "--gcs-allow-unsigned") for a in extra)
    gcs = [] if own_links else [kind, "udpout://127.0.0.1:14550", kind, "udpin://127.0.0.1:0"]
    n = "" if instance == 1 else f"-{instance}"
    with open(out / f"bridge{n}.log", "wb") as log:
        return await asyncio.create_subprocess_exec(
            sys.executable, "-m", "bridge.cli", "bridge", "--mission", mission_id, "--scenario", scenario_ref,
            *(a for port in mesh_ports for a in ("--zenoh-connect", str(port))), *gcs,
            "--ports-file", str(out / f"bridge{n}_ports.json"),
            "--stats-file", str(out / f"bridge{n}_stats.json"), "--tlog", str(out / f"fleet{n}.tlog"), *extra,
            stdin=asyncio.subprocess.DEVNULL, stdout=log, stderr=log, env=dict(env))


async def _supervise_bridge(first: asyncio.subprocess.Process, restart: Callable[[], Awaitable[
        asyncio.subprocess.Process]], bridges: list[asyncio.subprocess.Process]) -> None:
    """The scenario's bridge crash ([faults.bridge] with restart): once the bridge dies of SIGKILL, start a new
    one at once, as systemd would (it resynchronises from the drones' snapshots). One restart per run."""
    if await first.wait() == -signal.SIGKILL:
        bridges.append(await restart())


# -- results ----------------------------------------------------------------------------------------------
