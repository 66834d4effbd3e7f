"""`skybid run --secure` under attack: real onboard and bridge processes with `--fleet`, a simulated world with
MAVLink signing, and adversaries in this process: peers without a fleet certificate (TLS without one, plain
TCP, a certificate of another CA named drone1) dialling every drone, and an authenticated ground station
replaying the drones' own gossip under their keys, sending garbage under them, and sending unsigned, wrongly
signed and tampered MAVLink to a vehicle. The mission completes with the assignment the centralised allocator gives."""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from bridge.launcher import RunRequest, run
from bridge.provision import issue_outside, provision
from onboard.allocation.auction import EpochInputs, centralised_replay
from onboard.gossip import bus
from onboard.gossip.bus import MavTopic
from onboard.gossip.zenoh_config import loopback_config, to_zenoh
from onboard.gossip.zenoh_tls import secure_loopback_config
from onboard.mission.plan import gossip_mission
from skybid.keystore import Fleet, load_fleet
from skybid.mavcodec import MavCodec, SigningConfig, signing_timestamp
from skybid.scenario_files import load_scenario

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SMALL = """
name = "secure-small"
seed = 3
[[drones]]
id = 1
base = [0.0, -2.0, 0.0]
[[drones]]
id = 2
base = [0.0, 2.0, 0.0]
[mission]
takeoff_alt_m = 5.0
waypoints = [{ id = 1, position = [8.0, -4.0, 5.0] }, { id = 2, position = [8.0, 4.0, 5.0] }]
"""

MAV_CMD_COMPONENT_ARM_DISARM = 400


