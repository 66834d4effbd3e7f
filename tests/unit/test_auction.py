"""Bid rules, deterministic resolution, gossip-order invariance, battery, re-allocation, JSON loader."""

from __future__ import annotations

import json
import random
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard.allocation.assignment import Assignment, DroneRoute, assignment_hash
from onboard.allocation.auction import (
    AllocationDone,
    AllocationNode,
    HashesAgreed,
    HashMismatch,
    NodeOutput,
    Publish,
    allocate,
    allocate_json,
    centralised_replay,
)
from onboard.allocation.auction_rule import AuctionRule
from onboard.allocation.chaos_bid import ChaosBidRule
from onboard.allocation.epoch import AllocatorConfig, EpochInputs, reallocation_inputs
from onboard.allocation.instance import (
    Battery,
    Drone,
    Instance,
    InstanceError,
    Obstacle,
    Waypoint,
    instance_from_dict,
    instance_from_json,
    random_instance,
)
from onboard.allocation.messages import BidItem, LocalProtocolError, RemoteProtocolError, StateMessage
from onboard.allocation.optimal import solve_min_makespan
from onboard.allocation.result import AllocationResult, evaluate_assignment, improve_assignment
from onboard.allocation.rounds import RoundState
from onboard.allocation.routing import compile_problem, is_feasible

AUCTION = AllocatorConfig.auction()
SSI = AllocatorConfig.auction(local_search=False)
CHAOS = AllocatorConfig.chaos_bid()
ALL_CONFIGS = (AUCTION, SSI, CHAOS)


def line_instance(drones: dict[int, float], waypoints: dict[int, float], *, return_to_base: bool = False) -> Instance:
    """Drones and waypoints on the x axis (speed 1 m/s, base = start)."""
    return Instance(
        tuple(Drone(i, (x, 0.0, 0.0), (x, 0.0, 0.0), 1.0) for i, x in drones.items()),
        tuple(Waypoint(i, (x, 0.0, 0.0)) for i, x in waypoints.items()),
        return_to_base=return_to_base,
    )


def check_partition(inst: Instance, result: AllocationResult) -> None:
    seen = [w for r in result.assignment.routes for w in r.waypoint_ids] + list(result.assignment.unassigned)
    assert sorted(seen) == sorted(w.waypoint_id for w in inst.waypoints)  # each exactly once
    assert sorted(r.drone_id for r in result.assignment.routes) == sorted(d.drone_id for d in inst.drones)


# ----------------------------------------------------------------------------------------------------
# Chaos-bid: hand-checked Algorithm 1 example
# ----------------------------------------------------------------------------------------------------


def test_chaos_bid_hand_checked_example() -> None:
    # Drone 1 at x=0, drone 2 at x=10; waypoints 1..4 at x=4,5,6,7 and 5 at x=20 (speed 1: J in s).
    inst = line_instance({1: 0.0, 2: 10.0}, {1: 4.0, 2: 5.0, 3: 6.0, 4: 7.0, 5: 20.0})
    problem = compile_problem(inst)
    rule = ChaosBidRule()
    state = RoundState(problem)
    b1 = rule.bidder(problem, 0).bid(state)
    b2 = rule.bidder(problem, 1).bid(state)
    # Nearest-next chains with cumulative J (eq. 29): drone 1: 1 (4), 2 (5), 3 (6); drone 2: 4 (3), 3 (4), 2 (5).
    assert [(i.waypoint_id, i.cost_us) for i in b1] == [(1, 4_000_000), (2, 5_000_000), (3, 6_000_000)]
    assert [(i.waypoint_id, i.cost_us) for i in b2] == [(4, 3_000_000), (3, 4_000_000), (2, 5_000_000)]
    awards = rule.resolve(state, {0: b1, 1: b2})
    # Lowest bid per waypoint; the 5 s tie on waypoint 2 goes to the lower drone id.
    assert {a.waypoint_id: a.drone_id for a in awards} == {1: 1, 2: 1, 3: 2, 4: 2}
    result = centralised_replay(EpochInputs(0, inst, CHAOS))
    # Round 2: waypoint 5 costs drone 1 5 + 15 = 20 s and drone 2 4 + 14 = 18 s (J includes the committed route).
    assert result.assignment.as_dict() == {1: (1, 2), 2: (4, 3, 5)}
    assert result.makespan_s == pytest.approx(18.0)


