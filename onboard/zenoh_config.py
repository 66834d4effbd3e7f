"""Zenoh session configs for skybid: loopback (tests, one machine), LAN peers, router-based; json5 files.

Every builder returns a plain JSON-able dict (so it can be inspected, logged or written to a json5 file);
:func:`to_zenoh` turns a dict (or a file's config) into a ``zenoh.Config``. The recommendations are those of
the design notes (zenoh.md §1, §5), all with **multicast scouting off and explicit endpoints**:

* **Loopback** (:func:`loopback_config`): every peer listens on ``tcp/127.0.0.1:<port>`` (0 = any free
  port; gossip advertises the port actually bound) and dials one or more seeds; gossip scouting tells
  peers about each other, so N processes form a full mesh through one seed. ``scouting.delay: 100``
  bounds the occasional ~500 ms ``open()`` stall; ``lease: 1000`` makes a frozen peer's liveliness
  token disappear within 1 s (each peer enforces the lease the *remote* announces, so every drone must
  announce it). ``adminspace`` lets a seed that listened on port 0 read its real port
  (:func:`listening_locators`).
* **LAN peers** (:func:`lan_peer_config`): the same on real interfaces. Every drone listens (a drone
  without a listener is unreachable for the drones it did not dial), and dials the ground bridge and/or a
  few other drones; gossip completes the mesh. Put user/password or TLS on top (:func:`with_usrpwd`;
  zenoh.md §5) for anything beyond a lab.
* **Router-based** (:func:`router_config` + :func:`client_config`): one router process (``zenohd`` or a
  Python session in router mode) and drones in client mode. Use it when drones cannot reach each other
  directly, at the price of one more hop (measured RTT 0.3 ms vs 0.2 ms on loopback) and a single point of
  failure.

A json5 file is loaded with :func:`load_config` (zenoh's own parser: unknown fields are errors).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "DEFAULT_LEASE_MS",
    "DEFAULT_PORT",
    "ZenohConfigError",
    "client_config",
    "lan_peer_config",
    "listening_locators",
    "load_config",
    "loopback_config",
    "router_config",
    "to_zenoh",
    "with_usrpwd",
]

DEFAULT_LEASE_MS = 1000
"""Lease announced by every session, ms: a frozen peer is detected after this long."""

DEFAULT_PORT = 7447
"""zenoh's usual port for a LAN seed or router."""

ConfigDict = dict[str, Any]


class ZenohConfigError(ValueError):
    """An invalid zenoh configuration (message from zenoh's validator or ours)."""


def _retry() -> ConfigDict:
    return {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}


def _endpoint(ep: str | int, host: str = "127.0.0.1") -> str:
    """``7447`` → ``tcp/127.0.0.1:7447``; strings are zenoh locators (``tcp/10.0.0.5:7447``) kept as is."""
    if isinstance(ep, bool):
        raise ZenohConfigError(f"endpoint: expected a port or a locator, got {ep!r}")
    if isinstance(ep, int):
        if not 0 < ep < 65536:
            raise ZenohConfigError(f"endpoint: port out of range: {ep}")
        return f"tcp/{host}:{ep}"
    if "/" not in ep:
        raise ZenohConfigError(f"endpoint {ep!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return ep


def _peer(listen: Sequence[str], connect: Sequence[str], lease_ms: int, namespace: str | None) -> ConfigDict:
    if lease_ms < 100:
        raise ZenohConfigError(f"lease_ms must be >= 100, got {lease_ms}")
    cfg: ConfigDict = {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect), "retry": _retry()},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}, "delay": 100},
        "transport": {"link": {"tx": {"lease": lease_ms, "keep_alive": 4}}},
    }
    if namespace:
        cfg["namespace"] = namespace
    return cfg


