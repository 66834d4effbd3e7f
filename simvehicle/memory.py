"""The world's in-memory adapter: vehicles served over in-process datagram links, stepped in lockstep the moment
every answer is in (for a fleet whose companions share the world's process and event loop).

Theory of operation
-------------------
Each vehicle has one `MemoryEndpoint`, a MAVLink channel like the UDP endpoint's of `simvehicle.run`: its
client hands it datagrams (bytes, signed MAVLink 2 frames as on the wire) with `MemoryEndpoint.send`, and it
hands its output to the client's ``deliver`` callable, as bytes too. What a client sends is queued and
handled by the runner, never inside the client's call: neither side is re-entered by the other.

`MemoryRunner.run` steps the world, publishes every vehicle's telemetry (delivered at once), then yields to
the event loop until every partner has answered the tick (a setpoint stamped at least with the position just
sent). There is no grace timer: a partner is only not waited for when it cannot answer, which the vehicle and
its link say without any clock: it said goodbye (POWEROFF heartbeat), its client closed the link, or its
vehicle flies itself (LAND, RTL, HOLD, a failsafe after control, an autopilot take-off, as `SimRunner`'s
short grace covers). Those get `RELEASED_YIELDS` loop iterations to answer anyway, a count, not a time.
A wall-clock safety net (``stall_s``) only logs and releases a partner that never answers (a bug), and a
HEARTBEAT goes to every client each ``keepalive_s`` while the clock is held, as in `SimRunner`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Callable

from simvehicle.mavlink.server import VehicleServer
from simvehicle.run import RunStats, advance
from simvehicle.world.world import Collision, World

log = logging.getLogger(__name__)

RELEASED_YIELDS = 3  # event-loop iterations a released partner gets to answer a tick anyway
SETTLE_MAX_YIELDS = 64  # bound on the loop iterations of one tick's settling (see `MemoryRunner._settle`)
KEEPALIVE_S = 0.5  # wall seconds between HEARTBEATs to every client while the clock is held


class MemoryEndpoint:
    """One vehicle's in-memory MAVLink channel (a UDP endpoint's behaviour, minus the socket)."""

    def __init__(self, runner: MemoryRunner, server: VehicleServer) -> None:
        self.runner = runner
        self.server = server
        self.channel = server.open_channel(link_id=0)
        self.deliver: Callable[[bytes], None] | None = None
        self.connected = False  # the client has sent something
        self.closed = False

    def attach(self, deliver: Callable[[bytes], None]) -> None:
        """The client's receive function (called with every datagram the vehicle sends)."""
        self.deliver = deliver

    def send(self, data: bytes) -> None:
        """A datagram from the client: queued for the runner (never handled inside the client's call)."""
        if not self.closed:
            self.runner.inbox.append((self, data))
            self.runner.wake()

    def detach(self) -> None:
        """The client closed its link (a process that exits)."""
        self.closed = True
        self.deliver = None
        self.runner.on_detach(self)

    def handle(self, data: bytes) -> None:
        runner = self.runner
        server = self.server
        if not self.connected:
            self.connected = True
            greeting = server.greeting(runner.world.t_s)
            if greeting and self.deliver is not None:
                self.deliver(greeting)
            runner.on_client()
        before, bye = server.answered_ms, server.client_said_goodbye
        server.receive(self.channel, data, runner.world.t_s, datagram=True)
        self.flush()
        if server.answered_ms != before:
            runner.on_answer(server)
        elif server.client_said_goodbye and not bye:
            runner.on_goodbye(server)

    def flush(self) -> None:
        out = self.server.take_output(self.channel)
        if out and self.deliver is not None:
            self.deliver(out)


