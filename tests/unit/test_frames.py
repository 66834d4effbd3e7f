"""Frame conversions at the MAVLink boundary: ENU/FLU <-> NED/FRD, Euler and quaternions, geodetic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from skybid import frames
from skybid.frames import GeoOrigin

coord = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(coord, coord, coord)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
roll_yaw = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
pitch = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll), body -> world."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
                              math.sin(yaw))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    r: np.ndarray = rz @ ry @ rx
    return r


ENU_TO_NED = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
FRD_TO_FLU = np.diag([1.0, -1, -1])


def _angle_close(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(frames.wrap_pi(a - b)) < tol


@given(vec3)
def test_enu_ned_round_trip(v: tuple[float, float, float]) -> None:
    assert frames.ned_to_enu(frames.enu_to_ned(v)) == v
    assert frames.enu_to_ned(frames.ned_to_enu(v)) == v


def test_enu_to_ned_axes() -> None:
    assert frames.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)  # east 1, north 2, up 3
    assert frames.ned_to_enu((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)


@given(roll_yaw, pitch, roll_yaw)
def test_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    back = frames.euler_ned_to_enu(*frames.euler_enu_to_ned(roll, pitch, yaw))
    assert back[0] == pytest.approx(roll, abs=1e-12) and back[1] == pytest.approx(pitch, abs=1e-12)
    assert _angle_close(back[2], yaw)


@settings(max_examples=200)
@given(roll_yaw, pitch, roll_yaw)
def test_euler_conversion_is_the_frame_change_of_the_rotation(roll: float, pitch: float, yaw: float) -> None:
    # R_ned_frd = T R_enu_flu F: the same physical attitude described in the other frame pair.
    expected = ENU_TO_NED @ _rot(roll, pitch, yaw) @ FRD_TO_FLU
    assert_allclose(_rot(*frames.euler_enu_to_ned(roll, pitch, yaw)), expected, atol=1e-9)


def test_heading_facing_east_is_ned_yaw_90_degrees() -> None:
    assert frames.euler_enu_to_ned(0.0, 0.0, 0.0) == pytest.approx((0.0, 0.0, math.pi / 2))
    assert frames.euler_enu_to_ned(0.0, 0.0, math.pi / 2)[2] == pytest.approx(0.0)  # facing north
    assert frames.euler_ned_to_enu(0.0, 0.0, math.pi)[2] == pytest.approx(-math.pi / 2)  # NED 180 = south


def test_nose_up_is_positive_pitch_in_ned_and_negative_in_enu() -> None:
    # FLU: positive rotation about +y (left) puts the nose down; FRD: about +y (right) puts it up.
    nose_flu = _rot(0.0, -0.3, 0.0) @ np.array([1.0, 0, 0])
    assert nose_flu[2] > 0  # ENU pitch -0.3 is nose up
    assert frames.euler_enu_to_ned(0.0, -0.3, 0.0)[1] == pytest.approx(0.3)


@given(vec3)
def test_body_rates_flu_to_frd(w: tuple[float, float, float]) -> None:
    assert frames.rates_flu_to_frd(w) == (w[0], -w[1], -w[2])
    assert_allclose(frames.rates_flu_to_frd(w), FRD_TO_FLU @ np.array(w))


@given(roll_yaw, pitch, roll_yaw)
def test_quaternion_euler_round_trip(roll: float, pitch: float, yaw: float) -> None:
    q = frames.quat_from_euler(roll, pitch, yaw)
    assert math.fsum(x * x for x in q) == pytest.approx(1.0)
    r, p, y = frames.euler_from_quat(q)
    assert _angle_close(r, roll, 1e-6) and p == pytest.approx(pitch, abs=1e-6) and _angle_close(y, yaw, 1e-6)


@given(roll_yaw, pitch, roll_yaw)
def test_quaternion_matches_rotation_matrix(roll: float, pitch: float, yaw: float) -> None:
    w, x, y, z = frames.quat_from_euler(roll, pitch, yaw)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    assert_allclose(r, _rot(roll, pitch, yaw), atol=1e-9)


def test_euler_from_quat_clamps_gimbal_lock() -> None:
    q = frames.quat_from_euler(0.0, math.pi / 2, 0.0)
    q = (q[0] * (1 + 1e-12), q[1], q[2] * (1 + 1e-12), q[3])  # |2(wy - zx)| slightly above 1
    assert frames.euler_from_quat(q)[1] == pytest.approx(math.pi / 2)


@given(st.floats(-100.0, 100.0))
def test_wrap_pi_range_and_equivalence(a: float) -> None:
    w = frames.wrap_pi(a)
    assert -math.pi <= w < math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


horizontal = st.floats(-5000.0, 5000.0)


@given(st.tuples(horizontal, horizontal, st.floats(-500.0, 3000.0)),
       st.floats(-80.0, 80.0), st.floats(-179.0, 179.0))
def test_geodetic_round_trip_within_a_millimetre(p: tuple[float, float, float], lat0: float, lon0: float) -> None:
    origin = GeoOrigin(lat0, lon0, 100.0)
    lat, lon, alt = origin.to_geodetic(p)
    assert math.dist(origin.to_enu(lat, lon, alt), p) < 1e-3


def test_geodetic_directions_and_scale() -> None:
    o = GeoOrigin()
    lat, lon, alt = o.to_geodetic((0.0, 1000.0, 10.0))  # 1 km north, 10 m up
    assert lat > o.lat_deg and lon == o.lon_deg and alt == o.alt_amsl_m + 10.0
    assert (lat - o.lat_deg) * 111_200 == pytest.approx(1000.0, rel=5e-3)  # ~111.2 km per degree of latitude
    lat, lon, _ = o.to_geodetic((1000.0, 0.0, 0.0))  # 1 km east: lon degrees shrink with cos(lat)
    assert lat == o.lat_deg
    assert (lon - o.lon_deg) * 111_320 * math.cos(math.radians(o.lat_deg)) == pytest.approx(1000.0, rel=5e-3)
    assert o.to_enu(o.lat_deg, o.lon_deg, o.alt_amsl_m) == (0.0, 0.0, 0.0)


def test_integer_scalings_round() -> None:
    assert frames.deg_to_e7(47.3977421) == 473977421
    assert frames.e7_to_deg(473977421) == pytest.approx(47.3977421)
    assert frames.m_to_mm(-1.2345) == -1234 and frames.m_to_mm(0.0005) in (0, 1)
    assert frames.m_s_to_cm_s(1.006) == 101
    assert isinstance(frames.deg_to_e7(1.0), int)
