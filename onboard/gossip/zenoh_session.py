"""Zenoh sessions at the adapter edge: open and close that never hang, and the exit-time safety net.

* **Open and close never hang.** ``zenoh.open`` and ``Session.close`` run in daemon threads bounded by
  ``open_timeout_s``/``close_timeout_s`` (:func:`open_session`, :func:`close_session`); a session that opens
  after its timeout is closed by its thread. A safety net (``threading._register_atexit``) closes a session
  that was never closed before the interpreter joins zenoh's callback threads (zenoh.md §3.2 #2).
* Failures at this edge are :class:`BusError`, whose message names the step (open, declare, close).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from typing import TypeVar

import zenoh

__all__ = ["BusError", "close_session", "open_session"]

log = logging.getLogger(__name__)

T = TypeVar("T")


class BusError(RuntimeError):
    """zenoh failed at the adapter edge (open, declare, close); the message says which step."""


def _run_in_daemon(fn: Callable[[], T], name: str, loop: asyncio.AbstractEventLoop) -> asyncio.Future[T]:
    """Run a blocking zenoh call in a daemon thread (never blocks interpreter exit)."""
    fut: asyncio.Future[T] = loop.create_future()

    def done(value: T | None, exc: BaseException | None) -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(value)  # type: ignore[arg-type]

    def run() -> None:
        try:
            value = fn()
        except BaseException as exc:  # handed to the awaiting coroutine
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(done, None, exc)
            return
        with contextlib.suppress(RuntimeError):  # loop closed
            loop.call_soon_threadsafe(done, value, None)

    threading.Thread(target=run, name=name, daemon=True).start()
    return fut


def _register_exit_close(session: zenoh.Session) -> None:
    """Close a forgotten session before interpreter exit joins zenoh's non-daemon callback threads."""

    def close() -> None:
        with contextlib.suppress(Exception):
            if not session.is_closed():
                session.close()  # type: ignore[no-untyped-call]

    register = getattr(threading, "_register_atexit", None)
    if register is not None:
        with contextlib.suppress(RuntimeError):
            register(close)


async def open_session(cfg: zenoh.Config, timeout_s: float) -> zenoh.Session:
    """Open a zenoh session, bounded by ``timeout_s``; BusError if it fails or does not return in time."""
    loop = asyncio.get_running_loop()
    abandoned = threading.Event()

    def open_session() -> zenoh.Session:
        session = zenoh.open(cfg)
        if abandoned.is_set():  # open() returned after our timeout: nobody will close it
            session.close()  # type: ignore[no-untyped-call]
            raise BusError("zenoh.open() completed after its timeout")
        return session

    try:
        async with asyncio.timeout(timeout_s):
            session = await _run_in_daemon(open_session, "skybid-zenoh-open", loop)
    except TimeoutError:
        abandoned.set()
        raise BusError(f"zenoh.open() did not return within {timeout_s} s") from None
    except zenoh.ZError as exc:
        raise BusError(f"zenoh.open() failed: {exc}") from None
    _register_exit_close(session)
    return session


async def close_session(session: zenoh.Session, timeout_s: float, drone_id: int) -> None:
    """Close a session, bounded by ``timeout_s``; a failure or timeout is logged (closing never raises)."""
    try:
        async with asyncio.timeout(timeout_s):
            await _run_in_daemon(session.close, "skybid-zenoh-close", asyncio.get_running_loop())
    except TimeoutError:
        log.error("drone %d: zenoh session close timed out after %s s", drone_id, timeout_s)
    except zenoh.ZError as exc:
        log.error("drone %d: zenoh session close failed: %s", drone_id, exc)
