"""The return-to-base flag of control.md §6.4."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.allocation.energy import EnergyModel, charge_needed_ah, should_return
from skybid.scenario import BatteryModel

MODEL = EnergyModel(capacity_ah=2.0, reserve_frac=0.1, hover_current_a=BatteryModel().hover_current_a(1.0),
                    cruise_speed_m_s=3.04)


def test_hover_current_at_1kg_matches_table_fit() -> None:
    assert MODEL.hover_current_a == pytest.approx(8.47, abs=0.02)


def test_needed_charge_formula() -> None:
    # 30 m to the waypoint and 40 m from it home: 70 m at 3.04 m/s with 1.15 x hover current, plus landing.
    q = charge_needed_ah(MODEL, (0.0, 0.0, 10.0), (30.0, 0.0, 10.0), (30.0, 40.0, 0.0))
    flight = 1.15 * MODEL.hover_current_a * (70.0 / 3.04) / 3600
    landing = MODEL.hover_current_a * (5.0 + 10.0) / 3600
    assert q == pytest.approx(flight + landing, rel=1e-12)


def test_flag_fires_exactly_when_charge_above_reserve_is_short() -> None:
    pos, wp, base = (0.0, 0.0, 10.0), (50.0, 0.0, 10.0), (0.0, 0.0, 0.0)
    need = charge_needed_ah(MODEL, pos, wp, base)
    assert not should_return(MODEL, MODEL.reserve_ah + need + 1e-9, pos, wp, base)
    assert should_return(MODEL, MODEL.reserve_ah + need - 1e-9, pos, wp, base)


@settings(max_examples=200, deadline=None)
@given(d1=st.floats(0, 200), d2=st.floats(0, 200), charge=st.floats(0, 2))
def test_farther_waypoints_never_lower_the_need(d1: float, d2: float, charge: float) -> None:
    near, far = sorted((d1, d2))
    q_near = charge_needed_ah(MODEL, (0.0, 0.0, 10.0), (near, 0.0, 10.0), (0.0, 0.0, 0.0))
    q_far = charge_needed_ah(MODEL, (0.0, 0.0, 10.0), (far, 0.0, 10.0), (0.0, 0.0, 0.0))
    assert q_far >= q_near
    if should_return(MODEL, charge, (0.0, 0.0, 10.0), (near, 0.0, 10.0), (0.0, 0.0, 0.0)):
        assert should_return(MODEL, charge, (0.0, 0.0, 10.0), (far, 0.0, 10.0), (0.0, 0.0, 0.0))


def test_invalid_model_rejected() -> None:
    with pytest.raises(ValueError):
        EnergyModel(capacity_ah=0.0, reserve_frac=0.1, hover_current_a=8.0, cruise_speed_m_s=3.0)
