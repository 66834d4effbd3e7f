"""Drones on separate hosts agree over zenoh: network namespaces joined by veth pairs, and a router.

Each drone is a real allocation worker (``python -m onboard.cli.allocate ... --zenoh FILE``, the gossip every
onboard process runs) started inside its own network namespace (``ip netns exec``): its own interfaces,
addresses and loopback, so the only way to its peers is the veth pair into a hub namespace holding a bridge.
Addresses are 10.250.<run>.<host>/24 with <run> chosen per test run; namespace names carry the test's pid
and a random tag, so parallel runs never share anything. Every namespace is deleted on every exit path (the
veths and the bridge go with them); stale ones of a dead test process are swept first. Without the rights
to create namespaces (an unprivileged CI runner) the namespace tests skip and say why.

The router test runs on loopback everywhere: ``python -m onboard.gossip.zenoh_router`` and drones in client mode.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import secrets
import shutil
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.allocation.auction import centralised_replay
from onboard.allocation.instance import Instance, instance_document, random_instance
from onboard.gossip.zenoh_config import client_config, lan_peer_config
from skybid.testing import stop_process

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

PORT = 7447
NS_PREFIX = "sbmh"
STARTUP_S = 90.0  # a fresh interpreter + zenoh per drone on a loaded 2-core machine
AGREE_S = 60.0


# -- network namespaces -----------------------------------------------------------------------------------------

def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {proc.stderr.strip()}")


def _sweep_stale() -> None:
    """Namespaces a killed test run left behind (named after its pid)."""
    proc = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=20)
    for line in proc.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.fullmatch(rf"{NS_PREFIX}(\d+)x[0-9a-f]+-\w+", name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)


@dataclass
class Net:
    """A hub namespace with a bridge, and one namespace per host with a veth into it."""

    tag: str
    subnet: int
    hub: str
    hosts: dict[int, str] = field(default_factory=dict)  # host number -> namespace
    created: list[str] = field(default_factory=list)

    def addr(self, host: int) -> str:
        return f"10.250.{self.subnet}.{host}"

    def add_host(self, host: int) -> str:
        ns = f"{self.tag}-h{host}"
        _ip("netns", "add", ns)
        self.created.append(ns)
        a, b = f"{self.tag[-6:]}h{host}", f"{self.tag[-6:]}b{host}"  # interface names <= 15 chars
        _ip("link", "add", a, "netns", ns, "type", "veth", "peer", "name", b, "netns", self.hub)
        _ip("link", "set", b, "master", "br0", ns=self.hub)
        _ip("link", "set", b, "up", ns=self.hub)
        _ip("addr", "add", f"{self.addr(host)}/24", "dev", a, ns=ns)
        _ip("link", "set", a, "up", ns=ns)
        _ip("link", "set", "lo", "up", ns=ns)
        self.hosts[host] = ns
        return ns

    def delete(self) -> None:
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
        self.created.clear()


@contextlib.contextmanager
def namespaces() -> Iterator[Net]:
    """A fresh hub (bridge br0, address .1) for this test; skips when namespaces cannot be made here."""
    if shutil.which("ip") is None:
        pytest.skip("network namespaces: the `ip` tool (iproute2) is not installed")
    _sweep_stale()
    tag = f"{NS_PREFIX}{os.getpid()}x{secrets.token_hex(3)}"
    net = Net(tag, subnet=1 + secrets.randbelow(254), hub=f"{tag}-hub")
    try:
        _ip("netns", "add", net.hub)
    except (RuntimeError, OSError) as exc:
        pytest.skip(f"cannot create network namespaces here (needs root / CAP_SYS_ADMIN): {exc}")
    net.created.append(net.hub)
    try:
        _ip("link", "add", "br0", "type", "bridge", ns=net.hub)
        _ip("link", "set", "br0", "up", ns=net.hub)
        _ip("link", "set", "lo", "up", ns=net.hub)
        _ip("addr", "add", f"{net.addr(1)}/24", "dev", "br0", ns=net.hub)
        yield net
    finally:
        net.delete()


# -- drone workers ----------------------------------------------------------------------------------------------

@dataclass
class Worker:
    drone: int
    proc: asyncio.subprocess.Process
    log: Path
    events: list[dict[str, Any]] = field(default_factory=list)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""


async def _read(w: Worker) -> None:
    assert w.proc.stdout is not None
    while line := await w.proc.stdout.readline():
        with contextlib.suppress(ValueError):
            doc = json.loads(line)
            if isinstance(doc, dict):
                w.events.append(doc)


async def _wait(workers: Sequence[Worker], ok: Callable[[Worker], bool], what: str, timeout_s: float) -> None:
    try:
        async with asyncio.timeout(timeout_s):
            while not all(ok(w) for w in workers):
                for w in workers:
                    if w.proc.returncode is not None and not ok(w):
                        raise AssertionError(f"drone {w.drone} exited ({w.proc.returncode}) before {what}:\n{w.tail()}")
                await asyncio.sleep(0.05)  # polling the readers' event lists, bounded by the timeout
    except TimeoutError:
        logs = "\n".join(f"--- drone {w.drone}: {[e.get('event') for e in w.events]}\n{w.tail()[-800:]}"
                         for w in workers)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{logs}") from None


@contextlib.asynccontextmanager
async def drones(tmp: Path, instance_file: Path, mission: str, configs: dict[int, dict[str, Any]],
                 prefix: Callable[[int], list[str]] = lambda _: []) -> AsyncIterator[list[Worker]]:
    """One allocation worker per drone (waiting for `go`), each with its own zenoh config file."""
    workers: list[Worker] = []
    readers: list[asyncio.Task[None]] = []
    try:
        for drone, cfg in configs.items():
            cfg_file = tmp / f"zenoh-{drone}.json5"
            cfg_file.write_text(json.dumps(cfg))
            log = tmp / f"drone-{drone}.log"
            with open(log, "wb") as err:
                proc = await asyncio.create_subprocess_exec(
                    *prefix(drone), sys.executable, "-m", "onboard.cli.allocate", str(instance_file),
                    "--drone", str(drone), "--mission", mission, "--zenoh", str(cfg_file), "--wait-go",
                    "--log-level", "INFO", stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
                    stderr=err, env={**os.environ, "PYTHONUNBUFFERED": "1"})
            w = Worker(drone, proc, log)
            workers.append(w)
            readers.append(asyncio.create_task(_read(w)))
        yield workers
    finally:
        for w in workers:
            await stop_process(w.proc, timeout_s=10.0)
        for r in readers:
            r.cancel()


def _send(workers: Sequence[Worker], line: str) -> None:
    for w in workers:
        if w.proc.stdin is not None and not w.proc.stdin.is_closing():
            w.proc.stdin.write((line + "\n").encode())


def _last(w: Worker, event: str) -> dict[str, Any] | None:
    return next((e for e in reversed(w.events) if e.get("event") == event), None)


async def agree(workers: Sequence[Worker], instance: Instance) -> list[dict[str, Any]]:
    """Wait until every drone sees the whole fleet, start the epoch, and return every drone's agreement."""
    ids = sorted(d.drone_id for d in instance.drones)
    await _wait(workers, lambda w: _last(w, "mesh") is not None, "every drone to see every other drone", STARTUP_S)
    _send(workers, "go")
    await _wait(workers, lambda w: (a := _last(w, "agreed")) is not None and sorted(a["members"]) == ids,
                "agreement of the whole fleet", AGREE_S)
    agreed = [e for w in workers if (e := _last(w, "agreed")) is not None]
    _send(workers, "stop")
    for w in workers:
        async with asyncio.timeout(20.0):
            assert await w.proc.wait() == 0, w.tail()
    return agreed


