"""The result of an epoch as a value (pure): one route per member and the unassigned waypoints, and the
stable hash that drones compare to agree on it (allocation.md §3: the same inputs give the same assignment
bit for bit on every drone, so equal hashes mean equal assignments).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

__all__ = ["Assignment", "DroneRoute", "assignment_hash"]


@dataclass(frozen=True, slots=True)
class DroneRoute:
    """One drone's waypoints in visiting order (locked prefix first)."""

    drone_id: int
    waypoint_ids: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Assignment:
    """Result of an epoch: one route per member (sorted by drone id) and the unassigned waypoints.

    Every waypoint of the epoch appears exactly once: in one route or in ``unassigned`` (sorted).
    """

    routes: tuple[DroneRoute, ...]
    unassigned: tuple[int, ...] = ()

    def route_of(self, drone_id: int) -> tuple[int, ...]:
        """Waypoint ids of ``drone_id`` (KeyError if not a member)."""
        for route in self.routes:
            if route.drone_id == drone_id:
                return route.waypoint_ids
        raise KeyError(drone_id)

    def as_dict(self) -> dict[int, tuple[int, ...]]:
        """``{drone_id: waypoint ids}``."""
        return {r.drone_id: r.waypoint_ids for r in self.routes}

    def owner_of(self, waypoint_id: int) -> int | None:
        """Drone id holding ``waypoint_id``, or None if unassigned or absent."""
        for route in self.routes:
            if waypoint_id in route.waypoint_ids:
                return route.drone_id
        return None


def assignment_hash(assignment: Assignment) -> str:
    """Stable hash of an assignment: blake2b-128 (hex) over a canonical JSON encoding of integer ids.

    Routes are encoded sorted by drone id with waypoints in visiting order, then the sorted unassigned ids.
    """
    canonical = {
        "routes": [[r.drone_id, list(r.waypoint_ids)] for r in sorted(assignment.routes, key=lambda r: r.drone_id)],
        "unassigned": sorted(assignment.unassigned),
    }
    payload = b"skybid/assignment/v1\n" + json.dumps(canonical, separators=(",", ":"), sort_keys=True).encode()
    return hashlib.blake2b(payload, digest_size=16).hexdigest()
