"""The opt-in tier ``pytest -m autopilot``: tests against the real autopilots. Each needs its binary named by
``SKYBID_ARDUCOPTER`` / ``SKYBID_PX4`` and skips with that reason when it is unset (docs/autopilots.md)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from bridge.autopilots.sitl import ENV_VARS, AutopilotKind, find_binary, namespaces_available


def binary_or_skip(kind: AutopilotKind) -> Path:
    var = ENV_VARS[kind]
    if not os.environ.get(var):
        pytest.skip(f"{var} is not set: point it at the {kind.value} SITL binary (e.g. ../shared/sitl) to run this")
    if kind is AutopilotKind.PX4 and not namespaces_available():
        pytest.skip("PX4 SITL needs namespaces of its own (root with unshare, ip and mount)")
    return find_binary(kind, None)


@pytest.fixture(params=[AutopilotKind.ARDUCOPTER, AutopilotKind.PX4], ids=lambda k: k.value)
def autopilot(request: pytest.FixtureRequest) -> tuple[AutopilotKind, Path]:
    kind: AutopilotKind = request.param
    return kind, binary_or_skip(kind)
