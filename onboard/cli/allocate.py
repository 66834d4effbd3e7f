"""``skybid allocate``: allocate an instance's waypoints to its drones and print the assignment as JSON.

By default the allocation runs in this process (the centralised replay of the decentralized auction).
With ``--over-zenoh`` one process per drone is started on loopback zenoh (peer mode, multicast off); they
agree over gossip and the command prints the agreed assignment, which is exactly the centralised one.

    skybid allocate INSTANCE.json [--rule auction|chaos-bid] [--over-zenoh [--loss P] [--latency-ms MS]]

Output: ``{"assignment": {"<drone id>": [waypoint ids in visiting order]}, "makespan_s": ...,
"route_length_m": {...}, "unassigned": [...], "assignment_hash": ...}`` (over zenoh also ``"over_zenoh"``
with the epoch, rounds, messages and wall time to agreement). Bad input: one error line on stderr, exit 2.

The drone processes are this module's hidden worker mode (``python -m onboard.cli.allocate INSTANCE.json
--drone ID --connect ENDPOINT ...``): JSON lines on stdout (``ready``, ``mesh``, ``epoch``, ``agreed``,
``stats``), commands on stdin (``go`` starts the auction with ``--wait-go``; ``hold`` stops reacting,
answered by ``held``; ``stop`` or end of input closes the session and exits 0). :class:`Fleet` launches
and drives such processes (tests, benchmarks).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from onboard.allocation.auction import AllocatorConfig, AllocatorKind, allocate_json, allocation_output
from onboard.allocation.instance import Instance, InstanceError, instance_from_json

__all__ = [
    "DESCRIPTION",
    "CliError",
    "Fleet",
    "FleetError",
    "Worker",
    "add_arguments",
    "instance_document",
    "launch_fleet",
    "main",
    "run_from_args",
]

log = logging.getLogger("skybid.allocate")

PROG = "skybid allocate"
DESCRIPTION = """Allocate an instance's waypoints to its drones and print the assignment as JSON.

By default the allocation runs in this process. With --over-zenoh one process per drone is started on
loopback zenoh (peer mode, multicast off); they agree over gossip and the agreed assignment is printed,
which is exactly the centralised one (plus an "over_zenoh" entry with epoch, rounds, messages, wall time).
Bad input: one error line on stderr, exit status 2. See docs/zenoh.md."""
_MAX_ID = (1 << 31) - 1
_I64 = 1 << 63


class CliError(ValueError):
    """Bad command-line input (reported as one line, exit 2)."""


class FleetError(RuntimeError):
    """A drone process failed, exited early or did not agree in time (message carries its log tail)."""


# ----------------------------------------------------------------------------------------------------
# Arguments
# ----------------------------------------------------------------------------------------------------


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1), got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``skybid allocate`` (and of the hidden worker mode)."""
    p.add_argument("instance", metavar="INSTANCE.json",
                   help="drones, waypoints, speed (see onboard.allocation.instance)")
    p.add_argument(
        "--rule",
        choices=[k.value for k in AllocatorKind],
        default=AllocatorKind.AUCTION.value,
        help="bid rule: auction (SSI + local search, default) or chaos-bid (the paper's Algorithm 1)",
    )
    p.add_argument(
        "--over-zenoh", action="store_true", help="one process per drone on loopback zenoh; they agree over gossip"
    )
    p.add_argument(
        "--loss",
        type=_probability,
        default=0.0,
        help="with --over-zenoh: injected loss probability per received message (default 0)",
    )
    p.add_argument(
        "--latency-ms",
        type=_non_negative,
        default=0.0,
        help="with --over-zenoh: injected latency per received message, ms (default 0)",
    )
    p.add_argument("--seed", type=int, default=0, help="with --over-zenoh: seed of the injected faults")
    p.add_argument(
        "--timeout",
        type=_positive,
        default=120.0,
        help="with --over-zenoh: seconds to wait for agreement (default 120)",
    )
    p.add_argument(
        "--log-level",
        default="WARNING",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log level on stderr (default WARNING)",
    )
    hidden = argparse.SUPPRESS
    p.add_argument("--drone", type=int, default=None, help=hidden)
    p.add_argument("--connect", action="append", default=[], help=hidden)
    p.add_argument("--zenoh", default=None, help=hidden)  # a json5 config file instead of the loopback peer
    p.add_argument("--mission", default=None, help=hidden)
    p.add_argument("--wait-go", action="store_true", help=hidden)
    p.add_argument("--join-timeout", type=_positive, default=30.0, help=hidden)
    p.add_argument("--agree-timeout", type=_positive, default=10.0, help=hidden)
    p.add_argument("--jitter-ms", type=_non_negative, default=0.0, help=hidden)
    p.add_argument("--max-wall-s", type=_positive, default=600.0, help=hidden)
    p.add_argument("--profile-out", default=None, help=hidden)


