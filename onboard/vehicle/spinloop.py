"""An event loop that busy-polls before it sleeps, for lockstep runs where every process has a core of its own."""

from __future__ import annotations

import asyncio
import selectors
import time


class SpinSelector(selectors.DefaultSelector):
    """A selector that busy-polls up to ``spin_s`` before it blocks.

    In lockstep with a simulated world the next sample arrives a few hundred microseconds after our answer; a
    process that sleeps in ``epoll_wait`` in between is woken by an interrupt and then runs its Python code
    markedly slower (cold caches, a halted vCPU). Spinning costs a core while it lasts, so it only pays when
    every process of the run can have a core of its own (see `spin_loop`).
    """

    def __init__(self, spin_s: float) -> None:
        super().__init__()
        self.spin_s = spin_s

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        if (timeout is not None and timeout <= 0) or self.spin_s <= 0:
            return super().select(timeout)
        now = time.monotonic()
        end = now + (self.spin_s if timeout is None else min(self.spin_s, timeout))
        while True:
            ready = super().select(0)
            if ready:
                return ready
            left = end - time.monotonic()
            if left <= 0:
                break
        if timeout is not None:
            timeout = max(0.0, now + timeout - time.monotonic())
        return super().select(timeout)


def spin_loop(spin_s: float) -> asyncio.AbstractEventLoop:
    """A new event loop; with ``spin_s > 0`` it busy-polls that long before each sleep (`SpinSelector`)."""
    if spin_s <= 0:
        return asyncio.new_event_loop()
    return asyncio.SelectorEventLoop(SpinSelector(spin_s))
