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
The link moves bytes through a transport (`onboard.vehicle.transports`: UDP, TCP or serial). What arrives is
fed to the core at once, from the transport's callback, with ``time.monotonic()``; a ticker calls ``core.tick`` every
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
import time
from collections import deque
from collections.abc import AsyncGenerator, AsyncIterator, Callable, Iterator
from pathlib import Path

from onboard.vehicle.link_commands import Params7
from onboard.vehicle.link_config import LinkConfig, LocalProtocolError
from onboard.vehicle.link_core import LinkCore
from onboard.vehicle.link_errors import ActionError, ConnectError, LinkClosedError
from onboard.vehicle.link_events import (
    ActionFinished,
    CommandFinished,
    CommandOutcome,
    LinkEvent,
    LinkStats,
    NewSample,
    VehicleFound,
)
from onboard.vehicle.telemetry import (
    AccelerationSetpoint,
    PositionSetpoint,
    Sample,
    Setpoint,
    TrajectorySetpoint,
    Vec3,
    VehicleState,
    VelocitySetpoint,
)
from onboard.vehicle.transports import (
    LinkEnd,
    SerialTransport,
    TcpTransport,
    Transport,
    UdpTransport,
    check_endpoint,
)
from skybid.endpoints import Endpoint, Scheme
from skybid.flavors import Flavor, FlightMode
from skybid.mavcodec import SigningConfig, raw_frame, signing_timestamp
from skybid.signing import load_key

log = logging.getLogger(__name__)
_EVENT_QUEUE_LEN = 1024


def signing_from_key_file(path: Path, *, require_signed: bool = True, link_id: int = 0) -> SigningConfig:
    """A `SigningConfig` with the key from ``path`` (`skybid.signing.load_key` format)."""
    return SigningConfig(load_key(path), link_id=link_id, accept_unsigned=not require_signed)


# -- the link ------------------------------------------------------------------------------------------------

class VehicleLink:
    """The onboard computer's link to its autopilot. Create it with `open_link`."""

    def __init__(self, core: LinkCore, endpoint: Endpoint, tick_s: float,
                 transport: Callable[[LinkEnd], Transport] | None = None) -> None:
        self.core = core
        self.endpoint = endpoint
        self.tick_s = tick_s
        self._make_transport = transport  # an in-memory link (`open_link(transport=...)`) instead of the endpoint's
        self._transport: Transport | None = None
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

    def send_trajectory(self, sample: Sample, pos_enu_m: Vec3, vel_enu_m_s: Vec3, acc_enu_m_s2: Vec3,
                        yaw_rad: float | None = None) -> None:
        """Position + velocity + acceleration feed-forward for the autopilot's own position controller."""
        self.answer(sample, TrajectorySetpoint(pos_enu_m, vel_enu_m_s, acc_enu_m_s2, yaw_rad))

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
                if self._sample_box:
                    self.core.stats.missed_samples += 1  # superseded before the application took it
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
            if self._make_transport is not None:
                self._transport = self._make_transport(self)
            elif ep.scheme in (Scheme.UDP_OUT, Scheme.UDP_IN):
                peer = (ep.host, ep.port) if ep.scheme is Scheme.UDP_OUT else None
                local = None if ep.scheme is Scheme.UDP_OUT else (ep.host, ep.port)
                _, proto = await loop.create_datagram_endpoint(lambda: UdpTransport(self, peer), local_addr=local,
                                                               remote_addr=peer)
                self._transport = proto
            elif ep.scheme is Scheme.TCP:
                reader, writer = await asyncio.open_connection(ep.host, ep.port)
                tcp = TcpTransport(self, reader, writer)
                self._transport = tcp
                self._tasks.append(tg.create_task(tcp.run()))
            else:
                self._transport = SerialTransport(self, ep.device, ep.baud)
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


@contextlib.asynccontextmanager
async def open_link(url: str, config: LinkConfig = LinkConfig(), *, connect_timeout_s: float = 30.0,
                    tick_s: float = 0.01, transport: Callable[[LinkEnd], Transport] | None = None
                    ) -> AsyncIterator[VehicleLink]:
    """Open the link on ``url`` and wait for the autopilot's HEARTBEAT. ``transport``: make the link's
    transport from this instead (an in-memory link, `transports.MemoryTransport`); ``url`` then only names it.

    Raises
    ------
    EndpointError
        For a URL the link cannot use (checked before anything is opened).
    ConnectError
        If the endpoint cannot be opened or no autopilot is heard within ``connect_timeout_s`` (wall).
    """
    endpoint = check_endpoint(url) if transport is None else Endpoint(Scheme.UDP_OUT, url, 0)
    if config.signing is not None and config.signing.initial_timestamp == 0:
        # Signing timestamps guard against replay across runs: they come from the wall clock.
        config = dataclasses.replace(config, signing=dataclasses.replace(
            config.signing, initial_timestamp=signing_timestamp(time.time())))
    link = VehicleLink(LinkCore(config), endpoint, tick_s, transport)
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
