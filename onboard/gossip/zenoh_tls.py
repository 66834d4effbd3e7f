"""Zenoh configs for a provisioned fleet (`skybid.keystore`): mTLS on every link, access control by certificate.

What a node built here enforces (measured with zenoh 1.10.2, tests/integration/test_security_fleet.py):

* **Only TLS links** (``transport.link.protocols: ["tls"]``), **mutual** (``enable_mtls``): both ends present a
  certificate signed by the fleet CA, so a peer without one, or with one from another CA (a revoked node's
  after the CA was re-issued), gets no link at all, whichever side dialled.
* **Access control by common name** (:func:`fleet_cert_acl`), default **deny**: every member may subscribe
  and query; a node may put, delete, declare a liveliness token or a queryable, and reply only under its own
  keys (``skybid/<mission>/<node>/**`` incl. its raw MAVLink ``@mav`` keys, ``skybid-roster/<mission>/<node>``);
  every ground station (``ground-<NAME>``) speaks for the bus node ``ground``. zenoh learns the remote common
  name on *both* ends of a TLS link, so in a peer mesh the dialling side checks the listener too (the gap of
  user/password, docs/zenoh.md §4). A certificate of the CA whose name is not a member (a node revoked
  with ``--keep-ca``) gets a link on which nothing passes in either direction.
* ``verify_name_on_connect: false``: a node is identified by its certificate's common name, which the ACL
  checks, not by the address it was dialled at (addresses in the field change; certificates would need every
  one of them as a SAN). ``close_link_on_expiration``: a link ends when the peer's certificate expires.

:class:`LinkGuard` watches the session's links and counts (and logs) any link whose remote common name is not
a current member; with the settings above zenoh refuses the rest before the application sees anything.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from onboard.gossip.zenoh_config import (
    DEFAULT_LEASE_MS,
    ZenohConfigError,
    client_config,
    lan_peer_config,
    router_config,
)
from skybid.keystore import ROUTER_CN, Fleet, drone_cn, ground_cn

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "LinkGuard",
    "LinkGuardStats",
    "fleet_cert_acl",
    "node_config",
    "secure_client_config",
    "secure_loopback_config",
    "secure_peer_config",
    "secure_router_config",
    "tls_endpoint",
]

log = logging.getLogger(__name__)

HANDSHAKE_TIMEOUT_MS = 2000

_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_SPEAK = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
#: Every key the fleet uses. `**` reaches no verbatim chunk, so the raw MAVLink keys (@mav) are listed too.
_ALL_KEYS = ["skybid/**", "skybid/*/*/@mav/**", "skybid-roster/**"]


def _own_keys(node: str) -> list[str]:
    return [f"skybid/*/{node}/**", f"skybid/*/{node}/@mav/**", f"skybid-roster/*/{node}"]


def fleet_cert_acl(fleet: Fleet) -> dict[str, Any]:
    """The ``access_control`` section of every node of ``fleet`` (default deny; see the module notes)."""
    drones = [drone_cn(d) for d in fleet.drones]
    grounds = [ground_cn(g) for g in fleet.ground]
    members = [*drones, *grounds]
    if not members:
        raise ZenohConfigError(f"the fleet in {fleet.root} has no members")
    everyone = [*members, ROUTER_CN]
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress", "egress"], "messages": _READ,
         "key_exprs": _ALL_KEYS},
        # What this node sends to an authenticated peer (its own keys; a router forwards everyone's).
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": _SPEAK, "key_exprs": _ALL_KEYS},
        # The router checked each sender's keys on its own ingress: what it forwards passes.
        {"id": "routed", "permission": "allow", "flows": ["ingress"], "messages": _SPEAK, "key_exprs": _ALL_KEYS},
    ]
    subjects: list[dict[str, Any]] = [{"id": "fleet", "cert_common_names": everyone},
                                      {"id": "router", "cert_common_names": [ROUTER_CN]}]
    policies: list[dict[str, Any]] = [{"rules": ["read", "send"], "subjects": ["fleet"]},
                                      {"rules": ["routed"], "subjects": ["router"]}]
    speakers: list[tuple[str, list[str]]] = [(str(d), [drone_cn(d)]) for d in fleet.drones]
    if grounds:
        speakers.append(("ground", grounds))
    for node, cns in speakers:
        rules.append({"id": f"own-{node}", "permission": "allow", "flows": ["ingress"], "messages": _SPEAK,
                      "key_exprs": _own_keys(node)})
        subjects.append({"id": f"is-{node}", "cert_common_names": cns})
        policies.append({"rules": [f"own-{node}"], "subjects": [f"is-{node}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls_endpoint(ep: str | int, host: str = "127.0.0.1") -> str:
    """``7447`` → ``tls/127.0.0.1:7447``; a locator must be ``tls/...`` (a fleet node speaks nothing else)."""
    if isinstance(ep, bool):
        raise ZenohConfigError(f"endpoint: expected a port or a tls/ locator, got {ep!r}")
    if isinstance(ep, int):
        if not 0 <= ep < 65536:
            raise ZenohConfigError(f"endpoint: port out of range: {ep}")
        return f"tls/{host}:{ep}"
    if ep.isdigit():
        return tls_endpoint(int(ep), host)
    if not ep.startswith("tls/"):
        raise ZenohConfigError(f"endpoint {ep!r}: with a fleet keystore every link is mTLS, use tls/HOST:PORT")
    return ep


def _secure(cfg: dict[str, Any], fleet: Fleet, cn: str) -> dict[str, Any]:
    files = fleet.node(cn)
    link = cfg.setdefault("transport", {}).setdefault("link", {})
    link["protocols"] = ["tls"]
    link["tls"] = {
        "root_ca_certificate": str(fleet.ca_cert),
        "listen_certificate": str(files.cert), "listen_private_key": str(files.key),
        "connect_certificate": str(files.cert), "connect_private_key": str(files.key),
        "enable_mtls": True, "verify_name_on_connect": False, "close_link_on_expiration": True,
    }
    # A peer that stalls its handshake (or speaks plain TCP to a TLS port) holds an accept slot and, on the
    # dialling side, the session's close for this long (zenoh's default is 10 s).
    cfg["transport"]["unicast"] = {"open_timeout": HANDSHAKE_TIMEOUT_MS, "accept_timeout": HANDSHAKE_TIMEOUT_MS}
    cfg["access_control"] = fleet_cert_acl(fleet)
    return cfg


def secure_peer_config(fleet: Fleet, cn: str, *, listen: Sequence[str | int], connect: Sequence[str | int] = (),
                       lease_ms: int = DEFAULT_LEASE_MS, adminspace: bool = False) -> dict[str, Any]:
    """Node ``cn`` as a peer of the fleet mesh: listens on ``listen``, dials ``connect`` (ports mean
    ``tls/127.0.0.1:<port>``), mTLS on every link, the fleet ACL."""
    cfg = lan_peer_config(listen=[tls_endpoint(e) for e in listen], connect=[tls_endpoint(e) for e in connect],
                          lease_ms=lease_ms)
    if adminspace:
        cfg["adminspace"] = {"enabled": True}
    return _secure(cfg, fleet, cn)


def secure_loopback_config(fleet: Fleet, cn: str, *, listen_port: int = 0, connect: Sequence[str | int] = (),
                           adminspace: bool = False) -> dict[str, Any]:
    """:func:`secure_peer_config` on 127.0.0.1 (tests, `skybid run --secure`)."""
    return secure_peer_config(fleet, cn, listen=[listen_port], connect=connect, adminspace=adminspace)


def secure_router_config(fleet: Fleet, *, listen: Sequence[str | int]) -> dict[str, Any]:
    """The fleet router (its own certificate, CN ``router``): it checks every client's keys."""
    cfg = router_config(listen=[tls_endpoint(e) for e in listen])
    return _secure(cfg, fleet, ROUTER_CN)


