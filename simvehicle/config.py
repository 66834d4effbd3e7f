"""World configuration from a scenario file's ``[world]`` and ``[[drones]]`` tables (TOML).

Only the parts the simulator needs are read here; other top-level tables (``mission``, ``faults`` ...) belong to
other components and are left alone. Unknown keys inside the tables read here are errors.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from simvehicle.params import QuadParams
from simvehicle.world import Obstacle, VehicleSpec, WorldConfig
from skybid.flavors import Flavor
from skybid.frames import GeoOrigin


class ConfigError(ValueError):
    """A scenario file the simulator cannot use; the message names the file, the key and the problem."""


_WORLD_KEYS = {"origin", "obstacles", "ground_impact_m_s"}
_DRONE_KEYS = {"id", "base", "yaw_deg", "mass_kg", "battery_capacity_ah", "battery_reserve_frac", "initial_soc",
               "flavor", "prearm_delay_s", "collision_radius_m", "charge_time_s", "params"}


def _vec3(value: Any, where: str) -> tuple[float, float, float]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise ConfigError(f"{where}: expected [x, y, z] in metres, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _number(value: Any, where: str, positive: bool = False) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{where}: must be positive, got {value!r}")
    return float(value)


def world_from_dict(doc: dict[str, Any], source: str) -> WorldConfig:
    world = doc.get("world", {})
    if not isinstance(world, dict):
        raise ConfigError(f"{source}: [world] must be a table")
    for key in world:
        if key not in _WORLD_KEYS:
            raise ConfigError(f"{source}: unknown key world.{key} (known: {', '.join(sorted(_WORLD_KEYS))})")
    origin = GeoOrigin()
    if "origin" in world:
        o = world["origin"]
        if not isinstance(o, dict) or set(o) - {"lat_deg", "lon_deg", "alt_amsl_m"}:
            raise ConfigError(f"{source}: world.origin must be {{lat_deg, lon_deg, alt_amsl_m}}, got {o!r}")
        origin = GeoOrigin(*(_number(o.get(k, d), f"{source}: world.origin.{k}")
                             for k, d in (("lat_deg", origin.lat_deg), ("lon_deg", origin.lon_deg),
                                          ("alt_amsl_m", origin.alt_amsl_m))))
    obstacles = []
    for i, ob in enumerate(world.get("obstacles", [])):
        where = f"{source}: world.obstacles[{i}]"
        if not isinstance(ob, dict) or set(ob) - {"center", "radius_m"} or "center" not in ob:
            raise ConfigError(f"{where}: expected {{center = [x, y, z], radius_m = r}}, got {ob!r}")
        obstacles.append(Obstacle(_vec3(ob["center"], f"{where}.center"),
                                  _number(ob.get("radius_m"), f"{where}.radius_m", positive=True)))
    drones = doc.get("drones")
    if not isinstance(drones, list) or not drones:
        raise ConfigError(f"{source}: needs at least one [[drones]] table")
    specs = []
    for i, d in enumerate(drones):
        where = f"{source}: drones[{i}]"
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: must be a table")
        for key in d:
            if key not in _DRONE_KEYS:
                raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(_DRONE_KEYS))})")
        if "id" not in d or not isinstance(d["id"], int) or not 1 <= d["id"] <= 250:
            raise ConfigError(f"{where}.id: expected an integer 1..250, got {d.get('id')!r}")
        try:
            flavor = Flavor(d.get("flavor", "px4"))
        except ValueError:
            raise ConfigError(f"{where}.flavor: expected 'px4' or 'ardupilot', got {d.get('flavor')!r}") from None
        quad = QuadParams.paper()
        if "mass_kg" in d:
            quad = QuadParams(mass_kg=_number(d["mass_kg"], f"{where}.mass_kg", positive=True))
        params = d.get("params", {})
        if not isinstance(params, dict):
            raise ConfigError(f"{where}.params: expected a table of NAME = value")
        try:
            specs.append(VehicleSpec(
                sysid=d["id"], flavor=flavor, home_enu_m=_vec3(d.get("base", [0, 0, 0]), f"{where}.base"),
                yaw_rad=math.radians(_number(d.get("yaw_deg", 0.0), f"{where}.yaw_deg")), quad=quad,
                battery_capacity_ah=_number(d.get("battery_capacity_ah", 2.0), f"{where}.battery_capacity_ah", True),
                initial_soc_frac=_number(d.get("initial_soc", 1.0), f"{where}.initial_soc"),
                prearm_delay_s=(None if "prearm_delay_s" not in d
                                else _number(d["prearm_delay_s"], f"{where}.prearm_delay_s")),
                collision_radius_m=(None if "collision_radius_m" not in d
                                    else _number(d["collision_radius_m"], f"{where}.collision_radius_m")),
                charge_time_s=_number(d.get("charge_time_s", 0.0), f"{where}.charge_time_s"),
                param_overrides=tuple((str(k), _number(v, f"{where}.params.{k}")) for k, v in params.items()),
            ))
        except ValueError as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(f"{where}: {err}") from None
    try:
        return WorldConfig(tuple(specs), tuple(obstacles), origin,
                           ground_impact_m_s=_number(world.get("ground_impact_m_s", 2.0),
                                                     f"{source}: world.ground_impact_m_s", True))
    except ValueError as err:
        raise ConfigError(f"{source}: {err}") from None


def load_world(path: Path) -> WorldConfig:
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    return world_from_dict(doc, str(path))
