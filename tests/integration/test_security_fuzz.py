"""Hostile traffic on every gossip topic over real zenoh: random, truncated, oversized, wrong-version,
misaddressed and replayed payloads, and bogus liveliness keys, sent by a stranger session on the mesh while
two drones' buses agree an assignment. Everything malformed is counted and dropped; replays change nothing;
the agreement is the centralised replay's."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from onboard.allocation.auction import centralised_replay
from onboard.allocation.instance import random_instance
from onboard.gossip import bus
from onboard.gossip.bus import Topic
from onboard.gossip.membership import Mission
from onboard.gossip.zenoh_bus import open_bus
from onboard.gossip.zenoh_config import listening_locators, loopback_config, to_zenoh

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

MISSION = "fuzz"
TIMEOUT_S = 30.0


def hostile_payloads(rng: np.random.Generator, genuine: list[bytes]) -> list[bytes]:
    """Random bytes, truncations and bit flips of genuine payloads, a wrong version, an oversized blob."""
    out: list[bytes] = [b"", b"\x00", b"\xc1", bytes([0x93, 0x02, 0x01, 0x00]), rng.bytes(2_000_000)]
    out += [rng.bytes(int(rng.integers(1, 500))) for _ in range(40)]
    for g in genuine:
        out += [g[:n] for n in sorted({1, len(g) // 2, len(g) - 1}) if 0 < n < len(g)]
        for _ in range(5):
            flipped = bytearray(g)
            flipped[int(rng.integers(0, len(flipped)))] ^= 1 << int(rng.integers(0, 8))
            out.append(bytes(flipped))
        out.append(g + rng.bytes(7))  # trailing garbage
    return out


async def test_every_gossip_topic_survives_hostile_payloads(tmp_path: Path) -> None:
    rng = np.random.default_rng(31)
    inst = random_instance(rng, 2, 6)
    mission = Mission(MISSION, inst)
    seed_cfg = loopback_config(adminspace=True)
    async with open_bus(mission, 1, seed_cfg, autostart=False) as d1:
        port = int(listening_locators(d1.session)[0].rsplit(":", 1)[1])
        async with open_bus(mission, 2, loopback_config(connect=[port]), autostart=False) as d2:
            stranger = zenoh.open(to_zenoh(loopback_config(connect=[port])))
            captured: list[tuple[str, bytes]] = []
            lock = threading.Lock()

            def capture(sample: zenoh.Sample) -> None:
                with lock:
                    captured.append((str(sample.key_expr), sample.payload.to_bytes()))

            spy = stranger.declare_subscriber(f"skybid/{MISSION}/**", capture)
            try:
                assert await d1.wait_alive({1, 2}, TIMEOUT_S) and await d2.wait_alive({1, 2}, TIMEOUT_S)
                genuine = [bus.encode(bus.Progress(2)), bus.encode(bus.Pose(2, 1000, (1.0, 2.0, 3.0),
                                                                               (0.0, 0.0, 0.0)))]
                payloads = hostile_payloads(rng, genuine)
                keys = [bus.key(MISSION, node, topic) for node in (1, 2, 7, "ground") for topic in
                        (Topic.STATE, Topic.EPOCH, Topic.PROGRESS, Topic.TASKS, Topic.POSE)]
                keys += [f"skybid/{MISSION}/01/state", f"skybid/{MISSION}/2/bids", f"skybid/{MISSION}/x/progress"]

                def flood() -> int:
                    n = 0
                    for key in keys:
                        for p in payloads:
                            stranger.put(key, p)
                            n += 1
                    return n

                sent = await asyncio.to_thread(flood)
                tokens = [stranger.liveliness().declare_token(k) for k in
                          (f"skybid/{MISSION}/abc/alive", f"skybid/{MISSION}/1/alive/x", f"skybid/{MISSION}/01/alive")]
                d1.start()
                d2.start()
                a1, a2 = await d1.wait_agreed(TIMEOUT_S), await d2.wait_agreed(TIMEOUT_S)
                assert a1 is not None and a2 is not None
                assert a1.result.assignment == a2.result.assignment == centralised_replay(inst).assignment
                # Replay what the drones really said (captured by the spy), many times, after agreement.
                with lock:
                    real = [(k, p) for k, p in captured if k.endswith(("/state", "/progress", "/epoch"))]
                assert real, "the spy heard the drones' gossip"
                before = {d: (b.core.epoch, b.agreement.result.assignment if b.agreement else None)
                          for d, b in ((1, d1), (2, d2))}
                await asyncio.to_thread(lambda: [stranger.put(k, p) for _ in range(3) for k, p in real])
                marker = bus.key(MISSION, 7, Topic.STATE)
                stranger.put(marker, b"end of replays")  # in order on the same link: counted last

                async def settled() -> None:
                    while d1.stats.malformed + d2.stats.malformed < 2 * (sent // 2):
                        await asyncio.sleep(0.02)  # polling counters, bounded by the timeout

                async with asyncio.timeout(TIMEOUT_S):
                    await settled()
                after = {d: (b.core.epoch, b.agreement.result.assignment if b.agreement else None)
                         for d, b in ((1, d1), (2, d2))}
                assert after == before, "replayed gossip must not start epochs or change the assignment"
                for b in (d1, d2):
                    s = b.stats
                    assert s.malformed > 0.4 * sent, s
                    assert s.duplicates + b.core.stats.rejected + s.own_echo > 0, s  # replays recognised
                for t in tokens:
                    t.undeclare()  # type: ignore[no-untyped-call]
            finally:
                spy.undeclare()  # type: ignore[no-untyped-call]
                stranger.close()  # type: ignore[no-untyped-call]
