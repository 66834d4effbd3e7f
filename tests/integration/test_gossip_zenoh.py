"""Gossip over real zenoh: one process per drone on loopback (peer mode, multicast off, free ports).

Every fleet test checks that all drones hold the same epoch record and assignment hash, equal to
``centralised_replay`` of that record's inputs, and that every process exits by itself, with code 0, when
asked to stop. Waits are on conditions with timeouts (the processes' JSON events), never on sleeps.
"""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.allocation.auction import centralised_replay
from onboard.allocation.epoch import AllocatorConfig, AllocatorKind, EpochInputs, reallocation_inputs
from onboard.allocation.instance import Instance, instance_document, random_instance
from onboard.cli.allocate_fleet import Fleet, launch_fleet
from onboard.gossip import bus
from onboard.gossip.bus import EpochReason, EpochRecord, Topic
from onboard.gossip.membership import Mission
from onboard.gossip.timers import GossipConfig
from onboard.gossip.zenoh_bus import BusError, FaultConfig, open_bus
from onboard.gossip.zenoh_config import (
    ZenohConfigError,
    client_config,
    lan_peer_config,
    load_config,
    loopback_config,
    router_config,
    to_zenoh,
    with_usrpwd,
)

integration = pytest.mark.integration
TIMEOUT_S = 90.0


def write_instance(inst: Instance, path: Path) -> Path:
    path.write_text(json.dumps(instance_document(inst)))
    return path


def record_of(event: dict[str, Any]) -> EpochRecord:
    record = bus.decode(bytes.fromhex(event["record"]))
    assert isinstance(record, EpochRecord)
    return record


def check_agreed(agreed: dict[int, dict[str, Any]]) -> EpochRecord:
    """Identical record and hash everywhere, equal to the centralised replay of the record's inputs."""
    events = list(agreed.values())
    assert len({e["record"] for e in events}) == 1
    assert len({e["hash"] for e in events}) == 1
    assert not any(e["fallback"] for e in events)
    record = record_of(events[0])
    reference = centralised_replay(record.inputs)
    assert events[0]["hash"] == reference.assignment_hash
    assert {int(k): tuple(v) for k, v in events[0]["output"]["assignment"].items()} == reference.assignment.as_dict()
    return record


async def stop_cleanly(fleet: Fleet) -> dict[int, dict[str, Any]]:
    stats = await fleet.stop_all(timeout_s=15.0)  # raises unless every process exited by itself with 0
    for d, w in fleet.workers.items():
        if not w.killed:
            assert w.process.returncode == 0, d
            assert stats[d].get("event") == "stats", w.log_tail()
    return stats


# ----------------------------------------------------------------------------------------------------
# Agreement at 0 / 20 / 50 % loss
# ----------------------------------------------------------------------------------------------------

CASES = [
    pytest.param(2, 8, 0.0, 0, "auction", id="2x8-0%"),
    pytest.param(2, 8, 0.2, 1, "auction", id="2x8-20%"),
    pytest.param(2, 8, 0.5, 2, "auction", id="2x8-50%"),
    pytest.param(3, 10, 0.0, 0, "auction", id="3x10-0%"),
    pytest.param(3, 10, 0.2, 1, "auction", id="3x10-20%"),
    pytest.param(3, 10, 0.5, 2, "auction", id="3x10-50%"),
    pytest.param(3, 10, 0.2, 3, "chaos-bid", id="3x10-20%-chaos-bid"),
    pytest.param(10, 100, 0.0, 0, "auction", id="10x100-0%"),
    pytest.param(3, 10, 0.5, 4, "auction", id="3x10-50%-seed4", marks=pytest.mark.slow),
    pytest.param(3, 10, 0.5, 5, "chaos-bid", id="3x10-50%-chaos-bid", marks=pytest.mark.slow),
    pytest.param(10, 100, 0.2, 1, "auction", id="10x100-20%", marks=pytest.mark.slow),
    pytest.param(10, 100, 0.5, 2, "auction", id="10x100-50%", marks=pytest.mark.slow),
]


@integration
@pytest.mark.timeout(300)
@pytest.mark.parametrize(("n", "m", "loss", "seed", "rule"), CASES)
async def test_fleet_agrees_on_the_centralised_replay(
    tmp_path: Path, n: int, m: int, loss: float, seed: int, rule: str
) -> None:
    inst = random_instance(np.random.default_rng(seed), n, m)
    path = write_instance(inst, tmp_path / "instance.json")
    ids = [d.drone_id for d in inst.drones]
    extra = ["--loss", str(loss), "--seed", str(seed)]
    async with launch_fleet(path, ids, rule=rule, extra_args=extra) as fleet:
        agreed = await fleet.wait_agreed(ids, TIMEOUT_S, epoch=0)
        record = check_agreed(agreed)
        assert record.epoch == 0 and record.reason is EpochReason.START
        config = AllocatorConfig.for_kind(AllocatorKind(rule))
        assert agreed[ids[0]]["hash"] == centralised_replay(EpochInputs(0, inst, config)).assignment_hash
        stats = await stop_cleanly(fleet)
    if loss > 0:
        assert all(s["injected_drops"] > 0 for s in stats.values())
    assert all(s["malformed"] == 0 and s["rejected"] == 0 for s in stats.values())