def test_chaos_bid_from_route_end_variant_and_horizon() -> None:
    inst = line_instance({1: 0.0, 2: 10.0}, {1: 4.0, 2: 5.0, 3: 6.0, 4: 7.0, 5: 20.0})
    problem = compile_problem(inst)
    state = RoundState(problem)
    state.routes[0] = [problem.waypoint_index(1)]
    state.open.discard(problem.waypoint_index(1))
    from_end = ChaosBidRule(horizon=2, j_from_route_end=True).bidder(problem, 0).bid(state)
    assert [(i.waypoint_id, i.cost_us) for i in from_end] == [(2, 1_000_000), (3, 2_000_000)]
    with_route = ChaosBidRule(horizon=2).bidder(problem, 0).bid(state)
    assert [(i.waypoint_id, i.cost_us) for i in with_route] == [(2, 5_000_000), (3, 6_000_000)]


def test_chaos_bid_awards_at_most_horizon_per_drone_per_round() -> None:
    inst = random_instance(np.random.default_rng(5), 2, 12)
    problem = compile_problem(inst)
    rule = ChaosBidRule()
    state = RoundState(problem)
    bids = {i: rule.bidder(problem, i).bid(state) for i in range(2)}
    awards = rule.resolve(state, bids)
    for drone_id in problem.drone_ids:
        assert sum(a.drone_id == drone_id for a in awards) <= 3


# ----------------------------------------------------------------------------------------------------
# Auction: bids, ties, quality
# ----------------------------------------------------------------------------------------------------


def test_auction_bid_is_whole_route_after_cheapest_insertion() -> None:
    inst = line_instance({1: 0.0}, {1: 10.0, 2: 5.0, 3: 30.0}, return_to_base=True)
    problem = compile_problem(inst)
    state = RoundState(problem)
    state.routes[0] = [problem.waypoint_index(1)]
    state.open.discard(problem.waypoint_index(1))
    (item,) = AuctionRule().bidder(problem, 0).bid(state)
    # Closed route 0 → 5 → 10 → 0 = 20 m: inserted *before* waypoint 1 (position 0), leg home counted.
    assert (item.waypoint_id, item.cost_us, item.position) == (2, 20_000_000, 0)


def test_ties_are_broken_by_ids() -> None:
    # Drones 7 and 3 at the same point, one waypoint: the lower id wins whatever the listing order.
    inst = Instance(
        (Drone(7, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0), Drone(3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)),
        (Waypoint(1, (4.0, 3.0, 0.0)),),
    )
    for config in ALL_CONFIGS:
        assert allocate(inst, config).assignment.as_dict() == {3: (1,), 7: ()}
    # Equal costs on two waypoints: the lower waypoint id is bid first.
    sym = line_instance({1: 0.0}, {9: 5.0, 4: -5.0})
    problem = compile_problem(sym)
    (item,) = AuctionRule().bidder(problem, 0).bid(RoundState(problem))
    assert item.waypoint_id == 4
    # Resolution between equal keys of different drones.
    state = RoundState(compile_problem(inst))
    bids = {0: (BidItem(1, 5, 0),), 1: (BidItem(1, 5, 0),)}
    (award,) = AuctionRule().resolve(state, bids)
    assert award.drone_id == 3


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 4),
    m=st.integers(0, 12),
    config=st.sampled_from(ALL_CONFIGS),
    rtb=st.booleans(),
    ranges=st.lists(st.one_of(st.none(), st.floats(3.0, 40.0)), min_size=4, max_size=4),
)
def test_each_waypoint_once_and_routes_feasible(
    seed: int, n: int, m: int, config: AllocatorConfig, rtb: bool, ranges: list[float | None]
) -> None:
    base = random_instance(np.random.default_rng(seed), n, m, return_to_base=rtb)
    drones = tuple(
        replace(d, battery=None if r is None else Battery(1.0, 1.0, draw_ah_per_m=1.0 / r))
        for d, r in zip(base.drones, ranges, strict=False)
    )
    inst = replace(base, drones=drones)
    result = allocate(inst, config)
    check_partition(inst, result)
    problem = compile_problem(inst)
    for route in result.assignment.routes:
        i = problem.drone_index(route.drone_id)
        assert is_feasible(problem, i, [problem.waypoint_index(w) for w in route.waypoint_ids])
    # A waypoint no drone can fly to alone and get home from is always reported unassigned.
    for k in problem.open_waypoints:
        if not any(is_feasible(problem, i, [k]) for i in range(n)):
            assert problem.waypoint_ids[k] in result.assignment.unassigned


