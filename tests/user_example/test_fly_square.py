"""How an outside user tests their MAVSDK script against skybid: only the installed pytest plugin's public
API (the ``skybid_world`` fixture and ``skybid.testing`` helpers). Kept as a test so docs/testing.md stays
true."""

import pytest

from skybid.testing import read_tlog

from .fly_square import fly_square

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


@pytest.mark.parametrize("flavor", ["px4"])
async def test_fly_square_reaches_every_corner(skybid_world, flavor):
    async with skybid_world(vehicles=1, flavor=flavor, speed="4") as world:
        corners = await fly_square(world.vehicles[0].mavsdk_url, side_m=5.0, alt_m=5.0)
    assert len(corners) == 4
    for (n, e), (want_n, want_e) in zip(corners, [(5, 0), (5, 5), (0, 5), (0, 0)], strict=True):
        assert abs(n - want_n) < 0.3 and abs(e - want_e) < 0.3


async def test_a_whole_fleet_flies_paper_multi(skybid_fleet):
    from skybid.testing import (
        assert_all_visited,
        assert_charge_never_below,
        assert_mission_completed,
        assert_no_collision,
        assert_separation_kept,
    )

    async with skybid_fleet("paper-multi") as fleet:
        first = await fleet.wait_for_event("visited", drone=1)
        assert first["waypoint"] == 1
        result = await fleet.result()
    assert_mission_completed(result)
    assert_all_visited(result)
    assert_no_collision(result)
    assert_separation_kept(result, 1.0)
    assert_charge_never_below(result, 0.5)
    # The vehicles' logs: every frame with its time, readable with pymavlink tools too.
    messages = read_tlog(fleet.out_dir / "vehicle1.tlog")
    positions = [m for _, m in messages if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(positions) > 1000
    stamps = [t for t, _ in messages]
    assert stamps == sorted(stamps)
