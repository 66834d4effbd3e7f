"""Small 3-vector helpers and the obstacle / geofence value types shared by the control core.

Vectors are plain ``tuple[float, float, float]`` in the local ENU frame (metres, z up), not numpy arrays:
the controller works on 3-vectors, where one numpy ufunc call (~1 µs) costs more than the whole float
expression, and tuples are immutable, hashable and safe inside frozen dataclasses. Use :func:`vec3` to
convert a numpy array or list at the edge.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
"""A 3-vector (x, y, z) of floats; frame and unit are given by the name of the field that holds it."""

ZERO3: Vec3 = (0.0, 0.0, 0.0)
E3: Vec3 = (0.0, 0.0, 1.0)


def vec3(values: Iterable[float]) -> Vec3:
    """Convert any iterable of three numbers (list, tuple, numpy array) to a :data:`Vec3` of floats.

    Raises
    ------
    ValueError
        If ``values`` does not hold exactly three finite numbers.
    """
    x, y, z = (float(v) for v in values)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"non-finite vector ({x}, {y}, {z})")
    return (x, y, z)


def add(a: Vec3, b: Vec3) -> Vec3:
    """Return ``a + b``."""
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Vec3, b: Vec3) -> Vec3:
    """Return ``a - b``."""
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(k: float, a: Vec3) -> Vec3:
    """Return ``k * a``."""
    return (k * a[0], k * a[1], k * a[2])


def axpy(k: float, a: Vec3, b: Vec3) -> Vec3:
    """Return ``k * a + b``."""
    return (k * a[0] + b[0], k * a[1] + b[1], k * a[2] + b[2])


def dot(a: Vec3, b: Vec3) -> float:
    """Return the inner product ``aᵀb``."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a: Vec3, b: Vec3) -> Vec3:
    """Return the cross product ``a × b``."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm(a: Vec3) -> float:
    """Return the Euclidean norm ``|a|``."""
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def normalize(a: Vec3, fallback: Vec3 = E3) -> Vec3:
    """Return ``a/|a|``, or ``fallback`` when ``|a|`` is below 1e-12."""
    n = norm(a)
    if n < 1e-12:
        return fallback
    return (a[0] / n, a[1] / n, a[2] / n)


def distance(a: Vec3, b: Vec3) -> float:
    """Return ``|a - b|``."""
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


@dataclass(frozen=True, slots=True)
class Sphere:
    """A spherical obstacle (control.md §3.1).

    Parameters
    ----------
    center_enu_m
        Centre c_j, local ENU, m.
    radius_m
        Physical radius r_j, m. The controller inflates it by the vehicle radius and the margin δ
        (``ClbfGains.vehicle_radius_m``, ``ClbfGains.margin_m``).
    vel_enu_m_s
        Centre velocity u_j, ENU, m/s (zero for a static obstacle).
    acc_bound_m_s2
        Bound ā_j on the unknown acceleration of a moving, non-cooperating obstacle, m/s²; it is added to
        the barrier bound b_j (robust CBF, §3.2).
    """

    center_enu_m: Vec3
    radius_m: float
    vel_enu_m_s: Vec3 = ZERO3
    acc_bound_m_s2: float = 0.0

    def __post_init__(self) -> None:
        if not self.radius_m >= 0.0:
            raise ValueError(f"sphere radius must be >= 0, got {self.radius_m}")
        if not self.acc_bound_m_s2 >= 0.0:
            raise ValueError(f"acceleration bound must be >= 0, got {self.acc_bound_m_s2}")


@dataclass(frozen=True, slots=True)
class Geofence:
    """A cylindrical keep-in volume: horizontal radius around a base point, plus altitude limits.

    Each limit that is not ``None`` becomes one barrier row (control.md §3.1 machinery with a plane or
    cylinder distance instead of a sphere distance): ceiling h = z_max − z, floor h = z − z_min,
    cylinder h = R − |p_xy − base_xy|.

    Parameters
    ----------
    base_enu_m
        Base point, local ENU, m; only its x and y are used (centre of the cylinder).
    radius_m
        Maximum horizontal distance from the base point, m, or ``None``.
    alt_max_m
        Maximum local ENU z, m, or ``None``.
    alt_min_m
        Minimum local ENU z, m, or ``None`` (a floor; usually left off near take-off and landing).
    """

    base_enu_m: Vec3 = ZERO3
    radius_m: float | None = None
    alt_max_m: float | None = None
    alt_min_m: float | None = None

    def __post_init__(self) -> None:
        if self.radius_m is not None and not self.radius_m > 0.0:
            raise ValueError(f"geofence radius must be > 0, got {self.radius_m}")
        if self.alt_max_m is not None and self.alt_min_m is not None and not self.alt_max_m > self.alt_min_m:
            raise ValueError(f"geofence alt_max_m {self.alt_max_m} must exceed alt_min_m {self.alt_min_m}")