def test_unassigned_only_when_infeasible_for_everyone_auction() -> None:
    for seed in range(20):
        rng = np.random.default_rng(seed)
        base = random_instance(rng, 2, 8)
        drones = tuple(
            replace(d, battery=Battery(1.0, 1.0, draw_ah_per_m=1.0 / r))
            for d, r in zip(base.drones, rng.uniform(8.0, 30.0, 2), strict=True)
        )
        inst = replace(base, drones=drones)
        result = allocate(inst)
        problem = compile_problem(inst)
        held = {i: [problem.waypoint_index(w) for w in r.waypoint_ids] for i, r in enumerate(result.assignment.routes)}
        for w in result.assignment.unassigned:
            k = problem.waypoint_index(w)
            # No drone can insert it anywhere in its final route and still get home.
            for i, seq in held.items():
                assert not any(is_feasible(problem, i, [*seq[:e], k, *seq[e:]]) for e in range(len(seq) + 1))


def test_waypoint_beyond_battery_range_is_skipped_and_reported() -> None:
    battery = Battery(capacity_ah=2.0, charge_ah=2.0, reserve_ah=0.2, draw_ah_per_m=0.01)  # 180 m closed range
    inst = Instance(
        (Drone(1, (0.0, 0.0, 10.0), (0.0, 0.0, 10.0), 3.0, battery),),
        (Waypoint(1, (50.0, 0.0, 10.0)), Waypoint(2, (100.0, 0.0, 10.0)), Waypoint(3, (-20.0, 0.0, 10.0))),
    )
    for config in ALL_CONFIGS:
        result = allocate(inst, config)
        assert result.assignment.unassigned == (2,)  # 100 m out and back = 200 m > 180 m
        assert sorted(result.assignment.route_of(1)) == [1, 3]
        (metrics,) = result.metrics
        assert metrics.charge_needed_ah is not None and metrics.charge_needed_ah <= 2.0 - 0.2
    doc = {
        "drones": [
            {
                "id": 1,
                "position": [0, 0, 10],
                "base": [0, 0, 10],
                "battery": {"capacity_ah": 2.0, "reserve_ah": 0.2, "draw_ah_per_m": 0.01},
            }
        ],
        "waypoints": [{"id": 1, "position": [50, 0, 10]}, {"id": 2, "position": [100, 0, 10]}],
        "speed_m_s": 3.0,
    }
    out = allocate_json(json.dumps(doc))
    assert out["unassigned"] == [2]
    assert out["assignment"] == {"1": [1]}


def test_far_waypoint_goes_to_the_drone_that_can_reach_it() -> None:
    weak = Battery(1.0, 1.0, draw_ah_per_m=1.0 / 30.0)  # 30 m
    inst = Instance(
        (Drone(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, weak), Drone(2, (-5.0, 0.0, 0.0), (-5.0, 0.0, 0.0), 1.0)),
        (Waypoint(1, (20.0, 0.0, 0.0)), Waypoint(2, (1.0, 0.0, 0.0))),
    )
    for config in ALL_CONFIGS:
        result = allocate(inst, config)
        assert result.assignment.owner_of(1) == 2
        assert result.assignment.unassigned == ()


@pytest.mark.parametrize(("n", "m", "target"), [(2, 8, 1.05), (3, 10, 1.10)])
def test_auction_quality_against_the_optimum(n: int, m: int, target: float) -> None:
    ratios, ssi_ratios = [], []
    for seed in range(25):
        inst = random_instance(np.random.default_rng(seed), n, m)
        optimum = solve_min_makespan(compile_problem(inst)).makespan_us
        assert optimum is not None
        with_ls = allocate(inst).makespan_us
        alone = allocate(inst, SSI).makespan_us
        assert with_ls <= alone  # local search never worsens the makespan
        ratios.append(with_ls / optimum)
        ssi_ratios.append(alone / optimum)
    assert np.mean(ratios) <= target
    assert np.mean(ssi_ratios) <= 1.25


def test_local_search_keeps_locked_prefixes_and_unassigned() -> None:
    inst = random_instance(np.random.default_rng(2), 3, 9)
    inputs = EpochInputs(0, inst, SSI, ((1, (5, 6)), (2, (1,))))
    problem = inputs.compile()
    result = centralised_replay(inputs)
    improved = improve_assignment(problem, result.assignment)
    assert improved.route_of(1)[:2] == (5, 6)
    assert improved.route_of(2)[:1] == (1,)
    assert improved.unassigned == result.assignment.unassigned