class MemoryRunner:
    """Runs a `World` with one `MemoryEndpoint` per vehicle, lockstep with the clients in the same loop."""

    def __init__(self, world: World, servers: list[VehicleServer], *, stall_s: float = 30.0,
                 keepalive_s: float = KEEPALIVE_S) -> None:
        self.world = world
        self.servers = servers
        self.stall_s = stall_s
        self.keepalive_s = keepalive_s
        self.stats = RunStats()
        self.on_tick: Callable[[list[Collision]], None] | None = None
        self.on_event: Callable[..., None] | None = None
        self.endpoints = [MemoryEndpoint(self, s) for s in servers]
        self.inbox: deque[tuple[MemoryEndpoint, bytes]] = deque()
        self._wake = asyncio.Event()
        self._stop = False
        self._partner: dict[int, bool] = {s.sysid: False for s in servers}
        self._following_at_answer: dict[int, bool] = {s.sysid: False for s in servers}
        self._all_connected = asyncio.Event()
        self.held_s = 0.0  # wall seconds the clock waited for answers beyond the settling (holds, slow clients)

    def endpoint(self, sysid: int) -> MemoryEndpoint:
        return next(ep for ep in self.endpoints if ep.server.sysid == sysid)

    # -- client events ------------------------------------------------------------------------------
    def wake(self) -> None:
        self._wake.set()

    def on_client(self) -> None:
        if all(ep.connected for ep in self.endpoints):
            self._all_connected.set()

    def on_answer(self, server: VehicleServer) -> None:
        self._partner[server.sysid] = True
        self._following_at_answer[server.sysid] = server.autopilot.following_setpoints
        server.client_said_goodbye = False

    def on_goodbye(self, server: VehicleServer) -> None:
        self._partner[server.sysid] = False
        if self.on_event is not None:
            self.on_event("companion_goodbye", sysid=server.sysid)

    def on_detach(self, endpoint: MemoryEndpoint) -> None:
        self._partner[endpoint.server.sysid] = False
        self.wake()

    def stop(self) -> None:
        self._stop = True
        self.wake()

    # -- the clock ----------------------------------------------------------------------------------
    def _drain(self) -> None:
        inbox = self.inbox
        while inbox:
            endpoint, data = inbox.popleft()
            if not endpoint.closed:
                endpoint.handle(data)

    def _flush_all(self) -> None:
        for ep in self.endpoints:
            ep.flush()

    def _released(self, s: VehicleServer) -> bool:
        ap = s.autopilot
        left_control = self._following_at_answer[s.sysid] and ap.armed and not ap.following_setpoints
        return left_control or ap.flying_own_takeoff

    def _waiting_on(self) -> list[VehicleServer]:
        return [s for s in self.servers if self._partner[s.sysid] and s.answered_ms < s.position_published_ms]

    async def _settle(self) -> None:
        """Let every client run until it has nothing left to do for this tick (the event loop has no ready
        callback but ours), so a client's reaction to a tick's telemetry never depends on how fast it is, as
        it would with another process on another core. Bounded: a client that keeps itself busy gets
        ``SETTLE_MAX_YIELDS`` iterations."""
        loop = asyncio.get_running_loop()
        ready = getattr(loop, "_ready", None)  # the default loop's queue of ready callbacks
        for _ in range(SETTLE_MAX_YIELDS):
            await asyncio.sleep(0)
            self._drain()
            if ready is None or not ready:
                return

    async def _await_answers(self) -> None:
        await self._settle()
        pending = self._waiting_on()
        if not pending:
            return
        self.stats.lockstep_waits += 1
        start = time.monotonic()
        try:
            await self._hold(pending, start)
        finally:
            self.held_s += time.monotonic() - start

    async def _hold(self, pending: list[VehicleServer], start: float) -> None:
        yields = 0
        next_keepalive = start + self.keepalive_s
        while pending and not self._stop:
            if all(self._released(s) for s in pending):
                if yields >= RELEASED_YIELDS:
                    return  # the vehicles fly themselves: go on without their answer (as SimRunner's short grace)
                yields += 1
                await asyncio.sleep(0)
            else:
                self._wake.clear()
                try:
                    async with asyncio.timeout(self.keepalive_s):
                        await self._wake.wait()
                except TimeoutError:
                    now = time.monotonic()
                    if now >= next_keepalive:
                        next_keepalive = now + self.keepalive_s
                        for s in self.servers:
                            s.keepalive(self.world.t_s)
                        self._flush_all()
                    if now - start > self.stall_s:
                        self._give_up(pending, now - start)
            self._drain()
            pending = self._waiting_on()

    def _give_up(self, pending: list[VehicleServer], waited_s: float) -> None:
        for s in pending:
            if not self._released(s):
                self._partner[s.sysid] = False
                self.stats.lockstep_timeouts += 1
                log.warning("vehicle %d: no answer within %.1f s of wall time; not waiting for it", s.sysid, waited_s)
                if self.on_event is not None:
                    self.on_event("lockstep_timeout", sysid=s.sysid, grace_s=round(waited_s, 3))

    async def wait_for_clients(self) -> None:
        """Hold the clock at zero until every vehicle has heard from its client, then wait for all of them."""
        while not self._all_connected.is_set() and not self._stop:
            self._wake.clear()
            self._drain()
            if self._all_connected.is_set():
                break
            await self._wake.wait()
        self._drain()
        for sysid in self._partner:
            self._partner[sysid] = not self.endpoint(sysid).closed

    async def run(self, duration_s: float | None = None) -> RunStats:
        world = self.world
        wall0 = time.monotonic()
        sim0 = world.t_s
        for s in self.servers:
            s.tick(world.t_s)
        self._flush_all()
        await self._settle()
        while not self._stop:
            if duration_s is not None and world.t_s - sim0 >= duration_s - 1e-9:
                break
            self._drain()
            advance(world, self.servers, self.stats, self.on_tick)
            self._flush_all()
            await self._await_answers()
        self.stats.wall_s = time.monotonic() - wall0
        self.stats.sim_s = world.t_s - sim0
        return self.stats