@integration
@pytest.mark.timeout(180)
async def test_injected_latency_and_jitter_reorder_messages_but_not_the_result(tmp_path: Path) -> None:
    inst = random_instance(np.random.default_rng(20), 3, 10)
    path = write_instance(inst, tmp_path / "instance.json")
    extra = ["--loss", "0.2", "--latency-ms", "3", "--jitter-ms", "2.5", "--seed", "9"]
    async with launch_fleet(path, [1, 2, 3], extra_args=extra) as fleet:
        agreed = await fleet.wait_agreed([1, 2, 3], TIMEOUT_S, epoch=0)
        check_agreed(agreed)
        assert agreed[1]["hash"] == centralised_replay(inst).assignment_hash
        await stop_cleanly(fleet)


# ----------------------------------------------------------------------------------------------------
# Membership: a killed drone, a late joiner
# ----------------------------------------------------------------------------------------------------


async def _kill_and_reauction(tmp_path: Path, loss: float) -> None:
    inst = random_instance(np.random.default_rng(21), 3, 10)
    path = write_instance(inst, tmp_path / "instance.json")
    async with launch_fleet(path, [1, 2, 3], extra_args=["--loss", str(loss), "--seed", "3"]) as fleet:
        first = check_agreed(await fleet.wait_agreed([1, 2, 3], TIMEOUT_S, epoch=0))
        before = centralised_replay(first.inputs).assignment
        orphans = before.route_of(2)
        assert orphans
        fleet.kill(2)
        agreed = await fleet.wait_agreed([1, 3], TIMEOUT_S, members=[1, 3])
        record = check_agreed(agreed)
        assert record.epoch == 1 and record.reason is EpochReason.MEMBERSHIP
        routes = {int(k): v for k, v in agreed[1]["output"]["assignment"].items()}
        assert set(routes) == {1, 3}
        assert set(orphans) <= set(routes[1]) | set(routes[3])
        assert sorted(routes[1] + routes[3]) == sorted(w.waypoint_id for w in inst.waypoints)
        survivors = tuple(d for d in inst.drones if d.drone_id != 2)
        expected = reallocation_inputs(Instance(survivors, inst.waypoints), before, epoch=1)
        assert record.inputs == expected
        await stop_cleanly(fleet)
    assert fleet.workers[2].process.returncode == -9


@integration
@pytest.mark.timeout(180)
async def test_killing_a_drone_reauctions_its_waypoints(tmp_path: Path) -> None:
    await _kill_and_reauction(tmp_path, loss=0.0)


@integration
@pytest.mark.timeout(180)
async def test_killing_a_drone_reauctions_its_waypoints_under_loss(tmp_path: Path) -> None:
    # Issue #4: both survivors propose epoch 1 (records differing only in the proposer); under loss their
    # hashes agreed before the records crossed, and the agreement kept naming the superseded record.
    await _kill_and_reauction(tmp_path, loss=0.2)


@integration
@pytest.mark.timeout(180)
async def test_a_late_joiner_converges_via_the_snapshot_queryable(tmp_path: Path) -> None:
    inst = random_instance(np.random.default_rng(22), 3, 9)
    path = write_instance(inst, tmp_path / "instance.json")
    async with launch_fleet(path, [], extra_args=["--join-timeout", "1.5"]) as fleet:
        await fleet.spawn(1)
        await fleet.spawn(2)
        # Drone 3 is a mission member that never showed up: after the join timeout 1 and 2 go on alone.
        check_agreed(await fleet.wait_agreed([1, 2], TIMEOUT_S, members=[1, 2]))
        await fleet.spawn(3)
        ready = await fleet.wait_event([3], "ready", TIMEOUT_S)
        assert ready[3]["snapshot_replies"] == 2  # both snapshots fetched before its token appeared
        assert ready[3]["epoch"] >= 1  # it started from the running epoch's record, not the mission's epoch 0
        agreed = await fleet.wait_agreed([1, 2, 3], TIMEOUT_S, members=[1, 2, 3])
        record = check_agreed(agreed)
        assert record.epoch == 2 and record.reason is EpochReason.MEMBERSHIP
        assert agreed[3]["snapshots_merged"] == 2
        await stop_cleanly(fleet)


