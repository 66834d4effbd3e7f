"""An in-process stand-in for the zenoh sessions of a fleet that shares one process (``skybid run --in-process``):
the gossip bus (`onboard.gossip.zenoh_bus.ZenohBus`) runs unchanged on top of it and puts the same payloads
under the same keys; only the transport is a function call instead of a network.

Theory of operation
-------------------
A `MemoryMesh` is the network: every `MemorySession` opened on it sees every other's puts, liveliness tokens and
queryables. It implements the part of zenoh's session API the bus and the MAVLink tap use (subscribers with
``allowed_origin``, publishers and their matching status, liveliness tokens and subscribers with history,
queryables and ``get``), with zenoh's key-expression matching for ``*`` and ``**``. Callbacks run synchronously
in the caller's thread, as zenoh's run on its own threads: the bus hands them over to its loop and worker as
it does zenoh's. Nothing is lost or reordered; delivery follows the order of the puts.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class SampleKind(Enum):
    """zenoh's sample kinds (the bus compares with ``zenoh.SampleKind``; see `MemoryMesh.kinds`)."""

    PUT = 0
    DELETE = 1


def _chunks(key: str) -> tuple[str, ...]:
    return tuple(key.split("/"))


def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    """zenoh key-expression intersection for a concrete key: ``*`` one chunk, ``**`` any number."""
    if not pattern:
        return not key
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(pattern[1:], key[1:])


@dataclass(frozen=True, slots=True)
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass(frozen=True, slots=True)
class MemorySample:
    key_expr: str
    payload: _Payload
    kind: Any


@dataclass(slots=True)
class _Entity:
    session: MemorySession
    pattern: tuple[str, ...]
    callback: Callable[[Any], None]
    remote_only: bool = False
    history: bool = False

    def undeclare(self) -> None:
        self.session.mesh._remove(self)


@dataclass(slots=True)
class _Token:
    session: MemorySession
    key: str

    def undeclare(self) -> None:
        self.session.mesh._drop_token(self)


@dataclass(slots=True)
class _Reply:
    ok: MemorySample | None


@dataclass(slots=True)
class MemoryQuery:
    key_expr: str
    _replies: list[_Reply]
    _pending: threading.Semaphore
    _done: bool = False

    def reply(self, key: str, payload: bytes) -> None:
        if not self._done:
            self._replies.append(_Reply(MemorySample(key, _Payload(bytes(payload)), None)))

    def drop(self) -> None:
        if not self._done:
            self._done = True
            self._pending.release()


@dataclass(slots=True)
class _MatchingStatus:
    matching: bool


class MemoryPublisher:
    def __init__(self, session: MemorySession, key: str) -> None:
        self.session = session
        self.key = key
        self.matching_status = _MatchingStatus(False)  # nobody outside the process listens (no ground bridge)

    def put(self, payload: bytes) -> None:
        self.session.put(self.key, payload)

    def declare_matching_listener(self, _callback: Callable[[Any], None]) -> MemoryPublisher:
        return self

    def undeclare(self) -> None:
        pass


class _Liveliness:
    def __init__(self, session: MemorySession) -> None:
        self.session = session

    def declare_token(self, key: str) -> _Token:
        return self.session.mesh._add_token(_Token(self.session, key))

    def declare_subscriber(self, pattern: str, callback: Callable[[Any], None], history: bool = False) -> _Entity:
        return self.session.mesh._add_alive_sub(_Entity(self.session, _chunks(pattern), callback, history=history))


