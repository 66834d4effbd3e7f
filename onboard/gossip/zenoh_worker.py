"""The gossip worker: one thread that owns the zenoh adapter's :class:`~onboard.gossip.consensus.GossipNode`.

* **Threads.** The loop passes every sample, liveliness change, snapshot query and application command, in
  arrival order, to the worker (:meth:`GossipWorker.push`, :meth:`GossipWorker.submit`), which does all the
  core's work: decoding, merging, allocating, timers, publishing, snapshot answers. An allocation can take a
  second of CPU at 20×200; on the worker it never stalls the flight loop, which keeps answering the vehicle
  (the GIL is handed over every few ms). Notifications come back to the loop with
  ``call_soon_threadsafe``. The loop reads the core's views (``agreement``, ``alive``, ``visited``, ...)
  directly: each is one attribute read or one C-level copy under the GIL.
* **Batches and coalescing.** The worker drains its whole queue, feeds each item to the core, then
  publishes each topic the core asked for once, with the latest content (the core's ``Publish`` markers).
* **Dropped and malformed input.** Payloads that fail :func:`onboard.gossip.bus.decode_sample` (garbage, wrong
  version, foreign mission, sender and key disagreeing) are counted in ``stats.malformed`` and dropped;
  messages the core rejects in ``stats.rejected``. Neither can disturb agreement. A state re-published
  unchanged is recognised without decoding it (:func:`onboard.gossip.bus.state_without_seq`).
* **Partitions** (``hears``): the worker tells the core only of the peers that are alive *and* heard, and
  re-checks on every batch and timer wake, so a split and a heal look as a real network would show them.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from onboard.gossip import bus
from onboard.gossip.bus import BusProtocolError, Topic
from onboard.gossip.consensus import GossipNode
from onboard.gossip.events import (
    Agreed,
    Disagreed,
    EpochStarted,
    GossipOutput,
    MemberDown,
    MemberUp,
    Publish,
    Rejected,
    StateRepeat,
)
from onboard.gossip.membership import Mission

__all__ = ["BusStats", "GossipWorker", "Notification"]

log = logging.getLogger(__name__)

_MIN_TIMER_S = 0.0005
_STATE_SUFFIX = "/" + Topic.STATE.value


def _set_exception(fut: asyncio.Future[None], exc: BaseException) -> None:
    if not fut.done():
        fut.set_exception(exc)


def _set_result(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


Notification = EpochStarted | Agreed | Disagreed | Rejected
"""Outputs of the core the application may want to see (everything but ``Publish``)."""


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
    refused_links: int = 0  # links from a peer that is not a fleet member (`LinkGuard`; zenoh's thread)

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


class GossipWorker:
    """The thread that owns the core (see the module notes); the adapter feeds it and reads its results.

    Parameters
    ----------
    core : GossipNode
        The gossip core; only this thread calls it once started.
    stats : BusStats
        The adapter's counters (this thread writes all but the loop's, see :class:`BusStats`).
    publishers : dict
        The adapter's publishers per topic (declared and cleared by the adapter).
    is_open : callable
        Whether the adapter's session is open (nothing is published or answered otherwise).
    agreed, alive_changed : asyncio.Event
        Set on the loop when the core agrees, and when the alive set changes.
    notify : callable
        Runs on the loop with every core output but ``Publish``.
    """

    def __init__(
        self,
        core: GossipNode,
        mission: Mission,
        drone_id: int,
        stats: BusStats,
        *,
        hears: Callable[[int], bool] | None,
        clock: Callable[[], float],
        publishers: dict[Topic, zenoh.Publisher],
        is_open: Callable[[], bool],
        agreed: asyncio.Event,
        alive_changed: asyncio.Event,
        notify: Callable[[Notification], None],
    ) -> None:
        self.core = core
        self.mission = mission
        self.drone_id = drone_id
        self.stats = stats
        self._hears = hears
        self._clock = clock
        self._publishers = publishers
        self._is_open = is_open
        self._agreed = agreed
        self._alive_changed = alive_changed
        self._notify = notify
        self._tokens: dict[int, bool] = {}  # with `hears`: every peer's real liveliness ...
        self._told: set[int] = set()  # ... and the peers the core was told are up
        self._work: deque[_InboxItem] = deque()  # loop -> gossip worker, in arrival order
        self._work_ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._failed: asyncio.Future[None] | None = None  # the worker's exception, for the loop
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_payload: dict[str, bytes] = {}
        # Per state key: (sender, the last decoded state without its seq), valid while the core's record is
        # the one it was decoded under (see _process).
        self._last_state: dict[str, tuple[int, bytes]] = {}
        self._last_state_record: object = None
        self._started = False
        #: Set by the loop (:meth:`ZenohBus.hold`): input, liveliness and timers are ignored from then on.
        self.held = False

    # -- the loop's side ---------------------------------------------------------------------------

    def push(self, item: _InboxItem) -> None:  # loop thread
        """Queue ``item`` (:meth:`wake` the worker once the batch is queued)."""
        self._work.append(item)

    def wake(self) -> None:  # loop thread
        self._work_ready.set()

    def submit(self, item: _InboxItem) -> None:  # loop thread
        """Queue ``item`` and wake the worker."""
        self._work.append(item)
        self._work_ready.set()

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start the thread; its exception is re-raised by :meth:`watch` on ``loop``."""
        self._loop = loop
        self._failed = self._loop.create_future()
        self._thread = threading.Thread(target=self._run_worker, name=f"skybid-gossip-{self.drone_id}", daemon=True)
        self._thread.start()

    async def stop(self, timeout_s: float) -> None:
        """Stop the thread (an allocation in progress finishes first, for at most ``timeout_s``)."""
        worker, self._thread = self._thread, None
        if worker is None:
            return
        self._stopping = True
        self._work_ready.set()
        # An allocation in progress finishes first (it cannot be interrupted): bounded like the session close.
        await asyncio.to_thread(worker.join, timeout_s)
        if worker.is_alive():
            log.error("drone %d: gossip worker still busy after %s s", self.drone_id, timeout_s)

    async def watch(self) -> None:
        """Loop task: re-raise the worker's exception in the loop (a broken core must not go unnoticed)."""
        assert self._failed is not None
        await self._failed

    # -- the worker thread -------------------------------------------------------------------------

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

    def _to_loop(self, fn: Callable[..., object], *args: object) -> None:  # worker thread
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            loop.call_soon_threadsafe(fn, *args)

    def _run_worker(self) -> None:  # worker thread
        try:
            self._work_forever()
        except BaseException as exc:
            log.exception("drone %d: gossip worker failed", self.drone_id)
            if self._failed is not None:
                self._to_loop(_set_exception, self._failed, exc)

    def _work_forever(self) -> None:  # worker thread
        while not self._stopping:
            deadline = None if self.held else self.core.next_deadline()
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
                if self.held:
                    if item[0] is _Item.QUERY:
                        with contextlib.suppress(Exception):
                            item[2].drop()
                    elif item[0] is _Item.BARRIER:
                        self._to_loop(_set_result, item[2])
                    continue
                self._process(item, outputs)
            if self.held:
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
            if self._started and self._is_open():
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
        if not self._is_open() or not self._started:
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
