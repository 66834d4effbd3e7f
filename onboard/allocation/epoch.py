"""The shared inputs of an allocation epoch: the allocator choice, the instance and locked prefixes, their digest,
and how the next epoch's inputs are derived from the last one (pure).

The allocation of an epoch is a pure function of the epoch's shared inputs (:class:`EpochInputs`: member
set with each member's reported start state, open waypoints, obstacles, locked prefixes, allocator
config); every drone must hold identical ones, which :func:`inputs_digest` lets peers check (allocation.md §5).

Re-allocation (:func:`reallocation_inputs`): a new epoch over the unvisited waypoints among the new
member set. With ``rebid=True`` every unvisited waypoint is re-auctioned (allocation.md §4, strategy C),
except that each surviving drone keeps the waypoint it is currently flying to as a locked first waypoint
(changing target mid-leg wastes the leg flown so far; a released waypoint is never kept). With
``rebid=False`` every member keeps all its unvisited tasks, in order, as a locked prefix (the paper's
"without rebidding": a drone returning to recharge keeps its tasks, so it is planned with a recharged
battery when its charge cannot fly them) and only orphans of departed drones and previously unassigned
waypoints are auctioned, after the locked prefixes.
"""

from __future__ import annotations

import enum
import hashlib
import json
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field, replace

from onboard.allocation.assignment import Assignment
from onboard.allocation.instance import Instance
from onboard.allocation.routing import Problem, compile_problem

__all__ = ["AllocatorConfig", "AllocatorKind", "EpochInputs", "inputs_digest", "reallocation_inputs"]


class AllocatorKind(enum.Enum):
    """Which bid rule allocates the waypoints."""

    AUCTION = "auction"
    CHAOS_BID = "chaos-bid"


@dataclass(frozen=True, slots=True)
class AllocatorConfig:
    """Allocator choice and parameters (part of the shared epoch inputs).

    Attributes
    ----------
    kind : AllocatorKind
        Bid rule.
    local_search : bool
        Run :func:`~onboard.allocation.local_search.improve_routes` after the last round (default for
        ``AUCTION``; the paper's rule is run "as written", without it, by :meth:`chaos_bid`).
    horizon : int
        ``CHAOS_BID`` only: waypoints per trajectory bid (the paper: 3).
    j_from_route_end : bool
        ``CHAOS_BID`` only: price J from the end of the drone's committed route instead of including the
        committed route (allocation.md §4 measures both; including it is better and is the default).
    max_moves : int or None
        Cap on accepted inter-route local-search moves (None: 20·M + 100); a safety net, since every
        move strictly decreases a well-founded objective.
    """

    kind: AllocatorKind = AllocatorKind.AUCTION
    local_search: bool = True
    horizon: int = 3
    j_from_route_end: bool = False
    max_moves: int | None = None

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.max_moves is not None and self.max_moves < 0:
            raise ValueError(f"max_moves must be >= 0, got {self.max_moves}")

    @classmethod
    def auction(cls, *, local_search: bool = True) -> AllocatorConfig:
        """The default rule: SSI MiniMax with cheapest insertion, then local search."""
        return cls(kind=AllocatorKind.AUCTION, local_search=local_search)

    @classmethod
    def chaos_bid(cls, *, horizon: int = 3, j_from_route_end: bool = False) -> AllocatorConfig:
        """The paper's Algorithm 1 as written (no local search)."""
        return cls(kind=AllocatorKind.CHAOS_BID, local_search=False, horizon=horizon, j_from_route_end=j_from_route_end)

    @classmethod
    def for_kind(cls, kind: AllocatorKind) -> AllocatorConfig:
        """Default config of ``kind``."""
        return cls.auction() if kind is AllocatorKind.AUCTION else cls.chaos_bid()


@dataclass(frozen=True, slots=True)
class EpochInputs:
    """The shared inputs of one allocation epoch; every drone must hold identical ones.

    Attributes
    ----------
    epoch : int
        Epoch number (allocation.md §5.4: the highest epoch wins).
    instance : Instance
        Members with their reported start states, open waypoints, obstacles, ``return_to_base``.
    config : AllocatorConfig
        Bid rule and parameters.
    locked : tuple of (drone_id, waypoint ids)
        Prefixes kept by their drone (see :func:`onboard.allocation.routing.compile_problem`).
    """

    epoch: int
    instance: Instance
    config: AllocatorConfig = field(default_factory=AllocatorConfig)
    locked: tuple[tuple[int, tuple[int, ...]], ...] = ()

    def compile(self) -> Problem:
        """The integer-millimetre problem of this epoch."""
        return compile_problem(self.instance, dict(self.locked))


