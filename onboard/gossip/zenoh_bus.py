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
  application's commands, to the **gossip worker** (:mod:`onboard.gossip.zenoh_worker`): one thread that
  owns the core, so that an allocation never stalls the flight loop.
* **Inbox.** Bounded (``queue_size``); a full inbox drops and counts, which is safe: every message is
  idempotent state that the sender re-publishes (``stats.queue_drops``).
* **Fault injection** (:class:`FaultConfig`, seeded): each received sample is dropped with probability
  ``loss`` and/or delayed by ``latency_s`` ± ``jitter_s`` before it reaches the core, i.e. i.i.d. loss on
  every directed link. Liveliness and snapshot queries are not affected.
* **Partitions** (``hears``, a callable: can this drone hear drone N now?): samples from a drone it cannot
  hear are dropped (``stats.partition_drops``) and that drone's liveliness token is hidden from the core
  (it looks gone); when it can be heard again its token reappears (if it is really alive), so the core sees
  a split and a heal as a real network would show them. Re-checked on every batch and timer wake.
* **Open and close never hang** (:mod:`onboard.gossip.zenoh_session`): open and close are bounded by
  ``open_timeout_s``/``close_timeout_s``. The liveliness token is undeclared first so peers see this drone
  leave at once.
* **Lockstep hook.** :meth:`ZenohBus.wait_agreed` awaits the current epoch's agreement with a timeout;
  a drone whose vehicle runs lockstep calls it before answering a tick while :attr:`ZenohBus.deciding`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from onboard.allocation.instance import Point3
from onboard.gossip import bus
from onboard.gossip.bus import BusProtocolError, Topic
from onboard.gossip.consensus import GossipNode
from onboard.gossip.events import Agreement, GossipEvent, Leave, Rejoin, ReleaseTasks, ReportProgress
from onboard.gossip.membership import Mission
from onboard.gossip.timers import GossipConfig
from onboard.gossip.zenoh_config import to_zenoh
from onboard.gossip.zenoh_session import BusError, _run_in_daemon, close_session, open_session
from onboard.gossip.zenoh_tls import LinkGuard
from onboard.gossip.zenoh_worker import BusStats, GossipWorker, Notification, _InboxItem, _Item

__all__ = ["BusError", "BusStats", "FaultConfig", "Notification", "PoseSeen", "ZenohBus", "open_bus"]

log = logging.getLogger(__name__)

_POSE_SUFFIX = "/" + Topic.POSE.value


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
        link_guard: LinkGuard | None = None,
        session_factory: Callable[[], Any] | None = None,
        pose_clock: Callable[[], float] | None = None,
    ) -> None:
        self.mission = mission
        # An in-process session (`onboard.gossip.memory_session`) instead of opening zenoh with the config.
        self._session_factory = session_factory
        # What the arrival of a pose is stamped with, and its age judged by (`PoseSeen.wall_s`): the wall clock,
        # or an in-process run's world clock, so that a pose's staleness never depends on how fast the run is.
        self.pose_clock: Callable[[], float] = pose_clock or clock
        self._link_guard = link_guard
        self.drone_id = drone_id
        self.core = GossipNode(
            mission, drone_id, gossip, incarnation=time.time_ns() if incarnation is None else incarnation
        )
        self.stats = BusStats()
        self.faults = faults or FaultConfig()
        self._hears = hears
        self._zconfig = zenoh_config
        self._open_timeout_s = open_timeout_s
        self._close_timeout_s = close_timeout_s
        self._snapshot_timeout_s = snapshot_timeout_s
        self._clock = clock
        self._rng = random.Random(f"{self.faults.seed}/{drone_id}")
        self._queue_size = queue_size
        self._inbox: deque[_InboxItem] = deque()  # appended by zenoh threads, drained by the loop
        self._drain_due = False
        self._notes: asyncio.Queue[Notification] = asyncio.Queue(1024)
        self._agreed = asyncio.Event()
        self._alive_changed = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: zenoh.Session | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._entities: list[Any] = []
        self._publishers: dict[Topic, zenoh.Publisher] = {}
        self._worker = GossipWorker(
            self.core,
            mission,
            drone_id,
            self.stats,
            hears=hears,
            clock=clock,
            publishers=self._publishers,
            is_open=lambda: self._session is not None,
            agreed=self._agreed,
            alive_changed=self._alive_changed,
            notify=self._notify,
        )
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
        self._worker.held = True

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
        if self._session_factory is not None:
            self._session = self._session_factory()
        else:
            self._session = await open_session(to_zenoh(self._zconfig), self._open_timeout_s)
        if self._link_guard is not None:  # a fleet keystore's node: count links from non-members
            self._link_guard.attach(self._session, self._refused_link)
        try:
            self._declare()
        except zenoh.ZError as exc:
            await self._close()
            raise BusError(f"zenoh declaration failed: {exc}") from None

    def _refused_link(self, _name: str | None) -> None:  # zenoh's thread (the only writer of the counter)
        self.stats.refused_links += 1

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
        await self._worker.stop(self._close_timeout_s)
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
        if self._session_factory is not None:
            session.close()  # type: ignore[no-untyped-call]
        else:
            await close_session(session, self._close_timeout_s, self.drone_id)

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
        self._worker.wake()

    def _heard(self, key_expr: str) -> bool:
        assert self._hears is not None
        try:
            node, _ = bus.parse_key(key_expr, self.mission.mission_id)
        except BusProtocolError:
            return True  # the decoder counts it
        return not isinstance(node, int) or node == self.drone_id or self._hears(node)

    def _deliver_late(self, item: _InboxItem) -> None:
        self._route(item)
        self._worker.wake()

    def _route(self, item: _InboxItem) -> None:  # loop thread
        """Poses are kept here at once (the flight loop's barriers use them); the rest goes to the worker."""
        if item[0] is _Item.SAMPLE and item[1].endswith(_POSE_SUFFIX):
            self._take_pose(item[1], item[2])
            return
        self._worker.push(item)

    def _take_pose(self, key_expr: str, payload: bytes) -> None:  # loop thread
        try:
            node, msg = bus.decode_sample(self.mission.mission_id, key_expr, payload)
        except BusProtocolError:
            node, msg = None, None
        if node is None or node == self.drone_id or not isinstance(msg, bus.Pose):
            # Bad (or our own echo): the worker decodes it again and counts it, so each counter has one writer.
            self._worker.push((_Item.SAMPLE, key_expr, payload))
            return
        self.stats.poses += 1
        self.poses[msg.drone_id] = PoseSeen(msg.pos_enu_m, msg.vel_enu_m_s, msg.time_boot_ms, self.pose_clock(),
                                             msg.avoiding)

    def _to_worker(self, item: _InboxItem) -> None:  # loop thread
        self._worker.submit(item)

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
    ``queue_size``, ``incarnation``, ``clock``, ``session_factory``, ``pose_clock``).

    Raises
    ------
    BusError
        zenoh could not open or declare within ``open_timeout_s``.
    """
    zbus = ZenohBus(mission, drone_id, zenoh_config, **options)
    try:
        await zbus._open()
        zbus._worker.start(asyncio.get_running_loop())
        async with asyncio.TaskGroup() as tg:
            watch = tg.create_task(zbus._worker.watch(), name=f"skybid-bus-watch-{drone_id}")
            try:
                await zbus._join(autostart)
                yield zbus
            finally:
                watch.cancel()
    finally:
        await zbus._close()
