"""Seeded variants of a scenario for ``skybid batch`` (pure: a scenario document and a seed in, TOML text out).

Variant ``s`` of a scenario is the same file with

* ``seed = s``: it drives the scenario's generated waypoints (``[mission] random_waypoints``) and, unless
  ``[faults] seed`` is given, every random fault decision; an explicit ``faults.seed`` is replaced by ``s`` too;
* with jitter (the default), drawn from ``numpy.random.default_rng([s, JITTER_STREAM])``:
  every drone's base moved by up to ``BASE_JITTER_M`` in x and y (z kept), every listed waypoint by up to
  ``WAYPOINT_JITTER_M`` in x and y and ``WAYPOINT_JITTER_Z_M`` in z, a circle mission's start point by up to
  ``CIRCLE_START_JITTER_M`` in x and y and ``WAYPOINT_JITTER_Z_M`` in z (the circle itself and the obstacles
  stay: a sphere on the circle is the point of S2), and every battery capacity the file sets scaled by a factor
  in 1 ± ``PACK_JITTER_FRAC`` (the default 2 Ah pack is left alone);
* named ``NAME-seedS``.

Every draw keeps the clearances the scenario check asks for: waypoints and circle starts at least
``OBSTACLE_CLEARANCE_M`` beyond an obstacle's surface (as generated waypoints are), bases not under an
obstacle (horizontally ``OBSTACLE_CLEARANCE_M`` beyond its radius: take-offs go straight up), pads
``separation_m`` + 1 m apart, waypoints above ``MIN_ALT_M``. A draw that fails any check or the scenario's own
validation (`skybid.scenario.scenario_from_dict`) is drawn again, up to ``MAX_DRAWS`` times; the same scenario
and seed always give the same text.
"""

from __future__ import annotations

import copy
import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from skybid.scenario import Scenario, ScenarioError
from skybid.scenario_reader import scenario_from_dict

JITTER_STREAM = 0x5B1D  # a second seed word: the jitter's draws never coincide with the waypoint generator's
BASE_JITTER_M = 1.0
WAYPOINT_JITTER_M = 2.0
WAYPOINT_JITTER_Z_M = 0.5
CIRCLE_START_JITTER_M = 1.0
PACK_JITTER_FRAC = 0.05
OBSTACLE_CLEARANCE_M = 1.0
MIN_ALT_M = 2.0
MAX_DRAWS = 100


class VariantError(ValueError):
    """No valid variant could be drawn (the message says why)."""


@dataclass(frozen=True, slots=True)
class Variant:
    seed: int
    name: str
    toml: str
    scenario: Scenario


