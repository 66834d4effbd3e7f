"""Poses on the bus: a drone's position and velocity at 20 Hz, for the other drones' barriers."""

from __future__ import annotations

from dataclasses import dataclass

from onboard.allocation.instance import Point3
from onboard.gossip.bus_wire import _I64_MAX, _bool, _drone_id, _int, _list, _p, _point


@dataclass(frozen=True, slots=True)
class Pose:
    """A drone's position and velocity at a vehicle time (20 Hz): what other drones' barriers need.

    ``avoiding`` is True while the drone's own barrier filter flies it, so it takes half of every
    separation; False under its autopilot (take-off, landing), on the ground, or yielded to an operator:
    the others must then keep the whole separation themselves.
    """

    drone_id: int
    time_boot_ms: int
    pos_enu_m: Point3
    vel_enu_m_s: Point3
    avoiding: bool = False


def _enc_pose(p: Pose) -> list[object]:
    return [p.drone_id, p.time_boot_ms, _p(p.pos_enu_m), _p(p.vel_enu_m_s), p.avoiding]


def _dec_pose(value: object, where: str) -> Pose:
    drone_id, t_ms, pos, vel, avoiding = _list(value, where, 5)
    return Pose(_drone_id(drone_id, f"{where}.drone_id"), _int(t_ms, f"{where}.time_boot_ms", 0, _I64_MAX),
                _point(pos, f"{where}.pos_enu_m"), _point(vel, f"{where}.vel_enu_m_s"),
                _bool(avoiding, f"{where}.avoiding"))