def _instance(tmp: Path, n: int, m: int, seed: int) -> tuple[Instance, Path]:
    inst = random_instance(np.random.default_rng(seed), n, m, side_m=40.0, base_start=True, speed_m_s=4.0)
    path = tmp / "instance.json"
    path.write_text(json.dumps(instance_document(inst)))
    return inst, path


def _assert_same_as_centralised(agreed: list[dict[str, Any]], instance: Instance) -> None:
    expected = centralised_replay(instance)
    assert {a["hash"] for a in agreed} == {expected.assignment_hash}, agreed
    assert {a["epoch"] for a in agreed} == {0}
    assert not any(a["fallback"] for a in agreed)


# -- tests ----------------------------------------------------------------------------------------------------

@pytest.mark.slow  # 25-40 s on the loaded 2-core VM (three interpreters + zenoh, started inside namespaces)
async def test_three_hosts_peer_mesh_over_veth(tmp_path: Path) -> None:
    """Three drones in three namespaces, zenoh peers on their veth addresses: drones 2 and 3 only know drone
    1's address; gossip scouting tells them about each other; all agree on the centralised assignment."""
    instance, path = _instance(tmp_path, 3, 10, seed=71)
    with namespaces() as net:
        for host in (11, 12, 13):
            net.add_host(host)
        seed_ep = f"tcp/{net.addr(11)}:{PORT}"
        configs = {k + 1: lan_peer_config(listen=[f"tcp/{net.addr(host)}:{PORT}"],
                                          connect=[] if host == 11 else [seed_ep])
                   for k, host in enumerate((11, 12, 13))}
        mission = f"mh-{net.tag}"
        async with drones(tmp_path, path, mission, configs,
                          prefix=lambda d: ["ip", "netns", "exec", net.hosts[10 + d]]) as workers:
            agreed = await agree(workers, instance)
    _assert_same_as_centralised(agreed, instance)


