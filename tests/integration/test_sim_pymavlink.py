"""What MAVSDK does not cover, through pymavlink-level traffic against a real `skybid sim` process:
signing, malformed input and fuzzing on a port, several clients at once, ArduPilot's TCP stream and
streams-on-request, lockstep pacing and determinism, and command-line errors."""

from __future__ import annotations

import asyncio
import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skybid.mavcodec import MavCodec, SigningConfig, signing_timestamp
from skybid.signing import write_key
from skybid.testing import launch_world
from tests.integration.mavclient import UdpClient

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

ARM, TAKEOFF, SET_MODE, SET_INTERVAL = 400, 22, 176, 511
LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 32, 33


async def _take_off_px4(c: UdpClient, sysid: int, alt_m: float) -> None:
    await c.recv(lambda m: m.get_type() == "SYS_STATUS" and m.onboard_control_sensors_health & 0x10000000, 20)
    assert await c.command(sysid, ARM, 1) == 0
    home = await c.recv_type("HOME_POSITION", 10)
    assert await c.command(sysid, TAKEOFF, *([float("nan")] * 6), home.altitude / 1000 + alt_m) == 0
    await c.recv(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.relative_alt > (alt_m - 0.3) * 1000, 30)


async def test_signing_required_rejects_unsigned_and_wrong_key(tmp_path: Path) -> None:
    key = write_key(tmp_path / "v1.key")
    assert (tmp_path / "v1.key").stat().st_mode & 0o077 == 0, "key must be owner-only"
    args = ["--signing-key", str(tmp_path / "v1.key"), "--require-signing"]
    async with launch_world(1, "px4", "4", extra_args=args) as world:
        host_port = world.vehicles[0].host_port
        ts = signing_timestamp(1.8e9)
        async with UdpClient(host_port) as unsigned, \
                UdpClient(host_port, 246, 190, SigningConfig(bytes(32), initial_timestamp=ts)) as wrong, \
                UdpClient(host_port, 247, 190, SigningConfig(key, initial_timestamp=ts)) as right:
            # Telemetry is signed: a client with the right key verifies it.
            hb = await right.recv_type("HEARTBEAT", 5)
            assert hb.get_signed()
            for client in (unsigned, wrong):
                with pytest.raises(TimeoutError):
                    await client.command(1, 520, 1, timeout_s=1.0)  # REQUEST_AUTOPILOT_CAPABILITIES
            assert await right.command(1, 520, 1) == 0
    log = world.log()
    assert "bad frame(s) dropped" in log and " 0 bad frame(s)" not in log


async def test_garbage_truncated_bad_crc_and_fuzz_never_stop_the_world() -> None:
    async with launch_world(1, "px4", "4", extra_args=["--prearm-delay", "1"]) as world:
        async with UdpClient(world.vehicles[0].host_port) as c:
            await _take_off_px4(c, 1, 5.0)
            good = c.codec.encode(c.mav.command_long_encode(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0))
            rng = np.random.default_rng(7)
            for i in range(3000):
                kind = i % 5
                if kind == 0:
                    data = rng.bytes(int(rng.integers(1, 300)))
                elif kind == 1:
                    data = good[: int(rng.integers(1, len(good)))]
                elif kind == 2:
                    buf = bytearray(good)
                    buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
                    data = bytes(buf)
                elif kind == 3:
                    data = b"\xfd\xff" + rng.bytes(int(rng.integers(0, 600)))
                else:
                    data = rng.bytes(20) + good + rng.bytes(5)
                c.send_raw(data)
                if i % 200 == 0:
                    await asyncio.sleep(0)
            c.drain()
            # Still flying, still answering, still at altitude.
            assert await c.command(1, 520, 1) == 0
            pos = await c.recv_type("GLOBAL_POSITION_INT", 5)
            assert abs(pos.relative_alt / 1000 - 5.0) < 0.5
    assert world.process.returncode == 0, world.log()


