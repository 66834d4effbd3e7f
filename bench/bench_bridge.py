"""The ground bridge's cost: latency it adds from vehicle to ground station, throughput without loss, and what
the onboard tap costs a drone with and without a bridge listening.

Real parts on loopback: fake vehicles (UDP sockets in this process sending HEARTBEAT at 1 Hz and ATTITUDE at
``--rate`` Hz, each ATTITUDE numbered in ``time_boot_ms``), one onboard process holding one real
`onboard.vehicle.link.VehicleLink` per vehicle with its `onboard.vehicle.mavtap.MavTap` on one zenoh peer
session, and a real ``skybid bridge`` process forwarding to a ground-station socket in this process. Latency is
from the fake vehicle's ``sendto`` to the ground socket's receive, on this process's monotonic clock; the same
frames sent straight from vehicle socket to ground socket give the loopback baseline.

    .venv/bin/python bench/bench_bridge.py [--vehicles 20] [--rate 50] [--duration 10] [--quick]

Targets (issue #6): ≤ 1 ms median added latency; 20 vehicles × 50 messages/s forwarded without loss.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skybid.mavcodec import MavCodec

MISSION = "bench-bridge"


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- mTLS (bench_security.py): SKYBID_BENCH_FLEET=DIR makes every session a node of that fleet keystore -----

def _zconfig(cn: str, listen_port: int = 0, connect: list[int] | None = None) -> Any:
    from onboard.gossip.zenoh_config import loopback_config

    fleet_dir = os.environ.get("SKYBID_BENCH_FLEET")
    if not fleet_dir:
        return loopback_config(listen_port=listen_port, connect=connect or [])
    from onboard.gossip.zenoh_tls import secure_loopback_config
    from skybid.keystore import load_fleet

    return secure_loopback_config(load_fleet(fleet_dir), cn, listen_port=listen_port, connect=connect or [])


def _relay_key() -> str:
    # The fleet's ACL lets drone1 publish only under its own keys.
    return f"skybid/{MISSION}/1/@mav/up" if os.environ.get("SKYBID_BENCH_FLEET") else "bench/relay"


def _bridge_zenoh_args() -> list[str]:
    fleet_dir = os.environ.get("SKYBID_BENCH_FLEET")
    return ["--fleet", fleet_dir, "--zenoh-listen", "0"] if fleet_dir else []


# -- the onboard process ---------------------------------------------------------------------------------

async def _onboard(ports: list[int], zenoh_port: int, tap: bool) -> dict[str, Any]:
    import zenoh

    from onboard.gossip.zenoh_config import to_zenoh
    from onboard.vehicle.link import open_link
    from onboard.vehicle.link_config import LinkConfig
    from onboard.vehicle.mavtap import open_tap

    session = zenoh.open(to_zenoh(_zconfig("drone1", listen_port=zenoh_port)))
    try:
        async with contextlib.AsyncExitStack() as stack:
            taps = []
            for k, port in enumerate(ports, start=1):
                link = await stack.enter_async_context(open_link(f"udpout://127.0.0.1:{port}",
                                                                 LinkConfig(vehicle_sysid=k), connect_timeout_s=30))
                if tap:
                    taps.append(await stack.enter_async_context(open_tap(link, session, MISSION, k)))
            print("ready", flush=True)
            # The driver says "go" when the measured phase starts and closes stdin when it ends.
            assert (await asyncio.to_thread(sys.stdin.readline)).strip() == "go"
            t0, w0 = time.process_time(), time.monotonic()
            await asyncio.to_thread(sys.stdin.readline)
            return {"cpu_s": time.process_time() - t0, "wall_s": time.monotonic() - w0,
                    "frames_up": sum(t.stats.frames_up for t in taps),
                    "samples_up": sum(t.stats.samples_up for t in taps)}
    finally:
        session.close()  # type: ignore[no-untyped-call]


def onboard_main(args: argparse.Namespace) -> None:
    ports = [int(p) for p in args.vehicle_ports.split(",")]
    result = asyncio.run(_onboard(ports, args.zenoh_port, not args.no_tap))
    print(json.dumps(result), flush=True)


# -- the floor: bare zenoh between two Python processes ---------------------------------------------------

def relay_main(args: argparse.Namespace) -> None:
    """``--role zpub``: UDP in -> zenoh put; ``--role zsub``: zenoh sample -> UDP to the ground (no MAVLink)."""
    import zenoh

    from onboard.gossip.zenoh_config import to_zenoh

    if args.role == "zpub":
        session = zenoh.open(to_zenoh(_zconfig("drone1", listen_port=args.zenoh_port)))
        pub = session.declare_publisher(_relay_key(), congestion_control=zenoh.CongestionControl.DROP)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        print(sock.getsockname()[1], flush=True)
        sock.settimeout(1.0)
        deadline = time.monotonic() + args.duration
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                pub.put(sock.recv(65536))
    else:
        session = zenoh.open(to_zenoh(_zconfig("ground-bench", connect=[args.zenoh_port])))
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ground = ("127.0.0.1", int(args.vehicle_ports))

        def forward(sample: zenoh.Sample) -> None:
            out.sendto(sample.payload.to_bytes(), ground)

        session.declare_subscriber(_relay_key(), zenoh.handlers.Callback(forward, indirect=False))
        print("ready", flush=True)
        time.sleep(args.duration)
    session.close()  # type: ignore[no-untyped-call]


async def _zenoh_floor(rate_hz: float, duration_s: float) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    ground = Ground()
    loop.add_reader(ground.sock.fileno(), ground.readable)
    zport = _free_tcp_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    common = ["--zenoh-port", str(zport), "--duration", str(duration_s + 10.0)]
    pub = subprocess.Popen([sys.executable, __file__, "--role", "zpub", *common], stdout=subprocess.PIPE, text=True,
                           env=env)
    assert pub.stdout is not None
    port = int(await loop.run_in_executor(None, pub.stdout.readline))
    subp = subprocess.Popen([sys.executable, __file__, "--role", "zsub", "--vehicle-ports", str(ground.port), *common],
                            stdout=subprocess.PIPE, text=True, env=env)
    assert subp.stdout is not None
    await loop.run_in_executor(None, subp.stdout.readline)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    v = Vehicle(1, s, MavCodec(1, 1), peer=("127.0.0.1", port))
    try:
        await asyncio.sleep(1.0)
        return await _drive([v], ground, rate_hz, duration_s)
    finally:
        loop.remove_reader(ground.sock.fileno())
        ground.sock.close()
        s.close()
        for p in (pub, subp):
            p.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(10)


# -- the driver ------------------------------------------------------------------------------------------

@dataclass
class Vehicle:
    sysid: int
    sock: socket.socket
    codec: MavCodec
    peer: tuple[str, int] | None = None
    seq: int = 0


class Ground:
    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.codec = MavCodec(255, 190)
        self.sent: dict[tuple[int, int], float] = {}
        self.latency_s: list[float] = []
        self.received: dict[int, set[int]] = {}
        self.heartbeats: set[int] = set()  # vehicles heard through the bridge (warm-up)

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def readable(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            now = time.perf_counter()
            for m in self.codec.receive_datagram(data):
                if m.get_msgId() == 0:
                    self.heartbeats.add(m.get_srcSystem())
                if m.get_msgId() == 30:  # ATTITUDE
                    key = (m.get_srcSystem(), m.time_boot_ms)
                    sent = self.sent.pop(key, None)
                    self.received.setdefault(key[0], set()).add(key[1])
                    if sent is not None:
                        self.latency_s.append(now - sent)


async def _drive(vehicles: list[Vehicle], ground: Ground, rate_hz: float, duration_s: float,
                 direct: bool = False) -> dict[str, Any]:
    """Send ATTITUDE at ``rate_hz`` per vehicle for ``duration_s``; every vehicle staggered over the period."""
    period = 1.0 / rate_hz
    sent_total = 0
    ground.latency_s.clear()
    ground.received.clear()
    first_seq = {v.sysid: v.seq + 1 for v in vehicles}
    t_end = time.perf_counter() + duration_s
    next_hb = 0.0
    next_t = time.perf_counter()
    while (now := time.perf_counter()) < t_end:
        if now >= next_hb:
            next_hb = now + 1.0
            for v in vehicles:
                frame = v.codec.encode(v.codec.mav.heartbeat_encode(2, 12, 1, 0, 3))
                if v.peer is not None:
                    v.sock.sendto(frame, v.peer)
        for v in vehicles:
            v.seq += 1
            frame = v.codec.encode(v.codec.mav.attitude_encode(v.seq, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            target = ("127.0.0.1", ground.port) if direct else v.peer
            if target is None:
                continue
            ground.sent[(v.sysid, v.seq)] = time.perf_counter()
            v.sock.sendto(frame, target)
            sent_total += 1
            await asyncio.sleep(0)
        next_t += period
        await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
    await asyncio.sleep(2.0)  # stragglers: a frame not received by then is lost
    lat = sorted(ground.latency_s)
    lost = sum(len(set(range(first_seq[v.sysid], v.seq + 1)) - ground.received.get(v.sysid, set()))
               for v in vehicles)
    ground.sent.clear()

    def pct(q: float) -> float:
        return lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3 if lat else float("nan")

    return {"sent": sent_total, "received": len(lat), "lost": lost, "median_ms": pct(0.5), "p90_ms": pct(0.9),
            "p99_ms": pct(0.99), "max_ms": lat[-1] * 1e3 if lat else float("nan")}


async def _run_case(n: int, rate_hz: float, duration_s: float, tap: bool, bridge: bool) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    vehicles = []
    for k in range(1, n + 1):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        v = Vehicle(k, s, MavCodec(k, 1))
        vehicles.append(v)

        def on_vehicle(v: Vehicle = v) -> None:
            while True:
                try:
                    _, addr = v.sock.recvfrom(65536)
                except BlockingIOError:
                    return
                v.peer = addr
        loop.add_reader(s.fileno(), on_vehicle)
    ground = Ground()
    loop.add_reader(ground.sock.fileno(), ground.readable)
    zport = _free_tcp_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    onboard = subprocess.Popen(
        [sys.executable, __file__, "--role", "onboard", "--vehicle-ports",
         ",".join(str(v.sock.getsockname()[1]) for v in vehicles), "--zenoh-port", str(zport),
         *([] if tap else ["--no-tap"])], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    bridge_proc = None
    tmp = tempfile.mkdtemp(prefix="bench-bridge-")
    try:
        # The fake vehicles send heartbeats to whoever talked to them until every link is up.
        assert onboard.stdout is not None

        async def heartbeats() -> None:
            while True:
                for v in vehicles:
                    if v.peer is not None:
                        v.sock.sendto(v.codec.encode(v.codec.mav.heartbeat_encode(2, 12, 1, 0, 3)), v.peer)
                await asyncio.sleep(0.2)

        beat = asyncio.create_task(heartbeats())
        try:
            ready = await asyncio.wait_for(loop.run_in_executor(None, onboard.stdout.readline), 120)
        finally:
            beat.cancel()
        assert ready.strip() == "ready", ready
        if bridge:
            bridge_proc = subprocess.Popen(
                [sys.executable, "-m", "bridge.cli", "bridge", "--mission", MISSION, "--zenoh-connect", str(zport),
                 "--gcs", f"udpout://127.0.0.1:{ground.port}", "--quiet", "--ports-file", f"{tmp}/ports.json",
                 "--stats-file", f"{tmp}/stats.json", *_bridge_zenoh_args()],
                env=env, stdout=subprocess.DEVNULL)
            while not Path(f"{tmp}/ports.json").exists():
                await asyncio.sleep(0.05)
        # Warm-up: until every vehicle's HEARTBEAT reached the ground through the bridge (the taps saw its
        # subscriber), or 2 s without a bridge.
        beat = asyncio.create_task(heartbeats())
        try:
            deadline = time.monotonic() + (60.0 if bridge else 2.0)
            while time.monotonic() < deadline and not (bridge and {v.sysid for v in vehicles} <= ground.heartbeats):
                await asyncio.sleep(0.1)
        finally:
            beat.cancel()
        warmup_s = round(time.monotonic() - deadline + (60.0 if bridge else 2.0), 2)
        assert onboard.stdin is not None
        onboard.stdin.write("go\n")
        onboard.stdin.flush()
        result = await _drive(vehicles, ground, rate_hz, duration_s)
        onboard.stdin.close()
        if not bridge:
            result = {"sent": result["sent"]}
        assert onboard.stdout is not None
        onboard_out = json.loads((await loop.run_in_executor(None, onboard.stdout.read)).strip().splitlines()[-1])
        return {"vehicles": n, "rate_hz": rate_hz, "tap": tap, "bridge": bridge, "warmup_s": warmup_s, **result,
                "onboard_cpu_s": round(onboard_out["cpu_s"], 3), "onboard_wall_s": round(onboard_out["wall_s"], 2),
                "onboard_frames_up": onboard_out["frames_up"], "onboard_samples_up": onboard_out["samples_up"],
                **_bridge_counts(Path(tmp) / "stats.json", bridge_proc)}
    finally:
        for v in vehicles:
            loop.remove_reader(v.sock.fileno())
            v.sock.close()
        loop.remove_reader(ground.sock.fileno())
        ground.sock.close()
        for p in (bridge_proc, onboard):
            if p is not None and p.poll() is None:
                p.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(10)


def _bridge_counts(path: Path, proc: subprocess.Popen[bytes] | None) -> dict[str, Any]:
    """The bridge's own counters (it rewrites them at exit)."""
    if proc is None:
        return {}
    proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(10)
    if not path.exists():
        return {}
    doc = json.loads(path.read_text())
    link: dict[str, Any] = next(iter(doc["gcs"].values()), {})
    return {"bridge_up_samples": doc["mesh"]["up_samples"], "bridge_frames_up": doc["bridge"]["frames_up"],
            "bridge_sends": link.get("out"), "bridge_send_errors": link.get("send_errors")}