def variant(doc: dict[str, Any], seed: int, *, jitter: bool = True, source: str = "<memory>") -> Variant:
    """Variant ``seed`` of the parsed scenario document ``doc`` (not modified)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise VariantError(f"seed must be a non-negative integer, got {seed!r}")
    base_name = doc["name"] if isinstance(doc.get("name"), str) else source.rsplit("/", 1)[-1].removesuffix(".toml")
    rng = np.random.default_rng([seed, JITTER_STREAM])
    last: str = ""
    for _ in range(MAX_DRAWS if jitter else 1):
        out = copy.deepcopy(doc)
        out["name"] = f"{base_name}-seed{seed}"
        out["description"] = f"skybid batch variant {seed} of {base_name}" + (
            f": {doc['description']}" if isinstance(doc.get("description"), str) and doc["description"] else "")
        out["seed"] = seed
        if isinstance(out.get("faults"), dict) and "seed" in out["faults"]:
            out["faults"]["seed"] = seed
        if jitter:
            problem = _jitter(out, rng)
            if problem:
                last = problem
                continue
        text = dumps(out)
        try:
            scenario = scenario_from_dict(out, source=f"{source} (variant {seed})")
        except ScenarioError as err:
            last = str(err)
            continue
        return Variant(seed, out["name"], text, scenario)
    raise VariantError(f"no valid variant {seed} of {base_name} in {MAX_DRAWS if jitter else 1} draw(s): {last}")


def _obstacles(doc: dict[str, Any]) -> list[tuple[tuple[float, float, float], float]]:
    world = doc.get("world")
    raw = world.get("obstacles", []) if isinstance(world, dict) else []
    out = []
    for ob in raw if isinstance(raw, list) else []:
        if isinstance(ob, dict) and isinstance(ob.get("center"), list) and len(ob["center"]) == 3:
            c = ob["center"]
            out.append(((float(c[0]), float(c[1]), float(c[2])), float(ob.get("radius_m", 0.0))))
    return out


def _vec(v: Any) -> list[float] | None:
    if isinstance(v, list) and len(v) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        return [float(x) for x in v]
    return None  # left alone: the scenario's own validation reports it


def _jitter(doc: dict[str, Any], rng: np.random.Generator) -> str:
    """Move bases, waypoints, the circle start and packs in place; '' or the clearance a draw broke."""
    obstacles = _obstacles(doc)
    mission = doc.get("mission") if isinstance(doc.get("mission"), dict) else {}
    assert isinstance(mission, dict)
    takeoff_m = float(mission.get("takeoff_alt_m", 10.0))
    drones = doc.get("drones") if isinstance(doc.get("drones"), list) else []
    assert isinstance(drones, list)
    for d in drones:
        if not isinstance(d, dict):
            continue
        base = _vec(d.get("base"))
        if base is not None:
            base[0] += float(rng.uniform(-BASE_JITTER_M, BASE_JITTER_M))
            base[1] += float(rng.uniform(-BASE_JITTER_M, BASE_JITTER_M))
            d["base"] = [round(x, 3) for x in base]
            for c, r in obstacles:
                if c[2] - r < base[2] + takeoff_m + OBSTACLE_CLEARANCE_M and \
                        math.hypot(base[0] - c[0], base[1] - c[1]) < r + OBSTACLE_CLEARANCE_M:
                    return f"drone {d.get('id')}'s base under an obstacle"
        cap = d.get("battery_capacity_ah")
        if isinstance(cap, int | float) and not isinstance(cap, bool):
            d["battery_capacity_ah"] = round(float(cap) * float(rng.uniform(1 - PACK_JITTER_FRAC,
                                                                             1 + PACK_JITTER_FRAC)), 5)
    waypoints = mission.get("waypoints", [])
    for w in waypoints if isinstance(waypoints, list) else []:
        pos = _vec(w.get("position")) if isinstance(w, dict) else None
        if pos is None:
            continue
        problem = _move(pos, rng, WAYPOINT_JITTER_M, obstacles)
        if problem:
            return f"waypoint {w.get('id')} {problem}"
        w["position"] = [round(x, 3) for x in pos]
    circle = mission.get("circle")
    if isinstance(circle, dict):
        start = _vec(circle.get("start"))
        if start is not None:
            problem = _move(start, rng, CIRCLE_START_JITTER_M, obstacles)
            if problem:
                return f"circle start {problem}"
            circle["start"] = [round(x, 3) for x in start]
    return ""


def _move(pos: list[float], rng: np.random.Generator, xy_m: float,
          obstacles: list[tuple[tuple[float, float, float], float]]) -> str:
    pos[0] += float(rng.uniform(-xy_m, xy_m))
    pos[1] += float(rng.uniform(-xy_m, xy_m))
    pos[2] = max(MIN_ALT_M, pos[2] + float(rng.uniform(-WAYPOINT_JITTER_Z_M, WAYPOINT_JITTER_Z_M)))
    if any(math.dist(pos, c) < r + OBSTACLE_CLEARANCE_M for c, r in obstacles):
        return "too close to an obstacle"
    return ""


# -- TOML text -------------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise VariantError(f"cannot write the non-finite number {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    raise VariantError(f"cannot write a {type(v).__name__} as TOML")


def dumps(doc: dict[str, Any]) -> str:
    """TOML text of a scenario-shaped document: top-level tables as ``[table]``, arrays of tables as
    ``[[array]]``, anything deeper inline (``tomllib.loads(dumps(doc)) == doc``)."""
    head: list[str] = []
    sections: list[str] = []
    for k, v in doc.items():
        if isinstance(v, dict):
            sections.append(f"\n[{_key(k)}]")
            sections += _table_body(v)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                sections.append(f"\n[[{_key(k)}]]")
                sections += _table_body(item)
        else:
            head.append(f"{_key(k)} = {_value(v)}")
    return "\n".join(head + sections) + "\n"


def _table_body(t: dict[str, Any]) -> list[str]:
    lines = []
    for k, v in t.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):  # e.g. waypoints: one per line
            lines.append(f"{_key(k)} = [")
            lines += [f"  {_value(x)}," for x in v]
            lines.append("]")
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    return lines
