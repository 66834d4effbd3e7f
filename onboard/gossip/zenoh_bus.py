"""Zenoh adapter of the gossip core: one peer session per drone, asyncio hand-off, clean open and close.

Theory of operation
-------------------
:func:`open_bus` opens a zenoh session (peer mode, from :mod:`onboard.gossip.zenoh_config`) and wires it to a
:class:`~onboard.gossip.consensus.GossipNode`:

* **Declarations, in the order of zenoh.md §3.2 #8.** One subscriber on ``skybid/<mission>/**`` (state,
  epoch, progress, tasks of every node), a liveliness subscriber on ``skybid/<mission>/*/alive`` (with
  history), the queryable ``skybid/<mission>/<drone>/snapshot``; then, once a peer's token shows that
  peers are reachable (at most ``snapshot_timeout_s``), a snapshot query to every other drone
  (late-joiner catch-up); only then this drone's liveliness token, so that whoever sees the token can
  already reach our subscribers and queryable. Then the core starts (unless ``autostart=False``:
  :meth:`ZenohBus.start`).
* **Threads.** zenoh callbacks run on zenoh threads and only copy the key and bytes out into the inbox
  and, if the loop is not already due to drain it, call ``loop.call_soon_threadsafe`` once (a closed loop
  is ignored): a burst of samples costs one loop wake-up. The loop applies the injected faults, keeps the
  other drones' poses (the barriers need them now) and passes everything else, in arrival order with the
  application's commands, to the **gossip worker**: one thread that owns the core (decoding, merging,
  allocating, timers, publishing, snapshot answers). An allocation can take a second of CPU at 20×200;
  on the worker it never stalls the flight loop, which keeps answering the vehicle (the GIL is handed
  over every few ms). Notifications come back to the loop with ``call_soon_threadsafe``. The loop reads
  the core's views (``agreement``, ``alive``, ``visited``, ...) directly: each is one attribute read or one
  C-level copy under the GIL.
* **Inbox.** Bounded (``queue_size``); a full inbox drops and counts, which is safe: every message is
  idempotent state that the sender re-publishes (``stats.queue_drops``).
* **Batches and coalescing.** The worker drains its whole queue, feeds each item to the core, then
  publishes each topic the core asked for once, with the latest content (the core's ``Publish`` markers).
* **Dropped and malformed input.** Payloads that fail :func:`onboard.gossip.bus.decode_sample` (garbage, wrong
  version, foreign mission, sender and key disagreeing) are counted in ``stats.malformed`` and dropped;
  messages the core rejects in ``stats.rejected``. Neither can disturb agreement.
* **Fault injection** (:class:`FaultConfig`, seeded): each received sample is dropped with probability
  ``loss`` and/or delayed by ``latency_s`` ± ``jitter_s`` before it reaches the core, i.e. i.i.d. loss on
  every directed link. Liveliness and snapshot queries are not affected.
* **Partitions** (``hears``, a callable: can this drone hear drone N now?): samples from a drone it cannot
  hear are dropped (``stats.partition_drops``) and that drone's liveliness token is hidden from the core
  (it looks gone); when it can be heard again its token reappears (if it is really alive), so the core sees
  a split and a heal as a real network would show them. Re-checked on every batch and timer wake.
* **Open and close never hang.** ``zenoh.open`` and ``Session.close`` run in daemon threads bounded by
  ``open_timeout_s``/``close_timeout_s``; a session that opens after its timeout is closed by its thread.
  The liveliness token is undeclared first so peers see this drone leave at once. A safety net
  (``threading._register_atexit``) closes a session that was never closed before the interpreter joins
  zenoh's callback threads (zenoh.md §3.2 #2).
* **Lockstep hook.** :meth:`ZenohBus.wait_agreed` awaits the current epoch's agreement with a timeout;
  a drone whose vehicle runs lockstep calls it before answering a tick while :attr:`ZenohBus.deciding`.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import random
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from onboard.allocation.instance import Point3
from onboard.gossip import bus
from onboard.gossip.bus import BusProtocolError, Topic
from onboard.gossip.consensus import GossipNode
from onboard.gossip.events import (
    Agreed,
    Agreement,
    Disagreed,
    EpochStarted,
    GossipEvent,
    GossipOutput,
    Leave,
    MemberDown,
    MemberUp,
    Publish,
    Rejected,
    Rejoin,
    ReleaseTasks,
    ReportProgress,
    StateRepeat,
)
from onboard.gossip.membership import Mission
from onboard.gossip.timers import GossipConfig
from onboard.gossip.zenoh_config import to_zenoh

__all__ = ["BusError", "BusStats", "FaultConfig", "Notification", "PoseSeen", "ZenohBus", "open_bus"]

log = logging.getLogger(__name__)

T = TypeVar("T")

_MIN_TIMER_S = 0.0005
_POSE_SUFFIX = "/" + Topic.POSE.value
_STATE_SUFFIX = "/" + Topic.STATE.value


def _set_exception(fut: asyncio.Future[None], exc: BaseException) -> None:
    if not fut.done():
        fut.set_exception(exc)


def _set_result(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)

Notification = EpochStarted | Agreed | Disagreed | Rejected
"""Outputs of the core the application may want to see (everything but ``Publish``)."""


class BusError(RuntimeError):
    """zenoh failed at the adapter edge (open, declare, close); the message says which step."""


@dataclass(frozen=True, slots=True)
class FaultConfig:
    """Injected faults on received samples (tests, benchmarks, fault drills).

    Attributes
    ----------
    loss : float
        Probability that a received sample is dropped (i.i.d. per sample, so per directed link).
    latency_s : float
        Added delay, seconds.
    jitter_s : float
        Uniform ± jitter on the delay, seconds (reorders messages).
    seed : int
        Seed of the fault RNG (combined with the drone id).
    """

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss!r}")
        if self.latency_s < 0.0 or self.jitter_s < 0.0 or self.jitter_s > self.latency_s:
            raise ValueError("latency_s and jitter_s must be >= 0 with jitter_s <= latency_s")

    @property
    def active(self) -> bool:
        return self.loss > 0.0 or self.latency_s > 0.0


@dataclass(slots=True)
class BusStats:
    """Adapter counters (all since open). Each is written by one thread only: ``poses``, ``injected_drops``,
    ``partition_drops`` and ``queue_drops`` by the loop and zenoh's threads, the rest by the gossip worker."""

    received: int = 0
    bytes_in: int = 0
    published: int = 0
    bytes_out: int = 0
    malformed: int = 0
    duplicates: int = 0
    state_repeats: int = 0
    injected_drops: int = 0
    partition_drops: int = 0
    queue_drops: int = 0
    rejected: int = 0
    own_echo: int = 0
    snapshots_served: int = 0
    snapshot_replies: int = 0
    poses: int = 0  # other drones' poses taken on the loop (not in ``received``)

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


