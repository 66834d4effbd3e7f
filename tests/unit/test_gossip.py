"""The epoch/agreement state machine in memory: lossy, duplicating, reordering networks; epochs; fallbacks.

Every message crosses a simulated network as bytes (bus.encode → bus.decode_sample), with a fake clock:
no sockets, no sleeping.
"""

from __future__ import annotations

import heapq
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.allocation.assignment import Assignment
from onboard.allocation.auction import centralised_replay
from onboard.allocation.epoch import AllocatorConfig, EpochInputs, inputs_digest, reallocation_inputs
from onboard.allocation.instance import Battery, Drone, Instance, Waypoint, random_instance
from onboard.allocation.messages import LocalProtocolError
from onboard.gossip import bus
from onboard.gossip.bus import EpochReason, EpochRecord, GossipState, TaskAnnounce, Topic
from onboard.gossip.consensus import GossipNode
from onboard.gossip.events import (
    Agreed,
    Agreement,
    Disagreed,
    EpochStarted,
    GossipOutput,
    Leave,
    MemberDown,
    MemberUp,
    Publish,
    Rejected,
    Rejoin,
    ReleaseTasks,
    ReportProgress,
    StateRepeat,
)
from onboard.gossip.membership import Mission, better_record
from onboard.gossip.timers import GossipConfig

T = TypeVar("T")

# ----------------------------------------------------------------------------------------------------
# An in-memory network with a fake clock
# ----------------------------------------------------------------------------------------------------


@dataclass
class Net:
    """Drones exchanging bus payloads with random latency, loss and duplication; deterministic per seed."""

    mission: Mission
    cfg: GossipConfig
    rnd: random.Random
    p_drop: float = 0.0
    p_dup: float = 0.0
    latency: tuple[float, float] = (0.0005, 0.003)

    def __post_init__(self) -> None:
        self.now = 0.0
        self.nodes: dict[int, GossipNode] = {}
        self.alive: set[int] = set()
        self.queue: list[tuple[float, int, int, str, bytes]] = []
        self.seq = 0
        self.outputs: dict[int, list[GossipOutput]] = {}
        self.published = 0
        self.blocked: set[tuple[int, int]] = set()  # (src, dst) links that drop everything
        self.link_loss: dict[tuple[int | str, int], float] = {}  # (src, dst) loss overriding p_drop
        self.drop_if: Callable[[int | str, bus.BusMessage], bool] = lambda src, msg: False
        self.log: list[tuple[float, int | str, Topic]] = []  # every publish
        self.incarnation = 0
        self.bus_errors: dict[int, list[str]] = {}

    # -- membership --------------------------------------------------------------------------------

    def spawn(self, drone_id: int) -> GossipNode:
        self.incarnation += 1
        node = GossipNode(self.mission, drone_id, self.cfg, incarnation=self.incarnation)
        self.nodes[drone_id] = node
        self.outputs[drone_id] = []
        self.bus_errors[drone_id] = []
        return node

    def up(self, drone_id: int, *, snapshot: bool = True) -> None:
        """Token appears after subscriptions; snapshot query answered by every live drone; then start."""
        node = self.nodes[drone_id]
        for other in sorted(self.alive):
            node.handle(MemberUp(other), self.now)
        if snapshot:
            for other in sorted(self.alive):
                payload = bus.encode(self.nodes[other].snapshot())
                _, msg = bus.decode_sample(
                    self.mission.mission_id, bus.key(self.mission.mission_id, other, Topic.SNAPSHOT), payload
                )
                self.emit(drone_id, node.handle(msg, self.now))
        self.alive.add(drone_id)
        self.emit(drone_id, node.start(self.now))
        for other in sorted(self.alive - {drone_id}):
            self.emit(other, self.nodes[other].handle(MemberUp(drone_id), self.now))

    def start_all(self) -> None:
        for d in self.mission.drone_ids:
            self.spawn(d)
        for d in self.mission.drone_ids:
            self.up(d)

    def kill(self, drone_id: int) -> None:
        self.alive.discard(drone_id)
        for other in sorted(self.alive):
            self.emit(other, self.nodes[other].handle(MemberDown(drone_id), self.now))

    # -- traffic -------------------------------------------------------------------------------------

    def emit(self, src: int, outs: list[GossipOutput]) -> None:
        self.outputs[src].extend(o for o in outs if not isinstance(o, Publish))
        topics: dict[Topic, bool] = {}
        for o in outs:
            if isinstance(o, Publish):
                topics[o.topic] = topics.get(o.topic, False) or o.full
        node = self.nodes[src]
        for topic, full in topics.items():  # coalesced, like the adapter: the latest content once
            msg: bus.BusMessage | None
            if topic is Topic.STATE:
                msg = node.gossip_message(full)
            elif topic is Topic.EPOCH:
                msg = node.record
            else:
                msg = node.progress_message()
            if msg is not None:
                self.publish(src, topic, bus.encode(msg))

    def publish(self, src: int | str, topic: Topic, payload: bytes) -> None:
        self.published += 1
        self.log.append((self.now, src, topic))
        if self.drop_if(src, bus.decode(payload)):
            return
        k = bus.key(self.mission.mission_id, src, topic)
        for dst in sorted(self.alive - {src}):
            if (src, dst) in self.blocked:
                continue
            for _ in range(2 if self.rnd.random() < self.p_dup else 1):
                if self.rnd.random() < self.link_loss.get((src, dst), self.p_drop):
                    continue
                self.seq += 1
                heapq.heappush(self.queue, (self.now + self.rnd.uniform(*self.latency), self.seq, dst, k, payload))

    def inject(self, dst: int, key_expr: str, payload: bytes) -> None:
        self.seq += 1
        heapq.heappush(self.queue, (self.now, self.seq, dst, key_expr, payload))

    def step(self) -> None:
        deadlines = [(d, i) for i, n in self.nodes.items() if i in self.alive and (d := n.next_deadline()) is not None]
        t_tick = min(deadlines)[0] if deadlines else float("inf")
        t_msg = self.queue[0][0] if self.queue else float("inf")
        if t_msg <= t_tick:
            t, _, dst, k, payload = heapq.heappop(self.queue)
            self.now = max(self.now, t)
            if dst not in self.alive:
                return
            try:
                _, msg = bus.decode_sample(self.mission.mission_id, k, payload)
            except bus.BusProtocolError as exc:
                self.bus_errors[dst].append(str(exc))  # what the adapter counts and drops
                return
            self.emit(dst, self.nodes[dst].handle(msg, self.now))
            return
        self.now = max(self.now, t_tick)
        for d, i in deadlines:
            if d <= self.now:
                self.emit(i, self.nodes[i].tick(self.now))
                after = self.nodes[i].next_deadline()
                assert after is None or after > self.now, f"drone {i}: a deadline tick() does not move (would spin)"

    def run_until(self, predicate: Callable[[], bool], max_time: float = 60.0) -> float:
        start = self.now
        steps = 0
        while not predicate():
            steps += 1
            assert steps < 3_000_000 and self.now - start < max_time, f"no convergence by t={self.now:.3f} s"
            self.step()
        return self.now - start

    def run_for(self, seconds: float) -> None:
        end = self.now + seconds
        while True:
            deadlines = [d for i, n in self.nodes.items() if i in self.alive and (d := n.next_deadline()) is not None]
            nxt = min([*deadlines, *(q[0] for q in self.queue[:1])], default=float("inf"))
            if nxt > end:
                self.now = end
                return
            self.step()

    # -- predicates ----------------------------------------------------------------------------------

    def agreed(self, ids: Sequence[int] | None = None, members: Sequence[int] | None = None) -> Callable[[], bool]:
        def check() -> bool:
            chosen = sorted(self.alive) if ids is None else ids
            agreements = [self.nodes[i].agreement for i in chosen]
            if any(a is None or a.fallback for a in agreements):
                return False
            if members is not None and any(a is not None and a.record.members != tuple(members) for a in agreements):
                return False
            # One record everywhere: the one each drone holds and the one its agreement names (issue #4).
            records = {bus.record_digest(self.nodes[i].record) for i in chosen}
            records.update(bus.record_digest(a.record) for a in agreements if a is not None)
            return len(records) == 1

        return check

    def of(self, drone_id: int, kind: type[T]) -> list[T]:
        return [o for o in self.outputs[drone_id] if isinstance(o, kind)]


