"""pytest plugin of skybid (entry point ``pytest11: skybid``): fixtures that start a simulated world or a
whole fleet on free loopback ports, for testing your own MAVLink software against skybid.

    async def test_my_script(skybid_world):
        async with skybid_world(vehicles=2, flavor="ardupilot", speed="4") as world:
            url = world.vehicles[0].mavsdk_url      # udpout://127.0.0.1:<free port>
            ...

    async def test_my_fleet(skybid_fleet):
        async with skybid_fleet("paper-multi") as fleet:
            await fleet.wait_for_event("visited", drone=1)
            result = await fleet.result()
        assert_mission_completed(result)

The fixtures are factories of async context managers: every process is stopped and every port released
when the ``async with`` block ends, whatever happens in it, and two tests never share a port. They need
pytest-asyncio (``asyncio_mode = "auto"`` or ``@pytest.mark.asyncio``).
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

from skybid.testing import FleetHandle, WorldHandle, launch_fleet, launch_world

WorldFactory = Callable[..., contextlib.AbstractAsyncContextManager[WorldHandle]]
FleetFactory = Callable[..., contextlib.AbstractAsyncContextManager[FleetHandle]]


@pytest.fixture
def skybid_world() -> WorldFactory:
    """``skybid_world(vehicles=1, flavor="px4", speed="1", extra_args=(), tcp=False)``: a running ``skybid sim``;
    ``world.vehicles[i]`` has ``sysid``, ``mavsdk_url``, ``pymavlink_url``, ``udp`` and ``tcp``."""

    def factory(vehicles: int = 1, flavor: str = "px4", speed: str = "1", *, extra_args: Sequence[str] = (),
                tcp: bool = False) -> contextlib.AbstractAsyncContextManager[WorldHandle]:
        return launch_world(vehicles, flavor, speed, extra_args=extra_args, tcp=tcp)

    return factory


@pytest.fixture
def skybid_fleet(tmp_path: Path) -> FleetFactory:
    """``skybid_fleet(scenario, speed="max", controller=None, flavor=None)``: a running ``skybid run`` writing
    into a fresh folder under ``tmp_path``; the handle waits for events (``wait_for_event``) and the result."""
    counter = iter(range(1_000_000))

    @contextlib.asynccontextmanager
    async def factory(scenario: str, speed: str = "max", controller: str | None = None, flavor: str | None = None,
                      extra_args: Sequence[str] = ()) -> AsyncIterator[FleetHandle]:
        out = tmp_path / f"skybid-run-{next(counter)}"
        async with launch_fleet(scenario, out, speed=speed, controller=controller, flavor=flavor,
                                extra_args=extra_args) as fleet:
            yield fleet

    return factory


def pytest_configure(config: Any) -> None:
    config.addinivalue_line("markers", "skybid: tests that start skybid processes")
