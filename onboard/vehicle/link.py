"""asyncio adapter of the onboard vehicle link: sockets, serial ports and the wall clock around `LinkCore`.

Usage::

    async with open_link("udpout://127.0.0.1:14540") as link:
        await link.wait_ready()
        await link.arm()
        await link.takeoff(10.0)
        await link.start_offboard()
        async for sample in link.samples():
            link.send_acceleration(sample, controller(sample), yaw_rad=0.0)
            if done(sample):
                break
        await link.land()

Theory of operation
-------------------
Transports only move bytes: a UDP `DatagramProtocol` (``udpout://`` sends to a fixed address, ``udpin://``
binds and answers whoever sent last), a TCP stream (``tcp://``, a client, as to ArduPilot SITL's 5760) or a
serial port (``serial:///dev/ttyX:baud``, termios raw mode + ``loop.add_reader``). What arrives is fed to the
core at once, from the transport's callback, with ``time.monotonic()``; a ticker calls ``core.tick`` every
``tick_s``. After each step the frames the core produced are written and its events dispatched: action and
command results resolve futures, samples go to the one `samples` consumer (latest only, so a slow controller
never works on stale data), everything else to `events` subscribers.

All timeouts live in the core and run on vehicle time; the wall clock here is only its safety net.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import selectors
import termios
import time
from collections import deque
from collections.abc import AsyncGenerator, AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import cast

from onboard.vehicle.link_core import (
    ActionFinished,
    CommandFinished,
    CommandOutcome,
    LinkConfig,
    LinkCore,
    LinkEvent,
    LinkStats,
    LocalProtocolError,
    NewSample,
    Params7,
    VehicleFound,
)
from onboard.vehicle.telemetry import (
    AccelerationSetpoint,
    PositionSetpoint,
    Sample,
    Setpoint,
    Vec3,
    VehicleState,
    VelocitySetpoint,
)
from skybid.endpoints import Endpoint, EndpointError, Scheme, parse_endpoint
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import SigningConfig, raw_frame, signing_timestamp
from skybid.signing import load_key

log = logging.getLogger(__name__)

SUPPORTED_SCHEMES = (Scheme.UDP_OUT, Scheme.UDP_IN, Scheme.TCP, Scheme.SERIAL)
_EVENT_QUEUE_LEN = 1024


class LinkError(Exception):
    """Base of the vehicle link's errors."""


class ConnectError(LinkError):
    """The endpoint could not be opened, or no autopilot answered on it."""


class LinkClosedError(LinkError):
    """The transport went away (TCP peer closed, serial device error) or the link was closed."""


class ActionError(LinkError):
    """An action (arm, takeoff, ...) did not succeed; ``result`` says which and why."""

    def __init__(self, result: ActionFinished) -> None:
        super().__init__(f"{result.kind.value}: {result.detail}")
        self.result = result


def signing_from_key_file(path: Path, *, require_signed: bool = True, link_id: int = 0) -> SigningConfig:
    """A `SigningConfig` with the key from ``path`` (`skybid.signing.load_key` format)."""
    return SigningConfig(load_key(path), link_id=link_id, accept_unsigned=not require_signed)


# -- transports ----------------------------------------------------------------------------------------------

