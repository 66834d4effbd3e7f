"""``skybid run``: start a simulated world and one onboard process per drone, collect what they record, and
turn it into ``result.json``, plots and logs (adapter: processes and files).

Processes: ``python -m simvehicle`` (lockstep by default) and ``python -m onboard`` per drone, talking
MAVLink over loopback UDP on free ports. With ``--vehicle ID=URL`` a drone flies an external autopilot
instead (a real PX4/ArduPilot SITL or a vehicle); then no simulator is started for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import datetime
import functools
import json
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Awaitable, Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from bridge import metrics
from skybid.portsfile import PORTS_PREFIX
from skybid.scenario import ControllerKind, MissionKind, Scenario, ScenarioError
from skybid.scenario_files import load_scenario
from skybid.signing import write_key, write_run_keys
from skybid.testing import stop_process

if TYPE_CHECKING:
    from bridge.autopilots.launch import AutopilotSetup

FLEET_SYSID = 251  # the bridge's fleet system (skybid bridge --sysid default)

STARTUP_TIMEOUT_S = 60.0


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

    @property
    def stay_s(self) -> float | None:
        """How long finished drones stay for new tasks (wall seconds idle): ``idle_timeout_s`` if given, else
        until the operator stops the run when they attached a bridge (``--bridge``), else not at all."""
        if self.idle_timeout_s is not None:
            return self.idle_timeout_s
        return math.inf if self.bridge else None


class Progress:
    """Live progress of a run from the drones' event lines: one status line whenever something changes."""

    _PHASES: ClassVar[dict[str, str]] = {
        "ready": "ready", "takeoff_done": "flying", "return": "returning", "landed": "landed",
        "charging": "charging", "rejoin": "ready", "finished": "finished", "failed": "FAILED",
        "fault_kill": "KILLED", "takeover": "yielded", "idle": "idle", "new_tasks": "ready"}
    _STATUS: ClassVar[dict[str, str]] = {  # onboard.mission.phases.Phase values
        "preflight": "ready", "flying": "flying", "returning": "returning", "landing": "landing",
        "charging": "charging", "finished": "idle"}

    def __init__(self, scenario: Scenario) -> None:
        self.total = len(scenario.mission.waypoints)
        self.visited: set[int] = set()
        self.phase = {d.drone_id: "starting" for d in scenario.drones}
        self.soc: dict[int, str] = {}
        self.t_s = 0.0

    def __call__(self, line: str) -> None:
        fields = dict(part.split("=", 1) for part in line.split() if "=" in part)
        try:
            drone = int(fields.get("drone", "0"))
            self.t_s = max(self.t_s, float(fields.get("t", self.t_s)))
        except ValueError:
            print(line, flush=True)
            return
        event = fields.get("event", "")
        if event == "status":  # the drone's phase and charge, once a second of vehicle time: no line of its own
            self.phase[drone] = self._STATUS.get(fields.get("phase", ""), self.phase.get(drone, "?"))
        if event == "visited":
            self.visited.add(int(fields.get("waypoint", "-1")))
        if "soc" in fields:
            with contextlib.suppress(ValueError):  # a malformed charge is no charge: the line is still shown
                self.soc[drone] = f"{float(fields['soc']) * 100:.0f}%"
        if event in self._PHASES and drone in self.phase:
            self.phase[drone] = self._PHASES[event]
        if event in ("visited", "return", "released", "landed", "charging", "rejoin", "finished", "failed",
                     "takeoff_done", "assignment", "fault_kill", "failsafe_resume", "resumed", "takeover", "idle",
                     "new_tasks"):
            drones = "  ".join(f"drone {d}: {p}{' ' + self.soc[d] if d in self.soc else ''}"
                               for d, p in sorted(self.phase.items()))
            waypoints = f"visited {len(self.visited)}/{self.total}  " if self.total else ""
            print(f"[t={self.t_s:7.2f} s] {waypoints}{drones}   <- {line.split('event=', 1)[-1]}", flush=True)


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
            elif req.speed == "max":
                # Lockstep holds the vehicles' clock while the fleet agrees, so waiting costs no mission time;
                # a 20-drone epoch 0 takes minutes of wall time on 2 cores (docs/benchmarks.md, "Scale").
                args += ["--fleet-timeout-s", str(LOCKSTEP_FLEET_TIMEOUT_S)]
            if not req.bypass:
                args.append("--no-bypass")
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