def inputs_digest(inputs: EpochInputs) -> str:
    """Stable hash of the epoch inputs (floats encoded exactly with ``float.hex``)."""

    def p(point: tuple[float, float, float]) -> list[str]:
        return [float(c).hex() for c in point]

    inst = inputs.instance
    canonical = {
        "epoch": inputs.epoch,
        "drones": [
            [
                d.drone_id,
                p(d.pos_enu_m),
                p(d.base_enu_m),
                float(d.speed_m_s).hex(),
                None
                if d.battery is None
                else [
                    float(x).hex()
                    for x in (
                        d.battery.capacity_ah,
                        d.battery.charge_ah,
                        d.battery.reserve_ah,
                        d.battery.draw_ah_per_m,
                        d.battery.draw_ah_per_s,
                        d.battery.landing_ah,
                    )
                ],
            ]
            for d in sorted(inst.drones, key=lambda d: d.drone_id)
        ],
        "waypoints": [[w.waypoint_id, p(w.pos_enu_m)] for w in sorted(inst.waypoints, key=lambda w: w.waypoint_id)],
        "obstacles": [[p(o.center_enu_m), float(o.radius_m).hex()] for o in inst.obstacles],
        "return_to_base": inst.return_to_base,
        "margin": float(inst.obstacle_margin_m).hex(),
        "config": [
            inputs.config.kind.value,
            inputs.config.local_search,
            inputs.config.horizon,
            inputs.config.j_from_route_end,
            inputs.config.max_moves,
        ],
        "locked": sorted([d, list(w)] for d, w in inputs.locked),
    }
    payload = b"skybid/epoch-inputs/v1\n" + json.dumps(canonical, separators=(",", ":"), sort_keys=True).encode()
    return hashlib.blake2b(payload, digest_size=16).hexdigest()


# ----------------------------------------------------------------------------------------------------
# Re-allocation
# ----------------------------------------------------------------------------------------------------


def reallocation_inputs(
    instance: Instance,
    previous: Assignment,
    *,
    epoch: int,
    visited: Collection[int] = (),
    released: Collection[int] = (),
    current_targets: Mapping[int, int] | None = None,
    rebid: bool = True,
    config: AllocatorConfig | None = None,
) -> EpochInputs:
    """Inputs of a new epoch after visits, releases or a membership change.

    Parameters
    ----------
    instance : Instance
        The new member set with each member's *current* start state (a drone that returned to base and
        rejoins: position = base, ``battery.recharged()``) and the mission's waypoints (visited ones are
        dropped here).
    previous : Assignment
        The assignment being flown.
    epoch : int
        The new epoch number.
    visited : collection of int
        Waypoint ids already visited (immutable facts; never re-allocated).
    released : collection of int
        Waypoint ids given up (e.g. on a return-to-base flag); never kept as a current target.
    current_targets : mapping drone id -> waypoint id, optional
        The waypoint each member is flying to right now. None: for every member, the first unvisited,
        unreleased waypoint of its previous route. Pass ``{}`` for a full re-auction.
    rebid : bool
        True: re-auction every unvisited waypoint, each member keeping only its current target
        (locked first). False (``--no-rebid``): every member keeps all its unvisited previous tasks, in
        order, released ones included; only orphans of drones that left and previously unassigned
        waypoints are auctioned, after the kept prefixes. A member whose reported charge cannot fly its
        kept prefix (it is returning for battery or charging) is planned with a recharged battery, so
        that the prefix is never cut as battery-infeasible and given to another drone.
    config : AllocatorConfig, optional
        Allocator of the new epoch (default: auction + local search).
    """
    visited_set = set(visited)
    released_set = set(released)
    remaining = tuple(w for w in instance.waypoints if w.waypoint_id not in visited_set)
    remaining_ids = {w.waypoint_id for w in remaining}
    members = {d.drone_id for d in instance.drones}
    previous_routes = previous.as_dict()
    locked: dict[int, tuple[int, ...]] = {}
    for drone_id in sorted(members):
        route = [w for w in previous_routes.get(drone_id, ()) if w in remaining_ids]
        if not rebid:
            if route:
                locked[drone_id] = tuple(route)
            continue
        if current_targets is None:
            target = next((w for w in route if w not in released_set), None)
        else:
            target = current_targets.get(drone_id)
        if target is not None and target in route and target not in released_set:
            locked[drone_id] = (target,)
    new_instance = Instance(
        drones=instance.drones,
        waypoints=remaining,
        obstacles=instance.obstacles,
        return_to_base=instance.return_to_base,
        obstacle_margin_m=instance.obstacle_margin_m,
    )
    if not rebid and locked:
        new_instance = _recharge_for_kept_tasks(new_instance, locked)
    return EpochInputs(epoch, new_instance, config or AllocatorConfig(), tuple(sorted(locked.items())))


def _recharge_for_kept_tasks(instance: Instance, locked: Mapping[int, tuple[int, ...]]) -> Instance:
    """Without rebidding, plan a member whose charge cannot fly its kept tasks with a recharged battery.

    Such a drone is returning for battery or charging on its pad: it keeps its tasks and flies them after
    recharging. Planned with its reported charge, :func:`~onboard.allocation.routing.compile_problem` would cut the kept
    prefix as battery-infeasible and auction the cut tasks to another drone while this one still flies
    them (both targeted the same waypoint).
    """
    problem = compile_problem(instance, locked)
    short = {
        drone_id
        for drone_id, prefix in zip(problem.drone_ids, problem.locked, strict=True)
        if len(prefix) < len(locked.get(drone_id, ()))
    }
    if not short:
        return instance
    drones = tuple(
        replace(d, battery=d.battery.recharged()) if d.drone_id in short and d.battery is not None else d
        for d in instance.drones
    )
    return replace(instance, drones=drones)
