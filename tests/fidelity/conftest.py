"""The fidelity suites' marker: tests that need a real autopilot binary (SKYBID_ARDUCOPTER / SKYBID_PX4)."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "autopilot: needs a real autopilot SITL binary (SKYBID_ARDUCOPTER / SKYBID_PX4)")
