"""Ground-station endpoints of the bridge (adapter): UDP out/in and TCP server/client, bytes only.

Every link has a thread-safe `GcsLink.send` (the bridge forwards vehicle traffic from zenoh's thread
straight to the sockets, without an event-loop hop: that is most of its latency budget) and hands what a
ground station sends to ``on_receive(link, data, datagram)`` on the event loop, where the bridge parses and
routes it. A link with ``only`` set serves one drone (``--port-per-drone``): it carries that system's traffic
and its ground station's frames go to that drone only. A link is *signed-only* unless opened with
``allow_unsigned``: the bridge then forwards its commands only signed with the addressee's key
(`bridge.gcsauth`); telemetry goes to every link either way.

* ``udpout://host:port``: send to a fixed address (QGroundControl listens on 14550); replies from anywhere are
  accepted on our ephemeral port.
* ``udpin://host:port``: bind and serve every peer heard from (MAVSDK ``udpout://``, MAVProxy
  ``--master udpout:``); peers silent for `PEER_TIMEOUT_S` stop receiving.
* ``tcpin://host:port``: a server, any number of clients; ``tcp://host:port``: a client that reconnects.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from skybid.endpoints import Endpoint, EndpointError, Scheme, parse_endpoint
from skybid.mavcodec import MavCodec

log = logging.getLogger(__name__)

PEER_TIMEOUT_S = 30.0
MAX_UDP_PEERS = 32
TCP_RECONNECT_S = 1.0
TCP_WRITE_LIMIT = 1 << 20  # bytes buffered per TCP client before we drop its traffic

OnReceive = Callable[["GcsLink", bytes, bool], None]


@dataclass(slots=True)
class LinkStats:
    datagrams_in: int = 0
    bytes_in: int = 0
    sends: int = 0
    bytes_out: int = 0
    send_errors: int = 0
    # Ground-station commands by verdict (`bridge.gcsauth.Verdict`): forwarded, or dropped and why.
    cmd_signed: int = 0
    cmd_unchecked: int = 0
    cmd_dropped_unsigned: int = 0
    cmd_dropped_bad_signature: int = 0
    cmd_dropped_no_key: int = 0


class GcsLink:
    """One ground-station endpoint."""

    def __init__(self, endpoint: Endpoint, only: int | None = None, allow_unsigned: bool = False) -> None:
        self.endpoint = endpoint
        self.only = only
        self.allow_unsigned = allow_unsigned
        self.stats = LinkStats()
        self.codec: MavCodec | None = None  # the bridge's parser of what this ground station sends

    @property
    def name(self) -> str:
        url = self.endpoint.url()
        bound = getattr(self, "bound", None) or getattr(getattr(self, "parent", None), "bound", None)
        if self.endpoint.port == 0 and bound:  # two links on port 0 must not share a name (stats are by name)
            url = f"{url.rsplit(':', 1)[0]}:{bound[1]}"
        return (url + (f" (drone {self.only})" if self.only is not None else "")
                + (" (allow unsigned)" if self.allow_unsigned else ""))

    @property
    def connected(self) -> bool:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    async def start(self, loop: asyncio.AbstractEventLoop, on_receive: OnReceive) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class UdpLink(GcsLink):
    def __init__(self, endpoint: Endpoint, only: int | None = None, allow_unsigned: bool = False) -> None:
        super().__init__(endpoint, only, allow_unsigned)
        self.fixed = endpoint.scheme is Scheme.UDP_OUT
        self._peers: dict[tuple[str, int], float] = {}
        if self.fixed:
            self._peers[(endpoint.host, endpoint.port)] = float("inf")
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.bound: tuple[str, int] | None = None

    @property
    def connected(self) -> bool:
        return bool(self._peers)

    async def start(self, loop: asyncio.AbstractEventLoop, on_receive: OnReceive) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            if self.fixed:
                sock.bind(("0.0.0.0" if self.endpoint.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            else:
                sock.bind((self.endpoint.host, self.endpoint.port))
        except OSError as err:
            sock.close()
            raise EndpointError(f"{self.endpoint.url()}: cannot bind: {err.strerror or err}") from None
        self.bound = sock.getsockname()
        self._sock = sock
        self._loop = loop

        def readable() -> None:
            while True:
                try:
                    data, addr = sock.recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError as err:  # ICMP port unreachable while nobody listens yet
                    log.debug("%s: %s", self.name, err)
                    return
                self.stats.datagrams_in += 1
                self.stats.bytes_in += len(data)
                if not self.fixed:
                    if addr not in self._peers and len(self._peers) >= MAX_UDP_PEERS:
                        self._expire()
                    if addr in self._peers or len(self._peers) < MAX_UDP_PEERS:
                        self._peers[addr] = time.monotonic()
                on_receive(self, data, True)

        loop.add_reader(sock.fileno(), readable)

    def _expire(self) -> None:
        cutoff = time.monotonic() - PEER_TIMEOUT_S
        for addr, heard in list(self._peers.items()):
            if heard < cutoff:
                del self._peers[addr]

    def send(self, data: bytes) -> None:  # any thread
        sock = self._sock
        if sock is None:
            return
        cutoff = time.monotonic() - PEER_TIMEOUT_S
        for addr, heard in list(self._peers.items()):
            if heard < cutoff:
                continue
            try:
                sock.sendto(data, addr)
            except OSError:  # buffer full, or nobody listening on a fixed address yet
                self.stats.send_errors += 1
                continue
            self.stats.sends += 1
            self.stats.bytes_out += len(data)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(sock.fileno())
            sock.close()


class _TcpClient:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer


class TcpLink(GcsLink):
    """``tcpin://`` (server, many clients) or ``tcp://`` (client, reconnecting)."""

    def __init__(self, endpoint: Endpoint, only: int | None = None, allow_unsigned: bool = False) -> None:
        super().__init__(endpoint, only, allow_unsigned)
        self._clients: list[asyncio.StreamWriter] = []
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._task: asyncio.Task[None] | None = None
        self.bound: tuple[str, int] | None = None

    @property
    def connected(self) -> bool:
        return bool(self._clients)

    async def start(self, loop: asyncio.AbstractEventLoop, on_receive: OnReceive) -> None:
        self._loop = loop
        ep = self.endpoint

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            with self._lock:
                self._clients.append(writer)
            # A stream link: each client its own framing state, so the bridge gets a receive callback per client.
            client = _StreamLink(self, writer)
            try:
                while data := await reader.read(65536):
                    self.stats.datagrams_in += 1
                    self.stats.bytes_in += len(data)
                    on_receive(client, data, False)
            except (ConnectionError, OSError):
                pass
            finally:
                with self._lock:
                    if writer in self._clients:
                        self._clients.remove(writer)
                writer.close()

        if ep.scheme is Scheme.TCP_IN:
            try:
                self._server = await asyncio.start_server(serve, ep.host, ep.port)
            except OSError as err:
                raise EndpointError(f"{ep.url()}: cannot listen: {err.strerror or err}") from None
            self.bound = self._server.sockets[0].getsockname()
            return

        async def connect_forever() -> None:
            while True:
                try:
                    reader, writer = await asyncio.open_connection(ep.host, ep.port)
                except OSError:
                    await asyncio.sleep(TCP_RECONNECT_S)
                    continue
                await serve(reader, writer)
                await asyncio.sleep(TCP_RECONNECT_S)

        self._task = loop.create_task(connect_forever())

    def send(self, data: bytes) -> None:  # any thread
        loop = self._loop
        if loop is None or not self._clients:
            return
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            loop.call_soon_threadsafe(self._write, data)

    def _write(self, data: bytes) -> None:
        with self._lock:
            clients = list(self._clients)
        for w in clients:
            if w.is_closing() or w.transport.get_write_buffer_size() > TCP_WRITE_LIMIT:
                self.stats.send_errors += 1
                continue
            w.write(data)
            self.stats.sends += 1
            self.stats.bytes_out += len(data)

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._task is not None:
            self._task.cancel()
        with self._lock:
            for w in self._clients:
                w.close()
            self._clients.clear()