def make_net(
    inst: Instance,
    *,
    seed: int = 0,
    p_drop: float = 0.0,
    p_dup: float = 0.0,
    cfg: GossipConfig | None = None,
    **kw: object,
) -> Net:
    mission = Mission("t", inst, **kw)  # type: ignore[arg-type]
    return Net(
        mission, cfg or GossipConfig(join_timeout_s=2.0, agree_timeout_s=1.0), random.Random(seed), p_drop, p_dup
    )


def check_agreement(net: Net, ids: Sequence[int] | None = None) -> Agreement:
    chosen = sorted(net.alive) if ids is None else ids
    agreements = [net.nodes[i].agreement for i in chosen]
    first = agreements[0]
    assert first is not None
    for i, a in zip(chosen, agreements, strict=True):
        assert a is not None and not a.fallback
        assert a.result.assignment == first.result.assignment
        assert a.result.assignment_hash == first.result.assignment_hash
        assert bus.record_digest(a.record) == bus.record_digest(first.record) == bus.record_digest(net.nodes[i].record)
    reference = centralised_replay(first.record.inputs)
    assert first.result.assignment_hash == reference.assignment_hash
    assert first.result.assignment == reference.assignment
    return first


def inst_of(n: int, m: int, seed: int) -> Instance:
    return random_instance(np.random.default_rng(seed), n, m)


