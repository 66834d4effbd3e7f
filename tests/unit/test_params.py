"""Unit tests of `simvehicle.world.params.QuadParams` (control.md §1.3, §2.4)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from simvehicle.world import params as pm
from simvehicle.world.params import PARAMS_SIZE, QuadParams, pack_params


def test_params_derived_values_match_design() -> None:
    p = QuadParams.paper()
    assert p.mass_kg == 0.65
    assert QuadParams.paper_battery().mass_kg == 1.0
    assert_allclose(p.arm_xy_m, 0.1626, atol=1e-4)
    assert_allclose(p.max_thrust_n, 27.2, atol=0.05)
    assert_allclose(p.hover_rotor_speed_rad_s, 507, atol=1.0)
    assert_allclose(QuadParams.paper_battery().hover_rotor_speed_rad_s, 629, atol=1.0)
    assert_allclose(p.hover_current_a, 4.66, atol=0.005)
    assert_allclose(QuadParams.paper_battery().hover_current_a, 8.47, atol=0.005)


def test_params_to_array_layout() -> None:
    p = QuadParams(mass_kg=0.8, inertia_kg_m2=(1e-2, 2e-2, 3e-2), att_filter_omega_rad_s=33.0)
    row = p.to_array()
    assert row.shape == (PARAMS_SIZE,)
    assert row.dtype == np.float64
    assert row[pm.P_MASS] == 0.8
    assert (row[pm.P_IX], row[pm.P_IY], row[pm.P_IZ]) == (1e-2, 2e-2, 3e-2)
    assert row[pm.P_ATT_OMEGA_F] == 33.0
    assert row[pm.P_TILT_MAX] == p.tilt_max_rad
    assert pack_params([p, QuadParams()]).shape == (2, PARAMS_SIZE)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mass_kg": 0.0},
        {"mass_kg": 10.0},  # cannot lift itself
        {"inertia_kg_m2": (1e-2, -1e-2, 1e-2)},
        {"tilt_max_rad": 2.0},
        {"motor_tau_s": float("nan")},
        {"avionics_current_a": -1.0},
    ],
)
def test_params_reject_invalid(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        QuadParams(**kwargs)


def test_params_are_frozen_and_layout_indices_unique() -> None:
    p = QuadParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mass_kg = 1.0  # type: ignore[misc]
    indices = sorted(getattr(pm, name) for name in dir(pm) if name.startswith("P_"))
    assert indices == list(range(PARAMS_SIZE))
