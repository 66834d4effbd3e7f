"""Launch and drive allocation worker processes over loopback zenoh: the parent of ``skybid allocate --over-zenoh``,
and the fleet that tests and benchmarks use (:func:`launch_fleet`, :class:`Fleet`).

Each drone is a fresh interpreter running the worker mode of ``python -m onboard.cli.allocate`` (see
:mod:`onboard.cli.allocate_worker` for its stdio protocol); the fleet opens a seed zenoh session in this
process for the workers to dial, reads their JSON events, and sends them commands.

Why in `onboard.cli`: this is the parent side of the worker's command-line protocol (spawning processes,
their exit codes and logs), not gossip logic; it opens zenoh and subprocesses, so it stays out of the pure
`onboard.allocation`. zenoh is imported when the seed opens, so that importing this module (as
``skybid allocate`` does) stays cheap.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Fleet", "FleetError", "Worker", "allocate_over_zenoh", "launch_fleet"]

log = logging.getLogger("skybid.allocate")


class FleetError(RuntimeError):
    """A drone process failed, exited early or did not agree in time (message carries its log tail)."""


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


async def allocate_over_zenoh(
    instance_path: str | Path,
    drone_ids: Sequence[int],
    *,
    rule: str = "auction",
    loss: float = 0.0,
    latency_ms: float = 0.0,
    seed: int = 0,
    timeout_s: float = 120.0,
) -> dict[str, Any]:
    """``skybid allocate --over-zenoh``: one worker per drone, wait for their agreement, stop them.

    Returns the agreed ``skybid allocate`` output object plus an ``over_zenoh`` entry (epoch, rounds,
    messages, wall time to agreement); FleetError if a drone fails or they agree on different assignments.
    """
    ids = sorted(drone_ids)
    extra = ["--loss", str(loss), "--latency-ms", str(latency_ms), "--seed", str(seed)]
    t0 = time.monotonic()
    async with launch_fleet(instance_path, ids, rule=rule, extra_args=extra) as fleet:
        agreed = await fleet.wait_agreed(ids, timeout_s=timeout_s)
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