class _Item(enum.Enum):
    SAMPLE = 1
    ALIVE = 2
    QUERY = 3
    EVENT = 4  # a GossipEvent for the core: an application command, or a decoded snapshot reply at join
    START = 5
    BARRIER = 6  # resolves a loop future once everything queued before it is processed


_InboxItem = tuple[_Item, str, Any]


def _run_in_daemon(fn: Callable[[], T], name: str, loop: asyncio.AbstractEventLoop) -> asyncio.Future[T]:
    """Run a blocking zenoh call in a daemon thread (never blocks interpreter exit)."""
    fut: asyncio.Future[T] = loop.create_future()

    def done(value: T | None, exc: BaseException | None) -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(value)  # type: ignore[arg-type]

    def run() -> None:
        try:
            value = fn()
        except BaseException as exc:  # handed to the awaiting coroutine
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(done, None, exc)
            return
        with contextlib.suppress(RuntimeError):  # loop closed
            loop.call_soon_threadsafe(done, value, None)

    threading.Thread(target=run, name=name, daemon=True).start()
    return fut


def _register_exit_close(session: zenoh.Session) -> None:
    """Close a forgotten session before interpreter exit joins zenoh's non-daemon callback threads."""

    def close() -> None:
        with contextlib.suppress(Exception):
            if not session.is_closed():
                session.close()  # type: ignore[no-untyped-call]

    register = getattr(threading, "_register_atexit", None)
    if register is not None:
        with contextlib.suppress(RuntimeError):
            register(close)