async def test_several_clients_share_a_vehicle() -> None:
    async with launch_world(1, "px4", "4") as world:
        hp = world.vehicles[0].host_port
        async with UdpClient(hp, 245, 190) as a, UdpClient(hp, 246, 191) as b:
            await a.recv_type("HEARTBEAT", 5)
            await b.recv_type("HEARTBEAT", 5)
            # Each sender gets its own ACK (MAVSDK drops ACKs addressed to someone else).
            a.send(a.mav.command_long_encode(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = await a.recv_type("COMMAND_ACK", 3, command=520)
            assert (ack.target_system, ack.target_component) == (245, 190)
            b.send(b.mav.command_long_encode(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0))
            ack = await b.recv(lambda m: m.get_type() == "COMMAND_ACK" and m.target_system == 246, 3)
            assert ack.target_component == 191


async def test_ardupilot_tcp_boot_text_and_streams_on_request() -> None:
    async with launch_world(1, "ardupilot", "4", tcp=True, extra_args=["--prearm-delay", "4"]) as world:
        host, port = world.vehicles[0].tcp.rsplit(":", 1)
        reader, writer = await asyncio.open_connection(host, int(port))
        codec = MavCodec(245, 190)
        first = await asyncio.wait_for(reader.read(13), 5)
        assert first.startswith(b"Init Gyro"), first  # non-MAVLink bytes before MAVLink, as ArduPilot prints
        writer.write(codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 0, 3)))

        async def collect(seconds: float) -> list[str]:
            names: list[str] = []
            loop = asyncio.get_running_loop()
            end = loop.time() + seconds
            while (left := end - loop.time()) > 0:
                try:
                    data = await asyncio.wait_for(reader.read(4096), left)
                except TimeoutError:
                    break
                names += [m.get_type() for m in codec.receive_data(data)]
            return names

        unasked = set(await collect(1.0))
        assert "HEARTBEAT" in unasked
        assert not unasked & {"GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "LOCAL_POSITION_NED"}, unasked
        writer.write(codec.encode(codec.mav.command_long_encode(1, 1, SET_INTERVAL, 0, GLOBAL_POSITION_INT,
                                                                 100_000, 0, 0, 0, 0, 0)))
        names = await collect(1.0)
        assert "COMMAND_ACK" in names
        # 10 Hz of vehicle time at 4x: ~40 messages per wall second.
        assert 25 <= names.count("GLOBAL_POSITION_INT") <= 55, names.count("GLOBAL_POSITION_INT")
        writer.close()


async def _lockstep_flight(ticks: int) -> list[tuple[int, float, float, float]]:
    """A deterministic external controller: answers every LOCAL_POSITION_NED with a position setpoint."""
    samples: list[tuple[int, float, float, float]] = []
    async with launch_world(1, "px4", "max", extra_args=["--prearm-delay", "1", "--wait-for-clients"]) as world:
        async with UdpClient(world.vehicles[0].host_port, 1, 191) as c:
            c.send(c.mav.command_long_encode(1, 1, SET_INTERVAL, 0, LOCAL_POSITION_NED, 10_000, 0, 0, 0, 0, 0))
            armed = False
            async for m in c.messages():
                if m.get_type() != "LOCAL_POSITION_NED":
                    continue
                t = m.time_boot_ms
                if not armed and t >= 1500:
                    # Commands go out in answer to a given tick, so they act at the same vehicle time every run.
                    c.send(c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
                    c.send(c.mav.command_long_encode(1, 1, SET_MODE, 0, 129, 6, 0, 0, 0, 0, 0))
                    armed = True
                c.send(c.mav.set_position_target_local_ned_encode(t, 1, 1, 1, 0x9F8, 4.0, 3.0, -6.0,
                                                                   0, 0, 0, 0, 0, 0, 0.5, 0))
                if armed:
                    samples.append((t, m.x, m.y, m.z))
                if len(samples) >= ticks:
                    break
    return samples


async def test_lockstep_is_paced_by_setpoints_and_deterministic() -> None:
    loop = asyncio.get_running_loop()
    wall0 = loop.time()
    run1 = await _lockstep_flight(800)
    wall = loop.time() - wall0
    run2 = await _lockstep_flight(800)
    # Every 10 ms tick was answered: samples are consecutive ticks, none skipped.
    times = [s[0] for s in run1]
    assert all(b - a == 10 for a, b in itertools.pairwise(times)), "lockstep skipped ticks"
    assert run1 == run2, "same inputs in lockstep must give bit-identical trajectories"
    final = run1[-1]
    assert abs(final[1] - 4.0) < 0.5 and abs(final[2] - 3.0) < 0.5 and abs(final[3] + 6.0) < 0.5
    assert (times[-1] - times[0]) / 1000 > 7.9 and wall < 60


@pytest.mark.parametrize(("args", "needle"), [
    (["--vehicles", "abc"], "invalid int value"),
    (["--speed", "-3"], "speed must be positive"),
    (["--port", "70000"], "port out of range"),
    (["--flavor", "inav"], "flavours are px4 or ardupilot"),
    (["--scenario", "/nonexistent/world.toml"], "cannot read"),
    (["--vehicles", "2", "--flavor", "px4,px4,px4"], "lists 3 flavours for 2 vehicles"),
])
def test_bad_command_line_is_a_clear_error(args: list[str], needle: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "simvehicle", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert needle in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_scenario_file_names_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[drones]]\nid = 1\nbase = [0, 0]\n')
    proc = subprocess.run([sys.executable, "-m", "simvehicle", "--scenario", str(bad)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and str(bad) in proc.stderr and "base" in proc.stderr, proc.stderr
    bad.write_text('[world]\nwind = 3\n[[drones]]\nid = 1\n')
    proc = subprocess.run([sys.executable, "-m", "simvehicle", "--scenario", str(bad)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "world.wind: unknown key" in proc.stderr, proc.stderr