# ----------------------------------------------------------------------------------------------------
# Agreement under loss, duplication and reordering
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "m"), [(2, 8), (3, 10)])
@pytest.mark.parametrize("p_drop", [0.0, 0.2, 0.5])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_drone_agrees_on_the_centralised_replay(n: int, m: int, p_drop: float, seed: int) -> None:
    net = make_net(inst_of(n, m, seed), seed=seed, p_drop=p_drop, p_dup=0.1)
    net.start_all()
    net.run_until(net.agreed())
    a = check_agreement(net)
    assert a.epoch == 0 and a.record.reason is EpochReason.START
    assert a.result.assignment == centralised_replay(inst_of(n, m, seed)).assignment
    for i in net.nodes:
        assert net.of(i, Rejected) == [] and net.of(i, Disagreed) == []
        assert len(net.of(i, Agreed)) == 1


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 4),
    m=st.integers(0, 9),
    p_drop=st.sampled_from([0.0, 0.1, 0.3, 0.6]),
    p_dup=st.sampled_from([0.0, 0.5]),
    spread=st.sampled_from([(0.0, 0.0), (0.0001, 0.01), (0.001, 0.2)]),
    rule=st.sampled_from([AllocatorConfig.auction(), AllocatorConfig.chaos_bid()]),
)
def test_order_duplication_and_loss_never_change_the_result(
    seed: int, n: int, m: int, p_drop: float, p_dup: float, spread: tuple[float, float], rule: AllocatorConfig
) -> None:
    inst = random_instance(np.random.default_rng(seed), n, m, return_to_base=seed % 2 == 0)
    net = make_net(inst, seed=seed, p_drop=p_drop, p_dup=p_dup, config=rule)
    net.latency = spread
    net.start_all()
    net.run_until(net.agreed(), max_time=300.0)
    a = check_agreement(net)
    assert a.result.assignment == centralised_replay(EpochInputs(0, inst, rule)).assignment


@pytest.mark.slow
@pytest.mark.parametrize("p_drop", [0.0, 0.2, 0.5])
def test_10x100_in_memory(p_drop: float) -> None:
    net = make_net(inst_of(10, 100, 3), seed=3, p_drop=p_drop)
    net.start_all()
    net.run_until(net.agreed())
    check_agreement(net)


def test_lossless_round_costs_one_publish_per_drone() -> None:
    net = make_net(inst_of(5, 30, 4), seed=4)
    net.start_all()
    first = net.published
    net.run_until(net.agreed())
    # Start-up publishes records, progress and bids; then about one state per drone per round (no relays,
    # no heartbeats while the auction progresses), plus the hash round.
    assert net.published - first <= 5 * 30 * 1.3 + 20
    assert all(n.loss_estimate == 0.0 for n in net.nodes.values())


def test_loss_estimate_follows_the_injected_loss() -> None:
    net = make_net(inst_of(4, 40, 5), seed=5, p_drop=0.3)
    net.start_all()
    net.run_until(net.agreed())
    estimates = [n.loss_estimate for n in net.nodes.values()]
    assert all(0.15 < e < 0.45 for e in estimates), estimates


def test_a_recognised_repeat_counts_only_its_publish_counter() -> None:
    net = make_net(inst_of(3, 6, 5), seed=5)
    net.start_all()
    net.run_until(net.agreed())
    node = net.nodes[1]
    before = (node.record, node.agreement, node.loss_estimate)
    now = net.now
    for seq in range(1000, 1040, 2):  # every other re-publish of drone 2 missed
        assert node.handle(StateRepeat(2, seq), now) == []
    assert node.handle(StateRepeat(1, 5000), now) == [] and node.handle(StateRepeat(99, 1), now) == []
    assert (node.record, node.agreement) == before[:2]
    assert node.loss_estimate > before[2] + 0.2


# ----------------------------------------------------------------------------------------------------
# Epochs: membership, requests, tasks
# ----------------------------------------------------------------------------------------------------


def test_a_dead_members_tasks_are_reauctioned_in_a_new_epoch() -> None:
    inst = inst_of(3, 10, 7)
    net = make_net(inst, seed=7, p_drop=0.2)
    net.start_all()
    net.run_until(net.agreed())
    before = check_agreement(net).result.assignment
    orphans = before.route_of(2)
    assert orphans
    net.kill(2)
    net.run_until(net.agreed(members=(1, 3)))
    a = check_agreement(net)
    assert a.epoch == 1 and a.record.reason is EpochReason.MEMBERSHIP
    routes = a.result.assignment.as_dict()
    assert set(routes) == {1, 3}
    assert sorted(w for r in routes.values() for w in r) == sorted(w.waypoint_id for w in inst.waypoints)
    assert set(orphans) <= set(routes[1]) | set(routes[3])
    # The record is exactly the documented re-allocation: survivors keep their current (first) target.
    expected = reallocation_inputs(
        replace(inst, drones=tuple(d for d in inst.drones if d.drone_id != 2)), before, epoch=1
    )
    assert inputs_digest(a.record.inputs) == inputs_digest(expected)
    for d in (1, 3):
        assert routes[d][:1] == before.route_of(d)[:1]
        started = net.of(d, EpochStarted)
        assert [e.record.epoch for e in started] == [0, 1]