class _StreamLink(GcsLink):
    """One TCP client of a `TcpLink`, as the receive side sees it (own framing state in the bridge)."""

    def __init__(self, parent: TcpLink, writer: asyncio.StreamWriter) -> None:
        super().__init__(parent.endpoint, parent.only, parent.allow_unsigned)
        self.parent = parent
        self.writer = writer
        self.stats = parent.stats

    @property
    def connected(self) -> bool:
        return not self.writer.is_closing()

    def send(self, data: bytes) -> None:
        self.parent.send(data)

    def close(self) -> None:
        self.writer.close()


def make_link(url: str, only: int | None = None, allow_unsigned: bool = False) -> GcsLink:
    """A link for a ``--gcs`` URL; EndpointError for schemes a ground station link cannot use."""
    ep = parse_endpoint(url)
    if ep.scheme in (Scheme.UDP_OUT, Scheme.UDP_IN):
        if ep.scheme is Scheme.UDP_OUT and ep.port == 0:
            raise EndpointError(f"bad endpoint {url!r}: udpout needs the ground station's port")
        return UdpLink(ep, only, allow_unsigned)
    if ep.scheme in (Scheme.TCP, Scheme.TCP_IN):
        return TcpLink(ep, only, allow_unsigned)
    raise EndpointError(f"bad endpoint {url!r}: a ground station link is udpout://, udpin://, tcpin:// or tcp://")