# ----------------------------------------------------------------------------------------------------
# Hostile traffic
# ----------------------------------------------------------------------------------------------------


@integration
@pytest.mark.timeout(180)
async def test_malformed_payloads_are_counted_and_do_not_disturb_agreement(tmp_path: Path) -> None:
    inst = random_instance(np.random.default_rng(23), 3, 12)
    path = write_instance(inst, tmp_path / "instance.json")
    ids = [1, 2, 3]
    async with launch_fleet(path, ids, extra_args=["--wait-go"]) as fleet:
        await fleet.wait_event(ids, "mesh", TIMEOUT_S)
        m = fleet.mission
        good = bus.encode(bus.Progress(2))
        garbage = [
            (bus.key(m, 1, Topic.STATE), b""),
            (bus.key(m, 1, Topic.STATE), b"\xc1\x00garbage"),
            (bus.key(m, 2, Topic.STATE), bytes([0x93, 0x03, 0x01, 0x00])),  # schema version 3
            (bus.key(m, 3, Topic.EPOCH), bytes(range(256))),
            (bus.key(m, 3, Topic.PROGRESS), good),  # drone 2's progress on drone 3's key
            (bus.key(m, 1, Topic.TASKS), good),  # a progress on the tasks topic
            (f"skybid/{m}/01/state", good),  # not a canonical drone id
            (f"skybid/{m}/1/bids", good),  # unknown topic
        ]
        session = fleet.session

        def flood() -> None:
            for key_expr, payload in garbage:
                session.put(key_expr, payload)

        await asyncio.to_thread(flood)
        for d in ids:
            fleet.send(d, "go")
        for _ in range(5):  # and more while the auction runs
            await asyncio.to_thread(flood)
        check_agreed(await fleet.wait_agreed(ids, TIMEOUT_S, epoch=0))
        stats = await stop_cleanly(fleet)
    for d in ids:
        assert stats[d]["malformed"] >= len(garbage) - 1, stats[d]  # at least the ones not sent on its own keys
        assert stats[d]["gossip_epochs"] == 1


# ----------------------------------------------------------------------------------------------------
# skybid allocate
# ----------------------------------------------------------------------------------------------------


