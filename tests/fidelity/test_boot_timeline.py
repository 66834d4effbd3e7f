"""``skybid sim --boot-timeline real`` (issue #16, deliverable 3): a booting vehicle refuses what the real
autopilot refuses before it is ready, and accepts it after, at the real autopilot's times in vehicle time.

A real ``skybid sim`` process in lockstep (``--speed max``: nothing to wait for, so 40 s of boot take a second
or two), a blocking pymavlink client on real UDP. Each try is stamped by the vehicle's own clock: the newest
``time_boot_ms`` heard before the command went out and the first one heard after its ACK bracket the moment it
was decided. The thresholds are the measured ones in `REAL_BOOT` (docs/fidelity.md, "Boot timeline").
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

import pytest

from simvehicle.autopilot.ardupilot import ArduPilotAutopilot
from simvehicle.autopilot.px4 import Px4Autopilot
from skybid.testing import launch_world
from tests.fidelity.mav import MavClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

ATTITUDE, LOCAL_POSITION_NED, HOME_POSITION = 30, 32, 242
ARM, SET_MODE, SET_INTERVAL = 400, 176, 511
ACCEPTED = 0
CLOCK_S = 0.05  # a message with no time_boot_ms is stamped with the clock heard before it (50 Hz ATTITUDE)


@dataclass(frozen=True)
class Try:
    before_s: float  # newest vehicle time heard before the command went out
    after_s: float  # first vehicle time heard after its ACK
    result: int


class BootWatch:
    """A client that keeps the vehicle's clock (``time_boot_ms``) and notes when messages first appear."""

    def __init__(self, url: str, sysid: int) -> None:
        self.c = MavClient(url, target_system=sysid)
        self.now_s = -1.0
        self.first_s: dict[str, float] = {}

    def _take(self, m: Any) -> None:
        stamp = getattr(m, "time_boot_ms", None)
        if isinstance(stamp, int):
            self.now_s = max(self.now_s, stamp / 1000.0)
        self.first_s.setdefault(m.get_type(), self.now_s)

    def until_clock(self, timeout_s: float = 30.0) -> None:
        """Ask for a 50 Hz ATTITUDE (the clock), repeated until the vehicle is up and streams it."""
        for _ in range(int(timeout_s / 0.2)):
            self.c.mav.command_long_send(self.c.target_system, 1, SET_INTERVAL, 0, ATTITUDE, 20000, 0, 0, 0, 0, 0)
            m = self.c.recv_one(0.2)
            if m is not None:
                self._take(m)
            if "ATTITUDE" in self.first_s:
                return
        raise AssertionError("the vehicle never streamed ATTITUDE")

    def tick(self) -> None:
        """Wait for the next clock message (and note everything on the way)."""
        while (m := self.c.recv_one(5.0)) is not None:
            self._take(m)
            if m.get_type() == "ATTITUDE":
                return
        raise AssertionError("the vehicle went quiet")

    def command(self, command: int, *params: float) -> Try:
        before = self.now_s
        p = [*params, *([0.0] * (7 - len(params)))]
        self.c.mav.command_long_send(self.c.target_system, 1, command, 0, *p)
        result: int | None = None
        while result is None:
            m = self.c.recv_one(5.0)
            assert m is not None, f"no COMMAND_ACK for {command}"
            self._take(m)
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                result = m.result
        self.tick()
        return Try(before, self.now_s, result)

    def arm_tries_until_accepted(self, limit_s: float) -> list[Try]:
        tries: list[Try] = []
        while self.now_s < limit_s:
            t = self.command(ARM, 1)
            tries.append(t)
            if t.result == ACCEPTED:
                break
        return tries


def _refused_before_accepted_after(tries: list[Try], threshold_s: float) -> None:
    refused = [t for t in tries if t.result != ACCEPTED]
    accepted = [t for t in tries if t.result == ACCEPTED]
    assert refused and accepted, tries
    assert all(t.before_s < threshold_s for t in refused), (threshold_s, refused)
    assert accepted[0].after_s >= threshold_s, (threshold_s, accepted[0])


async def _watch(flavor: str, body: Any) -> None:
    async with launch_world(1, flavor, "max", extra_args=["--boot-timeline", "real", "--wait-for-clients"]) as world:
        ep = world.vehicles[0]

        def go() -> None:
            w = BootWatch(ep.pymavlink_url, ep.sysid)
            try:
                body(w)
            finally:
                w.c.close()

        await asyncio.to_thread(go)


def test_ardupilot_real_boot_refuses_arming_until_ready_and_guided_arming_until_position() -> None:
    boot = ArduPilotAutopilot.REAL_BOOT

    def body(w: BootWatch) -> None:
        w.until_clock()
        assert w.first_s["ATTITUDE"] >= boot.link_s  # silent before the link is up
        # STABILIZE: refused until the arming checks pass (~23 s), then accepted; disarm again.
        _refused_before_accepted_after(w.arm_tries_until_accepted(boot.armable_s + 5), boot.armable_s)
        assert w.command(ARM, 0).result == ACCEPTED
        assert w.now_s < boot.position_s, "the boot went past position while arming in STABILIZE"
        # GUIDED is accepted disarmed without a position (as on the real one); arming in it waits for one.
        assert w.command(SET_MODE, 1, 4).result == ACCEPTED
        guided = w.arm_tries_until_accepted(boot.position_s + 5)
        _refused_before_accepted_after(guided, boot.position_s)
        # HOME_POSITION from the EKF origin (~20 s) on, LOCAL_POSITION_NED from position on.
        assert boot.origin_s - CLOCK_S <= w.first_s["HOME_POSITION"] < boot.armable_s
        w.c.mav.command_long_send(w.c.target_system, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 100000, 0, 0, 0, 0, 0)
        for _ in range(20):
            w.tick()
        assert w.first_s["LOCAL_POSITION_NED"] >= boot.position_s - CLOCK_S

    asyncio.run(_watch("ardupilot", body))


def test_px4_real_boot_refuses_arming_until_ready() -> None:
    boot = Px4Autopilot.REAL_BOOT

    def body(w: BootWatch) -> None:
        w.until_clock()
        assert w.first_s["ATTITUDE"] >= boot.link_s
        _refused_before_accepted_after(w.arm_tries_until_accepted(boot.armable_s + 5), boot.armable_s)

    asyncio.run(_watch("px4", body))


def test_fast_boot_is_the_default() -> None:
    """Without the option the vehicle talks at once and is ready after the flavour's pre-arm delay (PX4 2 s)."""
    async def run() -> None:
        async with launch_world(1, "px4", "max", extra_args=["--wait-for-clients"]) as world:
            ep = world.vehicles[0]

            def go() -> None:
                w = BootWatch(ep.pymavlink_url, ep.sysid)
                try:
                    w.until_clock()
                    _refused_before_accepted_after(w.arm_tries_until_accepted(10.0), Px4Autopilot.DEFAULT_PREARM_S)
                finally:
                    w.c.close()

            await asyncio.to_thread(go)

    asyncio.run(run())