def test_a_record_removing_a_member_that_still_looks_alive_is_not_undone() -> None:
    # Drone 3 gets drone 1's "drone 2 is gone" record before its own liveliness view of drone 2 changes:
    # it must not propose drone 2 back (it did not ask to join).
    inst = inst_of(3, 8, 30)
    net = make_net(inst, seed=30)
    net.start_all()
    net.run_until(net.agreed())
    net.alive.discard(2)
    net.emit(1, net.nodes[1].handle(MemberDown(2), net.now))  # only drone 1 noticed so far
    assert net.nodes[1].members == (1, 3)
    net.run_until(lambda: net.nodes[3].members == (1, 3))
    assert net.nodes[3].epoch == 1 and 2 in net.nodes[3].alive
    net.emit(3, net.nodes[3].handle(MemberDown(2), net.now))
    net.run_until(net.agreed(members=(1, 3)))
    assert check_agreement(net).epoch == 1


def test_a_joiner_added_by_a_newer_record_is_kept_while_our_liveliness_view_catches_up() -> None:
    inst = inst_of(3, 8, 32)
    net = make_net(inst, seed=32)
    for d in (1, 2, 3):
        net.spawn(d)
    net.up(1)
    net.up(2)
    net.run_until(net.agreed(members=(1, 2)))  # drone 3 missed the join timeout
    # Drone 3 comes up, but only drone 1's liveliness view sees it for now.
    node3 = net.nodes[3]
    for d in (1, 2):
        node3.handle(MemberUp(d), net.now)
    net.alive.add(3)
    net.emit(3, node3.start(net.now))
    net.emit(1, net.nodes[1].handle(MemberUp(3), net.now))
    net.run_until(lambda: net.nodes[2].members == (1, 2, 3))
    assert 3 not in net.nodes[2].alive
    net.run_for(0.5)  # drone 2 must not drop drone 3 again (it never saw it leave)
    assert net.nodes[2].members == (1, 2, 3)
    net.emit(2, net.nodes[2].handle(MemberUp(3), net.now))
    net.run_until(net.agreed(members=(1, 2, 3)))
    assert check_agreement(net).epoch == 2


def test_a_drone_taken_for_dead_asks_to_join_again() -> None:
    inst = inst_of(3, 8, 31)
    net = make_net(inst, seed=31)
    net.start_all()
    net.run_until(net.agreed())
    # A liveliness glitch: 1 and 3 see drone 2 vanish and come back; it is re-admitted because it asks.
    for d in (1, 3):
        net.emit(d, net.nodes[d].handle(MemberDown(2), net.now))
    net.run_until(lambda: net.nodes[2].members == (1, 3))
    assert net.nodes[2].progress_message().request == 1  # its join request
    for d in (1, 3):
        net.emit(d, net.nodes[d].handle(MemberUp(2), net.now))
    net.run_until(net.agreed(members=(1, 2, 3)))
    assert check_agreement(net).epoch == 2


def test_concurrent_proposals_converge_on_the_lowest_digest() -> None:
    inst = inst_of(4, 8, 8)
    net = make_net(inst, seed=8)
    net.start_all()
    net.run_until(net.agreed())
    # Drones 1 and 3 see different positions of drone 4 when drone 2 dies: two different epoch-1 records.
    net.nodes[1].handle(bus.Progress(4, 99, 5, (1.0, 1.0, 0.0)), net.now)
    net.nodes[3].handle(bus.Progress(4, 99, 5, (2.0, 2.0, 0.0)), net.now)
    net.kill(2)
    candidates = {net.nodes[i].record for i in (1, 3)}
    assert len(candidates) == 2 and all(r.epoch == 1 for r in candidates)
    winner = min(candidates, key=bus.record_digest)
    net.run_until(net.agreed(members=(1, 3, 4)))
    a = check_agreement(net)
    assert a.epoch == 1 and bus.record_digest(a.record) == bus.record_digest(winner)


def test_survivors_that_agree_before_their_concurrent_records_meet_end_on_one_record() -> None:
    # Issue #4. When drone 2 dies, drones 1 and 3 both propose epoch 1 from the same view: the two records
    # differ only in the proposer (same inputs, one shared replica). Under loss the assignment hashes can
    # agree before either record crosses; each drone then flew its own record, and adopting the winning
    # record later did not re-announce the agreement: their Agreed named different records for ever.
    inst = inst_of(3, 10, 21)
    net = make_net(inst, seed=21)
    net.start_all()
    net.run_until(net.agreed())
    net.drop_if = lambda src, msg: src in (1, 3) and isinstance(msg, EpochRecord)  # only the records get lost
    net.kill(2)
    proposals = {d: net.nodes[d].record for d in (1, 3)}
    assert {r.proposer for r in proposals.values()} == {1, 3}
    assert len({inputs_digest(r.inputs) for r in proposals.values()}) == 1
    net.run_until(lambda: all((a := net.nodes[d].agreement) is not None and a.epoch == 1 for d in (1, 3)))
    agreed = {d: net.nodes[d].agreement for d in (1, 3)}
    assert len({a.result.assignment_hash for a in agreed.values() if a is not None}) == 1
    assert len({bus.record_digest(a.record) for a in agreed.values() if a is not None}) == 2
    net.drop_if = lambda src, msg: False  # the records cross (adoption or periodic re-publish)
    net.run_until(net.agreed(members=(1, 3)))
    a = check_agreement(net)
    winner = min(proposals.values(), key=bus.record_digest)
    assert bus.record_digest(a.record) == bus.record_digest(winner)
    for d in (1, 3):  # the latest Agreed each drone emitted names the winner (what the app and tests read)
        last = net.of(d, Agreed)[-1].agreement
        assert bus.record_digest(last.record) == bus.record_digest(winner) and not last.fallback
        assert last.result.assignment_hash == a.result.assignment_hash


