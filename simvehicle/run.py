"""The world's asyncio adapter: UDP and TCP MAVLink endpoints per vehicle, and the clock.

Theory of operation
-------------------
Each vehicle gets a UDP endpoint (one MAVLink channel; every peer that has sent to it receives its output)
and optionally a TCP server (one channel per connection). Received bytes are fed to the vehicle's
`VehicleServer` at once, stamped with the current simulation time, and its replies are sent straight back.

The clock runs in one of two ways:

* **real time** ``speed=K``: tick k is due at wall time start + k·tick/K; the loop sleeps until then.
* **lockstep** ``speed=None``: after the servers publish a tick's telemetry, the world waits until every
  vehicle whose client is streaming setpoints has answered that tick (a setpoint whose ``time_boot_ms`` is at
  least the time of the last position telemetry it was sent), or until ``grace_s`` of wall time passes; a
  vehicle whose client misses the grace stops blocking until it answers again. Vehicles without a setpoint
  stream never block. With the same inputs the trajectories are bit-identical.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

from simvehicle.mavlink.server import VehicleServer
from simvehicle.world.world import Collision, World

log = logging.getLogger(__name__)

MAX_UDP_PEERS = 16
FAST_POLL_S = 0.05  # lockstep: wall time to poll UDP answers directly before yielding to the event loop
KEEPALIVE_S = 0.5  # lockstep: wall seconds between HEARTBEATs to every client while the clock is held
PACE_WINDOW_S = 1.0  # lockstep: vehicle seconds the world may run ahead of a client it is not waiting for
RELEASED_GRACE_S = 0.01  # lockstep: wall grace for a partner whose vehicle flies itself (see SimRunner)


@dataclass(slots=True)
class RunStats:
    ticks: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    lockstep_waits: int = 0
    lockstep_timeouts: int = 0
    collisions: list[Collision] = field(default_factory=list)

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


class _UdpEndpoint(asyncio.DatagramProtocol):
    def __init__(self, runner: SimRunner, server: VehicleServer) -> None:
        self.runner = runner
        self.server = server
        self.channel = server.open_channel(link_id=0)
        self.transport: asyncio.DatagramTransport | None = None
        self.sock: socket.socket | None = None  # the raw socket, for the lockstep fast path
        self.peers: dict[tuple[str, int], None] = {}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if addr not in self.peers:
            if len(self.peers) >= MAX_UDP_PEERS:
                self.peers.pop(next(iter(self.peers)))
            self.peers[addr] = None
            self.runner.on_client(self)
            greeting = self.server.greeting(self.runner.world.t_s)
            if greeting and self.transport is not None:
                self.transport.sendto(greeting, addr)
        before, bye = self.server.answered_ms, self.server.client_said_goodbye
        self.runner.on_heard(self.server)
        self.server.receive(self.channel, data, self.runner.world.t_s, datagram=True)
        self.flush()
        if self.server.answered_ms != before:
            self.runner.on_answer(self.server)
        elif self.server.client_said_goodbye and not bye:
            self.runner.on_goodbye(self.server)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable from a vanished client
        log.debug("udp error on vehicle %d: %s", self.server.sysid, exc)

    def flush(self) -> None:
        out = self.server.take_output(self.channel)
        if out and self.sock is not None:
            for peer in self.peers:
                try:
                    self.sock.sendto(out, peer)
                except (BlockingIOError, ConnectionRefusedError):
                    pass  # a full buffer or a vanished client: telemetry is best effort, as on a radio
                except OSError as err:
                    log.debug("udp send to %s failed: %s", peer, err)

    def read_pending(self) -> None:
        """Read every datagram waiting on the socket (lockstep fast path, outside the event loop)."""
        assert self.sock is not None
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP errors surface here on Linux
                continue
            self.datagram_received(data, addr)


class _TcpLink:
    def __init__(self, runner: SimRunner, server: VehicleServer, writer: asyncio.StreamWriter, link_id: int) -> None:
        self.runner = runner
        self.server = server
        self.writer = writer
        self.channel = server.open_channel(link_id=link_id)

    def flush(self) -> None:
        out = self.server.take_output(self.channel)
        if out and not self.writer.is_closing():
            self.writer.write(out)


def advance(world: World, servers: list[VehicleServer], stats: RunStats,
            on_tick: Callable[[list[Collision]], None] | None) -> list[Collision]:
    """One world tick and what every runner does with it: count it and its collisions, tell ``on_tick``,
    and let every vehicle server see the new time (its telemetry goes out when the runner flushes)."""
    new = world.step()
    stats.collisions.extend(new)
    stats.ticks += 1
    if on_tick is not None:
        on_tick(new)
    now = world.t_s
    for s in servers:
        s.tick(now)
    return new


class SimRunner:
    """Runs a `World` with one `VehicleServer` per vehicle on loopback sockets."""

    def __init__(self, world: World, servers: list[VehicleServer], speed: float | None, *,
                 host: str = "127.0.0.1", udp_base_port: int = 14540, tcp_base_port: int | None = None,
                 grace_s: float = 0.5, spin_s: float = 0.0, released_grace_s: float = RELEASED_GRACE_S) -> None:
        if speed is not None and not speed > 0:
            raise ValueError(f"speed must be positive or None (lockstep), got {speed}")
        self.world = world
        self.servers = servers
        self.speed = speed
        self.host = host
        self.udp_base_port = udp_base_port
        self.tcp_base_port = tcp_base_port
        self.grace_s = grace_s
        self.released_grace_s = released_grace_s
        self.spin_s = spin_s
        self.stats = RunStats()
        self.on_tick: Callable[[list[Collision]], None] | None = None  # e.g. a RunRecorder
        self.on_event: Callable[..., None] | None = None  # (name, **fields), e.g. RunRecorder.event
        self.udp: list[_UdpEndpoint] = []
        self.tcp_links: list[_TcpLink] = []
        self.tcp_servers: list[asyncio.Server] = []
        self.endpoints: list[dict[str, object]] = []
        self._answer = asyncio.Event()
        self._partner: dict[int, bool] = {s.sysid: False for s in servers}
        # A partner whose vehicle left companion control since its last answer (a LAND, RTL or HOLD command, a
        # failsafe) usually stops answering, and a companion must stay quiet during an ArduPilot GUIDED
        # take-off: waiting the full grace would stall the clock once per landing or take-off. Such partners
        # get the short grace. Everywhere else the full grace holds: on the ground a drone may hold its answer
        # on purpose while the fleet agrees an epoch, and a PX4 take-off and the switch to OFFBOARD stay in
        # lockstep (the companion streams setpoints through them).
        self._following_at_answer: dict[int, bool] = {s.sysid: False for s in servers}
        # Pacing: a world that does not wait for a released partner must still not run away from it (a
        # starved companion would overflow its socket buffer and lose the HEARTBEATs it needs): it stays at
        # most PACE_WINDOW_S of vehicle time ahead of the last datagram it heard from a partner's client (the
        # onboard link sends a HEARTBEAT per second of the vehicle time it has read, so a 1 s window keeps the
        # lead from growing).
        self._heard_s: dict[int, float] = {s.sysid: 0.0 for s in servers}
        self._paced: dict[int, bool] = {s.sysid: False for s in servers}
        self._stop = asyncio.Event()
        self._selector = selectors.DefaultSelector()
        self._all_connected = asyncio.Event()

    # -- sockets -------------------------------------------------------------------------------------
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        for i, server in enumerate(self.servers):
            port = self.udp_base_port + i if self.udp_base_port else 0
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((self.host, port))
            except OSError:
                sock.close()
                raise
            sock.setblocking(False)
            _transport, proto = await loop.create_datagram_endpoint(
                lambda s=server: _UdpEndpoint(self, s), sock=sock)  # type: ignore[misc]
            udp_port = sock.getsockname()[1]
            assert isinstance(proto, _UdpEndpoint)
            proto.sock = sock
            self._selector.register(sock, selectors.EVENT_READ, proto)
            self.udp.append(proto)
            entry: dict[str, object] = {
                "sysid": server.sysid, "flavor": server.flavor.value, "udp": f"{self.host}:{udp_port}",
                "mavsdk_url": f"udpout://{self.host}:{udp_port}", "pymavlink_url": f"udpout:{self.host}:{udp_port}",
            }
            if self.tcp_base_port is not None:
                tcp_port = self.tcp_base_port + 10 * i if self.tcp_base_port else 0
                srv = await asyncio.start_server(functools.partial(self._serve_tcp, server), self.host, tcp_port)
                self.tcp_servers.append(srv)
                entry["tcp"] = f"{self.host}:{srv.sockets[0].getsockname()[1]}"
            self.endpoints.append(entry)

    async def _serve_tcp(self, server: VehicleServer, reader: asyncio.StreamReader,
                         writer: asyncio.StreamWriter) -> None:
        link = _TcpLink(self, server, writer, link_id=1 + len(self.tcp_links) % 254)
        self.tcp_links.append(link)
        greeting = server.greeting(self.world.t_s)
        if greeting:
            writer.write(greeting)
        try:
            while data := await reader.read(65536):
                self.on_heard(server)
                before = server.answered_ms
                server.receive(link.channel, data, self.world.t_s, datagram=False)
                link.flush()
                if server.answered_ms != before:
                    self.on_answer(server)
        except (ConnectionError, OSError):
            pass
        finally:
            self.tcp_links.remove(link)
            server.close_channel(link.channel)
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def write_ports_file(self, path: Path) -> None:
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps({"vehicles": self.endpoints}, indent=2))
        tmp.replace(path)  # atomic: a reader never sees half a file

    async def close(self) -> None:
        self._selector.close()
        for ep in self.udp:
            if ep.transport is not None:
                ep.transport.close()
        for srv in self.tcp_servers:
            srv.close()
        for link in list(self.tcp_links):
            link.writer.close()

    # -- clock ---------------------------------------------------------------------------------------
    def on_client(self, endpoint: _UdpEndpoint) -> None:
        if all(ep.peers for ep in self.udp):
            self._all_connected.set()

    def on_heard(self, server: VehicleServer) -> None:
        self._heard_s[server.sysid] = self.world.t_s

    def on_answer(self, server: VehicleServer) -> None:
        self._partner[server.sysid] = True
        self._following_at_answer[server.sysid] = server.autopilot.following_setpoints
        self._paced[server.sysid] = True
        server.client_said_goodbye = False
        self._answer.set()

    def on_goodbye(self, server: VehicleServer) -> None:
        """The companion announced it is shutting down (POWEROFF heartbeat): stop waiting for it now."""
        self._partner[server.sysid] = False
        self._paced[server.sysid] = False
        if self.on_event is not None:
            self.on_event("companion_goodbye", sysid=server.sysid)
        self._answer.set()

    def stop(self) -> None:
        self._stop.set()
        self._answer.set()  # a lockstep wait ends too

    def _flush_all(self) -> None:
        for ep in self.udp:
            ep.flush()
        for link in self.tcp_links:
            link.flush()

    def _waiting_on(self) -> list[VehicleServer]:
        return [s for s in self.servers
                if self._partner[s.sysid] and s.answered_ms < s.position_published_ms]

    def _poll_udp(self, deadline: float,
                  waiting: Callable[[], list[VehicleServer]] | None = None) -> list[VehicleServer]:
        """Lockstep fast path: read the UDP sockets directly until every partner answered (or ``waiting``
        returns nobody) or a short slice passes. One event-loop round trip per tick costs more than the whole
        physics step, so answers over UDP are taken here; anything else (TCP partners) falls back to the
        event loop."""
        waiting = waiting or self._waiting_on
        pending = waiting()
        now = time.monotonic()
        slice_end = min(deadline, now + FAST_POLL_S)
        spin_end = now + self.spin_s
        while pending:
            now = time.monotonic()
            remaining = slice_end - now
            if remaining <= 0:
                break
            # Spin briefly before sleeping: a vCPU that halts and wakes up every tick pays more than the tick.
            timeout = 0.0 if now < spin_end else remaining
            for key, _ in self._selector.select(timeout):
                cast(_UdpEndpoint, key.data).read_pending()
            pending = waiting()
        return pending

    async def _await_answers(self) -> None:
        pending = self._waiting_on()
        if not pending:
            return
        self.stats.lockstep_waits += 1
        start = time.monotonic()

        def deadline_of(s: VehicleServer) -> float:
            # Re-evaluated while waiting: a LAND or RTL that arrives during the wait releases the vehicle now.
            ap = s.autopilot
            left_control = self._following_at_answer[s.sysid] and ap.armed and not ap.following_setpoints
            released = left_control or ap.flying_own_takeoff
            return start + (self.released_grace_s if released else self.grace_s)

        next_keepalive = start + KEEPALIVE_S
        while pending and not self._stop.is_set():
            pending = self._poll_udp(min(next_keepalive, *(deadline_of(s) for s in pending)))
            now = time.monotonic()
            if now >= next_keepalive:
                next_keepalive = now + KEEPALIVE_S
                self._keepalive()
            for s in pending:
                if deadline_of(s) <= now:
                    self._partner[s.sysid] = False
                    log.info("vehicle %d: no setpoint answer within %.2f s; not waiting for it until it answers",
                             s.sysid, deadline_of(s) - start)
                    self.stats.lockstep_timeouts += 1
                    if self.on_event is not None:
                        self.on_event("lockstep_timeout", sysid=s.sysid, grace_s=round(deadline_of(s) - start, 3))
            self._answer.clear()
            pending = self._waiting_on()
            if not pending or self._stop.is_set():
                return
            with contextlib.suppress(TimeoutError):
                wake = min(next_keepalive, *(deadline_of(s) for s in pending))
                async with asyncio.timeout(max(0.0, wake - time.monotonic())):
                    await self._answer.wait()
            pending = self._waiting_on()

    def _keepalive(self) -> None:
        """The clock is held for a slow partner: tell every client the vehicles are alive (see KEEPALIVE_S)."""
        now = self.world.t_s
        for s in self.servers:
            s.keepalive(now)
        self._flush_all()

    def _lagging(self) -> list[VehicleServer]:
        t = self.world.t_s
        return [s for s in self.servers if self._paced[s.sysid] and t - self._heard_s[s.sysid] > PACE_WINDOW_S]

    async def _await_pace(self) -> None:
        lagging = self._lagging()
        if not lagging:
            return
        deadline = time.monotonic() + self.grace_s
        next_keepalive = time.monotonic() + KEEPALIVE_S
        while lagging and not self._stop.is_set():
            lagging = self._poll_udp(min(deadline, next_keepalive), self._lagging)
            if not lagging:
                return
            if time.monotonic() >= next_keepalive:
                next_keepalive = time.monotonic() + KEEPALIVE_S
                self._keepalive()
            if time.monotonic() >= deadline:
                for s in lagging:  # silent for a whole grace: gone, until it answers again
                    self._paced[s.sysid] = False
                    if self.on_event is not None:
                        self.on_event("pace_timeout", sysid=s.sysid, grace_s=self.grace_s)
                return
            await asyncio.sleep(0)  # TCP clients and signals

    async def wait_for_clients(self) -> None:
        """Hold the clock at zero until every vehicle has heard from a client (ArduPilot SITL starts its
        simulation when the first client connects), then treat every vehicle as a lockstep partner; `stop`
        ends the wait too."""
        stop = asyncio.ensure_future(self._stop.wait())
        connected = asyncio.ensure_future(self._all_connected.wait())
        try:
            await asyncio.wait({stop, connected}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
            connected.cancel()
        # A client that made the world wait for it is taken as a lockstep partner from the first tick on, so
        # a run is deterministic from t = 0 (it stops blocking after one missed grace period, as any partner).
        for sysid in self._partner:
            self._partner[sysid] = True

    async def run(self, duration_s: float | None = None) -> RunStats:
        """Run until ``duration_s`` of simulation time has passed, or `stop` is called."""
        world = self.world
        wall0 = time.monotonic()
        sim0 = world.t_s
        for s in self.servers:
            s.tick(world.t_s)
        self._flush_all()
        while not self._stop.is_set():
            if duration_s is not None and world.t_s - sim0 >= duration_s - 1e-9:
                break
            new = advance(world, self.servers, self.stats, self.on_tick)
            for c in new:
                log.warning("collision at t=%.2f s: vehicle %d with %s %d (%.3f)", c.t_s, c.sysid, c.kind.value,
                            c.other, c.value)
            now = world.t_s
            self._flush_all()
            if self.speed is None:
                await self._await_answers()
                await self._await_pace()
                if self.stats.ticks % 20 == 0:
                    await asyncio.sleep(0)  # let sockets and other tasks in even when nothing blocks
            else:
                due = wall0 + (now - sim0) / self.speed
                delay = due - time.monotonic()
                await asyncio.sleep(max(0.0, delay))
        self.stats.wall_s = time.monotonic() - wall0
        self.stats.sim_s = world.t_s - sim0
        return self.stats
