"""``skybid status``: a live terminal view of a mission's mesh (adapter around `FleetWatch` and `Mesh`).

It joins the mesh as one more peer (it publishes nothing), asks every drone for its snapshot, then follows
gossip, liveliness and the drones' MAVLink HEARTBEATs (``@mav/up``). `render` is a pure function of the
watch, so ``--once`` output is testable.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from collections import deque
from pathlib import Path
from typing import Any

from bridge.cli_common import zenoh_config_of
from bridge.fleetwatch import FleetWatch
from bridge.mesh import Mesh
from onboard.gossip.bus import BusMessage
from skybid.mavcodec import MavCodec, frame_ids, split_frames

LINK_STALE_S = 3.0  # no HEARTBEAT for this long: the vehicle link is shown as lost (MAVSDK's timeout)


def rows(watch: FleetWatch, now_s: float) -> list[dict[str, Any]]:
    out = []
    for d in sorted(watch.drones.values(), key=lambda v: v.drone_id):
        hb_age = None if d.last_heartbeat_s is None else now_s - d.last_heartbeat_s
        link = "-" if hb_age is None else ("ok" if hb_age < LINK_STALE_S else f"lost {hb_age:.0f}s")
        out.append({
            "drone": d.drone_id, "alive": d.alive, "mode": d.mode_text(), "armed": d.armed,
            "charge_ah": None if d.charge_ah is None else round(d.charge_ah, 3),
            "target": d.target, "visited": list(d.visited), "leaving": d.leaving,
            "position_enu_m": None if d.pos_enu_m is None else [round(x, 2) for x in d.pos_enu_m],
            "link": link, "frames": d.frames,
        })
    return out


def render(watch: FleetWatch, now_s: float) -> str:
    record = watch.record
    ids = watch.waypoint_ids
    head = (f"epoch {record.epoch if record else '-'}  members {list(record.members) if record else []}  "
            f"waypoints visited {len(watch.visited & ids)}/{len(ids)}")
    lines = [head, f"{'drone':>5} {'alive':>5} {'mode':<14} {'armed':>5} {'charge':>8} {'target':>6} "
                   f"{'visited':>7} {'position (ENU m)':<24} link"]
    for r in rows(watch, now_s):
        pos = "-" if r["position_enu_m"] is None else "({:.1f}, {:.1f}, {:.1f})".format(*r["position_enu_m"])
        charge = "-" if r["charge_ah"] is None else f"{r['charge_ah']:.3f}Ah"
        mode = r["mode"] + (" (ret)" if r["leaving"] else "")
        lines.append(f"{r['drone']:>5} {'yes' if r['alive'] else 'no':>5} {mode:<14} "
                     f"{'yes' if r['armed'] else 'no':>5} {charge:>8} {r['target'] or '-'!s:>6} "
                     f"{len(r['visited']):>7} {pos:<24} {r['link']}")
    return "\n".join(lines)


_COMMAND_COUNTERS = ("cmd_signed", "cmd_unchecked", "cmd_dropped_unsigned", "cmd_dropped_bad_signature",
                     "cmd_dropped_no_key")


def bridge_commands(path: Path | None) -> dict[str, dict[str, Any]] | None:
    """Per ground-station link: its command counters from a bridge's stats file (None if none/unreadable)."""
    if path is None:
        return None
    try:
        doc = json.loads(path.read_text())
        links = {name: {k: link[k] for k in ("allow_unsigned", *_COMMAND_COUNTERS) if k in link}
                 for name, link in doc.get("gcs", {}).items()}
        if "refused_links" in doc.get("mesh", {}):  # --fleet: zenoh links from peers that are not members
            links["zenoh: links refused (not fleet members)"] = {"refused_links": int(doc["mesh"]["refused_links"])}
        return links
    except (OSError, ValueError, AttributeError, TypeError):
        return None


def render_bridge(links: dict[str, dict[str, Any]]) -> str:
    lines = ["ground link                         policy         signed  unchecked  unsigned  bad sig  no key"]
    for name, c in links.items():
        if "refused_links" in c:
            lines.append(f"{name:<50} {c['refused_links']:>6}")
            continue
        policy = "allow-unsigned" if c.get("allow_unsigned") else "signed-only"
        lines.append(f"{name:<35} {policy:<14} {c.get('cmd_signed', 0):>6} {c.get('cmd_unchecked', 0):>10} "
                     f"{c.get('cmd_dropped_unsigned', 0):>9} {c.get('cmd_dropped_bad_signature', 0):>8} "
                     f"{c.get('cmd_dropped_no_key', 0):>7}")
    return "\n".join(lines)


async def status_main(args: argparse.Namespace, stop: asyncio.Event) -> int:
    watch = FleetWatch()
    inbox: deque[tuple[int, bytes]] = deque()
    codecs: dict[int, MavCodec] = {}

    def on_up(drone_id: int, payload: bytes, _unix_s: float) -> None:  # zenoh thread
        if len(inbox) < 10000:
            inbox.append((drone_id, payload))

    def on_bus(_node: int | str, msg: BusMessage) -> None:
        watch.message(msg)

    def on_alive(drone_id: int, up: bool) -> None:
        watch.alive(drone_id, up)

    mesh = Mesh(args.mission, zenoh_config_of(args), on_up, on_bus, on_alive)

    def drain() -> None:
        now = time.monotonic()
        while inbox:
            drone_id, payload = inbox.popleft()
            codec = codecs.setdefault(drone_id, MavCodec(255, 0))
            frames, _ = split_frames(payload)
            watch.frames(drone_id, len(frames), now)
            for frame in frames:
                sysid, compid, msgid = frame_ids(frame)
                if msgid == 0 and compid == 1 and sysid == drone_id:
                    for m in codec.receive_datagram(frame):
                        watch.heartbeat(drone_id, m.autopilot, m.base_mode, m.custom_mode, now)

    await mesh.open()
    try:
        for snap in await mesh.snapshots():
            watch.message(snap)
        if args.once:
            deadline = time.monotonic() + args.wait
            while time.monotonic() < deadline and not stop.is_set():
                drain()
                await asyncio.sleep(0.05)
            drain()
            links = bridge_commands(args.bridge_stats)
            if args.json:
                print(json.dumps({"epoch": watch.record.epoch if watch.record else None,
                                  "waypoints": sorted(watch.waypoint_ids), "visited": sorted(watch.visited),
                                  "drones": rows(watch, time.monotonic()),
                                  **({"bridge_commands": links} if links is not None else {})}))
            else:
                print(render(watch, time.monotonic()) + ("\n\n" + render_bridge(links) if links else ""))
            return 0
        while not stop.is_set():
            drain()
            links = bridge_commands(args.bridge_stats)
            print("\x1b[2J\x1b[H" + render(watch, time.monotonic()) + ("\n\n" + render_bridge(links) if links else ""),
                  flush=True)
            try:
                async with asyncio.timeout(1.0):
                    await stop.wait()
            except TimeoutError:
                pass
        return 0
    finally:
        await mesh.close()