def test_obstacles_are_routed_around_in_scenario_s3() -> None:
    # control.md §6.3: two drones, 8 waypoints at z = 10 m, a sphere at (20, 10, 10) with r = 0.5 m.
    wps = [(10, 10), (30, 10), (35, -8), (20, -10), (10, -15), (-5, -20), (-20, -5), (-15, 15)]
    drones = (
        Drone(1, (0.0, -2.0, 10.0), (0.0, -2.0, 10.0), 3.04),
        Drone(2, (0.0, 2.0, 10.0), (0.0, 2.0, 10.0), 3.04),
    )
    waypoints = tuple(Waypoint(k + 1, (float(x), float(y), 10.0)) for k, (x, y) in enumerate(wps))
    free = Instance(drones, waypoints)
    blocked = Instance(drones, waypoints, (Obstacle((20.0, 10.0, 10.0), 0.5),))
    free_problem, blocked_problem = compile_problem(free), compile_problem(blocked)
    for config in (AUCTION, CHAOS):
        result = allocate(blocked, config)
        check_partition(blocked, result)
        assert result.assignment.unassigned == ()
        # The same routes are never shorter with the obstacle than without it.
        on_free = evaluate_assignment(free_problem, result.assignment)
        for with_obstacle, without in zip(result.metrics, on_free.metrics, strict=True):
            assert with_obstacle.length_m >= without.length_m
    # (10,10,10) → (30,10,10) passes through the centre: 2·sqrt(10² − 1²) + arc with R = 0.5 + 0.5 m.
    expected_mm = 2 * np.sqrt(99.0) * 1000 + (np.pi - 2 * np.arccos(0.1)) * 1000
    assert blocked_problem.dist_mm[0, 1] == pytest.approx(expected_mm, abs=1)
    assert free_problem.dist_mm[0, 1] == 20_000


# ----------------------------------------------------------------------------------------------------
# Decentralized protocol: gossip invariance
# ----------------------------------------------------------------------------------------------------


def run_network(
    inputs: EpochInputs, rnd: random.Random, *, ring: bool, p_drop: float, p_dup: float
) -> tuple[dict[int, AllocationNode], dict[int, NodeOutput], dict[int, AllocationDone]]:
    """Deliver messages in random order with loss and duplication; re-publish when the network is idle."""
    ids = sorted(d.drone_id for d in inputs.instance.drones)
    nodes = {i: AllocationNode(inputs, i) for i in ids}
    if ring and len(ids) > 2:
        neighbours = {ids[k]: [ids[(k - 1) % len(ids)], ids[(k + 1) % len(ids)]] for k in range(len(ids))}
    else:
        neighbours = {i: [j for j in ids if j != i] for i in ids}
    pending: list[tuple[int, StateMessage]] = []
    verdicts: dict[int, NodeOutput] = {}
    done: dict[int, AllocationDone] = {}

    def emit(src: int, outputs: list[NodeOutput]) -> None:
        for out in outputs:
            if isinstance(out, Publish):
                pending.extend((dst, out.message) for dst in neighbours[src])
            elif isinstance(out, HashesAgreed | HashMismatch):
                verdicts[src] = out
            elif isinstance(out, AllocationDone):
                assert src not in done
                done[src] = out

    order = list(ids)
    rnd.shuffle(order)
    for i in order:
        emit(i, nodes[i].start())
    steps = 0
    while len(verdicts) < len(ids):
        steps += 1
        assert steps < 100_000
        if not pending:  # periodic re-publish after losses
            for i in ids:
                pending.extend((dst, nodes[i].state_message()) for dst in neighbours[i])
            continue
        k = rnd.randrange(len(pending))
        dst, msg = pending[k]
        if rnd.random() >= p_dup:
            pending.pop(k)
        if rnd.random() < p_drop:
            continue
        emit(dst, nodes[dst].handle(msg))
    return nodes, verdicts, done


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 1000),
    n=st.integers(2, 5),
    m=st.integers(1, 8),
    config=st.sampled_from(ALL_CONFIGS),
    ring=st.booleans(),
    p_drop=st.sampled_from([0.0, 0.2, 0.5]),
    p_dup=st.sampled_from([0.0, 0.3]),
    rnd=st.randoms(use_true_random=False),
)
def test_gossip_order_loss_and_duplication_do_not_change_the_assignment(
    seed: int,
    n: int,
    m: int,
    config: AllocatorConfig,
    ring: bool,
    p_drop: float,
    p_dup: float,
    rnd: random.Random,
) -> None:
    inst = random_instance(np.random.default_rng(seed), n, m, return_to_base=seed % 3 == 0)
    inputs = EpochInputs(seed % 5, inst, config)
    reference = centralised_replay(inputs)
    nodes, verdicts, done = run_network(inputs, rnd, ring=ring, p_drop=p_drop, p_dup=p_dup)
    for node in nodes.values():
        assert node.result.assignment == reference.assignment
        assert node.result.assignment_hash == reference.assignment_hash == assignment_hash(reference.assignment)
    assert all(v == HashesAgreed(reference.assignment_hash) for v in verdicts.values())
    assert sorted(done) == sorted(nodes)