def secure_client_config(fleet: Fleet, cn: str, *, routers: Sequence[str | int],
                         lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """Node ``cn`` as a client of the fleet router(s)."""
    cfg = client_config(routers=[tls_endpoint(e) for e in routers], lease_ms=lease_ms)
    return _secure(cfg, fleet, cn)


@dataclass(slots=True)
class LinkGuardStats:
    links: int = 0  # links opened with a member (or the router)
    refused_links: int = 0  # links whose remote presented no member's common name


class LinkGuard:
    """Counts and logs links whose remote is not a current member (no certificate name, or a revoked or unknown
    one). zenoh's ACL already lets nothing pass on such a link; this makes it visible (``stats``)."""

    def __init__(self, allowed: Collection[str], owner: str) -> None:
        self._allowed = frozenset(allowed) | {ROUTER_CN}
        self._owner = owner
        self._lock = threading.Lock()
        self.stats = LinkGuardStats()
        self.refused_names: list[str] = []
        self._listener: Any = None
        self._on_refused: Callable[[str | None], None] | None = None

    @classmethod
    def for_fleet(cls, fleet: Fleet, owner: str) -> LinkGuard:
        return cls(fleet.members, owner)

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {"links": self.stats.links, "refused_links": self.stats.refused_links,
                    "refused_names": sorted(set(self.refused_names))}

    def attach(self, session: zenoh.Session, on_refused: Callable[[str | None], None] | None = None) -> None:
        """Watch ``session``'s links (the ones open now too); ``on_refused(name)`` runs on zenoh's thread."""
        self._on_refused = on_refused
        self._listener = session.info.declare_link_events_listener(self._on_event, history=True)

    def allowed(self, name: str | None) -> bool:
        return name is not None and name in self._allowed

    def _on_event(self, event: zenoh.LinkEvent) -> None:  # zenoh's thread: count, log, return
        import zenoh

        if event.kind != zenoh.SampleKind.PUT:
            return
        name = event.link.auth_identifier
        with self._lock:
            if self.allowed(name):
                self.stats.links += 1
                return
            self.stats.refused_links += 1
            self.refused_names.append(str(name))
        if self._on_refused is not None:
            self._on_refused(name)
        log.warning("%s: refused a link from %s (%s): not a member of the fleet; nothing passes on it",
                    self._owner, event.link.dst, name or "no certificate name")


def node_config(fleet: Fleet, cn: str, *, listen_port: int | None, connect: Sequence[str | int]) -> dict[str, Any]:
    """What ``skybid onboard|bridge --fleet`` run: node ``cn`` of ``fleet`` as a mesh peer. ``listen_port``
    (``--zenoh-listen``) means ``tls/127.0.0.1:<port>``; None: the manifest's listen endpoints (provisioning's
    ``--listen``, ``tls/0.0.0.0:7447`` by default). It dials ``connect`` (``--zenoh-connect``) and the
    manifest's ``--connect`` endpoints."""
    listen: list[str | int] = [listen_port] if listen_port is not None else list(fleet.listen)
    dial: list[str | int] = [*connect, *(e for e in fleet.connect if e not in connect)]
    return secure_peer_config(fleet, cn, listen=listen, connect=dial)