def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def _bridge_fault_result(kill_at_s: float, out: Path) -> dict[str, Any]:
    """What became of the bridge crash: when it died (vehicle time), and whether a new bridge came up and
    learnt the fleet from the drones' snapshots (its fleet events marked "(history)")."""
    def text(name: str) -> str:
        path = out / name
        return path.read_text(errors="replace") if path.exists() else ""

    killed = [line for line in text("bridge.log").splitlines() if "event=fault_kill" in line]
    fields = dict(part.split("=", 1) for part in killed[0].split() if "=" in part) if killed else {}
    second = text("bridge-2.log")
    return {"kill_at_s": kill_at_s, "killed_at_s": float(fields["t"]) if "t" in fields else None,
            "restarted": (out / "bridge-2.log").exists(), "resynced": "(history)" in second}


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, 4)


def collect(scenario: Scenario, out: Path, controller: ControllerKind, codes: dict[int, int],
            wall_s: float, autopilot: AutopilotSetup | None = None) -> dict[str, Any]:
    sim_events = _read_jsonl(out / "sim_events.jsonl")
    collisions = [e for e in sim_events if e.get("event") == "collision"]
    depleted = [e for e in sim_events if e.get("event") == "depleted"]
    trace = _read_csv(out / "trace.csv")
    measured = None
    if autopilot is not None:  # no simulator: contacts, depletions and separation from the autopilots' telemetry
        from bridge.autopilots.launch import telemetry_result

        measured = telemetry_result(autopilot, scenario, out, trace)
        collisions, depleted = measured.collisions, measured.depleted
    # Vehicle time of the last thing any drone did (the world free-runs a little while it is being stopped).
    drone_events = [e for d in scenario.drones for e in _read_jsonl(out / f"drone{d.drone_id}" / "events.jsonl")]
    sim_s = max((float(e["t_s"]) for e in drone_events if e.get("t_s") is not None), default=0.0)
    obstacles = [(o.center_enu_m, o.radius_m) for o in scenario.obstacles]
    result: dict[str, Any] = {
        "scenario": scenario.name, "seed": scenario.seed, "controller": controller.value,
        "rebid": scenario.mission.rebid,
        "exit_codes": {str(k): v for k, v in codes.items()},
        "collisions": len(collisions), "collision_events": collisions, "depleted": len(depleted),
        "wall_time_s": round(wall_s, 3), "sim_time_s": round(sim_s, 3),
        "real_time_factor": round(sim_s / wall_s, 2) if wall_s > 0 else None,
        "out_dir": str(out),
    }
    mavlink = [e for e in sim_events if e.get("event") == "mavlink"]
    if mavlink:
        result["mavlink"] = mavlink[-1].get("vehicles", {})  # the vehicles' codec counters (rejected by cause)
    # Drones a [faults] failure takes out are not expected to finish; a motors_off vehicle's fall is expected.
    failed = {f.drone_id: f for f in scenario.faults.failures}
    if scenario.faults.active:
        link = [e for e in sim_events if e.get("event") == "link_faults"]
        result["faults"] = {"failures": [{"drone": f.drone_id, "at_s": f.at_s, "kind": f.kind.value}
                                         for f in failed.values()],
                            "link": link[-1].get("vehicles", {}) if link else {}}
        expected = [c for c in collisions if c.get("sysid") in failed
                    and float(c.get("t_s", 0.0)) >= failed[c["sysid"]].at_s]  # e.g. a motors_off vehicle's fall
        collisions = [c for c in collisions if c not in expected]
        result["faults"]["expected_collisions"] = expected
        if scenario.faults.bridge is not None:
            result["faults"]["bridge"] = _bridge_fault_result(scenario.faults.bridge.kill_at_s, out)
        result["collisions"], result["collision_events"] = len(collisions), collisions
    if scenario.mission.kind is MissionKind.CIRCLE:
        result.update(_circle_result(scenario, out, obstacles))
    else:
        result.update(_waypoint_result(scenario, out, obstacles, trace, drone_events, set(failed)))
    if measured is not None:
        result["min_separation_m"] = _finite(measured.min_separation_m)
        result["autopilot"] = measured.summary
    result["completed"] = bool(all(c == 0 for d, c in codes.items() if d not in failed)
                               and result.get("mission_completed", False) and not collisions and not depleted)
    return result