def test_merge_is_idempotent_and_rejects_conflicts() -> None:
    inst = random_instance(np.random.default_rng(1), 3, 5)
    inputs = EpochInputs(2, inst, AUCTION)
    a, b = AllocationNode(inputs, 1), AllocationNode(inputs, 2)
    a.start()
    b.start()
    msg = a.state_message()
    assert b.merge(msg) is True
    assert b.merge(msg) is False  # duplicate: nothing new
    # Another epoch is ignored; other inputs or a forged bid are errors.
    assert b.merge(replace(msg, epoch=3)) is False
    with pytest.raises(RemoteProtocolError, match="inputs differ"):
        b.merge(replace(msg, inputs_digest="0" * 32))
    (own,) = msg.bids
    forged = replace(own, items=(replace(own.items[0], cost_us=own.items[0].cost_us + 1),))
    with pytest.raises(RemoteProtocolError, match="two different bids"):
        b.merge(replace(msg, bids=(forged,)))
    with pytest.raises(RemoteProtocolError, match="not a member"):
        b.merge(replace(msg, sender_id=99))
    with pytest.raises(LocalProtocolError):
        AllocationNode(inputs, 99)
    with pytest.raises(LocalProtocolError):
        _ = AllocationNode(inputs, 3).result


def test_hash_mismatch_is_reported() -> None:
    inst = random_instance(np.random.default_rng(4), 2, 3)
    inputs = EpochInputs(0, inst, AUCTION)
    a, b = AllocationNode(inputs, 1), AllocationNode(inputs, 2)
    a.start()
    b.start()
    for _ in range(10):
        a.handle(b.state_message())
        b.handle(a.state_message())
    assert a.done and b.done
    c = AllocationNode(inputs, 1)
    c.start()
    msg = b.state_message()
    out = c.handle(replace(msg, hashes=((2, "f" * 32),)))
    assert any(isinstance(o, HashMismatch) for o in out)


def test_publish_outputs_build_the_state_only_when_read() -> None:
    # The gossip layer uses Publish only as a marker and sends its own latest state once per batch: no
    # full state per output (it was ~10 % of a 10x100 epoch's CPU). Read, it is the node's state then.
    inputs = EpochInputs(0, random_instance(np.random.default_rng(11), 2, 4), AUCTION)
    a, b = AllocationNode(inputs, 1), AllocationNode(inputs, 2)
    (pub,) = [o for o in a.start() if isinstance(o, Publish)]
    assert pub.node is a and pub.message == a.state_message()
    outs = a.handle(next(o.message for o in b.start() if isinstance(o, Publish)))
    assert any(isinstance(o, Publish) for o in outs)
    assert pub.message == a.state_message() and pub.message.closed  # the latest state, never an older one


def test_a_drone_that_passed_is_not_waited_for() -> None:
    # Drone 2 has no usable battery: it passes in round 0 and the others finish without it.
    inst = random_instance(np.random.default_rng(9), 3, 5)
    dead = replace(inst.drones[1], battery=Battery(1.0, 0.0, draw_ah_per_m=0.1))
    inputs = EpochInputs(0, replace(inst, drones=(inst.drones[0], dead, inst.drones[2])), AUCTION)
    nodes = {i: AllocationNode(inputs, i) for i in (1, 2, 3)}
    first = {i: nodes[i].start() for i in nodes}
    # Drone 2 publishes its pass once, then goes silent; 1 and 3 only talk to each other afterwards.
    pass_msg = next(o.message for o in first[2] if isinstance(o, Publish))
    nodes[1].handle(pass_msg)
    nodes[3].handle(pass_msg)
    for _ in range(20):
        nodes[1].handle(nodes[3].state_message())
        nodes[3].handle(nodes[1].state_message())
    reference = centralised_replay(inputs)
    assert nodes[1].result.assignment == nodes[3].result.assignment == reference.assignment
    assert reference.assignment.route_of(2) == ()


