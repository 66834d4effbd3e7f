"""``skybid bridge``: the ground bridge between ground stations and the fleet (adapter wiring the parts).

Theory of operation
-------------------
* **Vehicle → ground.** Each drone's onboard tap publishes its vehicle's frames on ``@mav/up``; the bridge
  writes every sample, unchanged, to every ground-station link straight from zenoh's thread (`bridge.gcs`), and
  to the drone's own link with ``--port-per-drone``. Then, on the event loop, it splits the sample into frames
  by their headers (`skybid.mavcodec.split_frames`) for the recorder and decodes the autopilot's HEARTBEATs
  for the drone's mode.
* **Ground → vehicle.** Frames from a ground station are parsed per link (malformed input is counted and
  dropped, `GcsLink.codec`) and routed by ``target_system``: a drone's sysid → that drone's ``@mav/down``;
  0 or none (HEARTBEAT, broadcasts) → every drone; the fleet's own sysid → `bridge.fleet.FleetSystem`; anything
  else is counted as unroutable. Frames travel exactly as received (a signed command stays signed).
* **Signed-only links.** On a link not opened with ``--gcs-allow-unsigned``, a frame that commands or changes
  state is forwarded only if signed with the key of the system it addresses (`bridge.gcsauth.GroundAuth`:
  vehicle N's key, the fleet key for the fleet system) and fresh; others are counted per link and dropped.
  Read-only frames (heartbeats, parameter/mission reads) pass on every link, and so does all telemetry.
* **Fleet system and events.** `FleetSystem` answers its own traffic; fleet events derived from the gossip
  (`bridge.fleetwatch.FleetWatch`) go out as STATUSTEXT from the fleet system and into the recorder.
* **No single point of failure.** The bridge only observes gossip and publishes tasks; drones never wait for
  it. On start it queries every drone's snapshot (`Mesh.snapshots`) and resumes: the latest ground tasks (so
  new waypoint ids continue), the adopted record and everyone's progress. Events it learns this way are
  logged, not announced again. Tasks are re-published every `TASKS_RESEND_S` until a record incorporates them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.fleet import Announce, CommandAll, FleetOutput, FleetSystem, Frame, Staged
from bridge.fleetwatch import FleetEvent, FleetWatch
from bridge.gcs import GcsLink, UdpLink, make_link
from bridge.gcsauth import GroundAuth, Verdict
from bridge.mesh import Mesh
from bridge.recorder import Recorder
from onboard.gossip.bus import BusMessage, EpochRecord, TaskAnnounce
from skybid.endpoints import Endpoint, Scheme
from skybid.frames import GeoOrigin
from skybid.mavcodec import (
    MavCodec,
    MAVLinkMessage,
    SigningConfig,
    frame_ids,
    raw_frame,
    signing_timestamp,
    split_frames,
)
from skybid.mavenums import Severity

log = logging.getLogger(__name__)

DEFAULT_GCS = "udpout://127.0.0.1:14550"
TICK_S = 0.05
TASKS_RESEND_S = 1.0
RESYNC_RETRY_S = 1.0
QUIET_START_S = 1.5  # events learnt before the first snapshot (or this long) are history: logged, not announced
MAX_DOWN_BATCH = 1200


@dataclass(frozen=True, slots=True)
class BridgeOptions:
    mission: str
    zenoh_config: Mapping[str, Any] | Any
    gcs: tuple[str, ...] = (DEFAULT_GCS,)
    port_per_drone: int | None = None
    sysid: int = 251
    compid: int = 1
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    known_waypoint_ids: tuple[int, ...] = ()
    tlog: Path | None = None
    ports_file: Path | None = None
    print_events: bool = True
    # System id -> key. A drone's key signs the fleet's own commands to it; each key (the fleet sysid's too) is
    # what a signed-only link's commands to that system must be signed with.
    signing_keys: Mapping[int, bytes] = field(default_factory=dict)
    gcs_allow_unsigned: tuple[str, ...] = ()  # links whose commands are forwarded unsigned (MAVSDK 4.1, QGC)
    per_drone_allow_unsigned: bool = False  # the same for the --port-per-drone links
    link_guard: Any = None  # `onboard.gossip.zenoh_tls.LinkGuard` with --fleet: counts links from non-members


#: Counter (a `bridge.gcs.LinkStats` field, and ``gcs_<name>`` in the bridge's totals) per verdict on a command.
COMMAND_COUNTERS = {Verdict.SIGNED: "cmd_signed", Verdict.UNCHECKED: "cmd_unchecked",
                    Verdict.UNSIGNED: "cmd_dropped_unsigned", Verdict.BAD_SIGNATURE: "cmd_dropped_bad_signature",
                    Verdict.NO_KEY: "cmd_dropped_no_key"}


@dataclass(slots=True)
class BridgeStats:
    gcs_frames_in: int = 0
    gcs_unroutable: int = 0
    frames_down: int = 0
    frames_up: int = 0
    up_malformed: int = 0
    fleet_frames_out: int = 0
    drones: set[int] = field(default_factory=set)
    commands: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COMMAND_COUNTERS.values(), 0))

    def as_dict(self) -> dict[str, Any]:
        return {"gcs_frames_in": self.gcs_frames_in, "gcs_unroutable": self.gcs_unroutable,
                "frames_down": self.frames_down, "frames_up": self.frames_up, "up_malformed": self.up_malformed,
                "fleet_frames_out": self.fleet_frames_out, "drones": sorted(self.drones),
                **{f"gcs_{k}": n for k, n in self.commands.items()}}



class Bridge:
    def __init__(self, opts: BridgeOptions) -> None:
        self.opts = opts
        self.fleet = FleetSystem(opts.origin, opts.sysid, opts.compid)
        self.fleet.note_waypoint_ids(opts.known_waypoint_ids)
        for drone_id, key in opts.signing_keys.items():
            if drone_id == opts.sysid:
                continue  # the fleet key: what ground stations sign their commands to the fleet with
            # Our own signing stream: link id = our sysid, timestamps from the wall clock (replay protection).
            self.fleet.sign_for(drone_id, SigningConfig(key, link_id=opts.sysid & 0xFF,
                                                        initial_timestamp=signing_timestamp(time.time())))
        self.watch = FleetWatch()
        self.stats = BridgeStats()
        self.auth = GroundAuth(opts.signing_keys)
        self.links: list[GcsLink] = [*(make_link(url) for url in opts.gcs),
                                     *(make_link(url, allow_unsigned=True) for url in opts.gcs_allow_unsigned)]
        self._warned: set[tuple[str, Verdict, int | None]] = set()
        self._shared: tuple[GcsLink, ...] = tuple(self.links)  # read by zenoh's thread: replaced, never mutated
        self._per_drone: dict[int, GcsLink] = {}
        self._up_codecs: dict[int, MavCodec] = {}
        self._up_inbox: deque[tuple[int, bytes, float]] = deque()
        self._up_pending = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self.recorder = Recorder(opts.tlog) if opts.tlog is not None else None
        self.mesh = Mesh(opts.mission, opts.zenoh_config, self._on_up, self._on_bus, self._on_alive,
                         link_guard=opts.link_guard)
        self._announce_until_seq = 0
        self._next_tasks_resend = 0.0
        self._resynced = False
        self._started_s = 0.0

    # -- lifecycle ---------------------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        self._started_s = time.monotonic()
        for link in self.links:
            await link.start(self._loop, self._on_gcs)
        try:
            await self.mesh.open()
            self._write_ports_file()
            ticker = asyncio.create_task(self._tick_loop())
            resync = asyncio.create_task(self._resync_loop())
            try:
                await stop.wait()
            finally:
                ticker.cancel()
                resync.cancel()
                for t in (ticker, resync):
                    with contextlib.suppress(asyncio.CancelledError):
                        await t
        finally:
            await self.mesh.close()
            for link in [*self.links, *self._per_drone.values()]:
                link.close()
            if self.recorder is not None:
                self.recorder.close()

    def _write_ports_file(self) -> None:
        path = self.opts.ports_file
        if path is None:
            return
        doc = {"gcs": [{"url": link.endpoint.url(), "bound": list(b) if (b := getattr(link, "bound", None)) else None,
                        "allow_unsigned": link.allow_unsigned} for link in self.links],
               "per_drone": {str(d): list(b) if (b := getattr(link, "bound", None)) else None
                             for d, link in self._per_drone.items()},
               "sysid": self.fleet.sysid, "compid": self.fleet.compid, "pid": os.getpid()}
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        tmp.replace(path)

    async def _tick_loop(self) -> None:
        while True:
            now = time.monotonic()
            ids = self.watch.waypoint_ids
            self.fleet.idle = bool(ids) and ids <= self.watch.visited  # the fleet's LOITER: nothing left to fly
            self._perform(self.fleet.tick(now))
            if self.fleet.announced is not None and self.fleet.announced.seq >= self._announce_until_seq > 0 \
                    and now >= self._next_tasks_resend:
                self._next_tasks_resend = now + TASKS_RESEND_S
                self.mesh.publish_tasks(self.fleet.announced)
            await asyncio.sleep(TICK_S)

    async def _resync_loop(self) -> None:
        """Catch up from the drones' snapshots; retried until some drone answers."""
        while True:
            snaps = await self.mesh.snapshots()
            for snap in snaps:
                self._learn(snap, announce=False)
            if snaps:
                self._resynced = True
                log.info("bridge: resynchronised from %d drone snapshot(s)", len(snaps))
                return
            await asyncio.sleep(RESYNC_RETRY_S)

    # -- vehicle → ground (zenoh thread) -----------------------------------------------------------------
    def _on_up(self, drone_id: int, payload: bytes, unix_s: float) -> None:
        for link in self._shared:
            link.send(payload)
        own = self._per_drone.get(drone_id)
        if own is not None:
            own.send(payload)
        self._up_inbox.append((drone_id, payload, unix_s))
        if not self._up_pending and self._loop is not None:
            self._up_pending = True
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._drain_up)

    def _drain_up(self) -> None:  # loop thread
        self._up_pending = False
        mono = time.monotonic()
        while self._up_inbox:
            drone_id, payload, unix_s = self._up_inbox.popleft()
            codec = self._up_codecs.get(drone_id)
            if codec is None:
                codec = self._up_codecs[drone_id] = MavCodec(self.fleet.sysid, self.fleet.compid)
                self._new_drone(drone_id)
            # The tap sends whole frames its link already accepted: split them by their headers and decode only
            # the autopilot's HEARTBEATs (1 Hz), not every frame (at lockstep speed that is thousands a second).
            frames, left = split_frames(payload)
            if left:
                self.stats.up_malformed += 1
            self.stats.frames_up += len(frames)
            self.watch.frames(drone_id, len(frames), mono)
            for frame in frames:
                if self.recorder is not None:
                    self.recorder.frame(unix_s, frame)
                sysid, compid, msgid = frame_ids(frame)
                if msgid == 0 and compid == 1 and sysid == drone_id:
                    for msg in codec.receive_datagram(frame):
                        self.watch.heartbeat(drone_id, msg.autopilot, msg.base_mode, msg.custom_mode, mono)

    def _new_drone(self, drone_id: int) -> None:
        self.stats.drones.add(drone_id)
        if drone_id == self.fleet.sysid:
            log.warning("bridge: drone %d has the fleet system's sysid; use --sysid to move the fleet", drone_id)
        base = self.opts.port_per_drone
        if base is not None and drone_id not in self._per_drone and self._loop is not None:
            link = UdpLink(Endpoint(Scheme.UDP_IN, "127.0.0.1", base + drone_id - 1), only=drone_id,
                           allow_unsigned=self.opts.per_drone_allow_unsigned)
            self._per_drone[drone_id] = link
            task = self._loop.create_task(link.start(self._loop, self._on_gcs))

            def started(t: asyncio.Task[None]) -> None:
                if t.cancelled():
                    return
                if t.exception() is not None:
                    log.error("bridge: per-drone port for drone %d: %s", drone_id, t.exception())
                    return
                self._write_ports_file()

            task.add_done_callback(started)

    # -- ground → vehicle (loop thread) ------------------------------------------------------------------
    def _on_gcs(self, link: GcsLink, data: bytes, datagram: bool) -> None:
        if link.codec is None:
            link.codec = MavCodec(self.fleet.sysid, self.fleet.compid)
        msgs = link.codec.receive_datagram(data) if datagram else link.codec.receive_data(data)
        if not msgs:
            return
        unix_s, mono = time.time(), time.monotonic()
        down: dict[int, list[bytes]] = {}
        drones = self.stats.drones
        for msg in msgs:
            raw = raw_frame(msg)
            self.stats.gcs_frames_in += 1
            if self.recorder is not None:
                self.recorder.frame(unix_s, raw)
            target = _target_system(msg)
            if link.only is not None and target != self.fleet.sysid:
                if target not in (None, 0, link.only):
                    self.stats.gcs_unroutable += 1
                    continue
                target = link.only
            if target is None or target == 0:
                if drones:
                    to, verdict = self.auth.broadcast(msg, drones, link.allow_unsigned, unix_s)
                    self._count(link, msg, verdict, target)
                    for d in to:
                        down.setdefault(d, []).append(raw)
                continue
            if target != self.fleet.sysid and target not in drones:
                self.stats.gcs_unroutable += 1
                continue
            if target == self.fleet.sysid and msg.get_type() == "FILE_TRANSFER_PROTOCOL":
                # The fleet serves no files: its NAK changes nothing and tells nothing, so it answers unsigned
                # requests too (a ground station on a signed-only link would otherwise wait for a time-out).
                self._perform(self.fleet.handle(msg, mono))
                continue
            verdict = self.auth.check(msg, target, link.allow_unsigned, unix_s)
            self._count(link, msg, verdict, target)
            if not verdict.forwarded:
                continue
            if target == self.fleet.sysid:
                self._perform(self.fleet.handle(msg, mono))
            else:
                down.setdefault(target, []).append(raw)
        for d, frames in down.items():
            self._send_down(d, frames)

    def _count(self, link: GcsLink, msg: MAVLinkMessage, verdict: Verdict, target: int | None) -> None:
        name = COMMAND_COUNTERS.get(verdict)
        if name is None:
            return
        setattr(link.stats, name, getattr(link.stats, name) + 1)
        self.stats.commands[name] += 1
        if not verdict.forwarded and (link.name, verdict, target) not in self._warned:
            self._warned.add((link.name, verdict, target))  # once per link, cause and addressee: no log flood
            hint = ("sign it with that system's key, or open the link with --gcs-allow-unsigned"
                    if verdict is not Verdict.NO_KEY else "the bridge has no --signing-key for that system")
            log.warning("bridge: %s: %s %s to system %s dropped (%s); %s", link.name, verdict.value,
                        msg.get_type(), target, "signed-only link", hint)

    def _send_down(self, drone_id: int, frames: list[bytes]) -> None:
        batch: list[bytes] = []
        size = 0
        for f in frames:
            if batch and size + len(f) > MAX_DOWN_BATCH:
                self.mesh.send_down(drone_id, b"".join(batch))
                batch, size = [], 0
            batch.append(f)
            size += len(f)
        if batch:
            self.mesh.send_down(drone_id, b"".join(batch))
        self.stats.frames_down += len(frames)

    # -- the fleet system --------------------------------------------------------------------------------
    def _perform(self, outputs: Sequence[FleetOutput]) -> None:
        for o in outputs:
            if isinstance(o, Frame):
                self._to_ground(o.data)
            elif isinstance(o, Announce):
                self._announce_until_seq = o.tasks.seq
                self._next_tasks_resend = time.monotonic() + TASKS_RESEND_S
                self.mesh.publish_tasks(o.tasks)
                n = len(o.tasks.waypoints)
                self._event(FleetEvent("tasks", f"mission start: {n} ground waypoints to bid",
                                       Severity.NOTICE, fields=(("seq", o.tasks.seq), ("waypoints", n))))
            elif isinstance(o, CommandAll):
                for d in sorted(self.stats.drones):
                    frame = self.fleet.command_for(d, o.command, o.params)
                    if self.recorder is not None:
                        self.recorder.frame(time.time(), frame)
                    self.mesh.send_down(d, frame)
                what = {20: "return to launch", 21: "land"}.get(o.command, f"command {o.command}")
                self._event(FleetEvent("command", f"all drones: {what}", Severity.NOTICE,
                                       fields=(("command", o.command),)))
            elif isinstance(o, Staged):
                self._event(FleetEvent("staged", f"mission: {len(o.waypoints)} waypoints staged, "
                                                 f"{o.ignored} items ignored", fields=(("waypoints", len(o.waypoints)),
                                                                                      ("ignored", o.ignored))))

    def _to_ground(self, frame: bytes) -> None:
        self.stats.fleet_frames_out += 1
        if self.recorder is not None:
            self.recorder.frame(time.time(), frame)
        for link in self._shared:
            link.send(frame)

    # -- gossip ------------------------------------------------------------------------------------------
    def _on_alive(self, drone_id: int, up: bool) -> None:
        for ev in self.watch.alive(drone_id, up):
            self._event(ev)

    def _on_bus(self, node: int | str, msg: BusMessage) -> None:
        self._learn(msg, announce=True)

    def _learn(self, msg: BusMessage, announce: bool) -> None:
        if isinstance(msg, TaskAnnounce):
            self.fleet.adopt_tasks(msg)
        snap_tasks = getattr(msg, "tasks", None)
        if isinstance(snap_tasks, TaskAnnounce):
            self.fleet.adopt_tasks(snap_tasks)
        record = msg if isinstance(msg, EpochRecord) else getattr(msg, "record", None)
        if isinstance(record, EpochRecord):
            self.fleet.note_waypoint_ids(w.waypoint_id for w in record.inputs.instance.waypoints)
            if record.tasks_seq >= self._announce_until_seq:
                self._announce_until_seq = 0  # the drones have incorporated our tasks: stop re-sending
        quiet = not announce or not (self._resynced or time.monotonic() - self._started_s > QUIET_START_S)
        for ev in self.watch.message(msg):
            self._event(ev, quiet=quiet)

    def _event(self, ev: FleetEvent, quiet: bool = False) -> None:
        if self.recorder is not None:
            self.recorder.event(time.time(), ev)
        if self.opts.print_events:
            extra = "".join(f" {k}={v}" for k, v in ev.fields)
            drone = f" drone={ev.drone_id}" if ev.drone_id is not None else ""
            print(f"bridge event={ev.kind}{drone}{extra}{' (history)' if quiet else ''} text=\"{ev.text}\"",
                  flush=True)
        if not quiet:
            self._to_ground(self.fleet.status_text(ev.text, ev.severity).data)

    def gcs_stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for link in [*self.links, *self._per_drone.values()]:
            codec = link.codec.stats.as_dict() if link.codec is not None else {}
            out[link.name] = {"in": link.stats.datagrams_in, "out": link.stats.sends,
                              "send_errors": link.stats.send_errors, "allow_unsigned": link.allow_unsigned,
                              **{n: getattr(link.stats, n) for n in COMMAND_COUNTERS.values()}, **codec}
        return out


def _target_system(msg: MAVLinkMessage) -> int | None:
    # MANUAL_CONTROL names its target system ``target``.
    target = getattr(msg, "target_system", None) if msg.get_type() != "MANUAL_CONTROL" else msg.target
    return int(target) if isinstance(target, int) else None
