"""The onboard MAVLink tap: the drone's vehicle traffic on the mesh for the ground bridge (adapter).

Theory of operation
-------------------
* **Up.** Every valid frame the link receives from the autopilot is published on
  ``skybid/<mission>/<drone>/@mav/up`` byte for byte (signed frames keep their signature: the tap never
  re-encodes). The frames of one datagram (or stream read) are concatenated into one sample (at most
  :data:`MAX_BATCH_BYTES`) and published at once, before the link's core handles them: the ground does not
  wait for the flight loop. (Batching across the datagrams of one loop iteration, flushed with
  ``call_soon``, cost 0.1-0.3 ms of latency; zenoh batches small samples on the wire anyway.)
* **Cheap without a bridge.** A matching listener tells the tap whether anyone subscribes to its ``up`` key;
  while nobody does the link keeps its usual receive path and the tap costs nothing per frame.
* **Down.** Frames published on ``skybid/<mission>/<drone>/@mav/down`` (the bridge routes a ground station's
  frames there by target system, and broadcasts to every drone's key) are written to the vehicle unchanged,
  one sample per write. The zenoh callback only copies the bytes and hands them to the loop.
* The tap uses the drone's existing zenoh session (the gossip bus's): no second session per drone.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass

import zenoh

from onboard.gossip import bus
from onboard.gossip.bus import MavTopic
from onboard.vehicle.link import VehicleLink

log = logging.getLogger(__name__)

MAX_BATCH_BYTES = 1200  # one sample stays below a typical MTU when the bridge forwards it as a datagram
MAX_DOWN_BYTES = 65536  # larger ground samples are not MAVLink traffic: dropped and counted


@dataclass(slots=True)
class TapStats:
    frames_up: int = 0
    samples_up: int = 0
    bytes_up: int = 0
    samples_down: int = 0
    bytes_down: int = 0
    dropped_down: int = 0
    publish_errors: int = 0


class MavTap:
    """Publishes a link's received frames and forwards ground frames to it. Create it with `open_tap`."""

    def __init__(self, link: VehicleLink, session: zenoh.Session, mission: str, drone_id: int) -> None:
        self.link = link
        self.stats = TapStats()
        self._loop = asyncio.get_running_loop()
        # DROP: a congested mesh loses telemetry, it never blocks the flight loop. Not express: an express
        # sample takes a whole slot of zenoh's small transmit queue, and bursts from many drones then drop.
        self._pub = session.declare_publisher(bus.mav_key(mission, drone_id, MavTopic.UP),
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._listener = self._pub.declare_matching_listener(self._on_matching)
        self._sub = session.declare_subscriber(bus.mav_key(mission, drone_id, MavTopic.DOWN), self._on_down)
        if self._pub.matching_status.matching:  # type: ignore[attr-defined]  # the stub says bool
            link.set_tap(self._on_frames)

    # -- up ----------------------------------------------------------------------------------------------
    def _on_matching(self, status: zenoh.MatchingStatus) -> None:  # zenoh thread
        with contextlib.suppress(RuntimeError):  # the loop is closed during shutdown
            self._loop.call_soon_threadsafe(self._set_active, bool(status.matching))

    def _set_active(self, active: bool) -> None:
        self.link.set_tap(self._on_frames if active else None)

    def _on_frames(self, frames: list[bytes]) -> None:  # loop thread, from the link's receive path
        self.stats.frames_up += len(frames)
        batch: list[bytes] = []
        size = 0
        for frame in frames:
            if batch and size + len(frame) > MAX_BATCH_BYTES:
                self._put(b"".join(batch))
                batch, size = [], 0
            batch.append(frame)
            size += len(frame)
        self._put(b"".join(batch))

    def _put(self, payload: bytes) -> None:
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            self.stats.publish_errors += 1
            log.debug("mav tap: publish failed: %s", exc)
            return
        self.stats.samples_up += 1
        self.stats.bytes_up += len(payload)

    # -- down --------------------------------------------------------------------------------------------
    def _on_down(self, sample: zenoh.Sample) -> None:  # zenoh thread: copy out, hand over
        data = sample.payload.to_bytes()
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._forward, data)

    def _forward(self, data: bytes) -> None:
        if not data or len(data) > MAX_DOWN_BYTES:
            self.stats.dropped_down += 1
            return
        self.link.send_raw([data])
        self.stats.samples_down += 1
        self.stats.bytes_down += len(data)

    def close(self) -> None:
        self.link.set_tap(None)
        for entity in (self._sub, self._listener, self._pub):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()  # type: ignore[no-untyped-call]


@contextlib.asynccontextmanager
async def open_tap(link: VehicleLink, session: zenoh.Session, mission: str, drone_id: int) -> AsyncIterator[MavTap]:
    """Tap ``link`` onto the mesh for as long as the block runs (call it from the link's event loop)."""
    tap = MavTap(link, session, mission, drone_id)
    try:
        yield tap
    finally:
        tap.close()
