"""How the flight loop turns gossiped poses into the barrier's neighbours (`onboard.mission.runner`)."""

from __future__ import annotations

from onboard.gossip.zenoh_bus import PoseSeen
from onboard.mission.runner import NEIGHBOUR_STALE_S, NON_AVOIDING_ACC_M_S2, neighbours_from_poses


def _pose(wall_s: float, avoiding: bool) -> PoseSeen:
    return PoseSeen((1.0, 2.0, 10.0), (0.5, 0.0, 0.0), 1000, wall_s, avoiding)


def test_a_drone_whose_filter_flies_it_shares_the_separation() -> None:
    (n,) = neighbours_from_poses({2: _pose(10.0, True)}, 1, 10.1)
    assert n.drone_id == 2 and n.reciprocal and n.acc_bound_m_s2 == 0.0
    assert n.pos_enu_m == (1.0, 2.0, 10.0) and n.vel_enu_m_s == (0.5, 0.0, 0.0)


def test_a_drone_under_its_autopilot_leaves_the_whole_separation_to_us() -> None:
    (n,) = neighbours_from_poses({3: _pose(10.0, False)}, 1, 10.1)
    assert not n.reciprocal and n.acc_bound_m_s2 == NON_AVOIDING_ACC_M_S2 > 0.0


def test_own_and_stale_poses_are_not_neighbours() -> None:
    poses = {1: _pose(10.0, True), 2: _pose(10.0 - NEIGHBOUR_STALE_S - 0.01, True), 3: _pose(10.0, False)}
    assert [n.drone_id for n in neighbours_from_poses(poses, 1, 10.0)] == [3]
