"""Zenoh authentication and access control for the fleet, with real zenoh sessions on loopback: only known
users with the right password get a link, and a drone can publish only under its own keys."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh

from onboard.gossip import bus
from onboard.gossip.bus import Topic
from onboard.gossip.zenoh_config import (
    fleet_acl,
    listening_locators,
    loopback_config,
    secure_client_config,
    secure_router_config,
    to_zenoh,
    user_of,
    with_fleet_auth,
    write_dictionary,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

MISSION = "sec"
NODES: list[int | str] = [1, 2, 3, "ground"]
PASSWORDS = {user_of(n): f"pw-{n}-secret" for n in NODES}
WAIT_S = 10.0


def wait_for(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)  # polling a condition, bounded above
    return cond()


@contextmanager
def session(cfg: dict[str, Any]) -> Iterator[zenoh.Session]:
    s = zenoh.open(to_zenoh(cfg))
    try:
        yield s
    finally:
        s.close()  # type: ignore[no-untyped-call]


class Inbox:
    """Keys and payloads a session received, thread-safe (zenoh calls back on its own threads)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def received(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.items]


@pytest.fixture
def dictionary(tmp_path: Path) -> Path:
    path = write_dictionary(tmp_path / "users.txt", PASSWORDS)
    assert path.stat().st_mode & 0o077 == 0, "the password dictionary must be owner-only"
    return path


@contextmanager
def router(dictionary: Path) -> Iterator[str]:
    cfg = secure_router_config(dictionary, NODES, listen=["tcp/127.0.0.1:0"], mission=MISSION)
    cfg["adminspace"] = {"enabled": True}
    with session(cfg) as r:
        locators = listening_locators(r)
        assert locators, "the router must report where it listens"
        yield locators[0]


def test_fleet_acl_is_valid_zenoh_config() -> None:
    acl = fleet_acl(NODES, MISSION)
    to_zenoh({**loopback_config(), "access_control": acl})  # zenoh's own validator accepts it
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["only-2"]["key_exprs"] == [f"skybid/{MISSION}/2/**", f"skybid/{MISSION}/2/@mav/**"]
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert "drone2" not in subjects["not-2"] and {"drone1", "drone3", "ground"} <= set(subjects["not-2"])


def test_router_refuses_wrong_password_and_unknown_user(dictionary: Path) -> None:
    with router(dictionary) as loc:
        with session(secure_client_config(1, PASSWORDS["drone1"], routers=[loc])) as ok:
            assert str(ok.zid())
        for node, password in ((2, "wrong"), (3, PASSWORDS["drone1"]), (9, "pw-9-secret")):
            with pytest.raises(zenoh.ZError):
                zenoh.open(to_zenoh(secure_client_config(node, password, routers=[loc])))
        # and no credentials at all
        with pytest.raises(zenoh.ZError):
            zenoh.open(to_zenoh({"mode": "client", "connect": {"endpoints": [loc]},
                                 "scouting": {"multicast": {"enabled": False}}}))


def test_router_drops_publications_under_another_nodes_keys(dictionary: Path) -> None:
    with router(dictionary) as loc, \
            session(secure_client_config(1, PASSWORDS["drone1"], routers=[loc])) as d1, \
            session(secure_client_config(2, PASSWORDS["drone2"], routers=[loc])) as d2:
        inbox = Inbox()
        sub = d1.declare_subscriber(f"skybid/{MISSION}/**", inbox)
        payload = bus.encode(bus.Progress(2))
        own = bus.key(MISSION, 2, Topic.PROGRESS)
        # The subscriber's declaration travels to d2 through the router: wait until d2's puts arrive.
        assert wait_for(lambda: (d2.put(own, payload), own in inbox.received())[1]), "own key never delivered"
        mav_sub = d1.declare_subscriber(f"skybid/{MISSION}/*/@mav/**", inbox)
        forged = [bus.key(MISSION, 3, Topic.STATE), bus.key(MISSION, 1, Topic.PROGRESS),
                  bus.key(MISSION, "ground", Topic.TASKS), bus.mav_key(MISSION, 3, bus.MavTopic.UP),
                  bus.mav_key(MISSION, 1, bus.MavTopic.DOWN)]
        own_mav = bus.mav_key(MISSION, 2, bus.MavTopic.UP)
        assert wait_for(lambda: (d2.put(own_mav, b"\xfd"), own_mav in inbox.received())[1]), "own @mav key lost"
        for key in forged:
            d2.put(key, payload)
        token = d2.liveliness().declare_token(bus.key(MISSION, 3, Topic.ALIVE))
        marker = bus.key(MISSION, 2, Topic.STATE)
        d2.put(marker, b"after the forgeries")  # same link, in order: once it is here, the forgeries were dropped
        assert wait_for(lambda: marker in inbox.received())
        assert not set(forged) & set(inbox.received()), inbox.received()
        alive = [str(r.ok.key_expr) for r in d1.liveliness().get(f"skybid/{MISSION}/*/alive", timeout=2.0)
                 if r.ok is not None]
        assert bus.key(MISSION, 3, Topic.ALIVE) not in alive
        own_token = d2.liveliness().declare_token(bus.key(MISSION, 2, Topic.ALIVE))
        assert wait_for(lambda: bus.key(MISSION, 2, Topic.ALIVE) in [
            str(r.ok.key_expr) for r in d1.liveliness().get(f"skybid/{MISSION}/*/alive", timeout=2.0)
            if r.ok is not None])
        for entity in (own_token, token, sub, mav_sub):
            entity.undeclare()  # type: ignore[no-untyped-call]


def test_peer_listener_checks_logins_and_keys(tmp_path: Path, dictionary: Path) -> None:
    """In a peer mesh each drone's listener checks who dials it and what they publish."""
    listener = with_fleet_auth(loopback_config(adminspace=True), 1, PASSWORDS["drone1"], dictionary, NODES, MISSION)
    with session(listener) as d1:
        port = int(listening_locators(d1)[0].rsplit(":", 1)[1])
        inbox = Inbox()
        sub = d1.declare_subscriber(f"skybid/{MISSION}/**", inbox)
        dialer = with_fleet_auth(loopback_config(connect=[port]), 2, PASSWORDS["drone2"], dictionary, NODES, MISSION)
        with session(dialer) as d2:
            own = bus.key(MISSION, 2, Topic.STATE)
            assert wait_for(lambda: (d2.put(own, b"x"), own in inbox.received())[1])
            forged = bus.key(MISSION, 3, Topic.STATE)
            d2.put(forged, b"forged")
            marker = bus.key(MISSION, 2, Topic.PROGRESS)
            d2.put(marker, b"after")
            assert wait_for(lambda: marker in inbox.received())
            assert forged not in inbox.received()
        # A client with a wrong password gets no link to the listener at all.
        with pytest.raises(zenoh.ZError):
            zenoh.open(to_zenoh(secure_client_config(3, "not-the-password", routers=[f"tcp/127.0.0.1:{port}"])))
        sub.undeclare()  # type: ignore[no-untyped-call]