@pytest.mark.parametrize(("seed", "p_drop"), [(15, 0.2), (1, 0.5), (6, 0.5)])
def test_a_killed_members_epoch_agrees_on_one_record_under_seeded_loss(seed: int, p_drop: float) -> None:
    # The same bug from i.i.d. loss alone (these seeds hit it before the fix), like the zenoh test.
    inst = inst_of(3, 10, 21)
    net = make_net(inst, seed=seed, p_drop=p_drop)
    net.start_all()
    net.run_until(net.agreed())
    net.kill(2)
    net.run_until(net.agreed(members=(1, 3)), max_time=30.0)
    a = check_agreement(net)
    assert a.epoch == 1 and a.record.reason is EpochReason.MEMBERSHIP
    for d in (1, 3):
        assert bus.record_digest(net.of(d, Agreed)[-1].agreement.record) == bus.record_digest(a.record)


def _loss_pattern(net: Net, n: int, pattern: str, rnd: random.Random) -> None:
    """Uniform loss, or a per directed link loss drawn from 0 to 70 % (asymmetric links)."""
    if pattern == "mixed":
        ids = range(1, n + 1)
        net.link_loss = {(a, b): rnd.choice([0.0, 0.2, 0.5, 0.7]) for a in ids for b in ids if a != b}
    else:
        net.p_drop = {"20%": 0.2, "50%": 0.5}[pattern]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 4),
    m=st.integers(2, 7),
    scenario=st.sampled_from(["kill", "late-join", "release-leave-rejoin"]),
    pattern=st.sampled_from(["20%", "50%", "mixed"]),
    p_dup=st.sampled_from([0.0, 0.3]),
    spread=st.sampled_from([(0.0005, 0.003), (0.0001, 0.02)]),
    wait=st.booleans(),
)
def test_membership_changes_under_random_loss_end_on_one_record_and_the_centralised_replay(
    seed: int,
    n: int,
    m: int,
    scenario: str,
    pattern: str,
    p_dup: float,
    spread: tuple[float, float],
    wait: bool,
) -> None:
    """Every live member ends agreed (no fallback) on the same record, with the hash of its centralised replay.

    ``wait``: let the fleet agree between the membership events (else they overlap running epochs).
    """
    rnd = random.Random(seed)
    inst = random_instance(np.random.default_rng(seed), n, m)
    net = make_net(inst, seed=seed, p_dup=p_dup)
    net.latency = spread
    _loss_pattern(net, n, pattern, rnd)
    everyone = tuple(range(1, n + 1))
    j = rnd.choice(everyone)
    others = tuple(d for d in everyone if d != j)
    if scenario == "late-join":
        for d in everyone:
            net.spawn(d)
        for d in others:
            net.up(d)
        if wait:  # drone j misses the join timeout: the others go on alone first
            net.run_until(net.agreed(ids=others, members=others), max_time=120.0)
        else:
            net.run_for(rnd.uniform(0.0, net.cfg.join_timeout_s))
        net.up(j)
        final = everyone
    else:
        net.start_all()
        net.run_until(net.agreed(), max_time=120.0)
        if scenario == "kill":
            net.kill(j)
            final = others
        else:
            route = net.nodes[j].agreement.result.assignment.route_of(j)  # type: ignore[union-attr]
            net.emit(j, net.nodes[j].handle(ReleaseTasks(route[:1]), net.now))
            if wait:
                net.run_until(lambda: net.agreed()() and net.nodes[j].epoch >= 1, max_time=120.0)
            net.emit(j, net.nodes[j].handle(Leave(), net.now))
            if wait:
                net.run_until(net.agreed(ids=others, members=others), max_time=120.0)
            net.emit(j, net.nodes[j].handle(Rejoin(inst.drone(j).base_enu_m), net.now))
            final = everyone
    net.run_until(net.agreed(ids=final, members=final), max_time=120.0)
    a = check_agreement(net, final)
    assert a.result.assignment_hash == centralised_replay(a.record.inputs).assignment_hash
    for d in final:
        assert net.of(d, Disagreed) == []
        assert bus.record_digest(net.of(d, Agreed)[-1].agreement.record) == bus.record_digest(a.record)


def test_better_record_is_a_strict_total_order() -> None:
    inst = inst_of(2, 3, 1)
    recs = [EpochRecord(EpochInputs(e, inst), EpochReason.MEMBERSHIP, p, 0, ()) for e in (0, 1, 2) for p in (1, 2, 3)]
    for a in recs:
        assert not better_record(a, a)
        for b in recs:
            if a != b:
                assert better_record(a, b) != better_record(b, a)
                if a.epoch > b.epoch:
                    assert better_record(a, b)