class Attack:
    """The adversaries, on a thread of their own until `stop`; what they saw for the assertions."""

    def __init__(self, fleet: Fleet, mission: str, ports: list[int], foreign: Fleet, stranger: Path) -> None:
        self.fleet, self.mission, self.ports, self.foreign = fleet, mission, ports, foreign
        self.stranger = stranger  # a certificate of the fleet's CA for drone9, not a member
        self.stop = threading.Event()
        self.captured: list[tuple[str, bytes]] = []
        self.outsiders_linked: list[str] = []
        self.forger_linked = False
        self.stranger_linked_to: set[str] = set()  # the certificate names of the nodes it held a link with
        self.sent = 0
        self.thread = threading.Thread(target=self._run, name="attack", daemon=True)

    def _outsiders(self) -> list[dict[str, Any]]:
        no_cert = secure_loopback_config(self.foreign, "drone1", connect=self.ports)
        tls = no_cert["transport"]["link"]["tls"]
        for k in ("listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"):
            tls.pop(k)
        tls["root_ca_certificate"] = str(self.fleet.ca_cert)
        no_cert["listen"]["endpoints"] = []
        return [no_cert, loopback_config(connect=self.ports),
                secure_loopback_config(self.foreign, "drone1", connect=self.ports)]

    def _stranger(self) -> dict[str, Any]:
        cfg = secure_loopback_config(self.fleet, "ground-bridge", connect=self.ports)
        tls = cfg["transport"]["link"]["tls"]
        for side in ("listen", "connect"):
            tls[f"{side}_certificate"] = str(self.stranger / "cert.pem")
            tls[f"{side}_private_key"] = str(self.stranger / "key.pem")
        return cfg

    def _run(self) -> None:
        sessions = [zenoh.open(to_zenoh(c)) for c in self._outsiders()]
        stranger = zenoh.open(to_zenoh(self._stranger()))
        forger = zenoh.open(to_zenoh(secure_loopback_config(self.fleet, "ground-bridge", connect=self.ports)))
        lock = threading.Lock()

        def capture(sample: zenoh.Sample) -> None:
            with lock:
                if len(self.captured) < 2000:
                    self.captured.append((str(sample.key_expr), sample.payload.to_bytes()))

        forger.declare_subscriber(bus.mission_pattern(self.mission), capture, allowed_origin=zenoh.Locality.REMOTE)
        forger.declare_subscriber(bus.mav_pattern(self.mission, MavTopic.UP), capture,
                                  allowed_origin=zenoh.Locality.REMOTE)
        intruder = MavCodec(255, 190)  # unsigned: what anyone without the vehicle's key can send
        guesser = MavCodec(254, 190, SigningConfig(os.urandom(32), initial_timestamp=signing_timestamp(time.time())))
        disarm = [c.encode(c.mav.command_long_encode(1, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
                  for c in (intruder, guesser)]  # a forced disarm, unsigned and signed with a wrong key
        try:
            while not self.stop.wait(0.1):  # the attack's pace (10 Hz), not a synchronisation
                with lock:
                    seen = list(self.captured[-8:])
                for s in [*sessions, stranger]:
                    for d in (1, 2):
                        s.put(bus.key(self.mission, d, bus.Topic.STATE), os.urandom(64))
                self.stranger_linked_to |= {str(link.auth_identifier) for link in stranger.info.links()}
                for key, payload in seen:  # the drones' own samples, replayed under their own keys
                    forger.put(key, payload)
                    if "/@mav/up" in key and len(payload) > 20:  # a signed vehicle frame, tampered, sent down
                        tampered = bytearray(payload)
                        tampered[12] ^= 0xFF
                        forger.put(bus.mav_key(self.mission, 1, MavTopic.DOWN), bytes(tampered))
                for d in (1, 2):
                    forger.put(bus.key(self.mission, d, bus.Topic.EPOCH), os.urandom(200))
                for frame in disarm:
                    forger.put(bus.mav_key(self.mission, 1, MavTopic.DOWN), frame)
                self.sent += 1
                self.forger_linked = self.forger_linked or bool(forger.info.peers_zid())
            self.outsiders_linked = [str(z) for s in sessions for z in s.info.peers_zid()]
        finally:
            for s in [*sessions, stranger, forger]:
                s.close()  # type: ignore[no-untyped-call]


async def test_secure_run_under_attack_completes_with_the_centralised_assignment(tmp_path: Path) -> None:
    scenario_file = tmp_path / "small.toml"
    scenario_file.write_text(SMALL)
    out = tmp_path / "run"
    task = asyncio.create_task(run(RunRequest(str(scenario_file), out_dir=out, quiet=True, secure=True,
                                              bridge=True, idle_timeout_s=0.1)))  # end when done
    async with asyncio.timeout(60):
        while not (out / "mesh.json").exists() and not task.done():
            await asyncio.sleep(0.05)  # waiting for the launcher's file, bounded above
    mesh = json.loads((out / "mesh.json").read_text())
    fleet = load_fleet(mesh["fleet"])
    stranger = issue_outside(fleet.root, "drone9", tmp_path / "stranger")
    attack = Attack(fleet, mesh["mission"], mesh["zenoh_connect"], provision(tmp_path / "foreign", [1, 2], []),
                    stranger)
    attack.thread.start()
    try:
        result = await task
    finally:
        attack.stop.set()
        await asyncio.to_thread(attack.thread.join, 20)
    assert result["completed"], result
    print(f"wall {result['wall_time_s']} s, sim {result['sim_time_s']} s, attack rounds {attack.sent}")
    assert attack.sent > 20, "the attack did not run during the mission"
    assert attack.forger_linked and any("@mav/up" in k for k, _ in attack.captured)  # it was in the mesh ...
    assert attack.outsiders_linked == []  # ... the outsiders never were
    # The stranger (the fleet's CA, not a member) got links, on which nothing passed: each drone it reached
    # counted and logged it.
    reached = sorted(int(cn[5:]) for cn in attack.stranger_linked_to if cn.startswith("drone"))
    assert reached, attack.stranger_linked_to
    for d in reached:
        doc = json.loads((out / f"drone{d}" / "onboard.json").read_text())["consensus"]
        assert doc["refused_links"] >= 1, (d, doc)
        assert "refused a link" in (out / f"drone{d}" / "onboard.log").read_text()
    assert result["consensus"]["refused_links"] >= len(reached)
    # Same assignment as the centralised allocator, on every drone, in the one epoch there was.
    m = gossip_mission(load_scenario(str(scenario_file)), mesh["mission"])
    expected = centralised_replay(EpochInputs(0, m.instance, m.config)).assignment_hash
    events = [json.loads(line) for d in (1, 2)
              for line in (out / f"drone{d}" / "events.jsonl").read_text().splitlines()]
    hashes = {(e["drone"], e["epoch"]): e["hash"] for e in events if e.get("event") == "assignment"}
    assert hashes == {(1, 0): expected, (2, 0): expected}
    # Nothing forged reached a decoder (the ACL dropped it first); the vehicle dropped the ground's MAVLink.
    assert result["consensus"]["malformed"] == 0 and result["consensus"]["disagreed_epochs"] == []
    vehicle1 = result["mavlink"]["1"]
    assert vehicle1["unsigned"] >= 1 and vehicle1["bad_signature"] >= 1, vehicle1
    assert fleet.root == (out / "fleet").resolve() and fleet.ca_key.stat().st_mode & 0o077 == 0


REQUEST_AUTOPILOT_CAPABILITIES = 520


async def test_vehicle_with_the_keystores_key_refuses_replayed_and_tampered_frames(tmp_path: Path) -> None:
    """Signing on with the key `skybid fleet provision` made: a signed command is answered; the same frame
    replayed, and a copy with one payload byte changed, are refused and counted by the vehicle."""
    from skybid.signing import load_key
    from skybid.testing import launch_world
    from tests.integration.mavclient import UdpClient

    fleet = provision(tmp_path / "ks", [1], [])
    key_file = fleet.vehicle_key(1)
    events = tmp_path / "events.jsonl"
    args = ["--signing-key", f"1={key_file}", "--require-signing", "--events-file", str(events)]
    async with launch_world(1, "px4", "4", extra_args=args) as world:
        hp = world.vehicles[0].host_port
        async with UdpClient(hp, 247, 190, SigningConfig(load_key(key_file),
                                                         initial_timestamp=signing_timestamp(1.8e9))) as gcs:
            assert (await gcs.recv_type("HEARTBEAT", 5)).get_signed()
            frame = gcs.codec.encode(gcs.mav.command_long_encode(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1,
                                                                 0, 0, 0, 0, 0, 0))
            gcs.send_raw(frame)
            await gcs.recv_type("COMMAND_ACK", 5, command=REQUEST_AUTOPILOT_CAPABILITIES)
            tampered = _tampered(frame)
            for _ in range(3):
                gcs.send_raw(frame)  # replayed: same stream, same timestamp
                gcs.send_raw(bytes(tampered))
            # A fresh signed frame after them is still answered (the link was not wedged by the attack).
            gcs.send(gcs.mav.command_long_encode(1, 1, REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0))
            await gcs.recv_type("COMMAND_ACK", 5, command=REQUEST_AUTOPILOT_CAPABILITIES)
    docs = [json.loads(line) for line in events.read_text().splitlines()]
    counters = [d for d in docs if d["event"] == "mavlink"][-1]["vehicles"]["1"]
    assert counters["bad_signature"] >= 6, counters  # three replays and three tampered copies
    assert counters["bad_crc"] == 0  # the tampered copies had a valid CRC: the signature caught them


def _tampered(frame: bytes) -> bytes:
    """``frame`` (a signed COMMAND_LONG) with one payload byte changed and its CRC recomputed, keeping the original
    signature: what an attacker on the link can make without the key."""
    from pymavlink.generator.mavcrc import x25crc

    n = frame[1]
    body = bytearray(frame[:10 + n])
    body[10] ^= 0x01  # param1's lowest byte
    crc = x25crc(bytes(body[1:]))
    crc.accumulate(bytes([152]))  # COMMAND_LONG's CRC_EXTRA
    return bytes(body) + crc.crc.to_bytes(2, "little") + frame[12 + n:]
