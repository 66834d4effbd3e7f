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

* **Authenticated fleet** (:func:`fleet_acl`, :func:`secure_router_config` + :func:`secure_client_config`,
  :func:`with_fleet_auth` for peers): user/password per drone (``drone<ID>``, the ground bridge ``ground``),
  a dictionary file readable by its owner only (:func:`write_dictionary`), and an access-control list that
  lets each user publish (put, delete, liveliness token, queryable, replies) only under its own node's keys
  ``skybid/<mission>/<node>/**``. zenoh checks both on the *accepting* side of a link: a router checks every
  drone; in a peer mesh a drone cannot check the peers it dialled itself, so use the router, or mTLS with
  ``cert_common_names`` subjects (docs/zenoh.md §4), where both ends of every link are authenticated.

A json5 file is loaded with :func:`load_config` (zenoh's own parser: unknown fields are errors).
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "DEFAULT_LEASE_MS",
    "DEFAULT_PORT",
    "GROUND_USER",
    "ZenohConfigError",
    "client_config",
    "fleet_acl",
    "lan_peer_config",
    "listening_locators",
    "load_config",
    "loopback_config",
    "router_config",
    "secure_client_config",
    "secure_router_config",
    "to_zenoh",
    "user_of",
    "with_fleet_auth",
    "with_usrpwd",
    "write_dictionary",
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


# -- authentication and access control ---------------------------------------------------------------------

GROUND_USER = "ground"
#: What a node may only do under its own keys (checked on ingress: what a remote peer sends us).
_OWN_MESSAGES = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]


def user_of(node: int | str) -> str:
    """The zenoh user name of a node: ``drone<ID>``, or ``ground`` for the ground bridge."""
    if node == GROUND_USER:
        return GROUND_USER
    if isinstance(node, bool) or not isinstance(node, int) or node < 0:
        raise ZenohConfigError(f"a node is a drone id >= 0 or {GROUND_USER!r}, got {node!r}")
    return f"drone{node}"


def _node_key(node: int | str) -> str:
    return GROUND_USER if node == GROUND_USER else str(int(node))


def fleet_acl(nodes: Sequence[int | str], mission: str | None = None) -> ConfigDict:
    """``access_control`` for a fleet: each node's user may publish only under ``skybid/<mission>/<node>/**``
    (and ``.../<node>/@mav/**``, its raw MAVLink).

    Everything else (subscribing, querying, liveliness subscribers, our own outgoing traffic) is allowed;
    for every node a deny rule covers its keys for every *other* user. ``mission`` None: any mission.
    """
    if not nodes:
        raise ZenohConfigError("fleet_acl needs at least one node")
    users = {n: user_of(n) for n in nodes}
    m = "*" if mission is None else mission
    rules, subjects, policies = [], [], []
    for node in users:
        others = [u for n, u in users.items() if n != node]
        if not others:
            continue
        key = _node_key(node)
        rules.append({"id": f"only-{key}", "permission": "deny", "flows": ["ingress"], "messages": _OWN_MESSAGES,
                      # `**` does not reach verbatim chunks: the raw MAVLink keys (@mav) need their own rule.
                      "key_exprs": [f"skybid/{m}/{key}/**", f"skybid/{m}/{key}/@mav/**"]})
        subjects.append({"id": f"not-{key}", "usernames": others})
        policies.append({"rules": [f"only-{key}"], "subjects": [f"not-{key}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_dictionary(path: str | Path, passwords: Mapping[str, str]) -> Path:
    """The accepting side's ``user:password`` file, owner-only (0600)."""
    for user, pw in passwords.items():
        if not user or ":" in user or "\n" in user or not pw or "\n" in pw:
            raise ZenohConfigError(f"user {user!r}: names and passwords must be non-empty, one line, no ':' in names")
    p = Path(path)
    p.unlink(missing_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as f:
        f.writelines(f"{user}:{pw}\n" for user, pw in passwords.items())
    return p


def secure_router_config(dictionary_file: str | Path, nodes: Sequence[int | str], *,
                         listen: Sequence[str] = (f"tcp/0.0.0.0:{DEFAULT_PORT}",), mission: str | None = None
                         ) -> ConfigDict:
    """A router that admits only users of ``dictionary_file`` and enforces :func:`fleet_acl` for ``nodes``."""
    cfg = router_config(listen=listen)
    cfg["transport"] = {"auth": {"usrpwd": {"dictionary_file": str(dictionary_file)}}}
    cfg["access_control"] = fleet_acl(nodes, mission)
    return cfg


def secure_client_config(node: int | str, password: str, *, routers: Sequence[str],
                         lease_ms: int = DEFAULT_LEASE_MS) -> ConfigDict:
    """A drone (or the ground) in client mode logging in to the router as :func:`user_of` ``node``."""
    return with_usrpwd(client_config(routers=routers, lease_ms=lease_ms), user_of(node), password)


def with_fleet_auth(cfg: Mapping[str, Any], node: int | str, password: str, dictionary_file: str | Path,
                    nodes: Sequence[int | str], mission: str | None = None) -> ConfigDict:
    """A peer config plus its login (:func:`user_of` ``node``), the dictionary its listener checks, and the
    fleet ACL its ingress enforces (on the links other peers opened to it; see the module notes)."""
    out = with_usrpwd(cfg, user_of(node), password, str(dictionary_file))
    out["access_control"] = fleet_acl(nodes, mission)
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