def _load_instance(path: str) -> tuple[str, Instance]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise CliError(f"{path}: not UTF-8 text ({exc.reason})") from None
    try:
        return text, instance_from_json(text)
    except InstanceError as exc:
        raise CliError(f"{path}: {exc}") from None


def instance_document(instance: Instance) -> dict[str, Any]:
    """The ``skybid allocate`` input JSON object of ``instance`` (inverse of ``instance_from_dict``)."""
    drones: list[dict[str, Any]] = []
    for d in instance.drones:
        doc: dict[str, Any] = {
            "id": d.drone_id,
            "position": list(d.pos_enu_m),
            "base": list(d.base_enu_m),
            "speed_m_s": d.speed_m_s,
        }
        if d.battery is not None:
            b = d.battery
            doc["battery"] = {
                "capacity_ah": b.capacity_ah,
                "charge_ah": b.charge_ah,
                "reserve_ah": b.reserve_ah,
                "draw_ah_per_m": b.draw_ah_per_m,
                "draw_ah_per_s": b.draw_ah_per_s,
                "landing_ah": b.landing_ah,
            }
        drones.append(doc)
    return {
        "drones": drones,
        "waypoints": [{"id": w.waypoint_id, "position": list(w.pos_enu_m)} for w in instance.waypoints],
        "speed_m_s": instance.drones[0].speed_m_s,
        "return_to_base": instance.return_to_base,
        "obstacles": [{"center": list(o.center_enu_m), "radius": o.radius_m} for o in instance.obstacles],
        "obstacle_margin_m": instance.obstacle_margin_m,
    }


def _check_bus_ids(instance: Instance, path: str) -> None:
    for d in instance.drones:
        if not 0 <= d.drone_id <= _MAX_ID:
            raise CliError(f"{path}: drone id {d.drone_id} cannot be used over zenoh (0..{_MAX_ID})")
    for w in instance.waypoints:
        if not -_I64 <= w.waypoint_id < _I64:
            raise CliError(f"{path}: waypoint id {w.waypoint_id} does not fit 64 bits")


def run_from_args(args: argparse.Namespace) -> int:
    """``skybid allocate`` (or a worker, with the hidden ``--drone``)."""
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    config = AllocatorConfig.for_kind(AllocatorKind(args.rule))
    try:
        text, instance = _load_instance(args.instance)
        if args.drone is not None:
            return _run_worker(args, instance, config)
        if not args.over_zenoh:
            _print(allocate_json(text, config))
            return 0
        _check_bus_ids(instance, args.instance)
        output = asyncio.run(_allocate_over_zenoh(args, instance))
    except CliError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except FleetError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    _print(output)
    return 0


def _print(doc: Mapping[str, object]) -> None:
    sys.stdout.write(json.dumps(doc) + "\n")
    sys.stdout.flush()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog=PROG, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


# ----------------------------------------------------------------------------------------------------
# Parent: run a fleet and print the agreed assignment
# ----------------------------------------------------------------------------------------------------


async def _allocate_over_zenoh(args: argparse.Namespace, instance: Instance) -> dict[str, Any]:
    ids = sorted(d.drone_id for d in instance.drones)
    extra = ["--loss", str(args.loss), "--latency-ms", str(args.latency_ms), "--seed", str(args.seed)]
    t0 = time.monotonic()
    async with launch_fleet(args.instance, ids, rule=args.rule, extra_args=extra) as fleet:
        agreed = await fleet.wait_agreed(ids, timeout_s=args.timeout)
        wall = time.monotonic() - t0
        hashes = {e["hash"] for e in agreed.values()}
        epochs = {e["epoch"] for e in agreed.values()}
        if len(hashes) != 1 or len(epochs) != 1:
            raise FleetError(f"drones agreed on different assignments: {sorted(hashes)} (epochs {sorted(epochs)})")
        stats = await fleet.stop_all()
    first = agreed[ids[0]]
    output: dict[str, Any] = dict(first["output"])
    output["over_zenoh"] = {
        "drones": len(ids),
        "epoch": first["epoch"],
        "rounds": first["rounds"],
        "messages_published": sum(s.get("published", 0) for s in stats.values()),
        "messages_received": sum(s.get("received", 0) for s in stats.values()),
        "malformed": sum(s.get("malformed", 0) for s in stats.values()),
        "wall_s": round(wall, 3),
    }
    return output


