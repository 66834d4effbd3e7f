"""What both differential suites keep of a scenario run against skybid: each step's outcome, by step id, run
once per flavour and reused by every step's test."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import Any

Outcomes = dict[str, dict[str, Any]]


def outcomes_by_flavour(run: Callable[[str], Coroutine[Any, Any, list[dict[str, Any]]]]) -> Callable[[str], Outcomes]:
    """``get(flavour)``: the outcomes of ``run(flavour)`` by step id, run the first time it is asked for."""
    cache: dict[str, Outcomes] = {}

    def get(flavor: str) -> Outcomes:
        if flavor not in cache:
            cache[flavor] = {r["step"]["id"]: r for r in asyncio.run(run(flavor))}
        return cache[flavor]

    return get