def test_a_member_never_seen_is_dropped_after_the_join_timeout_and_a_late_joiner_catches_up() -> None:
    inst = inst_of(3, 9, 9)
    net = make_net(inst, seed=9, p_drop=0.2)
    for d in (1, 2, 3):
        net.spawn(d)
    net.up(1)
    net.up(2)
    waited = net.run_until(net.agreed(members=(1, 2)))
    assert waited >= net.cfg.join_timeout_s  # they waited for drone 3 first
    a = check_agreement(net)
    assert a.epoch == 1
    # Drone 3 comes up: the snapshots alone give it the current record before any gossip is delivered.
    net.up(3)
    assert net.nodes[3].stats.snapshots_merged == 2
    assert bus.record_digest(net.nodes[3].record) == bus.record_digest(net.nodes[1].record)
    assert not net.nodes[3].is_member and not net.nodes[3].deciding
    net.run_until(net.agreed(members=(1, 2, 3)))
    b = check_agreement(net)
    assert b.epoch == 2 and b.record.reason is EpochReason.MEMBERSHIP


def test_snapshot_catch_up_replays_every_closed_round_at_once() -> None:
    inst = inst_of(2, 12, 10)
    net = make_net(inst, seed=10)
    net.start_all()
    net.run_until(net.agreed())
    done = net.nodes[1]
    # A fresh replica of drone 2 (e.g. its onboard app restarted before anyone noticed) gets drone 1's snapshot.
    fresh = GossipNode(net.mission, 2, net.cfg, incarnation=1000)
    fresh.handle(MemberUp(1), net.now)
    snap = bus.decode(bus.encode(done.snapshot()))
    fresh.handle(snap, net.now)
    outs = fresh.start(net.now)
    agreed = [o for o in outs if isinstance(o, Agreed)]
    assert agreed and agreed[0].agreement.result.assignment == net.nodes[2].agreement.result.assignment  # type: ignore[union-attr]
    assert fresh.allocation is not None and fresh.allocation.round_index == done.allocation.round_index  # type: ignore[union-attr]


def test_release_starts_a_request_epoch_without_the_released_waypoint_locked() -> None:
    inst = inst_of(3, 9, 11)
    net = make_net(inst, seed=11, p_drop=0.2)
    net.start_all()
    net.run_until(net.agreed())
    route = net.nodes[1].agreement.result.assignment.route_of(1)  # type: ignore[union-attr]
    assert route
    net.emit(1, net.nodes[1].handle(ReleaseTasks((route[0],)), net.now))
    net.run_until(lambda: net.agreed()() and net.nodes[1].epoch == 1)
    a = check_agreement(net)
    assert a.record.reason is EpochReason.REQUEST
    assert route[0] not in dict(a.record.inputs.locked).get(1, ())
    assert a.record.request_of(1)[1] == 1


def test_leave_and_rejoin() -> None:
    inst = inst_of(3, 9, 12)
    net = make_net(inst, seed=12)
    net.start_all()
    net.run_until(net.agreed())
    base = inst.drone(2).base_enu_m
    net.emit(2, net.nodes[2].handle(Leave(), net.now))
    net.run_until(net.agreed(ids=(1, 3), members=(1, 3)))
    assert not net.nodes[2].is_member and not net.nodes[2].deciding
    # Visited waypoints reported before rejoining are never re-allocated.
    visited = net.nodes[1].agreement.result.assignment.route_of(1)[:1]  # type: ignore[union-attr]
    net.emit(1, net.nodes[1].handle(ReportProgress((0.0, 0.0, 0.0), None, visited, None), net.now))
    net.emit(2, net.nodes[2].handle(Rejoin(base), net.now))
    net.run_until(net.agreed(members=(1, 2, 3)))
    a = check_agreement(net)
    assert a.epoch == 2
    assert not set(visited) & {w.waypoint_id for w in a.record.inputs.instance.waypoints}
    assert a.record.inputs.instance.drone(2).pos_enu_m == base


def test_without_rebidding_a_rejoin_leaves_the_tasks_of_a_drone_charging_on_its_pad_locked() -> None:
    # The paper-battery run with --no-rebid: drone 2 returned for battery after 7 keeping 8 and charges on
    # its pad; drone 1 (route done) rejoins recharged. Drone 2's reported charge could not fly 8, so the
    # epoch gave 8 to drone 1 while drone 2 kept it and flew it too.
    battery = Battery(1.0, 1.0, reserve_ah=0.1, draw_ah_per_m=0.005)  # range 180 m
    points = {1: (10.0, 10.0), 2: (30.0, 10.0), 3: (35.0, -8.0), 4: (20.0, -10.0), 5: (10.0, -15.0),
              6: (-5.0, -20.0), 7: (-20.0, -5.0), 8: (-15.0, 15.0)}
    bases = {1: (0.0, -2.0, 10.0), 2: (0.0, 2.0, 10.0)}
    inst = Instance(
        tuple(Drone(d, b, b, 3.0, battery) for d, b in bases.items()),
        tuple(Waypoint(w, (x, y, 10.0)) for w, (x, y) in points.items()),
        return_to_base=True,
    )
    net = make_net(inst, seed=5, rebid=False)
    net.start_all()
    net.run_until(net.agreed())
    before = check_agreement(net).result.assignment
    route1, route2 = before.route_of(1), before.route_of(2)
    assert route1 and len(route2) >= 2
    kept = route2[-1:]
    net.emit(2, net.nodes[2].handle(ReportProgress(bases[2], 0.05, route2[:-1], None), net.now))
    net.emit(1, net.nodes[1].handle(ReportProgress(bases[1], 0.2, route1, None), net.now))
    net.run_for(0.5)
    net.emit(1, net.nodes[1].handle(Rejoin(bases[1], 1.0), net.now))
    net.run_until(lambda: net.agreed()() and net.nodes[1].epoch == 1)
    a = check_agreement(net)
    assert dict(a.record.inputs.locked)[2] == kept
    assert a.result.assignment.route_of(2)[:1] == kept
    assert kept[0] not in a.result.assignment.route_of(1)
    assert a.result.assignment.unassigned == ()


