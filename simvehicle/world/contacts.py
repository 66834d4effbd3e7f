"""Contact detection between vehicles, obstacles and the ground (pure, no I/O): one numba kernel per tick.

The world calls `find_contacts` after every tick with the vehicles' positions. It writes one row per contact
into a preallocated array and returns how many it wrote; the world turns rows into `Collision` events. One
compiled call replaces the numpy broadcasting it used before, which cost more than the physics step itself
for a handful of vehicles (allocation of the N x M and N x N temporaries every 10 ms).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from simvehicle.world.physics import _jit

# Row layout of the output: kind, vehicle index, other index (obstacle index, vehicle index, or -1), value.
KIND_OBSTACLE, KIND_GROUND, KIND_VEHICLE = 0.0, 1.0, 2.0
ROW_KIND, ROW_INDEX, ROW_OTHER, ROW_VALUE = 0, 1, 2, 3

FloatArray = npt.NDArray[np.float64]


def capacity(n_vehicles: int, n_obstacles: int) -> int:
    """Rows the output array needs: every vehicle against every obstacle, the ground, every other vehicle."""
    return n_vehicles * n_obstacles + n_vehicles + n_vehicles * (n_vehicles - 1) // 2


@_jit
def find_contacts(pos_m: FloatArray, radii_m: FloatArray, obstacle_centers_m: FloatArray,
                  obstacle_radii_m: FloatArray, impact_speed_m_s: FloatArray, impact_limit_m_s: float,
                  out: FloatArray) -> int:
    """Write the contacts of this tick into ``out`` (see the row layout); return the row count.

    Obstacle and vehicle rows carry the penetration depth in metres, ground rows the impact speed in m/s.
    Vehicle pairs are reported once, lower index first.
    """
    n = pos_m.shape[0]
    k = 0
    for i in range(n):
        x, y, z = pos_m[i, 0], pos_m[i, 1], pos_m[i, 2]
        for j in range(obstacle_centers_m.shape[0]):
            dx = x - obstacle_centers_m[j, 0]
            dy = y - obstacle_centers_m[j, 1]
            dz = z - obstacle_centers_m[j, 2]
            depth = radii_m[i] + obstacle_radii_m[j] - math.sqrt(dx * dx + dy * dy + dz * dz)
            if depth > 0.0:
                out[k, 0], out[k, 1], out[k, 2], out[k, 3] = KIND_OBSTACLE, i, j, depth
                k += 1
        if impact_speed_m_s[i] > impact_limit_m_s:
            out[k, 0], out[k, 1], out[k, 2], out[k, 3] = KIND_GROUND, i, -1.0, impact_speed_m_s[i]
            k += 1
    for i in range(n):
        for j in range(i + 1, n):
            dx = pos_m[i, 0] - pos_m[j, 0]
            dy = pos_m[i, 1] - pos_m[j, 1]
            dz = pos_m[i, 2] - pos_m[j, 2]
            gap = radii_m[i] + radii_m[j] - math.sqrt(dx * dx + dy * dy + dz * dz)
            if gap > 0.0:
                out[k, 0], out[k, 1], out[k, 2], out[k, 3] = KIND_VEHICLE, i, j, gap
                k += 1
    return k
