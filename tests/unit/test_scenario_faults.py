"""The ``[faults]`` section of scenario files: strict validation, defaults, one clear error per problem."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from skybid.scenario import FailureKind, LinkFaults, ScenarioError
from skybid.scenario_files import load_scenario
from skybid.scenario_reader import scenario_from_dict

BASE: dict[str, Any] = {
    "seed": 5,
    "drones": [{"id": 1, "base": [0, 0, 0]}, {"id": 2, "base": [3, 0, 0]}, {"id": 3, "base": [6, 0, 0]}],
    "mission": {"waypoints": [{"id": 1, "position": [5, 5, 10]}]},
}


def with_faults(faults: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    d["faults"] = faults
    return d


def test_no_faults_section_means_no_faults() -> None:
    s = scenario_from_dict(copy.deepcopy(BASE))
    assert not s.faults.active
    assert s.faults.seed == 5  # the scenario's seed
    for name in ("paper-multi", "paper-battery", "fleet-10x100"):
        assert not load_scenario(name).faults.active


def test_full_section_is_read() -> None:
    s = scenario_from_dict(with_faults({
        "seed": 9,
        "gossip": {"loss": 0.2, "latency_ms": 4, "jitter_ms": 1},
        "partitions": [{"groups": [[1], [2, 3]], "start_s": 10, "heal_s": 20}],
        "links": [{"drones": [2], "loss": 0.05, "latency_ms": 30, "outages": [{"start_s": 12, "end_s": 15}]},
                  {"drones": [3], "loss": 0.01}],
        "failures": [{"drone": 3, "at_s": 14.5, "kind": "kill"}],
    }))
    f = s.faults
    assert f.active and f.seed == 9
    assert (f.gossip.loss_frac, f.gossip.latency_s, f.gossip.jitter_s) == (0.2, 0.004, 0.001)
    p = f.partitions[0]
    assert p.groups == ((1,), (2, 3)) and (p.start_s, p.heal_s) == (10.0, 20.0)
    assert p.separates(1, 2, 10.0) and not p.separates(2, 3, 15.0) and not p.separates(1, 2, 20.0)
    link = f.link_of(2)
    assert link is not None and link.loss_frac == 0.05 and link.latency_s == 0.03 and link.outages == ((12.0, 15.0),)
    assert f.link_of(1) is None and f.link_of(3) is not None
    failure = f.failure_of(3)
    assert failure is not None and failure.kind is FailureKind.KILL and failure.at_s == 14.5
    assert f.failure_of(1) is None


def test_bridge_crash_is_read_with_a_restart_by_default() -> None:
    f = scenario_from_dict(with_faults({"bridge": {"kill_at_s": 12.5}})).faults
    assert f.active and f.bridge is not None and f.bridge.kill_at_s == 12.5 and f.bridge.restart
    f = scenario_from_dict(with_faults({"bridge": {"kill_at_s": 3, "restart": False}})).faults
    assert f.bridge is not None and not f.bridge.restart


def test_links_without_drones_apply_to_every_drone() -> None:
    f = scenario_from_dict(with_faults({"links": [{"loss": 0.1}]})).faults
    assert [x.drone_id for x in f.links] == [1, 2, 3]


@pytest.mark.parametrize(("faults", "needle"), [
    ({"wind": 1}, "faults.wind: unknown key"),
    ([1], "faults: expected a table"),
    ({"gossip": {"loss": 1.0}}, "faults.gossip.loss: must be <= 0.9"),
    ({"gossip": {"loss": -0.1}}, "faults.gossip.loss: must be >= 0"),
    ({"gossip": {"loss": "lots"}}, "faults.gossip.loss: expected a number"),
    ({"gossip": {"latency_ms": 1, "jitter_ms": 2}}, "faults.gossip.jitter_ms: must be <= latency_ms"),
    ({"gossip": {"latency_ms": 5000}}, "faults.gossip.latency_ms: must be <= 2000"),
    ({"gossip": {"delay": 5}}, "faults.gossip.delay: unknown key"),
    ({"partitions": {"groups": [[1], [2, 3]]}}, "faults.partitions: expected an array of tables"),
    ({"partitions": [{"groups": [[1, 2, 3]], "start_s": 1, "heal_s": 2}]}, "faults.partitions[0].groups: expected two"),
    ({"partitions": [{"groups": [[1], [2, 9]], "start_s": 1, "heal_s": 2}]}, "no drone 9 in this scenario"),
    ({"partitions": [{"groups": [[1, 2], [2, 3]], "start_s": 1, "heal_s": 2}]}, "drone(s) [2] in more than one"),
    ({"partitions": [{"groups": [[1], [2]], "start_s": 1, "heal_s": 2}]}, "drone(s) [3] in no group"),
    ({"partitions": [{"groups": [[1], [2, 3]], "start_s": 5, "heal_s": 5}]}, "heal_s: must be after start_s"),
    ({"partitions": [{"groups": [[1], [2, 3]], "heal_s": 5}]}, "faults.partitions[0].start_s: missing"),
    ({"partitions": [{"groups": [[1], [2, 3]], "start_s": 1, "heal_s": 5},
                     {"groups": [[2], [1, 3]], "start_s": 4, "heal_s": 8}]}, "partitions must not overlap"),
    ({"links": [{"drones": [4]}]}, "faults.links[0].drones: no drone 4"),
    ({"links": [{"drones": []}]}, "faults.links[0].drones: expected a non-empty array"),
    ({"links": [{"drones": [1]}, {"drones": [1]}]}, "drone 1 already has link faults"),
    ({"links": [{"loss": 0.95}]}, "faults.links[0].loss: must be <= 0.9"),
    ({"links": [{"outages": [{"start_s": 3, "end_s": 2}]}]}, "outages[0].end_s: must be after start_s"),
    ({"links": [{"outages": [{"start_s": 3, "end_s": 5}, {"start_s": 4, "end_s": 6}]}]}, "not overlap"),
    ({"links": [{"outages": [{"start_s": 3}]}]}, "faults.links[0].outages[0].end_s: missing"),
    ({"failures": [{"drone": 1, "at_s": 3}]}, "faults.failures[0].kind: missing"),
    ({"failures": [{"drone": 1, "at_s": 3, "kind": "explode"}]}, "faults.failures[0].kind: expected one of"),
    ({"failures": [{"drone": 7, "at_s": 3, "kind": "kill"}]}, "faults.failures[0].drone: no drone 7"),
    ({"failures": [{"drone": True, "at_s": 3, "kind": "kill"}]}, "expected a drone id"),
    ({"failures": [{"drone": 1, "at_s": -3, "kind": "kill"}]}, "faults.failures[0].at_s: must be >= 0"),
    ({"failures": [{"at_s": 3, "kind": "kill"}]}, "faults.failures[0].drone: missing"),
    ({"failures": [{"drone": 1, "at_s": 3, "kind": "kill"}, {"drone": 1, "at_s": 4, "kind": "motors_off"}]},
     "drone 1 already fails"),
    ({"failures": [{"drone": d, "at_s": 3, "kind": "kill"} for d in (1, 2, 3)]}, "every drone fails"),
    ({"bridge": {}}, "faults.bridge.kill_at_s: missing"),
    ({"bridge": {"kill_at_s": -1}}, "faults.bridge.kill_at_s: must be >= 0"),
    ({"bridge": {"kill_at_s": 5, "restart": "yes"}}, "faults.bridge.restart: expected true or false"),
    ({"bridge": {"kill_at_s": 5, "after_s": 3}}, "faults.bridge.after_s: unknown key"),
    ({"bridge": 5}, "faults.bridge: expected a table"),
])
def test_bad_faults_are_one_clear_error(faults: Any, needle: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(with_faults(faults), source="mine.toml")
    assert str(info.value).startswith("mine.toml: ")
    assert needle in str(info.value)


# -- the injectors' pure parts ----------------------------------------------------------------------------

def test_link_injector_is_seeded_and_loses_about_the_fraction() -> None:
    from simvehicle.mavlink.link_faults import LinkFaultInjector

    spec = LinkFaults(1, loss_frac=0.2)
    a, b = LinkFaultInjector(spec, seed=3), LinkFaultInjector(spec, seed=3)
    other = LinkFaultInjector(spec, seed=4)
    frames = [(32, t / 100) for t in range(5000)]
    kept_a = [a.outbound(None, m, t, b"x") is not None for m, t in frames]
    kept_b = [b.outbound(None, m, t, b"x") is not None for m, t in frames]
    kept_o = [other.outbound(None, m, t, b"x") is not None for m, t in frames]
    assert kept_a == kept_b, "same seed, same decisions"
    assert kept_a != kept_o, "another seed, other decisions"
    assert 0.17 < 1 - sum(kept_a) / len(kept_a) < 0.23
    assert a.stats.dropped_out == len(kept_a) - sum(kept_a)
    # Inbound: keyed on the message's own time stamp, so the same answer is lost in every run.
    lost = [a.inbound(84, t, t / 1000) for t in range(0, 50_000, 10)]
    assert lost == [b.inbound(84, t, t / 1000) for t in range(0, 50_000, 10)]
    assert 0.17 < sum(lost) / len(lost) < 0.23


def test_link_injector_outages_and_latency() -> None:
    from simvehicle.mavlink.link_faults import LinkFaultInjector

    inj = LinkFaultInjector(LinkFaults(1, latency_s=0.02, outages=((1.0, 2.0),)), seed=0)
    assert inj.outbound(None, 32, 0.50, b"a") is None  # delayed, not sent now
    assert inj.release(0.51) == []
    released = inj.release(0.52)
    assert [(d.frame, d.sent_ms) for d in released] == [(b"a", 500)]
    assert inj.outbound(None, 32, 1.5, b"b") is None and inj.inbound(84, 1500, 1.5)  # in the outage: lost
    assert inj.outbound(None, 32, 1.99, b"c") is None
    assert inj.release(2.5) == []  # frames made during the outage were lost, not queued
    assert inj.stats.outage_out == 2 and inj.stats.outage_in == 1
    assert not inj.inbound(84, 2500, 2.5)


def test_partition_view() -> None:
    from onboard.mission.faults import PartitionView

    s = scenario_from_dict(with_faults({"partitions": [{"groups": [[1], [2, 3]], "start_s": 10, "heal_s": 20}]}))
    view = PartitionView(1, s.faults.partitions)
    assert view.hears(2, 5.0) and not view.hears(2, 10.0) and not view.hears(3, 19.99) and view.hears(2, 20.0)
    assert PartitionView(2, s.faults.partitions).hears(3, 15.0)
    assert view.active(15.0) is s.faults.partitions[0] and view.active(25.0) is None