# ----------------------------------------------------------------------------------------------------
# Worker: one drone process
# ----------------------------------------------------------------------------------------------------


def _emit(event: str, **fields: Any) -> None:
    sys.stdout.write(json.dumps({"event": event, **fields}) + "\n")
    sys.stdout.flush()


class _Profile:
    """Benchmarking aid (hidden ``--profile-out``): CPU profile of the loop thread from start to agreement."""

    def __init__(self, path: str | None) -> None:
        self.path = path
        self._profiler: Any = None

    def start(self) -> None:
        if self.path and self._profiler is None:
            import cProfile

            self._profiler = cProfile.Profile(time.thread_time)
            self._profiler.enable()

    def stop(self) -> None:
        if self._profiler is not None and self.path:
            self._profiler.disable()
            self._profiler.dump_stats(self.path)
            self.path = None


def _run_worker(args: argparse.Namespace, instance: Instance, config: AllocatorConfig) -> int:
    try:
        code = asyncio.run(_worker(args, instance, config))
    except Exception as exc:  # one line for the parent, then a clean exit code
        log.exception("worker failed")
        _emit("error", drone=args.drone, message=f"{type(exc).__name__}: {exc}")
        code = 1
    return code


def _stdin_lines(loop: asyncio.AbstractEventLoop, queue: asyncio.Queue[str | None]) -> None:
    """Read stdin in a daemon thread (never blocks exit); None marks end of input."""

    def put(line: str | None) -> None:
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(queue.put_nowait, line)

    def run() -> None:
        for line in sys.stdin:
            put(line.strip())
        put(None)

    threading.Thread(target=run, name="skybid-stdin", daemon=True).start()


async def _worker(args: argparse.Namespace, instance: Instance, config: AllocatorConfig) -> int:
    from onboard.gossip import bus
    from onboard.gossip.events import Agreed, Disagreed, EpochStarted
    from onboard.gossip.membership import Mission
    from onboard.gossip.timers import GossipConfig
    from onboard.gossip.zenoh_bus import FaultConfig, open_bus
    from onboard.gossip.zenoh_config import load_config, loopback_config

    me = args.drone
    mission = Mission(args.mission or "allocate", instance, config)
    if me not in mission.drone_ids:
        raise CliError(f"--drone {me} is not a drone of {args.instance}")
    zcfg = load_config(args.zenoh) if args.zenoh else loopback_config(connect=args.connect)
    gossip = GossipConfig(join_timeout_s=args.join_timeout, agree_timeout_s=args.agree_timeout)
    latency, jitter = args.latency_ms / 1000.0, min(args.jitter_ms, args.latency_ms) / 1000.0
    faults = FaultConfig(args.loss, latency, jitter, args.seed)
    loop = asyncio.get_running_loop()
    commands: asyncio.Queue[str | None] = asyncio.Queue()
    _stdin_lines(loop, commands)
    t_go: float | None = None
    profile = _Profile(args.profile_out)
    cpu_go = loop_cpu_go = 0.0

    async with open_bus(mission, me, zcfg, gossip=gossip, faults=faults, autostart=not args.wait_go) as zbus:
        if not args.wait_go:
            t_go, cpu_go, loop_cpu_go = time.time(), time.process_time(), time.thread_time()
            profile.start()
        _emit("ready", drone=me, t=time.time(), snapshot_replies=zbus.stats.snapshot_replies, epoch=zbus.core.epoch)

        async def watch_mesh() -> None:
            if await zbus.wait_alive(set(mission.drone_ids), timeout_s=args.max_wall_s):
                _emit("mesh", drone=me, t=time.time())

        async def watch_notes() -> None:
            while True:
                note = await zbus.next_notification()
                if isinstance(note, EpochStarted):
                    _emit(
                        "epoch",
                        drone=me,
                        epoch=note.record.epoch,
                        reason=note.record.reason.value,
                        members=list(note.record.members),
                        member=note.member,
                        t=time.time(),
                    )
                elif isinstance(note, Agreed):
                    profile.stop()
                    a = note.agreement
                    node = zbus.core.allocation
                    _emit(
                        "agreed",
                        drone=me,
                        epoch=a.epoch,
                        hash=a.result.assignment_hash,
                        fallback=a.fallback,
                        missing=list(a.missing),
                        members=list(a.record.members),
                        output=allocation_output(a.result),
                        record=bus.encode(a.record).hex(),
                        rounds=None if node is None else node.round_index,
                        t=time.time(),
                        t_go=t_go,
                        cpu_s=round(time.process_time() - cpu_go, 4),
                        loop_cpu_s=round(time.thread_time() - loop_cpu_go, 4),
                        stats=zbus.stats.as_dict(),
                        snapshots_merged=zbus.core.stats.snapshots_merged,
                    )
                elif isinstance(note, Disagreed):
                    _emit("disagreed", drone=me, epoch=note.epoch, hashes=[list(h) for h in note.hashes])

        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(watch_mesh()), tg.create_task(watch_notes())]
            try:
                async with asyncio.timeout(args.max_wall_s):
                    while True:
                        line = await commands.get()
                        if line is None or line == "stop":
                            break
                        if line == "go":
                            t_go, cpu_go, loop_cpu_go = time.time(), time.process_time(), time.thread_time()
                            profile.start()
                            zbus.start()
                        elif line == "hold":
                            zbus.hold()
                            _emit("held", drone=me)
                        else:
                            log.warning("unknown command %r", line)
            except TimeoutError:
                log.error("drone %d: no stop command within %s s; exiting", me, args.max_wall_s)
            finally:
                for task in tasks:
                    task.cancel()
        stats = {**zbus.stats.as_dict(), **{f"gossip_{k}": v for k, v in vars_of(zbus.core.stats).items()}}
    _emit("stats", drone=me, **stats)
    return 0


