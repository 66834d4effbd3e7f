"""Fixtures of the fidelity suites (the `autopilot` marker is registered in pyproject.toml)."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture
def var_tmp() -> Iterator[Path]:
    """A temporary directory outside /tmp: the recorders run the autopilots with a private /tmp."""
    with tempfile.TemporaryDirectory(prefix="skybid-fidelity-", dir="/var/tmp") as d:
        yield Path(d)
