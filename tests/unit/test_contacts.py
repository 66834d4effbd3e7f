"""The contact kernel against a brute-force reference over random scenes."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from simvehicle.world import contacts

coord = st.floats(-3.0, 3.0)
point = st.tuples(coord, coord, coord)


def _reference(pos: list[tuple[float, float, float]], radii: list[float], obstacles: list[tuple[tuple[float, float,
               float], float]], impacts: list[float], limit: float) -> list[tuple[float, int, int, float]]:
    rows: list[tuple[float, int, int, float]] = []
    for i, p in enumerate(pos):
        for j, (c, r) in enumerate(obstacles):
            depth = radii[i] + r - math.dist(p, c)
            if depth > 0:
                rows.append((contacts.KIND_OBSTACLE, i, j, depth))
        if impacts[i] > limit:
            rows.append((contacts.KIND_GROUND, i, -1, impacts[i]))
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            gap = radii[i] + radii[j] - math.dist(pos[i], pos[j])
            if gap > 0:
                rows.append((contacts.KIND_VEHICLE, i, j, gap))
    return rows


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(point, st.floats(0.0, 1.0), st.floats(0.0, 5.0)), min_size=1, max_size=6),
       st.lists(st.tuples(point, st.floats(0.1, 2.0)), max_size=3))
def test_kernel_finds_exactly_the_contacts_of_a_brute_force_check(
        vehicles: list[tuple[tuple[float, float, float], float, float]],
        obstacles: list[tuple[tuple[float, float, float], float]]) -> None:
    pos = [v[0] for v in vehicles]
    radii = [v[1] for v in vehicles]
    impacts = [v[2] for v in vehicles]
    # The world hands the kernel a strided view of its state array: test the same layout.
    state = np.zeros((len(pos), 17))
    state[:, 0:3] = pos
    out = np.zeros((contacts.capacity(len(pos), len(obstacles)), 4))
    n = contacts.find_contacts(state[:, 0:3], np.array(radii), np.array([o[0] for o in obstacles]).reshape(-1, 3),
                               np.array([o[1] for o in obstacles], dtype=np.float64), np.array(impacts), 2.0, out)
    got = [(k, int(i), int(j), v) for k, i, j, v in out[:n].tolist()]
    want = _reference(pos, radii, obstacles, impacts, 2.0)
    assert [(k, i, j) for k, i, j, _ in got] == [(k, i, j) for k, i, j, _ in want]
    assert np.allclose([v for *_, v in got], [v for *_, v in want])