async def _baseline(rate_hz: float, duration_s: float) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    ground = Ground()
    loop.add_reader(ground.sock.fileno(), ground.readable)
    try:
        return await _drive([Vehicle(1, s, MavCodec(1, 1))], ground, rate_hz, duration_s, direct=True)
    finally:
        loop.remove_reader(ground.sock.fileno())
        ground.sock.close()
        s.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--role", default="driver", choices=["driver", "onboard", "zpub", "zsub"])
    p.add_argument("--vehicle-ports", default="")
    p.add_argument("--zenoh-port", type=int, default=0)
    p.add_argument("--no-tap", action="store_true")
    p.add_argument("--vehicles", type=int, default=20)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    args = p.parse_args()
    if args.role == "onboard":
        onboard_main(args)
        return
    if args.role in ("zpub", "zsub"):
        relay_main(args)
        return
    d = 3.0 if args.quick else args.duration
    rows: list[dict[str, Any]] = []

    async def all_cases() -> None:
        rows.append({"case": "loopback baseline (vehicle socket -> ground socket)", **await _baseline(50.0, d)})
        rows.append({"case": "floor: bare zenoh put -> callback -> UDP, two processes, no MAVLink",
                     **await _zenoh_floor(50.0, d)})
        rows.append({"case": "1 vehicle x 50/s through onboard tap, zenoh, bridge",
                     **await _run_case(1, 50.0, d, tap=True, bridge=True)})
        rows.append({"case": f"{args.vehicles} vehicles x {args.rate:g}/s through the bridge",
                     **await _run_case(args.vehicles, args.rate, d, tap=True, bridge=True)})
        for tap in (False, True):
            rows.append({"case": f"onboard CPU, {args.vehicles} links, tap {'idle (no bridge)' if tap else 'absent'}",
                         **await _run_case(args.vehicles, args.rate, d, tap=tap, bridge=False)})

    asyncio.run(all_cases())
    cores = os.cpu_count()
    print(f"# bench_bridge {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"{platform.processor() or platform.machine()}, {cores} cores, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.1f}")
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