# ----------------------------------------------------------------------------------------------------
# Re-allocation
# ----------------------------------------------------------------------------------------------------


def _fly_first_leg(inst: Instance, previous: Assignment) -> tuple[tuple[Drone, ...], set[int]]:
    """Each drone has just visited its first waypoint and reports that position."""
    positions = {w.waypoint_id: w.pos_enu_m for w in inst.waypoints}
    visited = {r.waypoint_ids[0] for r in previous.routes if r.waypoint_ids}
    drones = tuple(
        replace(d, pos_enu_m=positions[previous.route_of(d.drone_id)[0]]) if previous.route_of(d.drone_id) else d
        for d in inst.drones
    )
    return drones, visited


def test_drone_loss_reauctions_everything_and_keeps_current_targets() -> None:
    inst = random_instance(np.random.default_rng(11), 3, 10)
    previous = allocate(inst).assignment
    drones, visited = _fly_first_leg(inst, previous)
    survivors = tuple(d for d in drones if d.drone_id != 2)
    inputs = reallocation_inputs(replace(inst, drones=survivors), previous, epoch=1, visited=visited)
    result = centralised_replay(inputs)
    remaining = {w.waypoint_id for w in inst.waypoints} - visited
    check_partition(inputs.instance, result)
    assert result.assignment.unassigned == ()
    assert {w for r in result.assignment.routes for w in r.waypoint_ids} == remaining
    for drone_id in (1, 3):
        old = [w for w in previous.route_of(drone_id) if w not in visited]
        if old:  # the waypoint it is flying to stays first
            assert result.assignment.route_of(drone_id)[0] == old[0]
    assert dict(inputs.locked).keys() <= {1, 3}


def test_released_waypoint_is_not_kept_and_rejoining_drone_can_take_it() -> None:
    inst = random_instance(np.random.default_rng(12), 2, 8)
    previous = allocate(inst).assignment
    drones, visited = _fly_first_leg(inst, previous)
    route1 = [w for w in previous.route_of(1) if w not in visited]
    assert route1
    released = {route1[0]}
    # Drone 1 returns to base: it rejoins from its base with a fresh battery.
    battery = Battery(2.0, 0.3, draw_ah_per_m=0.001)
    rejoined = replace(drones[0], pos_enu_m=drones[0].base_enu_m, battery=battery.recharged())
    members = replace(inst, drones=(rejoined, drones[1]))
    inputs = reallocation_inputs(members, previous, epoch=1, visited=visited, released=released)
    locked = dict(inputs.locked)
    assert route1[0] not in locked.get(1, ())
    result = centralised_replay(inputs)
    assert result.assignment.unassigned == ()
    assert result.assignment.owner_of(route1[0]) in (1, 2)
    # Full re-auction when no current target is kept.
    full = reallocation_inputs(members, previous, epoch=1, visited=visited, released=released, current_targets={})
    assert full.locked == ()


def test_no_rebid_keeps_every_task_of_the_returning_drone() -> None:
    inst = random_instance(np.random.default_rng(13), 3, 9)
    previous = allocate(inst).assignment
    drones, visited = _fly_first_leg(inst, previous)
    route1 = tuple(w for w in previous.route_of(1) if w not in visited)
    released = set(route1[-1:])
    rejoined = replace(drones[0], pos_enu_m=drones[0].base_enu_m)
    survivors = (rejoined, drones[2])  # drone 2 has left: its tasks are orphans
    inputs = reallocation_inputs(
        replace(inst, drones=survivors), previous, epoch=1, visited=visited, released=released, rebid=False
    )
    result = centralised_replay(inputs)
    assert result.assignment.route_of(1)[: len(route1)] == route1  # released one included, same order
    route3 = tuple(w for w in previous.route_of(3) if w not in visited)
    assert result.assignment.route_of(3)[: len(route3)] == route3
    orphans = set(previous.route_of(2)) - visited
    assert orphans <= {w for r in result.assignment.routes for w in r.waypoint_ids}
    assert result.assignment.unassigned == ()


