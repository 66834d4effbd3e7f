"""The fidelity suites' marker: tests that need a real autopilot binary (SKYBID_ARDUCOPTER / SKYBID_PX4)."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "autopilot: needs a real autopilot SITL binary (SKYBID_ARDUCOPTER / SKYBID_PX4)")


@pytest.fixture
def var_tmp() -> Iterator[Path]:
    """A temporary directory outside /tmp: the recorders run the autopilots with a private /tmp."""
    with tempfile.TemporaryDirectory(prefix="skybid-fidelity-", dir="/var/tmp") as d:
        yield Path(d)