class _Transport:
    """Moves bytes; the link feeds what it receives to ``on_bytes``."""

    def send(self, frames: list[bytes]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _Udp(_Transport, asyncio.DatagramProtocol):
    def __init__(self, link: VehicleLink, peer: tuple[str, int] | None) -> None:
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


class _Tcp(_Transport):
    def __init__(self, link: VehicleLink, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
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


class _Serial(_Transport):
    """A serial port in raw mode through termios, read with ``loop.add_reader``."""

    def __init__(self, link: VehicleLink, device: str, baud: int) -> None:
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


# -- event loop ----------------------------------------------------------------------------------------------

class SpinSelector(selectors.DefaultSelector):
    """A selector that busy-polls up to ``spin_s`` before it blocks.

    In lockstep with a simulated world the next sample arrives a few hundred microseconds after our answer; a
    process that sleeps in ``epoll_wait`` in between is woken by an interrupt and then runs its Python code
    markedly slower (cold caches, a halted vCPU). Spinning costs a core while it lasts, so it only pays when
    every process of the run can have a core of its own (see `spin_loop`).
    """

    def __init__(self, spin_s: float) -> None:
        super().__init__()
        self.spin_s = spin_s

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        if (timeout is not None and timeout <= 0) or self.spin_s <= 0:
            return super().select(timeout)
        now = time.monotonic()
        end = now + (self.spin_s if timeout is None else min(self.spin_s, timeout))
        while True:
            ready = super().select(0)
            if ready:
                return ready
            left = end - time.monotonic()
            if left <= 0:
                break
        if timeout is not None:
            timeout = max(0.0, now + timeout - time.monotonic())
        return super().select(timeout)


def spin_loop(spin_s: float) -> asyncio.AbstractEventLoop:
    """A new event loop; with ``spin_s > 0`` it busy-polls that long before each sleep (`SpinSelector`)."""
    if spin_s <= 0:
        return asyncio.new_event_loop()
    return asyncio.SelectorEventLoop(SpinSelector(spin_s))


# -- the link ------------------------------------------------------------------------------------------------

class VehicleLink:
    """The onboard computer's link to its autopilot. Create it with `open_link`."""

    def __init__(self, core: LinkCore, endpoint: Endpoint, tick_s: float) -> None:
        self.core = core
        self.endpoint = endpoint
        self.tick_s = tick_s
        self._transport: _Transport | None = None
        self._failure: Exception | None = None  # raised by the receive task
        self._wake = asyncio.Event()
        self._found = asyncio.Event()
        self._actions: dict[int, asyncio.Future[ActionFinished]] = {}
        self._commands: dict[int, asyncio.Future[CommandOutcome]] = {}
        self._sample_box: deque[Sample] = deque(maxlen=1)
        self._sample_wake = asyncio.Event()
        self._consuming = False
        self._subscribers: list[asyncio.Queue[LinkEvent | None]] = []
        self._closed: LinkClosedError | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._tap: Callable[[list[bytes]], None] | None = None  # onboard.vehicle.mavtap: received frames, raw

    # -- state ---------------------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        return self.core.state()

    @property
    def stats(self) -> LinkStats:
        return self.core.stats

    @property
    def sysid(self) -> int | None:
        return self.core.sysid

    @property
    def flavor(self) -> Flavor | None:
        return self.core.flavor

    # -- actions -------------------------------------------------------------------------------------------
    async def wait_ready(self) -> None:
        """Until the vehicle is armable. Raises `ActionError` after ``ready_timeout_s`` of vehicle time."""
        await self._action(self.core.wait_ready())

    async def arm(self) -> None:
        await self._action(self.core.arm())

    async def disarm(self) -> None:
        await self._action(self.core.disarm())

    async def takeoff(self, alt_rel_m: float) -> None:
        """Take off to ``alt_rel_m`` above home; returns once the altitude is reached."""
        await self._action(self.core.takeoff(alt_rel_m))

    async def start_offboard(self) -> None:
        """PX4 OFFBOARD / ArduPilot GUIDED: from now on our setpoints fly the vehicle."""
        await self._action(self.core.start_offboard())

    async def set_mode(self, mode: FlightMode) -> None:
        await self._action(self.core.set_mode(mode))

    async def land(self, wait_disarmed: bool = False) -> None:
        await self._action(self.core.land(wait_disarmed))

    async def return_to_launch(self, wait_landed: bool = True) -> None:
        await self._action(self.core.return_to_launch(wait_landed))

    async def command_long(self, command: int, params: Params7) -> CommandOutcome:
        """Any COMMAND_LONG, retried until ACKed; returns its outcome (TIMEOUT if never ACKed)."""
        self._check_open()
        ticket = self.core.command_long(command, params)
        fut: asyncio.Future[CommandOutcome] = asyncio.get_running_loop().create_future()
        self._commands[ticket] = fut
        self._pump()
        return await fut

    async def _action(self, action_id: int) -> None:
        self._check_open()
        fut: asyncio.Future[ActionFinished] = asyncio.get_running_loop().create_future()
        self._actions[action_id] = fut
        self._pump()
        try:
            result = await fut
        except asyncio.CancelledError:
            if self.core.action_running is not None:
                self.core.cancel_action()
                self._pump()
            raise
        if not result.ok:
            raise ActionError(result)

    # -- setpoints -----------------------------------------------------------------------------------------
    async def samples(self) -> AsyncGenerator[Sample, None]:
        """Every new position sample, for the application to answer (`send_acceleration` ...).

        While this generator runs, the application answers the samples; when it ends the link goes back to
        answering them itself with a hold at the last position. Only the newest unprocessed sample is kept.
        Wrap it in ``contextlib.aclosing`` to hand control back at a precise moment after a ``break``.
        """
        self._check_open()
        if self._consuming:
            raise LocalProtocolError("samples() is already being iterated")
        self._consuming = True
        self._sample_box.clear()
        self.core.take_control()
        try:
            while True:
                while not self._sample_box:
                    self._check_open()
                    self._sample_wake.clear()
                    await self._sample_wake.wait()
                yield self._sample_box.popleft()
        finally:
            self._consuming = False
            self._sample_box.clear()
            self.core.release_control()
            self._pump()

    def answer(self, sample: Sample, setpoint: Setpoint) -> None:
        """Send ``setpoint`` as the answer to ``sample`` (stamped with its ``time_boot_ms``), now."""
        self.core.answer(sample, setpoint)
        self._pump()

    def send_acceleration(self, sample: Sample, acc_enu_m_s2: Vec3, yaw_rad: float | None = None) -> None:
        """Acceleration setpoint (ENU, m/s²; yaw ENU rad, None = keep heading) answering ``sample``."""
        self.answer(sample, AccelerationSetpoint(acc_enu_m_s2, yaw_rad))

    def send_velocity(self, sample: Sample, vel_enu_m_s: Vec3, yaw_rad: float | None = None) -> None:
        self.answer(sample, VelocitySetpoint(vel_enu_m_s, yaw_rad))

    def send_position(self, sample: Sample, pos_enu_m: Vec3, yaw_rad: float | None = None) -> None:
        self.answer(sample, PositionSetpoint(pos_enu_m, yaw_rad))

    # -- events --------------------------------------------------------------------------------------------
    async def events(self) -> AsyncGenerator[LinkEvent, None]:
        """Everything the link reports except samples and results (takeovers, link loss, mode changes ...)."""
        q: asyncio.Queue[LinkEvent | None] = asyncio.Queue(maxsize=_EVENT_QUEUE_LEN)
        self._subscribers.append(q)
        try:
            while (ev := await q.get()) is not None:
                yield ev
        finally:
            self._subscribers.remove(q)

    # -- plumbing ------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed is not None:
            raise self._closed

    def _feed(self, data: bytes, datagram: bool) -> None:
        # Fast path: feed the core straight from the transport's callback, so a sample reaches the app (and
        # its answer the wire) one event-loop iteration after the datagram, not two. A failure of the core is
        # handed to the receive task, which raises it as before.
        if self._failure is not None:
            return
        try:
            if self._tap is not None:
                self._feed_tapped(data, datagram)
            elif datagram:
                self.core.receive_datagram(data, time.monotonic())
            else:
                self.core.receive_data(data, time.monotonic())
            self._pump()
        except Exception as err:
            self._failure = err
            self._wake.set()

    def _feed_tapped(self, data: bytes, datagram: bool) -> None:
        # The core's own receive path, with every valid frame also handed to the tap exactly as received.
        # The frames go to the tap before the core handles them: the ground sees them without waiting for
        # the flight loop's work on this datagram.
        core, tap, now = self.core, self._tap, time.monotonic()
        assert tap is not None
        msgs = core.codec.receive_datagram(data) if datagram else core.codec.receive_data(data)
        if msgs:
            tap([raw_frame(msg) for msg in msgs])
        for msg in msgs:
            core.handle_message(msg, now)
        core.tick(now)

    @contextlib.contextmanager
    def holding_clock(self) -> Iterator[None]:
        """Leave the vehicle's samples unanswered for the block (see `LinkCore.hold_clock`): a lockstep world
        keeps its clock still (up to its grace) while we wait on wall-time things such as the zenoh mesh."""
        self.core.hold_clock(True)
        try:
            yield
        finally:
            self.core.hold_clock(False)
            self._pump()

    def set_tap(self, tap: Callable[[list[bytes]], None] | None) -> None:
        """Hand the frames of every datagram (or stream read) received from the vehicle, unchanged, to ``tap``
        (None: stop)."""
        self._tap = tap

    def send_raw(self, frames: list[bytes]) -> None:
        """Write frames to the vehicle as they are (e.g. a ground station's, forwarded by the bridge)."""
        if self._transport is not None and self._closed is None:
            self._transport.send(frames)

    async def _receive_loop(self) -> None:
        await self._wake.wait()
        if self._failure is not None:
            raise self._failure

    async def _tick_loop(self) -> None:
        while True:
            self.core.tick(time.monotonic())
            self._pump()
            await asyncio.sleep(self.tick_s)

    def _pump(self) -> None:
        frames = self.core.take_frames()
        if frames and self._transport is not None and self._closed is None:
            self._transport.send(frames)
        for ev in self.core.take_events():
            self._dispatch(ev)

    def _dispatch(self, ev: LinkEvent) -> None:
        if isinstance(ev, NewSample):
            if self._consuming:
                self._sample_box.append(ev.sample)
                self._sample_wake.set()
            return
        if isinstance(ev, ActionFinished):
            fut = self._actions.pop(ev.action_id, None)
            if fut is not None and not fut.done():
                fut.set_result(ev)
        elif isinstance(ev, CommandFinished):
            cfut = self._commands.pop(ev.ticket, None)
            if cfut is not None and not cfut.done():
                cfut.set_result(ev.outcome)
            return
        elif isinstance(ev, VehicleFound):
            self._found.set()
        for q in self._subscribers:
            if q.full():
                q.get_nowait()  # a subscriber that does not keep up loses the oldest events, not the link
            q.put_nowait(ev)

    def _transport_closed(self, why: str, expected: bool = False) -> None:
        if self._closed is not None:
            return
        if not expected:
            log.warning("vehicle link closed: %s", why)
        self._closed = LinkClosedError(why)
        futures: list[asyncio.Future[ActionFinished] | asyncio.Future[CommandOutcome]] = [
            *self._actions.values(), *self._commands.values()]
        for fut in futures:
            if not fut.done():
                fut.set_exception(self._closed)
        self._actions.clear()
        self._commands.clear()
        self._sample_wake.set()
        for q in self._subscribers:
            if q.full():
                q.get_nowait()
            q.put_nowait(None)

    async def _open(self, tg: asyncio.TaskGroup) -> None:
        ep = self.endpoint
        loop = asyncio.get_running_loop()
        try:
            if ep.scheme in (Scheme.UDP_OUT, Scheme.UDP_IN):
                peer = (ep.host, ep.port) if ep.scheme is Scheme.UDP_OUT else None
                local = None if ep.scheme is Scheme.UDP_OUT else (ep.host, ep.port)
                _, proto = await loop.create_datagram_endpoint(lambda: _Udp(self, peer), local_addr=local,
                                                               remote_addr=peer)
                self._transport = proto
            elif ep.scheme is Scheme.TCP:
                reader, writer = await asyncio.open_connection(ep.host, ep.port)
                tcp = _Tcp(self, reader, writer)
                self._transport = tcp
                self._tasks.append(tg.create_task(tcp.run()))
            else:
                self._transport = _Serial(self, ep.device, ep.baud)
        except OSError as err:
            raise ConnectError(f"cannot open {ep.url()}: {err.strerror or err}") from None
        self._tasks.append(tg.create_task(self._receive_loop()))
        self._tasks.append(tg.create_task(self._tick_loop()))

    async def _close(self) -> None:
        for task in self._tasks:
            task.cancel()
        if self._transport is not None:
            if self._closed is None:
                with contextlib.suppress(Exception):  # best effort: the link may already be broken
                    self.core.goodbye()
                    self._pump()
            self._transport.close()
        self._transport_closed("the link was closed", expected=True)
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def wait_connected(self, timeout_s: float) -> None:
        """Until the autopilot's first HEARTBEAT (wall-clock timeout: there is no vehicle time yet)."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._found.wait()
        except TimeoutError:
            raise ConnectError(f"no autopilot heard on {self.endpoint.url()} within {timeout_s:g} s") from None


def _baud_constant(baud: int) -> int:
    speed = getattr(termios, f"B{baud}", None)
    if not isinstance(speed, int):
        raise EndpointError(f"serial baud rate {baud} is not supported by this system")
    return speed


def _check_endpoint(url: str) -> Endpoint:
    ep = parse_endpoint(url)
    if ep.scheme not in SUPPORTED_SCHEMES:
        raise EndpointError(f"bad endpoint {url!r}: the vehicle link speaks udpout://host:port, udpin://host:port, "
                            f"tcp://host:port or serial:///dev/ttyX:baud, not {ep.scheme.value}://")
    if ep.scheme is Scheme.UDP_OUT and ep.port == 0:
        raise EndpointError(f"bad endpoint {url!r}: udpout needs the vehicle's port")
    if ep.scheme is Scheme.SERIAL:
        _baud_constant(ep.baud)
    return ep


@contextlib.asynccontextmanager
async def open_link(url: str, config: LinkConfig = LinkConfig(), *, connect_timeout_s: float = 30.0,
                    tick_s: float = 0.01) -> AsyncIterator[VehicleLink]:
    """Open the link on ``url`` and wait for the autopilot's HEARTBEAT.

    Raises
    ------
    EndpointError
        For a URL the link cannot use (checked before anything is opened).
    ConnectError
        If the endpoint cannot be opened or no autopilot is heard within ``connect_timeout_s`` (wall).
    """
    endpoint = _check_endpoint(url)
    if config.signing is not None and config.signing.initial_timestamp == 0:
        # Signing timestamps guard against replay across runs: they come from the wall clock.
        config = dataclasses.replace(config, signing=dataclasses.replace(
            config.signing, initial_timestamp=signing_timestamp(time.time())))
    link = VehicleLink(LinkCore(config), endpoint, tick_s)
    # Python 3.11's TaskGroup wraps an exception raised in its body in an ExceptionGroup: catch ours and the
    # caller's and raise them unchanged once the group is done (cancellation passes through untouched).
    failure: Exception | None = None
    async with asyncio.TaskGroup() as tg:
        try:
            await link._open(tg)
            await link.wait_connected(connect_timeout_s)
            yield link
        except Exception as err:
            failure = err
        finally:
            await link._close()
    if failure is not None:
        raise failure
