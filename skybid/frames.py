"""Frame conversions, applied only at the MAVLink boundary.

Everything inside skybid (scenarios, control cores, physics, results) uses a local **ENU** frame in metres,
z up, with **FLU** body axes. MAVLink speaks **NED** / **FRD**, geodetic coordinates and scaled integers. This
module is the one place where the two meet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

#: WGS-84 semi-major axis and first eccentricity squared.
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def enu_to_ned(v_enu: Vec3) -> Vec3:
    """ENU vector (east, north, up) -> NED vector (north, east, down)."""
    return (v_enu[1], v_enu[0], -v_enu[2])


def ned_to_enu(v_ned: Vec3) -> Vec3:
    """NED vector (north, east, down) -> ENU vector (east, north, up). Its own inverse's mirror."""
    return (v_ned[1], v_ned[0], -v_ned[2])


def euler_enu_to_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Vec3:
    """ZYX Euler angles of FLU-in-ENU -> ZYX Euler angles of FRD-in-NED.

    Roll is unchanged, pitch changes sign (FLU +y points left), yaw is measured from north clockwise
    instead of from east counter-clockwise.
    """
    return (roll_rad, -pitch_rad, wrap_pi(math.pi / 2 - yaw_rad))


def euler_ned_to_enu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Vec3:
    """ZYX Euler angles of FRD-in-NED -> ZYX Euler angles of FLU-in-ENU (inverse of `euler_enu_to_ned`)."""
    return (roll_rad, -pitch_rad, wrap_pi(math.pi / 2 - yaw_rad))


def rates_flu_to_frd(w_flu: Vec3) -> Vec3:
    """Body rates about FLU axes -> body rates about FRD axes."""
    return (w_flu[0], -w_flu[1], -w_flu[2])


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles -> unit quaternion (w, x, y, z)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def euler_from_quat(q_wxyz: tuple[float, float, float, float]) -> Vec3:
    """Unit quaternion (w, x, y, z) -> ZYX Euler angles (roll, pitch, yaw) in radians."""
    w, x, y, z = q_wxyz
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return (roll, pitch, yaw)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Geodetic origin of the local ENU frame (flat-earth tangent plane; mm-accurate over a few km)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def _radii_m(self) -> tuple[float, float]:
        lat = math.radians(self.lat_deg)
        s2 = math.sin(lat) ** 2
        r_meridian = _WGS84_A_M * (1 - _WGS84_E2) / (1 - _WGS84_E2 * s2) ** 1.5
        r_normal = _WGS84_A_M / math.sqrt(1 - _WGS84_E2 * s2)
        return r_meridian, r_normal * math.cos(lat)

    def to_geodetic(self, p_enu_m: Vec3) -> Vec3:
        """Local ENU position -> (lat_deg, lon_deg, alt_amsl_m)."""
        r_n, r_e = self._radii_m()
        return (
            self.lat_deg + math.degrees(p_enu_m[1] / r_n),
            self.lon_deg + math.degrees(p_enu_m[0] / r_e),
            self.alt_amsl_m + p_enu_m[2],
        )

    def to_enu(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> Vec3:
        """(lat_deg, lon_deg, alt_amsl_m) -> local ENU position in metres."""
        r_n, r_e = self._radii_m()
        return (
            math.radians(lon_deg - self.lon_deg) * r_e,
            math.radians(lat_deg - self.lat_deg) * r_n,
            alt_amsl_m - self.alt_amsl_m,
        )


# MAVLink integer scalings, named so that call sites read as units.
def deg_to_e7(deg: float) -> int:
    return round(deg * 1e7)


def e7_to_deg(e7: int) -> float:
    return e7 * 1e-7


def m_to_mm(m: float) -> int:
    return round(m * 1000.0)


def m_s_to_cm_s(v: float) -> int:
    return round(v * 100.0)