@dataclass(frozen=True, slots=True)
class PoseSeen:
    """Another drone's last pose and the local wall time (s, monotonic) it arrived."""

    pos_enu_m: Point3
    vel_enu_m_s: Point3
    time_boot_ms: int
    wall_s: float
    avoiding: bool = False  # its own barrier filter flies it (see `bus.Pose`)


class ZenohBus:
    """A drone's zenoh bus: session, declarations, asyncio pump and the gossip core. Use :func:`open_bus`."""

    def __init__(
        self,
        mission: Mission,
        drone_id: int,
        zenoh_config: Mapping[str, Any] | zenoh.Config,
        *,
        gossip: GossipConfig | None = None,
        faults: FaultConfig | None = None,
        hears: Callable[[int], bool] | None = None,
        open_timeout_s: float = 10.0,
        close_timeout_s: float = 5.0,
        snapshot_timeout_s: float = 0.5,
        queue_size: int = 8192,
        incarnation: int | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.mission = mission
        self.drone_id = drone_id
        self.core = GossipNode(
            mission, drone_id, gossip, incarnation=time.time_ns() if incarnation is None else incarnation
        )
        self.stats = BusStats()
        self.faults = faults or FaultConfig()
        self._hears = hears
        self._tokens: dict[int, bool] = {}  # with `hears`: every peer's real liveliness ...
        self._told: set[int] = set()  # ... and the peers the core was told are up
        self._zconfig = zenoh_config
        self._open_timeout_s = open_timeout_s
        self._close_timeout_s = close_timeout_s
        self._snapshot_timeout_s = snapshot_timeout_s
        self._clock = clock
        self._rng = random.Random(f"{self.faults.seed}/{drone_id}")
        self._queue_size = queue_size
        self._inbox: deque[_InboxItem] = deque()  # appended by zenoh threads, drained by the loop
        self._drain_due = False
        self._work: deque[_InboxItem] = deque()  # loop -> gossip worker, in arrival order
        self._work_ready = threading.Event()
        self._worker: threading.Thread | None = None
        self._stopping = False
        self._failed: asyncio.Future[None] | None = None  # the worker's exception, for the loop
        self._notes: asyncio.Queue[Notification] = asyncio.Queue(1024)
        self._agreed = asyncio.Event()
        self._alive_changed = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._entities: list[Any] = []
        self._publishers: dict[Topic, zenoh.Publisher] = {}
        self._last_payload: dict[str, bytes] = {}
        # Per state key: (sender, the last decoded state without its seq), valid while the core's record is
        # the one it was decoded under (see _process).
        self._last_state: dict[str, tuple[int, bytes]] = {}
        self._last_state_record: object = None
        self._started = False
        self._held = False
        #: Latest pose of every other drone (for the barriers), with the local wall time it arrived.
        self.poses: dict[int, PoseSeen] = {}

    # -- application API -----------------------------------------------------------------------------

    @property
    def agreement(self) -> Agreement | None:
        """The current epoch's agreement, once reached."""
        return self.core.agreement

    @property
    def deciding(self) -> bool:
        """Lockstep hook: this drone is a member of an epoch that is not agreed yet."""
        return self.core.deciding

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("bus is not open")
        return self._session

    async def wait_agreed(self, timeout_s: float | None = None) -> Agreement | None:
        """Wait until the current epoch is agreed; the agreement, or None after ``timeout_s``.

        The lockstep hook: ``if bus.deciding: agreement = await bus.wait_agreed(hold_s)`` before answering
        a vehicle tick holds that answer until the epoch agrees, for at most ``hold_s`` of wall time.
        """
        try:
            async with asyncio.timeout(timeout_s):
                while self.core.agreement is None:
                    self._agreed.clear()
                    await self._agreed.wait()
        except TimeoutError:
            return None
        return self.core.agreement

    async def wait_alive(self, drone_ids: set[int] | frozenset[int], timeout_s: float | None = None) -> bool:
        """Wait until every drone of ``drone_ids`` has a liveliness token (this drone counts as alive)."""
        try:
            async with asyncio.timeout(timeout_s):
                while not set(drone_ids) <= (self.core.alive | {self.drone_id}):
                    self._alive_changed.clear()
                    await self._alive_changed.wait()
        except TimeoutError:
            return False
        return True

    async def _wait_any_peer(self, timeout_s: float) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                while not self.core.alive - {self.drone_id}:
                    self._alive_changed.clear()
                    await self._alive_changed.wait()
        except TimeoutError:
            return False
        return True

    async def next_notification(self) -> Notification:
        """The next :data:`Notification` (epoch started, agreed, disagreed, rejected)."""
        return await self._notes.get()

    def start(self) -> None:
        """Start the allocation (only needed with ``autostart=False``)."""
        self._to_worker((_Item.START, "", None))

    def hold(self) -> None:
        """Stop taking part (before closing when the whole fleet stops): incoming messages, liveliness
        changes and timers are ignored from now on, so departing peers do not start new epochs here."""
        self._held = True

    def report_progress(
        self,
        pos_enu_m: Point3,
        charge_ah: float | None = None,
        visited: tuple[int, ...] = (),
        target: int | None = None,
    ) -> None:
        """Publish own progress (position ENU m, charge Ah, visited waypoints, current target)."""
        self._command(ReportProgress(pos_enu_m, charge_ah, visited, target))

    def publish_pose(self, time_boot_ms: int, pos_enu_m: Point3, vel_enu_m_s: Point3, avoiding: bool) -> None:
        """Publish this drone's pose (best effort: a lost pose is replaced by the next one); ``avoiding``:
        whether its barrier filter is flying it now (see `bus.Pose`)."""
        pub = self._publishers.get(Topic.POSE)
        if pub is None:
            return
        pose = bus.Pose(self.drone_id, time_boot_ms, pos_enu_m, vel_enu_m_s, avoiding)
        with contextlib.suppress(zenoh.ZError):
            pub.put(bus.encode(pose))

    def release(self, waypoint_ids: tuple[int, ...]) -> None:
        """Give up waypoints and ask for a re-auction (new epoch)."""
        self._command(ReleaseTasks(tuple(waypoint_ids)))

    def leave(self) -> None:
        """Leave the allocation (e.g. return to recharge); a new epoch re-auctions this drone's tasks."""
        self._command(Leave())

    def rejoin(self, pos_enu_m: Point3, charge_ah: float | None = None) -> None:
        """Come back into the allocation from ``pos_enu_m`` with ``charge_ah``."""
        self._command(Rejoin(pos_enu_m, charge_ah))

    def _command(self, event: GossipEvent) -> None:
        self._to_worker((_Item.EVENT, "", event))

    # -- open / close --------------------------------------------------------------------------------

    async def _open(self) -> None:
        """Open the session and declare subscribers, queryable and publishers (no token yet)."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        cfg = to_zenoh(self._zconfig)
        abandoned = threading.Event()

        def open_session() -> zenoh.Session:
            session = zenoh.open(cfg)
            if abandoned.is_set():  # open() returned after our timeout: nobody will close it
                session.close()  # type: ignore[no-untyped-call]
                raise BusError("zenoh.open() completed after its timeout")
            return session

        try:
            async with asyncio.timeout(self._open_timeout_s):
                self._session = await _run_in_daemon(open_session, "skybid-zenoh-open", loop)
        except TimeoutError:
            abandoned.set()
            raise BusError(f"zenoh.open() did not return within {self._open_timeout_s} s") from None
        except zenoh.ZError as exc:
            raise BusError(f"zenoh.open() failed: {exc}") from None
        _register_exit_close(self._session)
        try:
            self._declare()
        except zenoh.ZError as exc:
            await self._close()
            raise BusError(f"zenoh declaration failed: {exc}") from None

    async def _join(self, autostart: bool) -> None:
        """Catch up from peers' snapshots, then show our token (and start). The pump must be running."""
        await self._fetch_snapshots()
        self._token = self.session.liveliness().declare_token(
            bus.key(self.mission.mission_id, self.drone_id, Topic.ALIVE)
        )
        if autostart:
            self.start()
        await self._synced()  # the caller sees the caught-up (and started) core

    async def _synced(self) -> None:
        """Wait until the worker has processed everything queued so far."""
        assert self._loop is not None
        done: asyncio.Future[None] = self._loop.create_future()
        self._to_worker((_Item.BARRIER, "", done))
        await done

    def _declare(self) -> None:
        s, m, me = self.session, self.mission.mission_id, self.drone_id
        self._entities.append(
            s.declare_subscriber(bus.mission_pattern(m), self._on_sample, allowed_origin=zenoh.Locality.REMOTE)
        )
        self._entities.append(
            s.liveliness().declare_subscriber(bus.key_pattern(m, Topic.ALIVE), self._on_alive, history=True)
        )
        self._entities.append(s.declare_queryable(bus.key(m, me, Topic.SNAPSHOT), self._on_query))
        for topic in (Topic.STATE, Topic.EPOCH, Topic.PROGRESS, Topic.POSE):
            self._publishers[topic] = s.declare_publisher(bus.key(m, me, topic))

    async def _fetch_snapshots(self) -> None:
        """Late-joiner catch-up: ask every drone's queryable for its snapshot before starting.

        Right after ``open()`` the other drones' queryables may not be routable yet (a query would find
        none). Every drone declares its queryable before its liveliness token, so we first wait (at most
        ``snapshot_timeout_s``) for one peer's token; no peer by then means there is nobody to catch up from.
        """
        selector = bus.key_pattern(self.mission.mission_id, Topic.SNAPSHOT)
        timeout = self._snapshot_timeout_s
        session = self.session
        if not await self._wait_any_peer(timeout):
            return

        def query() -> list[tuple[str, bytes]]:
            out: list[tuple[str, bytes]] = []
            for reply in session.get(selector, timeout=timeout):
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            return out

        try:
            async with asyncio.timeout(timeout + 2.0):
                replies = await _run_in_daemon(query, "skybid-zenoh-get", asyncio.get_running_loop())
        except (TimeoutError, zenoh.ZError) as exc:
            log.warning("drone %d: snapshot query failed: %s", self.drone_id, exc)
            return
        for key_expr, payload in replies:
            try:
                node, msg = bus.decode_sample(self.mission.mission_id, key_expr, payload)
            except BusProtocolError as exc:
                log.warning("drone %d: bad snapshot from %s: %s", self.drone_id, key_expr, exc)
                self._to_worker((_Item.SAMPLE, key_expr, payload))  # the worker counts it (one writer per counter)
                continue
            if node == self.drone_id:
                continue
            self.stats.snapshot_replies += 1
            self._to_worker((_Item.EVENT, key_expr, msg))

    async def _close(self) -> None:
        await self._stop_worker()
        session = self._session
        if session is None:
            return
        self._session = None
        if self._token is not None:
            with contextlib.suppress(zenoh.ZError):
                self._token.undeclare()  # type: ignore[no-untyped-call]  # peers see us leave now, not after the lease
            self._token = None
        for entity in self._entities:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._entities.clear()
        self._publishers.clear()
        try:
            async with asyncio.timeout(self._close_timeout_s):
                await _run_in_daemon(session.close, "skybid-zenoh-close", asyncio.get_running_loop())
        except TimeoutError:
            log.error("drone %d: zenoh session close timed out after %s s", self.drone_id, self._close_timeout_s)
        except zenoh.ZError as exc:
            log.error("drone %d: zenoh session close failed: %s", self.drone_id, exc)

    # -- zenoh threads → loop ------------------------------------------------------------------------

    def _hand_over(self, item: _InboxItem) -> None:  # zenoh thread
        loop = self._loop
        if loop is None:
            return
        if len(self._inbox) >= self._queue_size:
            self.stats.queue_drops += 1  # approximate under races; only a counter
            if item[0] is _Item.QUERY:
                with contextlib.suppress(Exception):
                    item[2].drop()
            return
        self._inbox.append(item)
        if self._drain_due:
            return  # the loop will see this item in the drain it already has scheduled
        self._drain_due = True
        try:
            loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # loop closed during shutdown
            with contextlib.suppress(IndexError):
                while True:
                    stale = self._inbox.popleft()
                    if stale[0] is _Item.QUERY:
                        with contextlib.suppress(Exception):
                            stale[2].drop()

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread
        self._hand_over((_Item.SAMPLE, str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:  # zenoh thread
        self._hand_over((_Item.ALIVE, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _on_query(self, query: zenoh.Query) -> None:  # zenoh thread
        self._hand_over((_Item.QUERY, str(query.key_expr), query))

    def _drain(self) -> None:  # loop thread
        self._drain_due = False  # before popping: an item appended from now on schedules a new drain
        inbox = self._inbox
        while inbox:
            item = inbox.popleft()
            if item[0] is _Item.SAMPLE and self._hears is not None and not self._heard(item[1]):
                self.stats.partition_drops += 1
                continue
            if item[0] is _Item.SAMPLE and self.faults.active:
                if self.faults.loss and self._rng.random() < self.faults.loss:
                    self.stats.injected_drops += 1
                    continue
                if self.faults.latency_s:
                    j = self.faults.jitter_s
                    delay = self.faults.latency_s + (self._rng.uniform(-j, j) if j else 0.0)
                    assert self._loop is not None
                    self._loop.call_later(delay, self._deliver_late, item)
                    continue
            self._route(item)
        self._work_ready.set()

    def _heard(self, key_expr: str) -> bool:
        assert self._hears is not None
        try:
            node, _ = bus.parse_key(key_expr, self.mission.mission_id)
        except BusProtocolError:
            return True  # the decoder counts it
        return not isinstance(node, int) or node == self.drone_id or self._hears(node)

    def _sync_members(self, now: float, outputs: list[GossipOutput]) -> None:
        """Tell the core which peers are up: alive and, under a partition, heard."""
        assert self._hears is not None
        heard = {n for n, up in self._tokens.items() if up and self._hears(n)}
        if heard == self._told:
            return
        for n in sorted(heard - self._told):
            outputs += self.core.handle(MemberUp(n), now)
        for n in sorted(self._told - heard):
            outputs += self.core.handle(MemberDown(n), now)
        self._told = heard
        self._to_loop(self._alive_changed.set)

    def _deliver_late(self, item: _InboxItem) -> None:
        self._route(item)
        self._work_ready.set()

    def _route(self, item: _InboxItem) -> None:  # loop thread
        """Poses are kept here at once (the flight loop's barriers use them); the rest goes to the worker."""
        if item[0] is _Item.SAMPLE and item[1].endswith(_POSE_SUFFIX):
            self._take_pose(item[1], item[2])
            return
        self._work.append(item)

    def _take_pose(self, key_expr: str, payload: bytes) -> None:  # loop thread
        try:
            node, msg = bus.decode_sample(self.mission.mission_id, key_expr, payload)
        except BusProtocolError:
            node, msg = None, None
        if node is None or node == self.drone_id or not isinstance(msg, bus.Pose):
            # Bad (or our own echo): the worker decodes it again and counts it, so each counter has one writer.
            self._work.append((_Item.SAMPLE, key_expr, payload))
            return
        self.stats.poses += 1
        self.poses[msg.drone_id] = PoseSeen(msg.pos_enu_m, msg.vel_enu_m_s, msg.time_boot_ms, self._clock(),
                                             msg.avoiding)

    def _to_worker(self, item: _InboxItem) -> None:  # loop thread
        self._work.append(item)
        self._work_ready.set()

    def _to_loop(self, fn: Callable[..., object], *args: object) -> None:  # worker thread
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            loop.call_soon_threadsafe(fn, *args)

    # -- the gossip worker -------------------------------------------------------------------------

    def _start_worker(self) -> None:
        assert self._loop is not None
        self._failed = self._loop.create_future()
        self._worker = threading.Thread(target=self._run_worker, name=f"skybid-gossip-{self.drone_id}", daemon=True)
        self._worker.start()

    async def _stop_worker(self) -> None:
        worker, self._worker = self._worker, None
        if worker is None:
            return
        self._stopping = True
        self._work_ready.set()
        # An allocation in progress finishes first (it cannot be interrupted): bounded like the session close.
        await asyncio.to_thread(worker.join, self._close_timeout_s)
        if worker.is_alive():
            log.error("drone %d: gossip worker still busy after %s s", self.drone_id, self._close_timeout_s)

    async def _watch_worker(self) -> None:
        """Loop task: re-raise the worker's exception in the loop (a broken core must not go unnoticed)."""
        assert self._failed is not None
        await self._failed

    def _run_worker(self) -> None:  # worker thread
        try:
            self._work_forever()
        except BaseException as exc:
            log.exception("drone %d: gossip worker failed", self.drone_id)
            if self._failed is not None:
                self._to_loop(_set_exception, self._failed, exc)

    def _work_forever(self) -> None:  # worker thread
        while not self._stopping:
            deadline = None if self._held else self.core.next_deadline()
            # Always wait (at least 0.5 ms): a deadline that tick() does not move must never spin.
            delay = 0.25 if deadline is None else max(_MIN_TIMER_S, deadline - self._clock())
            self._work_ready.wait(delay)
            self._work_ready.clear()  # before draining: an item queued from now on wakes the next wait
            if self._stopping:
                return
            outputs: list[GossipOutput] = []
            work = self._work
            while work:
                item = work.popleft()
                if self._held:
                    if item[0] is _Item.QUERY:
                        with contextlib.suppress(Exception):
                            item[2].drop()
                    elif item[0] is _Item.BARRIER:
                        self._to_loop(_set_result, item[2])
                    continue
                self._process(item, outputs)
            if self._held:
                continue
            now = self._clock()
            if self._hears is not None and self._started:
                self._sync_members(now, outputs)  # a partition starts or heals on the vehicle's clock
            deadline = self.core.next_deadline()
            if deadline is not None and now >= deadline:
                outputs += self.core.tick(now)
            self._perform(outputs)

    def _process(self, item: _InboxItem, outputs: list[GossipOutput]) -> None:  # worker thread
        kind, key_expr, value = item
        now = self._clock()
        if kind is _Item.EVENT:
            outputs += self.core.handle(value, now)
            return
        if kind is _Item.START:
            if not self._started:
                self._started = True
                outputs += self.core.start(now)
            return
        if kind is _Item.BARRIER:
            self._to_loop(_set_result, value)
            return
        if kind is _Item.QUERY:
            self._answer(value)
            return
        if kind is _Item.ALIVE:
            try:
                node, topic = bus.parse_key(key_expr, self.mission.mission_id)
            except BusProtocolError:
                self.stats.malformed += 1
                return
            if topic is Topic.ALIVE and isinstance(node, int) and node != self.drone_id:
                if self._hears is not None:
                    self._tokens[node] = bool(value)
                    self._sync_members(now, outputs)
                    return
                outputs += self.core.handle(MemberUp(node) if value else MemberDown(node), now)
                self._to_loop(self._alive_changed.set)
            return
        payload: bytes = value
        self.stats.received += 1
        self.stats.bytes_in += len(payload)
        if self._last_payload.get(key_expr) == payload:
            self.stats.duplicates += 1  # e.g. an unchanged periodic re-publish
            return
        repeat = bus.state_without_seq(payload) if key_expr.endswith(_STATE_SUFFIX) else None
        if repeat is not None:
            if self._last_state_record is not self.core.record:  # merged under another record: decode again
                self._last_state.clear()
                self._last_state_record = self.core.record
            last = self._last_state.get(key_expr)
            if last is not None and last[1] == repeat[1]:
                # The sender's state, unchanged since we merged it, re-published (every second once agreed):
                # merging it again would change nothing, only its publish counter is news.
                self.stats.state_repeats += 1
                outputs += self.core.handle(StateRepeat(last[0], repeat[0]), now)
                return
        try:
            node, msg = bus.decode_sample(self.mission.mission_id, key_expr, payload)
        except BusProtocolError as exc:
            self.stats.malformed += 1
            log.debug("drone %d: dropped %s: %s", self.drone_id, key_expr, exc)
            return
        if node == self.drone_id:
            self.stats.own_echo += 1
            return
        self._last_payload[key_expr] = payload
        if repeat is not None and isinstance(msg, bus.GossipState):
            self._last_state[key_expr] = (msg.sender_id, repeat[1])
        outputs += self.core.handle(msg, now)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            if self._started and self._session is not None:
                payload = bus.encode(self.core.snapshot())
                query.reply(bus.key(self.mission.mission_id, self.drone_id, Topic.SNAPSHOT), payload)
                self.stats.snapshots_served += 1
        except zenoh.ZError as exc:
            log.warning("drone %d: snapshot reply failed: %s", self.drone_id, exc)
        finally:
            query.drop()  # type: ignore[no-untyped-call]

    def _perform(self, outputs: list[GossipOutput]) -> None:  # worker thread
        """Publish each requested topic once (latest content); hand notifications to the loop."""
        state_full: bool | None = None
        topics: set[Topic] = set()
        for o in outputs:
            if isinstance(o, Publish):
                if o.topic is Topic.STATE:
                    state_full = bool(state_full) or o.full
                else:
                    topics.add(o.topic)
                continue
            if isinstance(o, Rejected):
                self.stats.rejected += 1
                log.debug("drone %d: rejected: %s", self.drone_id, o.reason)
            elif isinstance(o, EpochStarted):
                log.info(
                    "drone %d: epoch %d (%s) members %s",
                    self.drone_id,
                    o.record.epoch,
                    o.record.reason.value,
                    list(o.record.members),
                )
            elif isinstance(o, Agreed):
                self._to_loop(self._agreed.set)
            elif isinstance(o, Disagreed):
                log.error("drone %d: epoch %d assignment hashes differ: %s", self.drone_id, o.epoch, o.hashes)
            self._to_loop(self._notify, o)
        if self._session is None or not self._started:
            return
        if Topic.EPOCH in topics:
            self._publish(Topic.EPOCH, bus.encode(self.core.record))
        if state_full is not None:
            msg = self.core.gossip_message(state_full)
            if msg is not None:
                self._publish(Topic.STATE, bus.encode(msg))
        if Topic.PROGRESS in topics:
            self._publish(Topic.PROGRESS, bus.encode(self.core.progress_message()))

    def _publish(self, topic: Topic, payload: bytes) -> None:
        try:
            self._publishers[topic].put(payload)
        except zenoh.ZError as exc:
            log.warning("drone %d: publish on %s failed: %s", self.drone_id, topic.value, exc)
            return
        self.stats.published += 1
        self.stats.bytes_out += len(payload)

    def _notify(self, note: Notification) -> None:  # loop thread
        if self._notes.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self._notes.get_nowait()  # notifications are hints; the state is in the core
        self._notes.put_nowait(note)


@contextlib.asynccontextmanager
async def open_bus(
    mission: Mission,
    drone_id: int,
    zenoh_config: Mapping[str, Any] | zenoh.Config,
    *,
    autostart: bool = True,
    **options: Any,
) -> AsyncIterator[ZenohBus]:
    """Open a drone's bus; close it (token first, then the session, bounded) on exit.

    ``options`` are the keyword arguments of :class:`ZenohBus` (``gossip``, ``faults``, timeouts,
    ``queue_size``, ``incarnation``, ``clock``).

    Raises
    ------
    BusError
        zenoh could not open or declare within ``open_timeout_s``.
    """
    zbus = ZenohBus(mission, drone_id, zenoh_config, **options)
    try:
        await zbus._open()
        zbus._start_worker()
        async with asyncio.TaskGroup() as tg:
            watch = tg.create_task(zbus._watch_worker(), name=f"skybid-bus-watch-{drone_id}")
            try:
                await zbus._join(autostart)
                yield zbus
            finally:
                watch.cancel()
    finally:
        await zbus._close()