def loopback_config(
    *,
    listen_port: int = 0,
    connect: Sequence[str | int] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    namespace: str | None = None,
    adminspace: bool = False,
) -> ConfigDict:
    """A peer on 127.0.0.1 (tests, single machine).

    Parameters
    ----------
    listen_port : int
        Port to listen on (0: any free port).
    connect : sequence of port or locator
        Seeds to dial (ports mean ``tcp/127.0.0.1:<port>``).
    lease_ms : int
        Announced lease.
    namespace : str, optional
        Prefix every key with it on the wire (a second isolation guard between test runs).
    adminspace : bool
        Enable the admin space (needed by :func:`listening_locators`).
    """
    if not 0 <= listen_port < 65536:
        raise ZenohConfigError(f"listen_port out of range: {listen_port}")
    cfg = _peer([f"tcp/127.0.0.1:{listen_port}"], [_endpoint(c) for c in connect], lease_ms, namespace)
    if adminspace:
        cfg["adminspace"] = {"enabled": True}
    return cfg


def lan_peer_config(
    *,
    listen: Sequence[str] = (f"tcp/0.0.0.0:{DEFAULT_PORT}",),
    connect: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    namespace: str | None = None,
) -> ConfigDict:
    """A drone (or bridge) peer on a LAN: explicit endpoints, multicast off, gossip on.

    ``listen`` should be reachable by the other drones (e.g. ``tcp/10.0.0.11:7447``); ``connect`` lists the
    ground bridge and/or a few drones (``tcp/10.0.0.1:7447``). Every drone must listen.
    """
    if not listen:
        raise ZenohConfigError("a LAN peer must listen on at least one endpoint (peers do not relay)")
    return _peer([_endpoint(e) for e in listen], [_endpoint(e) for e in connect], lease_ms, namespace)


def router_config(
    *, listen: Sequence[str] = (f"tcp/0.0.0.0:{DEFAULT_PORT}",), connect: Sequence[str] = ()
) -> ConfigDict:
    """A router (what ``zenohd`` runs; a Python session in router mode works as well)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [_endpoint(e) for e in listen]},
        "connect": {"endpoints": [_endpoint(e) for e in connect], "retry": _retry()},
        "scouting": {"multicast": {"enabled": False}, "delay": 100},
    }


def client_config(*, routers: Sequence[str], lease_ms: int = DEFAULT_LEASE_MS) -> ConfigDict:
    """A drone in client mode talking only to ``routers`` (fails at open if none is reachable)."""
    if not routers:
        raise ZenohConfigError("client mode needs at least one router endpoint")
    return {
        "mode": "client",
        "connect": {"endpoints": [_endpoint(e) for e in routers], "retry": _retry()},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms, "keep_alive": 4}}},
    }


def with_usrpwd(cfg: Mapping[str, Any], user: str, password: str, dictionary_file: str | None = None) -> ConfigDict:
    """``cfg`` plus user/password authentication (the accepting side checks ``dictionary_file``)."""
    out: ConfigDict = json.loads(json.dumps(cfg))
    auth: ConfigDict = {"user": user, "password": password}
    if dictionary_file is not None:
        auth["dictionary_file"] = dictionary_file
    out.setdefault("transport", {}).setdefault("auth", {})["usrpwd"] = auth
    return out


def to_zenoh(cfg: Mapping[str, Any] | zenoh.Config) -> zenoh.Config:
    """A ``zenoh.Config`` from a dict (validated by zenoh); a ``zenoh.Config`` is returned as is."""
    import zenoh

    if isinstance(cfg, zenoh.Config):
        return cfg
    try:
        return zenoh.Config.from_json5(json.dumps(cfg))
    except (zenoh.ZError, TypeError, ValueError) as exc:
        raise ZenohConfigError(f"invalid zenoh config: {exc}") from None


def load_config(path: str | Path) -> zenoh.Config:
    """Load a zenoh json5 config file (zenoh's parser; unknown fields are errors)."""
    import zenoh

    p = Path(path)
    if not p.is_file():
        raise ZenohConfigError(f"zenoh config {str(p)!r}: no such file")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh config {str(p)!r}: {exc}") from None


def listening_locators(session: zenoh.Session, timeout_s: float = 1.0) -> list[str]:
    """The locators a session really listens on (needs ``adminspace`` enabled), e.g. after port 0.

    Blocking (a local admin-space query): call it from a worker thread in asyncio code.
    """
    for reply in session.get(f"@/{session.zid()}/**", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            doc = json.loads(reply.ok.payload.to_string())
        except (ValueError, UnicodeDecodeError):
            continue
        if isinstance(doc, dict) and isinstance(doc.get("locators"), list):
            return [str(x) for x in doc["locators"]]
    return []