@dataclass(slots=True)
class MemoryMesh:
    """The in-process network of one run's sessions."""

    kinds: tuple[Any, Any] = (SampleKind.PUT, SampleKind.DELETE)  # (PUT, DELETE) as the bus compares them
    _subs: list[_Entity] = field(default_factory=list)
    _alive_subs: list[_Entity] = field(default_factory=list)
    _queryables: list[_Entity] = field(default_factory=list)
    _tokens: list[_Token] = field(default_factory=list)
    _lock: threading.RLock = field(default_factory=threading.RLock)
    puts: int = 0

    def open(self) -> MemorySession:
        return MemorySession(self)

    # -- entities -----------------------------------------------------------------------------------
    def _remove(self, entity: _Entity) -> None:
        with self._lock:
            for group in (self._subs, self._alive_subs, self._queryables):
                if entity in group:
                    group.remove(entity)

    def _add_token(self, token: _Token) -> _Token:
        with self._lock:
            self._tokens.append(token)
            subs = list(self._alive_subs)
        sample = MemorySample(token.key, _Payload(b""), self.kinds[0])
        for sub in subs:
            if _match(sub.pattern, _chunks(token.key)):
                sub.callback(sample)
        return token

    def _drop_token(self, token: _Token) -> None:
        with self._lock:
            if token not in self._tokens:
                return
            self._tokens.remove(token)
            subs = list(self._alive_subs)
        sample = MemorySample(token.key, _Payload(b""), self.kinds[1])
        for sub in subs:
            if _match(sub.pattern, _chunks(token.key)):
                sub.callback(sample)

    def _add_alive_sub(self, sub: _Entity) -> _Entity:
        with self._lock:
            self._alive_subs.append(sub)
            tokens = list(self._tokens) if sub.history else []
        for token in tokens:
            if _match(sub.pattern, _chunks(token.key)):
                sub.callback(MemorySample(token.key, _Payload(b""), self.kinds[0]))
        return sub

    # -- data ---------------------------------------------------------------------------------------
    def put(self, origin: MemorySession, key: str, payload: bytes) -> None:
        chunks = _chunks(key)
        sample = MemorySample(key, _Payload(bytes(payload)), self.kinds[0])
        with self._lock:
            self.puts += 1
            subs = [s for s in self._subs if not (s.remote_only and s.session is origin)]
        for sub in subs:
            if _match(sub.pattern, chunks):
                sub.callback(sample)

    def get(self, selector: str, timeout: float) -> Iterator[_Reply]:
        pattern = _chunks(selector)
        with self._lock:
            targets = [q for q in self._queryables if any(_match(pattern, _chunks(k)) for k in _keys_of(q))]
        replies: list[_Reply] = []
        pending = threading.Semaphore(0)
        queries = [MemoryQuery(selector, replies, pending) for _ in targets]
        for q, query in zip(targets, queries, strict=True):
            q.callback(query)
        deadline = time.monotonic() + timeout
        for _query in queries:
            if not pending.acquire(timeout=max(0.0, deadline - time.monotonic())):
                break
        for query in queries:
            query._done = True
        return iter(list(replies))


def _keys_of(q: _Entity) -> list[str]:
    return ["/".join(q.pattern)]


class MemorySession:
    """One drone's session on a `MemoryMesh` (zenoh.Session's calls that skybid makes)."""

    def __init__(self, mesh: MemoryMesh) -> None:
        self.mesh = mesh
        self.closed = False

    def declare_subscriber(self, pattern: str, callback: Callable[[Any], None], allowed_origin: Any = None
                           ) -> _Entity:
        remote_only = getattr(allowed_origin, "name", "") == "REMOTE"
        entity = _Entity(self, _chunks(pattern), callback, remote_only=remote_only)
        with self.mesh._lock:
            self.mesh._subs.append(entity)
        return entity

    def declare_queryable(self, key: str, callback: Callable[[Any], None]) -> _Entity:
        entity = _Entity(self, _chunks(key), callback)
        with self.mesh._lock:
            self.mesh._queryables.append(entity)
        return entity

    def declare_publisher(self, key: str, **_options: Any) -> MemoryPublisher:
        return MemoryPublisher(self, key)

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    def put(self, key: str, payload: bytes) -> None:
        if not self.closed:
            self.mesh.put(self, key, payload)

    def get(self, selector: str, timeout: float = 10.0) -> Iterator[_Reply]:
        return self.mesh.get(selector, timeout)

    def close(self) -> None:
        self.closed = True
        with self.mesh._lock:
            for group in (self.mesh._subs, self.mesh._alive_subs, self.mesh._queryables):
                group[:] = [e for e in group if e.session is not self]
            tokens = [t for t in self.mesh._tokens if t.session is self]
        for token in tokens:
            token.undeclare()