def _waypoint_result(scenario: Scenario, out: Path, obstacles: list[tuple[metrics.Vec3, float]],
                     trace: list[dict[str, str]], drone_events: list[dict[str, Any]],
                     failed: Collection[int] = ()) -> dict[str, Any]:
    onboard = {}
    for d in scenario.drones:
        path = out / f"drone{d.drone_id}" / "onboard.json"
        onboard[d.drone_id] = json.loads(path.read_text()) if path.exists() else {}
        if not onboard[d.drone_id]:  # killed before it could write its summary: its visits are in its events
            where = {w.waypoint_id: list(w.pos_enu_m) for w in scenario.mission.waypoints}
            onboard[d.drone_id] = {"visits": [
                {"id": e["waypoint"], "t_s": e["t_s"], "position": where.get(e["waypoint"], [0.0, 0.0, 0.0])}
                for e in drone_events if e.get("drone") == d.drone_id and e.get("event") == "visited"]}
    starts = [e["t_s"] for e in drone_events if e.get("event") == "takeoff_done" and e.get("t_s") is not None]
    t0 = min(starts) if starts else 0.0
    visits: dict[int, tuple[int, float]] = {}
    for drone_id, doc in onboard.items():
        for v in doc.get("visits", []):
            if v["id"] not in visits or v["t_s"] < visits[v["id"]][1]:
                visits[v["id"]] = (drone_id, v["t_s"])
    waypoints: list[dict[str, Any]] = [{"id": w.waypoint_id, "position": list(w.pos_enu_m),
                  "visited_by": visits[w.waypoint_id][0] if w.waypoint_id in visits else None,
                  "visited_at_s": round(visits[w.waypoint_id][1] - t0, 3) if w.waypoint_id in visits else None,
                  # drones that flew through it (more than one: visited twice, e.g. across a partition)
                  "visitors": sorted(k for k, doc in onboard.items()
                                     if any(v["id"] == w.waypoint_id for v in doc.get("visits", [])))}
                 for w in scenario.mission.waypoints]
    # Waypoints a ground station added through the bridge (ids from 1001): where the drone that visited it was.
    scenario_ids = {w.waypoint_id for w in scenario.mission.waypoints}
    for wid in sorted(set(visits) - scenario_ids):
        by, at = visits[wid]
        where = next(v["position"] for v in onboard[by].get("visits", []) if v["id"] == wid)
        waypoints.append({"id": wid, "position": where, "visited_by": by, "visited_at_s": round(at - t0, 3),
                          "visitors": sorted(k for k, doc in onboard.items()
                                             if any(v["id"] == wid for v in doc.get("visits", []))),
                          "source": "ground"})
    all_visited = all(w["visited_by"] is not None for w in waypoints)
    landed = _last_landings(drone_events, failed)
    finished = {e["drone"] for e in drone_events if e.get("event") == "finished"}
    # Ground truth from the simulator's trace.
    by_drone: dict[int, list[dict[str, str]]] = {}
    for row in trace:
        by_drone.setdefault(int(row["sysid"]), []).append(row)
    pos = {k: [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in rows] for k, rows in by_drone.items()}
    airborne = {k: [r["on_ground"] == "0" for r in rows] for k, rows in by_drone.items()}
    min_sep = None
    ids = sorted(pos)
    for a_i, a in enumerate(ids):
        for b in ids[a_i + 1:]:
            for pa, pb, fa, fb in zip(pos[a], pos[b], airborne[a], airborne[b], strict=False):
                if fa or fb:
                    gap = math.dist(pa, pb)
                    min_sep = gap if min_sep is None else min(min_sep, gap)
    clear = metrics.clearance([p for k in ids for p in pos[k]], obstacles)
    drones = []
    for d in scenario.drones:
        doc = onboard.get(d.drone_id, {})
        socs = [float(r["soc_frac"]) for r in by_drone.get(d.drone_id, [])]
        returns = [{"at_s": round(r["t_s"] - t0, 3), "soc": round(r["charge_ah"] / d.battery_capacity_ah, 4),
                    "reason": r["reason"]} for r in doc.get("returns", [])]
        battery = [r for r in returns if r["reason"] == "battery"]
        drones.append({
            "id": d.drone_id, "visited": doc.get("visited", []),
            # Returns to recharge (the paper's count) and the charge at each; `returns` lists every flight home
            # (route done too) with its time from the first take-off, as visited_at_s.
            "returns_to_base": len(battery), "soc_at_returns": [r["soc"] for r in battery], "returns": returns,
            "min_soc": round(min(socs), 4) if socs else None, "final_soc": round(socs[-1], 4) if socs else None,
            "depleted": any(r["depleted"] == "1" for r in by_drone.get(d.drone_id, [])),
        })
    consensus = [doc.get("consensus", {}) for doc in onboard.values()]
    disagreed = disagreeing_epochs(drone_events)
    last_visit = max((v[1] for v in visits.values()), default=None)
    _waypoint_plots(scenario, out, pos, by_drone, obstacles, onboard, t0, drone_events)
    return {
        "mission_completed": all_visited and finished >= {d.drone_id for d in scenario.drones} - set(failed),
        "completion_time_s": round(last_visit - t0, 3) if all_visited and last_visit is not None else None,
        "all_landed_s": round(max(landed) - t0, 3) if landed else None,
        "min_obstacle_clearance_m": _finite(clear), "min_separation_m": _finite(min_sep),
        "assignment_agreed": (all(c.get("epochs", 0) >= 1 for c in consensus) and bool(consensus)
                              and not disagreed),
        "waypoints": waypoints, "drones": drones,
        "consensus": {"epochs": max((c.get("epochs", 0) for c in consensus), default=0),
                      "messages": sum(c.get("published", 0) for c in consensus),
                      "malformed": sum(c.get("malformed", 0) for c in consensus),
                      "refused_links": sum(c.get("refused_links", 0) for c in consensus),
                      "disagreed_epochs": disagreed},
    }