def _paper_battery_pair(charge2_ah: float) -> tuple[Instance, Assignment]:
    """The paper-battery run at drone 1's rejoin: drone 1 back from base with a full battery; drone 2 on
    its pad (charge ``charge2_ah``) keeping waypoint 8 of its epoch-0 route (5, 6, 7 visited); 2 and 3 were
    left unassigned (nobody could afford them)."""
    battery = Battery(1.0, 1.0, reserve_ah=0.1, draw_ah_per_m=0.005)  # range 180 m
    drones = (
        Drone(1, (0.0, -2.0, 10.0), (0.0, -2.0, 10.0), 3.0, battery),
        Drone(2, (0.0, 2.0, 10.0), (0.0, 2.0, 10.0), 3.0, replace(battery, charge_ah=charge2_ah)),
    )
    points = {1: (10.0, 10.0), 2: (30.0, 10.0), 3: (35.0, -8.0), 4: (20.0, -10.0), 5: (10.0, -15.0),
              6: (-5.0, -20.0), 7: (-20.0, -5.0), 8: (-15.0, 15.0)}
    inst = Instance(drones, tuple(Waypoint(w, (x, y, 10.0)) for w, (x, y) in points.items()), return_to_base=True)
    previous = Assignment((DroneRoute(1, (1, 4)), DroneRoute(2, (5, 6, 7, 8))), unassigned=(2, 3))
    return inst, previous


def test_no_rebid_keeps_the_tasks_of_a_drone_charging_on_its_pad() -> None:
    # Drone 2's charge (below its reserve) cannot fly its kept waypoint 8: planned with that charge, the
    # locked prefix was cut as battery-infeasible and 8 went to drone 1, while drone 2 kept it and flew it.
    inst, previous = _paper_battery_pair(0.05)
    inputs = reallocation_inputs(inst, previous, epoch=1, visited={1, 4, 5, 6, 7}, rebid=False)
    assert dict(inputs.locked) == {2: (8,)}
    assert inputs.compile().locked[1] == (inputs.compile().waypoint_index(8),)  # the prefix survives compiling
    assert inputs.instance.drone(2).battery == inst.drone(2).battery.recharged()  # type: ignore[union-attr]
    result = centralised_replay(inputs)
    check_partition(inputs.instance, result)
    assert result.assignment.route_of(2)[:1] == (8,)
    assert 8 not in result.assignment.route_of(1)
    assert {2, 3} <= set(result.assignment.route_of(1)) | set(result.assignment.route_of(2))  # only these auctioned
    # A drone whose charge covers its kept tasks is planned with the charge it reported.
    enough = reallocation_inputs(_paper_battery_pair(0.5)[0], previous, epoch=1, visited={1, 4, 5, 6, 7}, rebid=False)
    assert enough.instance.drone(2).battery.charge_ah == 0.5  # type: ignore[union-attr]
    assert centralised_replay(enough).assignment.route_of(2)[:1] == (8,)


def test_rebid_reauctions_what_a_low_drone_cannot_fly_and_keeps_reported_charges() -> None:
    # The mirror case: with rebidding a drone keeps only its current target, and only while its charge can
    # fly it (a drone that cannot has released its tasks and returns); nothing is planned as recharged.
    inst, previous = _paper_battery_pair(0.05)
    inputs = reallocation_inputs(inst, previous, epoch=1, visited={1, 4, 5, 6, 7}, current_targets={2: 8})
    assert inputs.instance.drones == inst.drones
    result = centralised_replay(inputs)
    check_partition(inputs.instance, result)
    assert result.assignment.route_of(2) == ()
    assert 8 in result.assignment.route_of(1)
    # With the charge to fly it, the current target stays first.
    inst, previous = _paper_battery_pair(0.5)
    inputs = reallocation_inputs(inst, previous, epoch=1, visited={1, 4, 5, 6, 7}, current_targets={2: 8})
    assert dict(inputs.locked) == {2: (8,)}
    assert centralised_replay(inputs).assignment.route_of(2)[:1] == (8,)


# ----------------------------------------------------------------------------------------------------
# JSON loader and the allocate output
# ----------------------------------------------------------------------------------------------------

