"""`skybid onboard --dry-run` reports readiness against both simulated flavours and never arms."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys

import pytest
import zenoh

from onboard.gossip.zenoh_config import loopback_config, to_zenoh
from skybid.testing import launch_world

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def _report(stdout: str) -> dict[str, object]:
    out: dict[str, object] = {}
    for line in stdout.splitlines():
        if line.startswith("event=dry_run "):
            key, _, value = line[len("event=dry_run "):].partition("=")
            out[key] = json.loads(value)
    return out


async def _dry_run(*args: str) -> tuple[int, dict[str, object], str]:
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "bridge.cli", "onboard", *args,
                                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 150)
    assert proc.returncode is not None
    return proc.returncode, _report(out.decode()), err.decode()


@pytest.mark.parametrize(("flavor", "guided"), [("px4", "OFFBOARD"), ("ardupilot", "GUIDED")])
async def test_dry_run_reports_readiness_without_arming(flavor: str, guided: str) -> None:
    async with launch_world(1, flavor, "4", extra_args=["--prearm-delay", "2"]) as world:
        v = world.vehicles[0]
        code, report, err = await _dry_run("--vehicle", v.mavsdk_url, "--id", "1", "--dry-run", "--no-fleet")
        assert code == 0, (report, err)
        assert report["flavor"] == flavor and report["sysid"] == 1 and report["ready"] is True
        assert report["autopilot"] == (12 if flavor == "px4" else 3)
        assert guided in report["modes_available"]  # type: ignore[operator]
        assert all(report["streams"].values())  # type: ignore[union-attr]
        assert report["armed"] is False
        assert "Arming" not in world.log() and "Armed" not in world.log()


async def test_dry_run_needs_the_fleet_unless_told_otherwise() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    async with launch_world(1, "px4", "4") as world:
        url = world.vehicles[0].mavsdk_url
        code, report, _ = await _dry_run("--vehicle", url, "--id", "1", "--dry-run", "--zenoh-connect", str(port),
                                         "--mission", "dry")
        assert code == 1 and report["peers_seen"] == []
        # A peer of mission "dry" (drone 7) is alive: now the fleet is reachable.
        session = zenoh.open(to_zenoh(loopback_config(listen_port=port)))
        try:
            token = session.liveliness().declare_token("skybid/dry/7/alive")
            code, report, _ = await _dry_run("--vehicle", url, "--id", "1", "--dry-run", "--zenoh-connect",
                                             str(port), "--mission", "dry")
            token.undeclare()
        finally:
            session.close()
        assert code == 0 and report["peers_seen"] == ["7"]


async def test_bad_url_is_a_clear_error() -> None:
    code, _, err = await _dry_run("--vehicle", "carrier-pigeon://x", "--id", "1", "--dry-run", "--no-fleet")
    assert code == 2 and "carrier-pigeon" in err
