"""The bridge's side of the zenoh mesh (adapter): one peer session, MAVLink and gossip subscriptions,
publishers for ground frames and tasks, snapshot queries for resynchronisation.

* ``skybid/<mission>/*/@mav/up`` is delivered to ``on_up(drone_id, payload, unix_s)`` **on zenoh's thread**
  (the bridge forwards it to ground stations from there: no event-loop hop on the hot path).
* Gossip (``skybid/<mission>/**``: progress, poses, epochs, states, tasks) and liveliness
  (``skybid/<mission>/*/alive``, with history) are copied out and handed to the event loop in batches
  (one ``call_soon_threadsafe`` per burst), decoded there with `onboard.gossip.bus.decode_sample`; malformed
  payloads are counted and dropped.
* `Mesh.snapshots` queries every drone's ``snapshot`` queryable: a (re)started bridge learns the adopted
  record, everyone's progress and the latest ground tasks without anything else restarting.
* The bridge publishes nothing but ground frames (``@mav/down``, to one drone's key) and tasks
  (``skybid/<mission>/ground/tasks``); it never speaks for a drone.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from onboard.gossip import bus
from onboard.gossip.bus import GROUND, BusMessage, BusProtocolError, MavTopic, Snapshot, TaskAnnounce, Topic
from onboard.gossip.zenoh_config import to_zenoh
from onboard.gossip.zenoh_tls import LinkGuard

log = logging.getLogger(__name__)

OPEN_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 3.0
SNAPSHOT_TIMEOUT_S = 1.0

OnUp = Callable[[int, bytes, float], None]
OnBus = Callable[[int | str, BusMessage], None]
OnAlive = Callable[[int, bool], None]


@dataclass(slots=True)
class MeshStats:
    up_samples: int = 0
    up_bytes: int = 0
    down_samples: int = 0
    bus_messages: int = 0
    malformed: int = 0
    tasks_published: int = 0
    refused_links: int = 0  # links from peers that are not fleet members (--fleet; `LinkGuard`)


class Mesh:
    def __init__(self, mission: str, zenoh_config: Mapping[str, Any] | zenoh.Config, on_up: OnUp, on_bus: OnBus,
                 on_alive: OnAlive, link_guard: LinkGuard | None = None) -> None:
        self.mission = bus.validate_mission_id(mission)
        self._link_guard = link_guard
        self._config = zenoh_config
        self._on_up = on_up
        self._on_bus = on_bus
        self._on_alive = on_alive
        self.stats = MeshStats()
        self.session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._inbox: deque[tuple[str, bytes | bool]] = deque()
        self._drain_pending = False
        self._down: dict[int, zenoh.Publisher] = {}
        self._tasks_pub: zenoh.Publisher | None = None
        self._entities: list[Any] = []

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        cfg = to_zenoh(self._config)
        try:
            async with asyncio.timeout(OPEN_TIMEOUT_S):
                self.session = await asyncio.to_thread(zenoh.open, cfg)
        except (TimeoutError, zenoh.ZError) as exc:
            raise RuntimeError(f"zenoh: cannot open the bridge's session: {exc}") from None
        s = self.session
        _close_before_exit(s)
        if self._link_guard is not None:
            self._link_guard.attach(s, self._refused_link)
        self._entities = [
            # On zenoh's own receive thread (no hand-off to a Python thread): the callback only writes to sockets.
            s.declare_subscriber(bus.mav_pattern(self.mission, MavTopic.UP),
                                 zenoh.handlers.Callback(self._up, indirect=False)),
            s.declare_subscriber(bus.mission_pattern(self.mission), self._gossip),
            s.liveliness().declare_subscriber(bus.key_pattern(self.mission, Topic.ALIVE), self._alive, history=True),
        ]
        self._tasks_pub = s.declare_publisher(bus.key(self.mission, GROUND, Topic.TASKS),
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    # -- zenoh threads: copy out, hand over ---------------------------------------------------------------
    def _refused_link(self, _name: str | None) -> None:
        self.stats.refused_links += 1

    def _up(self, sample: zenoh.Sample) -> None:
        now = time.time()
        key = str(sample.key_expr)
        try:
            drone, _ = bus.parse_mav_key(key, self.mission)
        except BusProtocolError:
            self.stats.malformed += 1
            return
        payload = sample.payload.to_bytes()
        self.stats.up_samples += 1
        self.stats.up_bytes += len(payload)
        self._on_up(drone, payload, now)

    def _gossip(self, sample: zenoh.Sample) -> None:
        self._hand_over(str(sample.key_expr), sample.payload.to_bytes())

    def _alive(self, sample: zenoh.Sample) -> None:
        self._hand_over(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _hand_over(self, key: str, value: bytes | bool) -> None:
        self._inbox.append((key, value))
        if not self._drain_pending and self._loop is not None:
            self._drain_pending = True
            with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                self._loop.call_soon_threadsafe(self._drain)

    # -- loop thread --------------------------------------------------------------------------------------
    def _drain(self) -> None:
        self._drain_pending = False
        while self._inbox:
            key, value = self._inbox.popleft()
            if isinstance(value, bool):
                try:
                    node, topic = bus.parse_key(key, self.mission)
                except BusProtocolError:
                    self.stats.malformed += 1
                    continue
                if topic is Topic.ALIVE and isinstance(node, int):
                    self._on_alive(node, value)
                continue
            try:
                node, msg = bus.decode_sample(self.mission, key, value)
            except BusProtocolError as exc:
                self.stats.malformed += 1
                log.debug("bridge: dropped %s: %s", key, exc)
                continue
            self.stats.bus_messages += 1
            self._on_bus(node, msg)

    def send_down(self, drone_id: int, payload: bytes) -> None:
        """Ground frames for one drone's vehicle."""
        s = self.session
        if s is None:
            return
        pub = self._down.get(drone_id)
        if pub is None:
            pub = self._down[drone_id] = s.declare_publisher(bus.mav_key(self.mission, drone_id, MavTopic.DOWN),
                                                             express=True)
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            log.warning("bridge: down to drone %d failed: %s", drone_id, exc)
            return
        self.stats.down_samples += 1

    def publish_tasks(self, tasks: TaskAnnounce) -> None:
        if self._tasks_pub is None:
            return
        try:
            self._tasks_pub.put(bus.encode(tasks))
        except zenoh.ZError as exc:
            log.warning("bridge: publishing tasks failed: %s", exc)
            return
        self.stats.tasks_published += 1

    async def snapshots(self, timeout_s: float = SNAPSHOT_TIMEOUT_S) -> list[Snapshot]:
        """Every drone's snapshot (late-joiner state); malformed replies are counted and dropped."""
        s = self.session
        if s is None:
            return []

        def query() -> list[tuple[str, bytes]]:
            out = []
            for reply in s.get(bus.key_pattern(self.mission, Topic.SNAPSHOT), timeout=timeout_s):
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            return out

        snaps: list[Snapshot] = []
        for key, payload in await asyncio.to_thread(query):
            try:
                _, msg = bus.decode_sample(self.mission, key, payload)
            except BusProtocolError:
                self.stats.malformed += 1
                continue
            if isinstance(msg, Snapshot):
                snaps.append(msg)
        return snaps

    async def close(self) -> None:
        s, self.session = self.session, None
        if s is None:
            return
        done = threading.Event()

        def close() -> None:
            with contextlib.suppress(Exception):
                s.close()  # type: ignore[no-untyped-call]
            done.set()

        threading.Thread(target=close, name="skybid-bridge-zenoh-close", daemon=True).start()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(CLOSE_TIMEOUT_S):
                while not done.is_set():
                    await asyncio.sleep(0.01)  # waiting for the closing thread, bounded above


def _close_before_exit(session: zenoh.Session) -> None:
    """Close a session the program forgot before the interpreter joins zenoh's threads (zenoh.md §3.2 #2)."""
    register = getattr(threading, "_register_atexit", None)
    if register is None:  # pragma: no cover - CPython has it
        return

    def close() -> None:
        with contextlib.suppress(Exception):
            session.close()  # type: ignore[no-untyped-call]

    register(close)