GOOD = {
    "drones": [
        {"id": 1, "position": [0, -2, 10], "base": [0, -2, 10]},
        {"id": 2, "position": [0, 2, 10], "base": [0, 2, 10]},
    ],
    "waypoints": [
        {"id": 1, "position": [10, 10, 10]},
        {"id": 2, "position": [30, 10, 10]},
        {"id": 3, "position": [-5, -20, 10]},
    ],
    "speed_m_s": 3.0,
    "return_to_base": False,
    "obstacles": [{"center": [20, 10, 10], "radius": 0.5}],
}


def test_allocate_json_output_format() -> None:
    out = allocate_json(json.dumps(GOOD))
    assert set(out) == {"assignment", "makespan_s", "route_length_m", "unassigned", "assignment_hash"}
    assert set(out["assignment"]) == {"1", "2"}
    assert sorted(w for ws in out["assignment"].values() for w in ws) == [1, 2, 3]
    assert out["makespan_s"] == pytest.approx(max(out["route_length_m"].values()) / 3.0, rel=1e-6)
    assert out["unassigned"] == []
    json.dumps(out)  # serialisable
    assert allocate_json(GOOD) == out
    chaos = allocate_json(GOOD, CHAOS)
    assert sorted(w for ws in chaos["assignment"].values() for w in ws) == [1, 2, 3]
    inst = instance_from_dict(GOOD)
    assert inst.drone(2).speed_m_s == 3.0 and inst.obstacles[0].radius_m == 0.5


def _with(path: list[str | int], value: object, *, delete: bool = False) -> Any:
    doc = json.loads(json.dumps(GOOD))
    node = doc
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        (_with(["drones"], None, delete=True), "input: missing required key 'drones'"),
        (_with(["speed_m_s"], None, delete=True), "input: missing required key 'speed_m_s'"),
        (_with(["drones", 0, "base"], None, delete=True), "drones[0]: missing required key 'base'"),
        (_with(["waypoints", 1, "id"], None, delete=True), "waypoints[1]: missing required key 'id'"),
        (_with(["drones", 1, "position"], "abc"), 'drones[1].position: expected a list of 3 numbers, got "abc"'),
        (_with(["drones", 0, "id"], "1"), 'drones[0].id: expected an integer, got "1"'),
        (_with(["drones", 0, "id"], True), "drones[0].id: expected an integer, got true"),
        (_with(["speed_m_s"], "fast"), 'speed_m_s: expected a number, got "fast"'),
        (_with(["speed_m_s"], 0), "speed_m_s: must be > 0, got 0"),
        (_with(["return_to_base"], 1), "return_to_base: expected true or false, got 1"),
        (_with(["waypoints", 0, "position"], [1, 2]), "waypoints[0].position: expected a list of 3 numbers"),
        (_with(["obstacles", 0, "radius"], -1), "obstacles[0].radius: must be > 0, got -1"),
        (_with(["drones"], {"id": 1}), "drones: expected a list, got an object"),
        (_with(["drones"], []), "drones: must not be empty"),
        (_with(["waypoints"], []), "waypoints: must not be empty"),
        (_with(["drones", 1, "id"], 1), "drones[1].id: duplicate id 1"),
        (_with(["waypoints", 2, "id"], 2), "waypoints[2].id: duplicate id 2"),
        (_with(["drones", 0, "bsae"], [0, 0, 0]), "drones[0]: unknown key 'bsae'"),
        (_with(["drones", 0, "battery"], {"capacity_ah": 1.0, "charge_ah": 2.0}), "drones[0].battery.charge_ah"),
        (
            _with(["drones", 0, "position"], [0, 0, float("nan")]),
            "drones[0].position: coordinates must be finite, got [0, 0, NaN]",
        ),
        ([1, 2], "input: expected an object, got [1, 2]"),
    ],
)
def test_loader_errors_have_one_clear_message(doc: object, message: str) -> None:
    with pytest.raises(InstanceError) as info:
        instance_from_dict(doc)
    text = str(info.value)
    assert text.startswith(message)
    assert "\n" not in text
    assert isinstance(info.value, ValueError)


def test_loader_rejects_bad_json_text_and_drone_inside_obstacle() -> None:
    with pytest.raises(InstanceError, match=r"^invalid JSON: .*line 1, column"):
        instance_from_json('{"drones": [}')
    with pytest.raises(InstanceError, match="inside obstacles"):
        instance_from_dict(_with(["obstacles", 0, "center"], [0, -2, 10]))
    with pytest.raises(InstanceError, match="speed_m_s"):
        allocate_json(_with(["speed_m_s"], -3))