def test_ground_tasks_start_an_epoch_with_the_new_waypoints() -> None:
    inst = inst_of(2, 5, 13)
    net = make_net(inst, seed=13, p_drop=0.2)
    net.start_all()
    net.run_until(net.agreed())
    announce = TaskAnnounce(1, (Waypoint(100, (3.0, 3.0, 0.0)), Waypoint(101, (7.0, 1.0, 0.0))))
    net.publish(bus.GROUND, Topic.TASKS, bus.encode(announce))
    net.run_until(lambda: net.agreed()() and net.nodes[1].epoch >= 1)
    a = check_agreement(net)
    assert a.record.reason is EpochReason.TASKS and a.record.tasks_seq == 1
    assigned = {w for r in a.result.assignment.routes for w in r.waypoint_ids}
    assert {100, 101} <= assigned
    # The same announcement again changes nothing.
    net.publish(bus.GROUND, Topic.TASKS, bus.encode(announce))
    net.run_for(1.0)
    assert net.nodes[1].epoch == a.epoch


# ----------------------------------------------------------------------------------------------------
# Agreement timeouts, mismatches, bad input
# ----------------------------------------------------------------------------------------------------


def test_timeout_fallback_when_a_members_hash_never_arrives() -> None:
    inst = inst_of(3, 6, 14)
    net = make_net(inst, seed=14)

    def hash_of_3(src: int | str, msg: bus.BusMessage) -> bool:  # drone 3's hash never gets out
        return src == 3 and isinstance(msg, GossipState) and any(d == 3 for d, _ in msg.state.hashes)

    net.drop_if = hash_of_3
    net.start_all()
    net.run_until(lambda: net.nodes[3].agreement is not None)
    assert not net.nodes[3].agreement.fallback  # type: ignore[union-attr]  # drone 3 heard every hash
    assert net.nodes[1].deciding and net.nodes[2].deciding
    waited = net.run_until(lambda: net.nodes[1].agreement is not None and net.nodes[2].agreement is not None)
    assert waited >= net.cfg.agree_timeout_s - 0.1
    for d in (1, 2):
        a = net.nodes[d].agreement
        assert a is not None and a.fallback and a.missing == (3,)
        assert a.result.assignment_hash == centralised_replay(inst).assignment_hash
        assert not net.nodes[d].deciding and net.nodes[d].stats.fallbacks == 1
    # The link heals: the fallback is confirmed by a full agreement.
    net.drop_if = lambda src, msg: False
    net.run_until(net.agreed())
    check_agreement(net)
    assert [o.agreement.fallback for o in net.of(1, Agreed)] == [True, False]


def test_fallback_never_overrides_a_differing_hash() -> None:
    inst = inst_of(2, 4, 15)
    net = make_net(inst, seed=15)
    net.start_all()
    net.run_until(lambda: net.nodes[1].allocation is not None and net.nodes[1].allocation.done)
    net.blocked = {(2, 1)}
    node = net.nodes[1]
    forged = node.gossip_message(full=True)
    assert forged is not None
    # A (buggy) drone 2 reports another assignment hash; drone 1 must not fly anything.
    msg = replace(forged.state, sender_id=2, hashes=((2, "f" * 32),), bids=())
    net.inject(1, bus.key("t", 2, Topic.STATE), bus.encode(replace(forged, state=msg, seq=10_000)))
    net.run_for(net.cfg.agree_timeout_s + 0.5)
    assert node.agreement is None and node.deciding
    assert net.of(1, Disagreed)


def test_malformed_and_foreign_payloads_do_not_disturb_agreement() -> None:
    inst = inst_of(3, 10, 16)
    net = make_net(inst, seed=16, p_drop=0.2)
    net.start_all()
    rnd = random.Random(1)
    real = net.nodes[2].gossip_message(full=True, publish=False)
    assert real is not None
    other = bus.encode(real)
    garbage = [
        b"",
        b"\xc1\xc1",
        bytes(rnd.randrange(256) for _ in range(40)),
        bus.encode(bus.Progress(9)),  # a drone that is not in the mission
        other,  # drone 2's real state published on drone 3's key
    ]
    for k in range(30):
        for dst in (1, 2, 3):
            net.inject(dst, bus.key("t", 3, Topic.STATE), garbage[k % len(garbage)])
            net.inject(dst, bus.key("t", 1, Topic.EPOCH), garbage[(k + 1) % len(garbage)])
            net.inject(dst, bus.key("t", 9, Topic.PROGRESS), bus.encode(bus.Progress(9)))
            net.inject(dst, "skybid/other-mission/1/state", other)
        net.run_for(0.003)
    net.run_until(net.agreed())
    check_agreement(net)
    assert all(len(net.bus_errors[d]) > 0 for d in (1, 2, 3))
    assert all(net.nodes[d].stats.rejected > 0 for d in (1, 2, 3))  # drone 9's progress


