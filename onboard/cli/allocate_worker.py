"""The hidden worker mode of ``skybid allocate``: one drone's allocation process over zenoh.

``python -m onboard.cli.allocate INSTANCE.json --drone ID --connect ENDPOINT ...`` (parsed by
:mod:`onboard.cli.allocate`, which calls :func:`run_worker`): the drone opens its zenoh bus
(:func:`onboard.gossip.zenoh_bus.open_bus`), takes part in the gossip, and talks to its parent over stdio:
JSON lines on stdout (``ready``, ``mesh``, ``epoch``, ``agreed``, ``disagreed``, ``stats``, ``error``),
commands on stdin (``go`` starts the auction with ``--wait-go``; ``hold`` stops reacting, answered by
``held``; ``stop`` or end of input closes the session and exits 0). :mod:`onboard.cli.allocate_fleet` is the
other end of this protocol.

Why here and not in `onboard.gossip`: this is a process's main loop (stdin/stdout protocol, exit codes, a
profiler for benchmarks), an edge of the command line like :mod:`onboard.cli.daemon`, not part of the gossip
layer; it only drives the gossip's own zenoh adapter. It opens zenoh and threads, so it must stay out of the
pure `onboard.allocation`. The gossip modules are imported when the worker starts, so that ``skybid
allocate`` without ``--over-zenoh`` never loads zenoh.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from onboard.allocation.epoch import AllocatorConfig
from onboard.allocation.instance import Instance
from onboard.allocation.result import allocation_output

__all__ = ["WorkerOptions", "run_worker"]

log = logging.getLogger("skybid.allocate")


@dataclass(frozen=True, slots=True)
class WorkerOptions:
    """One worker's settings (the hidden ``skybid allocate`` arguments; see :func:`onboard.cli.allocate.add_arguments`).

    Attributes
    ----------
    drone_id : int
        This drone (``--drone``).
    instance_path : str
        The instance file, for messages.
    mission : str or None
        Mission name (the zenoh key prefix; ``--mission``); None: ``"allocate"``.
    zenoh_file : str or None
        A json5 zenoh config file (``--zenoh``) instead of the loopback peer config dialling ``connect``.
    connect : tuple of str
        Endpoints to dial (``--connect``).
    join_timeout_s, agree_timeout_s : float
        Gossip timeouts (:class:`onboard.gossip.consensus.GossipConfig`).
    loss, latency_ms, jitter_ms, seed
        Injected faults per received message (probability, ms, ms, seed).
    wait_go : bool
        Start the auction on the ``go`` command instead of at once.
    max_wall_s : float
        Exit after this long without a ``stop``.
    profile_out : str or None
        Write a CPU profile of the loop thread from start to agreement here (benchmarking aid).
    """

    drone_id: int
    instance_path: str
    mission: str | None = None
    zenoh_file: str | None = None
    connect: tuple[str, ...] = ()
    join_timeout_s: float = 30.0
    agree_timeout_s: float = 10.0
    loss: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    seed: int = 0
    wait_go: bool = False
    max_wall_s: float = 600.0
    profile_out: str | None = None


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


def run_worker(opts: WorkerOptions, instance: Instance, config: AllocatorConfig) -> int:
    """Run one drone's worker until ``stop`` or end of input; its exit code (errors become an ``error`` event)."""
    try:
        code = asyncio.run(_worker(opts, instance, config))
    except Exception as exc:  # one line for the parent, then a clean exit code
        log.exception("worker failed")
        _emit("error", drone=opts.drone_id, message=f"{type(exc).__name__}: {exc}")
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


async def _worker(opts: WorkerOptions, instance: Instance, config: AllocatorConfig) -> int:
    from onboard.gossip import bus
    from onboard.gossip.events import Agreed, Disagreed, EpochStarted
    from onboard.gossip.membership import Mission
    from onboard.gossip.timers import GossipConfig
    from onboard.gossip.zenoh_bus import FaultConfig, open_bus
    from onboard.gossip.zenoh_config import load_config, loopback_config

    me = opts.drone_id
    mission = Mission(opts.mission or "allocate", instance, config)
    if me not in mission.drone_ids:
        raise ValueError(f"--drone {me} is not a drone of {opts.instance_path}")
    zcfg = load_config(opts.zenoh_file) if opts.zenoh_file else loopback_config(connect=opts.connect)
    gossip = GossipConfig(join_timeout_s=opts.join_timeout_s, agree_timeout_s=opts.agree_timeout_s)
    latency, jitter = opts.latency_ms / 1000.0, min(opts.jitter_ms, opts.latency_ms) / 1000.0
    faults = FaultConfig(opts.loss, latency, jitter, opts.seed)
    loop = asyncio.get_running_loop()
    commands: asyncio.Queue[str | None] = asyncio.Queue()
    _stdin_lines(loop, commands)
    t_go: float | None = None
    profile = _Profile(opts.profile_out)
    cpu_go = loop_cpu_go = 0.0

    async with open_bus(mission, me, zcfg, gossip=gossip, faults=faults, autostart=not opts.wait_go) as zbus:
        if not opts.wait_go:
            t_go, cpu_go, loop_cpu_go = time.time(), time.process_time(), time.thread_time()
            profile.start()
        _emit("ready", drone=me, t=time.time(), snapshot_replies=zbus.stats.snapshot_replies, epoch=zbus.core.epoch)

        async def watch_mesh() -> None:
            if await zbus.wait_alive(set(mission.drone_ids), timeout_s=opts.max_wall_s):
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
                async with asyncio.timeout(opts.max_wall_s):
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
                log.error("drone %d: no stop command within %s s; exiting", me, opts.max_wall_s)
            finally:
                for task in tasks:
                    task.cancel()
        stats = {**zbus.stats.as_dict(), **{f"gossip_{k}": v for k, v in vars_of(zbus.core.stats).items()}}
    _emit("stats", drone=me, **stats)
    return 0


def vars_of(obj: object) -> dict[str, int]:
    """Integer fields of a slots dataclass (stats objects)."""
    return {name: getattr(obj, name) for name in getattr(obj, "__slots__", ())}
