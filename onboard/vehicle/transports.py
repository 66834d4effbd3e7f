"""The byte movers under the vehicle link (`onboard.vehicle.link`): UDP, TCP and serial, and the endpoints they
speak.

Theory of operation
-------------------
Transports only move bytes: a UDP `DatagramProtocol` (``udpout://`` sends to a fixed address, ``udpin://``
binds and answers whoever sent last), an in-memory datagram link (`MemoryTransport`, for a fleet that shares
one process with its simulated world: the same frames, handed over as bytes), a TCP stream (``tcp://``, a
client, as to ArduPilot SITL's 5760) or a serial port (``serial:///dev/ttyX:baud``, termios raw mode +
``loop.add_reader``). What arrives is handed at once, from the transport's callback, to the link (`LinkEnd`),
which feeds its core; the link writes the frames its core produces with ``send``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import termios
from collections.abc import Callable
from typing import Protocol, cast

from onboard.vehicle.link_errors import ConnectError
from skybid.endpoints import Endpoint, EndpointError, Scheme, parse_endpoint

log = logging.getLogger(__name__)

SUPPORTED_SCHEMES = (Scheme.UDP_OUT, Scheme.UDP_IN, Scheme.TCP, Scheme.SERIAL)


class LinkEnd(Protocol):
    """What a transport hands its bytes and its end to (the `VehicleLink`)."""

    def _feed(self, data: bytes, datagram: bool) -> None: ...

    def _transport_closed(self, why: str, expected: bool = False) -> None: ...


class Transport:
    """Moves bytes; what it receives goes to its `LinkEnd`."""

    def send(self, frames: list[bytes]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class UdpTransport(Transport, asyncio.DatagramProtocol):
    def __init__(self, link: LinkEnd, peer: tuple[str, int] | None) -> None:
        self.link = link
        self.peer = peer  # udpout: fixed; udpin: learned from what arrives
        self.fixed = peer is not None
        self.transport: asyncio.DatagramTransport | None = None
        self.unsent = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.fixed:
            self.peer = addr
        self.link._feed(data, datagram=True)

    def error_received(self, exc: Exception) -> None:
        log.debug("udp: %s", exc)  # ICMP port unreachable while the vehicle is not up yet: keep trying

    def send(self, frames: list[bytes]) -> None:
        t = self.transport
        if t is None or t.is_closing() or self.peer is None:
            self.unsent += len(frames)
            return
        for frame in frames:
            if self.fixed:
                t.sendto(frame)
            else:
                t.sendto(frame, self.peer)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class MemoryTransport(Transport):
    """A datagram link inside one process: what the link writes goes to ``peer`` as one datagram of bytes
    (the frames of one write, concatenated, as a UDP peer may receive them), and the other side hands its
    datagrams to `deliver`. Both ends see only bytes, so the protocol path is the wire's."""

    def __init__(self, link: LinkEnd, peer: Callable[[bytes], None]) -> None:
        self.link = link
        self.peer: Callable[[bytes], None] | None = peer
        self.unsent = 0

    def deliver(self, data: bytes) -> None:
        """A datagram from the other end."""
        if self.peer is not None:
            self.link._feed(data, datagram=True)

    def send(self, frames: list[bytes]) -> None:
        if self.peer is None:
            self.unsent += len(frames)
            return
        self.peer(b"".join(frames))

    def close(self) -> None:
        self.peer = None


class TcpTransport(Transport):
    def __init__(self, link: LinkEnd, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.link = link
        self.reader = reader
        self.writer = writer

    async def run(self) -> None:
        try:
            while data := await self.reader.read(65536):
                self.link._feed(data, datagram=False)
        except (ConnectionError, OSError) as err:
            self.link._transport_closed(f"tcp: {err}")
            return
        self.link._transport_closed("tcp: the vehicle closed the connection")

    def send(self, frames: list[bytes]) -> None:
        if not self.writer.is_closing():
            self.writer.write(b"".join(frames))

    def close(self) -> None:
        self.writer.close()


class SerialTransport(Transport):
    """A serial port in raw mode through termios, read with ``loop.add_reader``."""

    def __init__(self, link: LinkEnd, device: str, baud: int) -> None:
        speed = _baud_constant(baud)
        self.link = link
        self.loop = asyncio.get_running_loop()
        try:
            self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as err:
            raise ConnectError(f"cannot open serial device {device}: {err.strerror}") from None
        try:
            attrs = termios.tcgetattr(self.fd)
            attrs[0] = 0  # iflag: no translation, no flow control
            attrs[1] = 0  # oflag: raw output
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # cflag: 8N1, no modem control
            attrs[3] = 0  # lflag: no echo, not canonical, no signals
            attrs[4] = attrs[5] = speed
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error as err:
            os.close(self.fd)
            raise ConnectError(f"{device} is not a serial port: {err}") from None
        self.out = bytearray()
        self.writing = False
        self.closed = False
        self.loop.add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        except OSError as err:
            self._fail(f"serial: {err.strerror}")
            return
        if data:
            self.link._feed(data, datagram=False)

    def send(self, frames: list[bytes]) -> None:
        if self.closed:
            return
        self.out += b"".join(frames)
        self._write()

    def _write(self) -> None:
        while self.out and not self.closed:
            try:
                n = os.write(self.fd, self.out)
            except BlockingIOError:
                break
            except OSError as err:
                self._fail(f"serial: {err.strerror}")
                return
            del self.out[:n]
        if self.out and not self.writing:
            self.writing = True
            self.loop.add_writer(self.fd, self._writable)
        elif not self.out and self.writing:
            self.writing = False
            self.loop.remove_writer(self.fd)

    def _writable(self) -> None:
        self._write()

    def _fail(self, why: str) -> None:
        self.close()
        self.link._transport_closed(why)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.loop.remove_reader(self.fd)
        if self.writing:
            self.loop.remove_writer(self.fd)
        os.close(self.fd)


def _baud_constant(baud: int) -> int:
    speed = getattr(termios, f"B{baud}", None)
    if not isinstance(speed, int):
        raise EndpointError(f"serial baud rate {baud} is not supported by this system")
    return speed


def check_endpoint(url: str) -> Endpoint:
    """``url`` parsed, if the link can speak it (`EndpointError` before anything is opened if not)."""
    ep = parse_endpoint(url)
    if ep.scheme not in SUPPORTED_SCHEMES:
        raise EndpointError(f"bad endpoint {url!r}: the vehicle link speaks udpout://host:port, udpin://host:port, "
                            f"tcp://host:port or serial:///dev/ttyX:baud, not {ep.scheme.value}://")
    if ep.scheme is Scheme.UDP_OUT and ep.port == 0:
        raise EndpointError(f"bad endpoint {url!r}: udpout needs the vehicle's port")
    if ep.scheme is Scheme.SERIAL:
        _baud_constant(ep.baud)
    return ep