def _last_landings(drone_events: Sequence[Mapping[str, Any]], failed: Collection[int] = ()) -> list[float]:
    """Each drone's last landing, unless it took off again after it (a run stopped with a drone in the air
    has not "all landed"): an empty list then. Drones a [faults] failure took out are not waited for."""
    last: dict[int, tuple[str, float]] = {}
    for e in drone_events:
        if e.get("drone") in failed:
            continue
        if e.get("event") in ("takeoff_done", "landed") and e.get("t_s") is not None:
            last[int(e["drone"])] = (str(e["event"]), float(e["t_s"]))
    if any(kind != "landed" for kind, _ in last.values()):
        return []
    return [t for _, t in last.values()]


def disagreeing_epochs(drone_events: Sequence[Mapping[str, Any]]) -> list[int]:
    """Epochs for which the drones' logged assignment hashes differ (each drone logs the assignment it flies
    for every epoch it adopts): an agreement is only an agreement if everyone flies the same one."""
    hashes: dict[int, set[str]] = {}
    for e in drone_events:
        if e.get("event") == "assignment" and isinstance(e.get("epoch"), int) and isinstance(e.get("hash"), str):
            hashes.setdefault(e["epoch"], set()).add(e["hash"])
    return sorted(epoch for epoch, seen in hashes.items() if len(seen) > 1)


def _waypoint_plots(scenario: Scenario, out: Path, pos: Mapping[int, Sequence[metrics.Vec3]],
                    by_drone: dict[int, list[dict[str, str]]], obstacles: list[tuple[metrics.Vec3, float]],
                    onboard: dict[int, dict[str, Any]], t0: float, drone_events: list[dict[str, Any]]) -> None:
    wps = [w.pos_enu_m for w in scenario.mission.waypoints]
    returns: dict[str, list[metrics.Vec3]] = {}
    for k, doc in onboard.items():
        battery_returns = [r for r in doc.get("returns", []) if r["reason"] == "battery"]
        if battery_returns and "return_positions" in doc:
            returns[f"return drone {k}"] = [tuple(p) for p in doc["return_positions"]]
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.trajectory_plots(out, {f"drone {k}": p for k, p in pos.items()}, obstacles, waypoints=wps,
                           marks=returns, title=scenario.name)
    soc_series = {f"drone {k}": ([float(r["t_s"]) - t0 for r in rows], [float(r["soc_frac"]) for r in rows])
                  for k, rows in by_drone.items()}
    moments = [(r["t_s"] - t0, f"drone {k} returns ({r['reason']})") for k, doc in onboard.items()
               for r in doc.get("returns", [])]
    plots.time_plot(out / "charge.png", soc_series, "state of charge", f"{scenario.name}: charge", vlines=moments)
    _assignment_and_objective_plots(scenario, out, by_drone, obstacles, onboard, t0, drone_events)
    if obstacles:
        dist = {f"drone {k}": ([float(r["t_s"]) - t0 for r in rows],
                               [min(math.dist((float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), c) - rad
                                    for c, rad in obstacles) for r in rows]) for k, rows in by_drone.items()}
        plots.time_plot(out / "obstacle_distance.png", dist, "distance to obstacle surface [m]",
                        f"{scenario.name}: distance to obstacles")