def vars_of(obj: object) -> dict[str, int]:
    """Integer fields of a slots dataclass (stats objects)."""
    return {name: getattr(obj, name) for name in getattr(obj, "__slots__", ())}


# ----------------------------------------------------------------------------------------------------
# Fleet: launch and drive worker processes (the parent, tests, benchmarks)
# ----------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Worker:
    """One drone process and the JSON events it printed."""

    drone_id: int
    process: asyncio.subprocess.Process
    log_path: Path
    events: list[dict[str, Any]] = field(default_factory=list)
    reader: asyncio.Task[None] | None = None
    killed: bool = False  # by Fleet.kill (on purpose)
    forced: bool = False  # did not exit when asked and had to be killed

    def log_tail(self, lines: int = 30) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def last(self, event: str) -> dict[str, Any] | None:
        for e in reversed(self.events):
            if e.get("event") == event:
                found: dict[str, Any] = e
                return found
        return None


class Fleet:
    """Drone worker processes around a seed zenoh session in this process (use :func:`launch_fleet`).

    The seed listens on ``tcp/127.0.0.1:<any free port>`` (read back from the admin space, so no port
    race); every worker listens on its own free port, dials the seed, and gossip scouting completes the
    mesh. Workers are fresh interpreters (fork + exec): no forked copy of this zenoh-holding process
    ever runs Python (zenoh.md 3.2 #5).
    """

    def __init__(
        self,
        instance_path: str | Path,
        *,
        rule: str = "auction",
        mission: str | None = None,
        extra_args: Sequence[str] = (),
        workdir: Path,
    ) -> None:
        self.instance_path = str(Path(instance_path).resolve())
        self.rule = rule
        self.mission = mission or f"allocate-{os.getpid()}-{time.monotonic_ns() % 1_000_000_000}"
        self.extra_args = list(extra_args)
        self.workdir = workdir
        self.workers: dict[int, Worker] = {}
        self.seed_endpoint = ""
        self._session: Any = None
        self._changed = asyncio.Condition()

    async def _open_seed(self) -> None:
        import zenoh

        from onboard.gossip.zenoh_config import listening_locators, loopback_config, to_zenoh
        from onboard.gossip.zenoh_session import _run_in_daemon

        cfg = to_zenoh(loopback_config(adminspace=True))
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(10.0):
                self._session = await _run_in_daemon(lambda: zenoh.open(cfg), "skybid-seed-open", loop)
                locators = await _run_in_daemon(lambda: listening_locators(self._session), "skybid-seed-get", loop)
        except (TimeoutError, zenoh.ZError) as exc:
            raise FleetError(f"could not open the seed zenoh session: {exc}") from None
        tcp = [x for x in locators if x.startswith("tcp/")]
        if not tcp:
            raise FleetError(f"seed session reports no tcp locator ({locators})")
        self.seed_endpoint = tcp[0]

    async def _close_seed(self) -> None:
        from onboard.gossip.zenoh_session import _run_in_daemon

        if self._session is None:
            return
        session, self._session = self._session, None
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5.0):
                await _run_in_daemon(session.close, "skybid-seed-close", asyncio.get_running_loop())

    async def spawn(self, drone_id: int, *args: str) -> Worker:
        """Start drone ``drone_id``'s process (extra worker arguments after the fleet's)."""
        log_path = self.workdir / f"drone-{drone_id}-{len(self.workers)}.log"
        cmd = [
            sys.executable,
            "-m",
            "onboard.cli.allocate",
            self.instance_path,
            "--drone",
            str(drone_id),
            "--rule",
            self.rule,
            "--mission",
            self.mission,
            "--connect",
            self.seed_endpoint,
            "--log-level",
            "INFO",
            *self.extra_args,
            *args,
        ]
        with open(log_path, "wb") as err:
            proc = await asyncio.create_subprocess_exec(
                *cmd,
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
                stderr=err,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
                limit=1 << 24,
            )
        worker = Worker(drone_id, proc, log_path)
        self.workers[drone_id] = worker
        worker.reader = asyncio.create_task(self._read(worker), name=f"skybid-fleet-read-{drone_id}")
        return worker

    async def _read(self, worker: Worker) -> None:
        assert worker.process.stdout is not None
        while True:
            line = await worker.process.stdout.readline()
            if not line:
                break
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if isinstance(event, dict):
                async with self._changed:
                    worker.events.append(event)
                    self._changed.notify_all()
        await worker.process.wait()
        async with self._changed:
            self._changed.notify_all()

    def send(self, drone_id: int, command: str) -> None:
        """Write a command line to a worker's stdin (``go``, ``stop``)."""
        stdin = self.workers[drone_id].process.stdin
        if stdin is not None and not stdin.is_closing():
            stdin.write((command + "\n").encode())

    async def wait_for(
        self, predicate: Callable[[], bool], timeout_s: float, what: str, watch: Sequence[int] = ()
    ) -> None:
        """Wait until ``predicate()`` holds; FleetError on timeout or if a watched worker exits first."""
        try:
            async with asyncio.timeout(timeout_s):
                async with self._changed:
                    while not predicate():
                        for d in watch:
                            w = self.workers[d]
                            if w.process.returncode is not None and w.reader is not None and w.reader.done():
                                raise FleetError(
                                    f"drone {d} exited with {w.process.returncode} before {what}:\n{w.log_tail()}"
                                )
                        await self._changed.wait()
        except TimeoutError:
            tails = "\n".join(f"--- drone {d}:\n{w.log_tail(12)}" for d, w in self.workers.items())
            raise FleetError(f"timed out after {timeout_s} s waiting for {what}\n{tails}") from None

    async def wait_event(
        self,
        drone_ids: Sequence[int],
        event: str,
        timeout_s: float,
        match: Callable[[dict[str, Any]], bool] = lambda e: True,
    ) -> dict[int, dict[str, Any]]:
        """The latest ``event`` satisfying ``match`` from each of ``drone_ids``, once all have one."""

        def found() -> dict[int, dict[str, Any]]:
            out = {}
            for d in drone_ids:
                hit = next((e for e in reversed(self.workers[d].events) if e.get("event") == event and match(e)), None)
                if hit is not None:
                    out[d] = hit
            return out

        await self.wait_for(
            lambda: len(found()) == len(drone_ids), timeout_s, f"{event} from {list(drone_ids)}", watch=drone_ids
        )
        return found()

    async def wait_agreed(
        self,
        drone_ids: Sequence[int],
        timeout_s: float,
        *,
        epoch: int | None = None,
        members: Sequence[int] | None = None,
    ) -> dict[int, dict[str, Any]]:
        """Wait until each of ``drone_ids`` reported agreement on one and the same epoch record.

        ``epoch``/``members`` restrict which agreements count. Returns each drone's ``agreed`` event.
        """

        def ok(e: dict[str, Any]) -> bool:
            return (
                (epoch is None or e["epoch"] == epoch)
                and (members is None or e["members"] == list(members))
                and not e["fallback"]
            )

        def agreed_now() -> bool:
            latest = [self.workers[d].last("agreed") for d in drone_ids]
            if any(e is None or not ok(e) for e in latest):
                return False
            return len({(e["epoch"], e["record"]) for e in latest if e is not None}) == 1

        await self.wait_for(agreed_now, timeout_s, f"agreement of {list(drone_ids)}", watch=drone_ids)
        return {d: e for d in drone_ids if (e := self.workers[d].last("agreed")) is not None}

    @property
    def session(self) -> Any:
        """The seed's zenoh session (e.g. to publish test traffic on the fleet's keys)."""
        if self._session is None:
            raise FleetError("the seed session is closed")
        return self._session

    def kill(self, drone_id: int) -> None:
        """SIGKILL a worker (its liveliness token vanishes at once: the kernel closes its sockets)."""
        worker = self.workers[drone_id]
        worker.killed = True
        with contextlib.suppress(ProcessLookupError):
            worker.process.send_signal(signal.SIGKILL)

    async def stop(self, drone_id: int, timeout_s: float = 15.0) -> int:
        """Ask a worker to close its session and exit; kill it after ``timeout_s``. Returns its exit code."""
        w = self.workers[drone_id]
        if w.process.returncode is None:
            self.send(drone_id, "stop")
            if w.process.stdin is not None:
                with contextlib.suppress(Exception):
                    w.process.stdin.close()
            try:
                async with asyncio.timeout(timeout_s):
                    await w.process.wait()
            except TimeoutError:
                log.error("drone %d did not exit within %s s; killing it", drone_id, timeout_s)
                w.forced = True
                with contextlib.suppress(ProcessLookupError):
                    w.process.kill()
                await w.process.wait()
        if w.reader is not None:
            with contextlib.suppress(Exception):
                await w.reader
        assert w.process.returncode is not None
        return w.process.returncode

    async def stop_all(self, timeout_s: float = 15.0) -> dict[int, dict[str, Any]]:
        """Stop every worker (in parallel); their final ``stats`` events.

        Two phases: every running worker first ``hold``s (stops reacting), then all ``stop``; so no worker
        sees the others leave while it still takes part (which would start new epochs for nothing).
        """
        running = [d for d, w in self.workers.items() if w.process.returncode is None]
        for d in running:
            self.send(d, "hold")

        def held() -> bool:
            return all(
                self.workers[d].last("held") is not None or self.workers[d].process.returncode is not None
                for d in running
            )

        with contextlib.suppress(FleetError):
            await self.wait_for(held, min(timeout_s, 5.0), "hold acknowledgements")
        for d in self.workers:
            self.send(d, "stop")
        ids = list(self.workers)
        codes = await asyncio.gather(*(self.stop(d, timeout_s) for d in ids))
        bad = {
            d: c
            for d, c in zip(ids, codes, strict=True)
            if self.workers[d].forced or (c != 0 and not self.workers[d].killed)
        }
        if bad:
            raise FleetError(
                f"drone processes did not exit cleanly {bad}:\n" + "\n".join(self.workers[d].log_tail(12) for d in bad)
            )
        return {d: (w.last("stats") or {}) for d, w in self.workers.items()}


@contextlib.asynccontextmanager
async def launch_fleet(
    instance_path: str | Path,
    drone_ids: Sequence[int] = (),
    *,
    rule: str = "auction",
    mission: str | None = None,
    extra_args: Sequence[str] = (),
) -> AsyncIterator[Fleet]:
    """Open a seed session, start one worker per ``drone_ids``; stop everything on exit (bounded)."""
    with tempfile.TemporaryDirectory(prefix="skybid-fleet-") as tmp:
        fleet = Fleet(instance_path, rule=rule, mission=mission, extra_args=extra_args, workdir=Path(tmp))
        await fleet._open_seed()
        try:
            for d in drone_ids:
                await fleet.spawn(d)
            yield fleet
        finally:
            try:
                with contextlib.suppress(FleetError):
                    await fleet.stop_all(timeout_s=10.0)
            finally:
                await fleet._close_seed()


if __name__ == "__main__":
    sys.exit(main())