async def _skybid(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "bridge.cli",
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(120):
        out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


@integration
@pytest.mark.timeout(180)
@pytest.mark.parametrize("rule", ["auction", "chaos-bid"])
async def test_skybid_allocate_prints_the_same_assignment_over_zenoh(tmp_path: Path, rule: str) -> None:
    inst = random_instance(np.random.default_rng(24), 3, 8)
    path = str(write_instance(inst, tmp_path / "instance.json"))
    code, out, err = await _skybid("allocate", path, "--rule", rule)
    assert code == 0 and err == ""
    central = json.loads(out)
    code, out, err = await _skybid("allocate", path, "--rule", rule, "--over-zenoh", "--loss", "0.2")
    assert code == 0, err
    assert err == ""
    zen = json.loads(out)
    assert zen["assignment"] == central["assignment"]
    assert zen["assignment_hash"] == central["assignment_hash"]
    assert zen["makespan_s"] == central["makespan_s"] and zen["route_length_m"] == central["route_length_m"]
    assert zen["over_zenoh"]["drones"] == 3 and zen["over_zenoh"]["epoch"] == 0


@pytest.mark.parametrize(
    ("content", "extra", "message"),
    [
        (None, [], "cannot read"),
        ("{", [], "invalid JSON"),
        ('{"drones": []}', [], "input: missing required key"),
        (
            json.dumps(
                {
                    "drones": [{"id": -1, "position": [0, 0, 0], "base": [0, 0, 0]}],
                    "waypoints": [{"id": 1, "position": [1, 0, 0]}],
                    "speed_m_s": 1,
                }
            ),
            ["--over-zenoh"],
            "drone id -1 cannot be used over zenoh",
        ),
    ],
)
def test_skybid_allocate_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None, extra: list[str], message: str
) -> None:
    from bridge.cli import main

    path = tmp_path / "instance.json"
    if content is not None:
        path.write_text(content)
    assert main(["allocate", str(path), *extra]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("skybid allocate: error: ") and message in lines[0], lines


def test_skybid_allocate_help_and_central_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bridge.cli import main

    with pytest.raises(SystemExit) as info:
        main(["allocate", "--help"])
    assert info.value.code == 0
    assert "--over-zenoh" in capsys.readouterr().out
    inst = random_instance(np.random.default_rng(25), 2, 5)
    path = write_instance(inst, tmp_path / "instance.json")
    assert main(["allocate", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["assignment_hash"] == centralised_replay(inst).assignment_hash


# ----------------------------------------------------------------------------------------------------
# The adapter in this process: lockstep hook, open/close, configs
# ----------------------------------------------------------------------------------------------------


@integration
@pytest.mark.timeout(60)
async def test_wait_agreed_hook_and_bounded_hold() -> None:
    inst = random_instance(np.random.default_rng(26), 2, 4)
    mission = Mission("hook-test", inst)
    solo = Mission("hook-solo", random_instance(np.random.default_rng(26), 1, 4))
    cfg = loopback_config()
    async with open_bus(solo, 1, cfg, autostart=False) as zbus:
        assert not zbus.deciding and zbus.agreement is None
        zbus.start()
        agreement = await zbus.wait_agreed(5.0)
        assert agreement is not None and not zbus.deciding
        assert agreement.result.assignment == centralised_replay(solo.instance).assignment
    # Drone 2 never comes: drone 1 holds (deciding) and the bounded wait returns None.
    gossip = GossipConfig(join_timeout_s=30.0)
    async with open_bus(mission, 1, cfg, gossip=gossip) as zbus:
        assert zbus.deciding
        assert await zbus.wait_agreed(0.2) is None
        assert zbus.deciding


@integration
@pytest.mark.timeout(60)
async def test_an_allocation_never_stalls_the_event_loop() -> None:
    # One drone and 120 waypoints: the whole auction and its local search run in one go (a few hundred ms of
    # CPU). On the gossip worker the loop, where the flight loop answers the vehicle, keeps running meanwhile.
    solo = Mission("worker-solo", random_instance(np.random.default_rng(28), 1, 120))
    async with open_bus(solo, 1, loopback_config(), autostart=False) as zbus:
        ticks = 0

        async def flight_loop() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.001)
                ticks += 1

        flying = asyncio.create_task(flight_loop())
        zbus.start()
        assert zbus.agreement is None  # start() only queued the work
        agreement = await zbus.wait_agreed(30.0)
        flying.cancel()
    assert agreement is not None
    assert agreement.result.assignment == centralised_replay(solo.instance).assignment
    assert ticks >= 5, ticks


@integration
@pytest.mark.timeout(60)
async def test_open_failures_are_bus_errors_and_never_hang() -> None:
    inst = random_instance(np.random.default_rng(27), 1, 2)
    mission = Mission("open-test", inst)
    bad = loopback_config()
    bad["listen"]["endpoints"] = ["tcp/256.0.0.1:1"]  # not an address
    with pytest.raises(BusError, match=r"zenoh\.open"):
        async with open_bus(mission, 1, bad, open_timeout_s=10.0):
            pass
    with pytest.raises(ZenohConfigError):
        async with open_bus(mission, 1, {"mode": "peer", "scouting": {"multicast": {"enable": False}}}):
            pass


def test_config_builders_are_valid_zenoh_configs(tmp_path: Path) -> None:
    for cfg in (
        loopback_config(connect=[7447, "tcp/127.0.0.1:7448"], namespace="t1", adminspace=True),
        lan_peer_config(listen=["tcp/10.0.0.11:7447"], connect=["tcp/10.0.0.1:7447"]),
        router_config(),
        client_config(routers=["tcp/10.0.0.1:7447"]),
        with_usrpwd(lan_peer_config(), "drone1", "secret"),
    ):
        to_zenoh(cfg)
        assert cfg.get("scouting", {}).get("multicast", {}).get("enabled") is False
    peer = loopback_config(connect=[7447])
    assert peer["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert peer["transport"]["link"]["tx"]["lease"] == 1000
    with pytest.raises(ZenohConfigError, match="must listen"):
        lan_peer_config(listen=[])
    with pytest.raises(ZenohConfigError, match="PROTO/ADDRESS"):
        loopback_config(connect=["localhost:7447"])
    with pytest.raises(ZenohConfigError, match="at least one router"):
        client_config(routers=[])
    with pytest.raises(ZenohConfigError, match="invalid zenoh config"):
        to_zenoh({"mode": "peer", "scouting": {"multicast": {"enable": False}}})
    f = tmp_path / "drone.json5"
    f.write_text('{ mode: "peer", // json5 comment\n scouting: { multicast: { enabled: false } } }')
    load_config(f)
    with pytest.raises(ZenohConfigError, match="no such file"):
        load_config(tmp_path / "missing.json5")
    f.write_text("{ mode: 7 }")
    with pytest.raises(ZenohConfigError):
        load_config(f)
    with pytest.raises(ValueError, match="loss"):
        FaultConfig(loss=1.0)
    with pytest.raises(ValueError, match="jitter"):
        FaultConfig(latency_s=0.001, jitter_s=0.01)