def _assignment_and_objective_plots(scenario: Scenario, out: Path, by_drone: dict[int, list[dict[str, str]]],
                                    obstacles: list[tuple[metrics.Vec3, float]], onboard: dict[int, dict[str, Any]],
                                    t0: float, drone_events: list[dict[str, Any]]) -> None:
    wp = {w.waypoint_id: w.pos_enu_m for w in scenario.mission.waypoints}
    for doc in onboard.values():  # waypoints a ground station added through the bridge: where they were visited
        for v in doc.get("visits", []):
            wp.setdefault(int(v["id"]), tuple(v["position"]))
    first_routes: dict[int, list[int]] = {}
    for e in drone_events:  # already read by collect(), in each drone's file order
        if e.get("event") == "assignment" and e.get("drone") not in first_routes:
            first_routes[int(e["drone"])] = [int(w) for w in e.get("route", [])]
    alt = scenario.mission.takeoff_alt_m
    starts = {f"drone {d.drone_id}": (d.base_enu_m[0], d.base_enu_m[1], d.base_enu_m[2] + alt) for d in scenario.drones}
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.assignment_plot(out / "assignment.png", starts,
                          {f"drone {k}": [wp[w] for w in r if w in wp] for k, r in first_routes.items()}, wp, obstacles,
                          f"{scenario.name}: agreed assignment (epoch 0) and expected routes")
    # Distance from each drone to the waypoint it is heading for (the next one it visits).
    series: dict[str, tuple[list[float], list[float]]] = {}
    for k, rows in by_drone.items():
        visits = sorted((v["t_s"], v["id"]) for v in onboard.get(k, {}).get("visits", []))
        ts, ds = [], []
        for r in rows:
            t = float(r["t_s"])
            nxt = next((w for tv, w in visits if tv >= t), None)
            if nxt is None or r["on_ground"] == "1":
                continue
            ts.append(t - t0)
            ds.append(math.dist((float(r["x_m"]), float(r["y_m"]), float(r["z_m"])), wp[nxt]))
        series[f"drone {k}"] = (ts, ds)
    plots.time_plot(out / "objective_distance.png", series, "distance to next waypoint [m]",
                    f"{scenario.name}: distance to objectives", hlines=[(scenario.mission.visit_radius_m,
                                                                         "visit radius")])


def _circle_result(scenario: Scenario, out: Path, obstacles: list[tuple[metrics.Vec3, float]]) -> dict[str, Any]:
    drone = scenario.drones[0].drone_id
    rows = _read_csv(out / f"drone{drone}" / "certificates.csv")
    if not rows:
        return {"mission_completed": False}
    t = [float(r["t_s"]) for r in rows]
    err = [float(r["err_m"]) for r in rows]
    pos = [(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in rows]
    ref = [(float(r["ref_x_m"]), float(r["ref_y_m"]), float(r["ref_z_m"])) for r in rows]
    m = metrics.tracking_metrics(t, err, pos, ref, obstacles)
    circle = scenario.mission.circle
    assert circle is not None
    done = t[-1] >= circle.duration_s - 0.02
    from bridge import plots  # matplotlib: 0.6 s of import, wanted only once the run is over
    plots.trajectory_plots(out, {f"drone {drone}": pos}, obstacles, reference=ref, title=scenario.name)
    plots.time_plot(out / "tracking_error.png", {"|e|": (t, err)}, "tracking error [m]",
                    f"{scenario.name}: tracking error", log_y=True,
                    hlines=[(0.02, "2 cm"), (0.05, "5 cm"), (0.10, "10 cm")])
    plots.time_plot(out / "lyapunov.png", {"V": (t, [max(float(r["V"]), 1e-9) for r in rows])}, "V",
                    f"{scenario.name}: Lyapunov function", log_y=True)
    if obstacles:
        dist = [min(math.dist(p, c) - rad for c, rad in obstacles) for p in pos]
        plots.time_plot(out / "obstacle_distance.png", {"distance to surface": (t, dist)}, "distance [m]",
                        f"{scenario.name}: distance to the obstacle surface",
                        hlines=[(scenario.mission.safety_margin_m, "margin δ"), (0.0, "surface")])
    return {
        "mission_completed": done,
        "convergence_time_s": _finite(m.convergence_time_s), "tracking_rmse_m": _finite(m.tracking_rmse_m),
        "min_obstacle_clearance_m": _finite(m.min_obstacle_clearance_m),
        "avoidance_duration_s": _finite(m.avoidance_duration_s), "avoidance_start_s": _finite(m.avoidance_start_s),
        "first_below_s": {k: _finite(v) for k, v in m.first_below_m.items()},
        "max_tracking_error_after_5s_m": _finite(max((e for tt, e in zip(t, err, strict=True) if tt > 5.0),
                                                     default=None)),
    }
