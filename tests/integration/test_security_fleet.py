"""A provisioned fleet (`skybid fleet provision`) against a real adversary, with real zenoh sessions on loopback:
mTLS on every link and access control by certificate name. Each assertion that something did *not* arrive is
synchronised by a marker the same session sends afterwards on the same link (zenoh delivers a link's reliable
samples in order), so no test waits a fixed time for an absence."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bridge.provision import provision, revoke, rotate
from onboard.gossip import bus
from onboard.gossip.bus import MavTopic, Topic
from onboard.gossip.zenoh_config import ZenohConfigError, listening_locators, loopback_config, to_zenoh
from onboard.gossip.zenoh_tls import (
    LinkGuard,
    fleet_cert_acl,
    secure_client_config,
    secure_loopback_config,
    secure_router_config,
)
from skybid.keystore import Fleet, KeystoreError, load_fleet

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

M = "secfleet"
WAIT_S = 10.0


def wait_for(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)  # polling a condition, bounded above
    return cond()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Fleet:
    return provision(tmp_path_factory.mktemp("ks") / "fleet", [1, 2, 3], ["base"])


@contextmanager
def session(cfg: dict[str, Any] | zenoh.Config) -> Iterator[zenoh.Session]:
    s = zenoh.open(to_zenoh(cfg))
    try:
        yield s
    finally:
        s.close()  # type: ignore[no-untyped-call]


def port_of(s: zenoh.Session) -> int:
    locs = listening_locators(s)
    assert locs, "the session listens nowhere"
    return int(locs[0].rsplit(":", 1)[1])


class Inbox:
    """Keys (and payloads) a session received from other sessions (zenoh calls back on its own threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def __contains__(self, key: str) -> bool:
        with self.lock:
            return any(k == key for k, _ in self.items)

    def has(self, key: str, payload: bytes) -> bool:
        with self.lock:
            return (key, payload) in self.items

    def snapshot(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.items]


def listen_all(s: zenoh.Session) -> Inbox:
    """Everything a drone or the bridge subscribes to (gossip, raw MAVLink both ways, the roster), remote only."""
    inbox = Inbox()
    for pattern in (bus.mission_pattern(M), bus.mav_pattern(M, MavTopic.UP), bus.mav_pattern(M, MavTopic.DOWN),
                    "skybid-roster/**"):
        s.declare_subscriber(pattern, inbox, allowed_origin=zenoh.Locality.REMOTE)
    return inbox


def node_keys(node: int | str) -> list[str]:
    """Keys a node publishes (state, tasks, its raw MAVLink, its roster entry)."""
    if node == "ground":
        return [bus.key(M, bus.GROUND, Topic.TASKS), bus.mav_key(M, 1, MavTopic.DOWN)]
    assert isinstance(node, int)
    return [bus.key(M, node, Topic.STATE), bus.mav_key(M, node, MavTopic.UP), f"skybid-roster/{M}/{node}"]


def marker(node: int | str) -> str:
    return bus.key(M, node, Topic.PROGRESS)


def linked(a: zenoh.Session, b: zenoh.Session) -> bool:
    return b.info.zid() in a.info.peers_zid() and a.info.zid() in b.info.peers_zid()


def test_provisioned_keystore_is_owner_only_and_its_configs_are_valid(fleet: Fleet) -> None:
    private = [fleet.ca_key, *(fleet.node(cn).key for cn in fleet.members), *fleet.signing_keys().values()]
    assert len(fleet.signing_keys()) == 4  # three vehicles and the fleet system
    for path in private:
        assert path.stat().st_mode & 0o077 == 0, path
    assert fleet.members == ("drone1", "drone2", "drone3", "ground-base")
    for cn in fleet.members:  # zenoh's own parser accepts every written config
        zenoh.Config.from_file(str(fleet.node_dir(cn) / "zenoh-peer.json5"))
    zenoh.Config.from_file(str(fleet.root / "router" / "zenoh-router.json5"))
    acl = fleet_cert_acl(fleet)
    assert acl["default_permission"] == "deny"
    with pytest.raises(ZenohConfigError, match="mTLS"):
        secure_loopback_config(fleet, "drone1", connect=["tcp/127.0.0.1:7447"])


def test_keystore_refuses_readable_keys_and_unknown_nodes(tmp_path: Path) -> None:
    f = provision(tmp_path / "ks", [1], [])
    with pytest.raises(KeystoreError, match="already holds"):
        provision(tmp_path / "ks", [1], [])
    with pytest.raises(KeystoreError, match="not a node"):
        f.node("drone7")
    f.node("drone1").key.chmod(0o644)
    with pytest.raises(KeystoreError, match="readable by others"):
        f.node("drone1")
    with pytest.raises(KeystoreError, match="not a fleet keystore"):
        load_fleet(tmp_path)


def test_members_gossip_both_ways_with_liveliness_and_queries(fleet: Fleet) -> None:
    """The default-deny ACL still lets the fleet do all it does: puts, raw MAVLink, tokens, snapshot queries."""
    with session(secure_loopback_config(fleet, "drone1", adminspace=True)) as d1:
        p1 = port_of(d1)
        with session(secure_loopback_config(fleet, "drone2", connect=[p1])) as d2, \
                session(secure_loopback_config(fleet, "ground-base", connect=[p1])) as g:
            in1, in2, ing = listen_all(d1), listen_all(d2), listen_all(g)
            alive: list[str] = []
            g.liveliness().declare_subscriber(bus.key_pattern(M, Topic.ALIVE),
                                              lambda smp: alive.append(str(smp.key_expr)), history=True)

            def answer(q: zenoh.Query) -> None:
                with q:
                    q.reply(bus.key(M, 1, Topic.SNAPSHOT), b"snap1")

            d1.declare_queryable(bus.key(M, 1, Topic.SNAPSHOT), answer)
            token = d1.liveliness().declare_token(bus.key(M, 1, Topic.ALIVE))
            assert wait_for(lambda: linked(d1, d2) and linked(d1, g))
            for key in node_keys(1):
                d1.put(key, b"x")
            for key in node_keys(2):
                d2.put(key, b"x")
            for key in node_keys("ground"):
                g.put(key, b"x")
            assert wait_for(lambda: all(k in in2 and k in ing for k in node_keys(1)))
            assert wait_for(lambda: all(k in in1 and k in ing for k in node_keys(2)))
            assert wait_for(lambda: all(k in in1 and k in in2 for k in node_keys("ground")))
            assert wait_for(lambda: bus.key(M, 1, Topic.ALIVE) in alive)
            replies = [r.ok for r in g.get(bus.key_pattern(M, Topic.SNAPSHOT), timeout=5.0) if r.ok]
            assert [r.payload.to_bytes() for r in replies] == [b"snap1"]
            token.undeclare()


@pytest.mark.parametrize("kind", ["no-certificate", "plain-tcp", "other-ca"])
def test_a_peer_without_a_fleet_certificate_cannot_join_or_publish(fleet: Fleet, tmp_path: Path, kind: str) -> None:
    """Whichever side dials: the adversary dialling a drone, and a drone dialling an adversary listening where
    it expected a peer."""
    other = provision(tmp_path / "other", [1, 2, 3], [])  # a CA the fleet does not trust, same names

    def adversary(listen: bool, connect: list[int]) -> dict[str, Any]:
        if kind == "plain-tcp":
            return loopback_config(connect=connect, adminspace=listen)
        cfg = secure_loopback_config(other, "drone2", connect=connect, adminspace=listen)
        if kind == "no-certificate":
            tls = cfg["transport"]["link"]["tls"]
            for field in ("listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"):
                tls.pop(field)  # it still trusts the fleet CA (a public file), but has no certificate of it
            tls["root_ca_certificate"] = str(fleet.ca_cert)
            cfg["listen"]["endpoints"] = []  # a TLS listener needs a certificate
        return cfg

    with session(secure_loopback_config(fleet, "drone1", adminspace=True)) as d1:
        guard = LinkGuard.for_fleet(fleet, "drone1")
        guard.attach(d1)
        inbox = listen_all(d1)
        p1 = port_of(d1)
        with session(secure_loopback_config(fleet, "drone3", connect=[p1])) as d3:
            assert wait_for(lambda: linked(d1, d3))
            with session(adversary(listen=True, connect=[p1])) as bad:
                bad_port = port_of(bad) if kind != "no-certificate" else None
                d3_dials = (session(secure_loopback_config(fleet, "drone3", connect=[bad_port, p1]))
                            if bad_port is not None else None)
                for key in [*node_keys(2), *node_keys(1), *node_keys("ground")]:
                    bad.put(key, b"forged")
                d3.put(marker(3), b"after")  # sent after the adversary's puts, from a linked member
                assert wait_for(lambda: marker(3) in inbox)
                if d3_dials is not None:
                    with d3_dials as d3b:
                        # The drone's dial reached the adversary's port; still no session either way.
                        assert wait_for(lambda: linked(d1, d3b))
                        assert bad.info.zid() not in d3b.info.peers_zid()
                assert bad.info.peers_zid() == []
                assert bad.info.zid() not in d1.info.peers_zid()
                assert inbox.snapshot() == [marker(3)], "the adversary's puts must never arrive"
        assert guard.stats.refused_links == 0  # refused before any link existed
        assert guard.stats.links >= 1


def test_a_drone_cannot_publish_under_another_drones_keys_in_either_direction(fleet: Fleet) -> None:
    """drone2 dials drone1: each forges the other's keys (and the ground's); neither receives a forged sample,
    whichever end of the link it is (user/password checks only the accepting end; mTLS checks both)."""
    with session(secure_loopback_config(fleet, "drone1", adminspace=True)) as d1:
        p1 = port_of(d1)
        with session(secure_loopback_config(fleet, "drone2", connect=[p1])) as d2:
            in1, in2 = listen_all(d1), listen_all(d2)
            assert wait_for(lambda: linked(d1, d2))
            # The dialling side (drone2) forges drone1's keys; the listening side (drone1) forges drone2's.
            for key in [*node_keys(1), *node_keys(3), *node_keys("ground")]:
                d2.put(key, b"forged-by-2")
            tok2 = d2.liveliness().declare_token(bus.key(M, 1, Topic.ALIVE))
            for key in [*node_keys(2), *node_keys(3), *node_keys("ground")]:
                d1.put(key, b"forged-by-1")
            d2.put(marker(2), b"after")
            d1.put(marker(1), b"after")
            assert wait_for(lambda: marker(2) in in1 and marker(1) in in2)
            assert in1.snapshot() == [marker(2)], "drone1 (listener) accepted a forgery"
            assert in2.snapshot() == [marker(1)], "drone2 (dialler) accepted a forgery"
            seen = [str(r.ok.key_expr) for r in d1.liveliness().get(bus.key_pattern(M, Topic.ALIVE), timeout=2.0)
                    if r.ok]
            assert seen == [], "a forged liveliness token reached drone1"
            tok2.undeclare()


def test_a_revoked_certificate_is_refused(tmp_path: Path) -> None:
    """`revoke` re-issues the CA: the revoked drone's certificate (signed by the old CA) gets no link; the
    others, re-signed, still talk."""
    old = provision(tmp_path / "ks", [1, 2, 3], ["base"])
    stolen_dir = tmp_path / "stolen"
    stolen_dir.mkdir()
    for src, name in ((old.node_dir("drone3") / "cert.pem", "cert.pem"), (old.node_dir("drone3") / "key.pem",
                                                                           "key.pem"), (old.ca_cert, "ca.pem")):
        (stolen_dir / name).write_bytes(src.read_bytes())
    new = revoke(old.root, "drone3")
    assert new.generation == 2 and new.revoked == ("drone3",) and new.drones == (1, 2)
    with pytest.raises(KeystoreError, match="revoked"):
        new.node("drone3")
    stolen = secure_loopback_config(old, "drone1")  # the thief's config: drone3's old files
    tls = stolen["transport"]["link"]["tls"]
    tls.update(root_ca_certificate=str(stolen_dir / "ca.pem"))
    for side in ("listen", "connect"):
        tls[f"{side}_certificate"] = str(stolen_dir / "cert.pem")
        tls[f"{side}_private_key"] = str(stolen_dir / "key.pem")
    with session(secure_loopback_config(new, "drone1", adminspace=True)) as d1:
        inbox = listen_all(d1)
        p1 = port_of(d1)
        stolen["connect"]["endpoints"] = [f"tls/127.0.0.1:{p1}"]
        with session(secure_loopback_config(new, "drone2", connect=[p1])) as d2, session(stolen) as thief:
            assert wait_for(lambda: linked(d1, d2))
            for key in node_keys(3):
                thief.put(key, b"revoked")
            d2.put(marker(2), b"after")
            assert wait_for(lambda: marker(2) in inbox)
            assert thief.info.peers_zid() == []
            assert inbox.snapshot() == [marker(2)]


def test_revoked_with_keep_ca_gets_a_link_on_which_nothing_passes_and_is_counted(tmp_path: Path) -> None:
    """`revoke --keep-ca` only takes the name out of the ACL: the certificate still verifies, the link forms,
    the guard counts and logs it, and nothing passes in either direction."""
    old = provision(tmp_path / "ks", [1, 2, 3], [])
    thief_cfg = secure_loopback_config(old, "drone3", adminspace=True)  # built before the files move away
    new = revoke(old.root, "drone3", keep_ca=True)
    assert new.generation == 1
    with session(secure_loopback_config(new, "drone1", adminspace=True)) as d1:
        guard = LinkGuard.for_fleet(new, "drone1")
        guard.attach(d1)
        in1 = listen_all(d1)
        p1 = port_of(d1)
        thief_cfg = json.loads(json.dumps(thief_cfg).replace(str(old.node_dir("drone3")),
                                                             str(new.root / "revoked" / "drone3-g1")))
        thief_cfg["connect"]["endpoints"] = [f"tls/127.0.0.1:{p1}"]
        with session(secure_loopback_config(new, "drone2", connect=[p1])) as d2, session(thief_cfg) as thief:
            in_thief = listen_all(thief)
            assert wait_for(lambda: linked(d1, d2) and guard.stats.refused_links >= 1)
            assert guard.refused_names[0] == "drone3"
            for key in node_keys(3):
                thief.put(key, b"revoked")
            d1.put(marker(1), b"to everyone")
            d2.put(marker(2), b"after")
            assert wait_for(lambda: marker(2) in in1)
            assert in1.snapshot() == [marker(2)]
            d2.put(marker(2), b"to everyone")
            assert wait_for(lambda: in1.snapshot().count(marker(2)) == 2)
            # drone1's and drone2's markers were sent to every member before drone2's second one arrived
            # at drone1; the thief holds a link to drone1 only (drone2 never learnt of it: no gossip passes).
            assert marker(1) not in in_thief, "a member sent data to a revoked node"


def test_rotate_gives_a_node_a_new_key_that_the_fleet_accepts(tmp_path: Path) -> None:
    f = provision(tmp_path / "ks", [1, 2], [])
    before = f.node("drone2").key.read_bytes()
    f = rotate(f.root, "drone2", signing=True)
    assert f.node("drone2").key.read_bytes() != before
    with session(secure_loopback_config(f, "drone1", adminspace=True)) as d1:
        with session(secure_loopback_config(f, "drone2", connect=[port_of(d1)])) as d2:
            assert wait_for(lambda: linked(d1, d2))


def test_router_variant_checks_every_client(fleet: Fleet) -> None:
    """Through the fleet router: members reach each other, a drone forging another's keys is dropped."""
    with session(secure_router_config(fleet, listen=[0]) | {"adminspace": {"enabled": True}}) as r:
        rp = port_of(r)
        with session(secure_client_config(fleet, "drone1", routers=[rp])) as c1, \
                session(secure_client_config(fleet, "drone2", routers=[rp])) as c2:
            in1 = listen_all(c1)
            in2 = listen_all(c2)
            c2.put(marker(2), b"warm-up")  # subscriptions propagated through the router once this arrives
            assert wait_for(lambda: marker(2) in in1)
            for key in node_keys(1):
                c2.put(key, b"forged")
            c1.put(node_keys(1)[0], b"own")
            c2.put(marker(2), b"after")
            assert wait_for(lambda: in2.has(node_keys(1)[0], b"own"))
            assert wait_for(lambda: in1.snapshot().count(marker(2)) == 2)
            assert in1.snapshot() == [marker(2), marker(2)]