def test_a_record_with_members_outside_the_mission_is_rejected() -> None:
    inst = inst_of(2, 3, 17)
    net = make_net(inst, seed=17)
    net.start_all()
    net.run_until(net.agreed())
    alien = inst_of(3, 3, 17)  # drone 3 is not in the mission
    bogus = EpochRecord(EpochInputs(5, alien), EpochReason.MEMBERSHIP, 1)
    outs = net.nodes[1].handle(bus.decode(bus.encode(bogus)), net.now)
    assert any(isinstance(o, Rejected) for o in outs)
    assert net.nodes[1].epoch == 0


def test_a_state_of_unknown_inputs_makes_the_drone_show_its_record() -> None:
    inst = inst_of(2, 3, 18)
    net = make_net(inst, seed=18)
    net.start_all()
    net.run_for(0.05)
    msg = net.nodes[2].gossip_message(full=True, publish=False)
    assert msg is not None
    # Same epoch, other inputs: the sender may hold a better record: kept, and drone 1 shows its record.
    bad = replace(msg, state=replace(msg.state, inputs_digest="0" * 32), seq=10_000)
    net.inject(1, bus.key("t", 2, Topic.STATE), bus.encode(bad))
    t0 = net.now
    net.run_for(0.1)
    assert any(src == 1 and topic is Topic.EPOCH and t0 <= t <= t0 + 0.05 for t, src, topic in net.log)
    assert net.nodes[1].stats.rejected == 0
    net.run_until(net.agreed())
    check_agreement(net)


# ----------------------------------------------------------------------------------------------------
# Hooks and small contracts
# ----------------------------------------------------------------------------------------------------


def test_lockstep_hook_deciding_until_agreed() -> None:
    inst = inst_of(2, 5, 19)
    net = make_net(inst, seed=19)
    for d in (1, 2):
        net.spawn(d)
    assert not net.nodes[1].deciding  # not started
    net.up(1)
    net.up(2)
    assert net.nodes[1].deciding and net.nodes[2].deciding
    net.run_until(net.agreed())
    assert not net.nodes[1].deciding and not net.nodes[2].deciding


def test_a_single_drone_agrees_with_itself_at_once() -> None:
    inst = inst_of(1, 5, 20)
    node = GossipNode(Mission("solo", inst), 1)
    outs = node.start(0.0)
    (agreed,) = [o for o in outs if isinstance(o, Agreed)]
    assert agreed.agreement.result.assignment == centralised_replay(inst).assignment
    assert not node.deciding


def test_states_received_before_start_are_replayed() -> None:
    inst = inst_of(2, 4, 21)
    mission = Mission("t", inst)
    a, b = GossipNode(mission, 1), GossipNode(mission, 2)
    a.start(0.0)
    early = a.gossip_message(full=True)
    assert early is not None
    b.handle(MemberUp(1), 0.0)
    assert b.handle(early, 0.0) == []  # not started: kept, no output
    b.start(0.0)
    assert b.stats.states_merged == 1


def test_trimmed_messages_leave_out_rounds_every_peer_has_closed() -> None:
    net = make_net(inst_of(3, 12, 22), seed=22)
    net.start_all()
    net.run_until(lambda: all(n.allocation is not None and n.allocation.round_index >= 6 for n in net.nodes.values()))
    node = net.nodes[1]
    full = node.gossip_message(full=True, publish=False)
    trimmed = node.gossip_message(publish=False)
    assert full is not None and trimmed is not None
    assert full.closed_from == 0 and len(full.state.closed) == full.round_index
    assert trimmed.closed_from > 0
    assert trimmed.state.closed == full.state.closed[trimmed.closed_from :]
    # A never-heard member forces everything.
    node._peer_round.pop(2)
    assert node.gossip_message(publish=False).closed_from == 0  # type: ignore[union-attr]


def test_node_and_config_validation() -> None:
    inst = inst_of(2, 2, 23)
    with pytest.raises(LocalProtocolError, match="not a drone of mission"):
        GossipNode(Mission("t", inst), 7)
    node = GossipNode(Mission("t", inst), 1)
    node.start(0.0)
    with pytest.raises(LocalProtocolError, match="twice"):
        node.start(0.0)
    with pytest.raises(ValueError, match="mission id"):
        Mission("a/b", inst)
    with pytest.raises(ValueError, match="must be > 0"):
        GossipConfig(resend_busy_s=0.0)
    assert Mission("t", inst).start_record().inputs == EpochInputs(0, inst)
    assert Assignment(()).as_dict() == {}