@pytest.mark.slow  # ~30 s on the loaded 2-core VM
async def test_hosts_agree_through_a_router_in_its_own_namespace(tmp_path: Path) -> None:
    """A router in the hub namespace (10.250.x.1), two drones in client mode in their own namespaces: they
    reach each other only through it."""
    instance, path = _instance(tmp_path, 2, 8, seed=72)
    with namespaces() as net:
        for host in (21, 22):
            net.add_host(host)
        async with router(tmp_path, ["ip", "netns", "exec", net.hub], f"tcp/{net.addr(1)}:{PORT}") as locators:
            assert locators == [f"tcp/{net.addr(1)}:{PORT}"]
            configs = {d: client_config(routers=locators) for d in (1, 2)}
            async with drones(tmp_path, path, f"mhr-{net.tag}", configs,
                              prefix=lambda d: ["ip", "netns", "exec", net.hosts[20 + d]]) as workers:
                agreed = await agree(workers, instance)
    _assert_same_as_centralised(agreed, instance)


@contextlib.asynccontextmanager
async def router(tmp: Path, prefix: list[str], listen: str) -> AsyncIterator[list[str]]:
    """`python -m onboard.gossip.zenoh_router` listening on ``listen``; yields the locators it reports."""
    ports = tmp / f"router-{secrets.token_hex(3)}.json"
    log = tmp / "router.log"
    with open(log, "wb") as out:
        proc = await asyncio.create_subprocess_exec(
            *prefix, sys.executable, "-m", "onboard.gossip.zenoh_router", "--listen", listen,
            "--ports-file", str(ports),
            stdin=asyncio.subprocess.DEVNULL, stdout=out, stderr=out, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        async with asyncio.timeout(STARTUP_S):
            while not ports.exists():
                assert proc.returncode is None, log.read_text()
                await asyncio.sleep(0.05)  # polling for the ports file, bounded by the timeout
        locators = [str(x) for x in json.loads(ports.read_text())["locators"]]
        yield locators
    finally:
        code = await stop_process(proc)
    assert code == 0, log.read_text()  # SIGTERM: closed cleanly (only checked when the test body passed)


async def test_gossip_agrees_through_a_router_on_loopback(tmp_path: Path) -> None:
    """The router-based config for larger fleets: one router on a free port, three drones in client mode
    (they never dial each other); the fleet agrees on the centralised assignment through the router."""
    instance, path = _instance(tmp_path, 3, 12, seed=73)
    async with router(tmp_path, [], "tcp/127.0.0.1:0") as locators:
        assert len(locators) == 1 and locators[0].startswith("tcp/127.0.0.1:")
        configs = {d: client_config(routers=locators) for d in (1, 2, 3)}
        async with drones(tmp_path, path, f"router-{os.getpid()}-{secrets.token_hex(3)}", configs) as workers:
            agreed = await agree(workers, instance)
    _assert_same_as_centralised(agreed, instance)


@pytest.mark.parametrize("args", [["--listen", "not-a-locator"], ["--config", "{CFG}"],
                                  ["--config", "{CFG}", "--listen", "tcp/127.0.0.1:0"]])
async def test_router_rejects_bad_configs(tmp_path: Path, args: list[str]) -> None:
    cfg = tmp_path / "router.json5"
    cfg.write_text('{ mode: "router", no_such_field: 1 }')
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "onboard.gossip.zenoh_router", *(a.replace("{CFG}", str(cfg)) for a in args),
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await proc.communicate()
    assert proc.returncode == 2 and out == b""
    assert err.decode().startswith("zenoh_router: ") and len(err.decode().strip().splitlines()) == 1
