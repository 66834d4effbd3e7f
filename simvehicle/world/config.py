"""The simulator's view of a scenario: its ``[world]`` and ``[[drones]]`` as a `WorldConfig`.

The scenario schema and its validation live in `skybid.scenario` and `skybid.scenario_reader` (shared with the
onboard module and the launcher); this module only maps the validated values onto the simulator's types.
"""

from __future__ import annotations

import math
from pathlib import Path

from simvehicle.world.params import QuadParams
from simvehicle.world.world import Obstacle, VehicleSpec, WorldConfig
from skybid.scenario import Scenario, ScenarioError
from skybid.scenario_files import load_scenario

ConfigError = ScenarioError


def world_from_scenario(scenario: Scenario) -> WorldConfig:
    specs = tuple(
        VehicleSpec(
            sysid=d.drone_id, flavor=d.flavor, home_enu_m=d.base_enu_m, yaw_rad=math.radians(d.yaw_deg),
            quad=QuadParams.paper() if d.mass_kg == QuadParams.paper().mass_kg else QuadParams(mass_kg=d.mass_kg),
            battery_capacity_ah=d.battery_capacity_ah, initial_soc_frac=d.initial_soc_frac,
            prearm_delay_s=d.prearm_delay_s, collision_radius_m=d.collision_radius_m,
            charge_time_s=d.charge_time_s, param_overrides=d.params,
        )
        for d in scenario.drones)
    obstacles = tuple(Obstacle(o.center_enu_m, o.radius_m) for o in scenario.obstacles)
    try:
        return WorldConfig(specs, obstacles, scenario.origin)
    except ValueError as err:  # e.g. a mass the rotors cannot lift
        raise ScenarioError(f"{scenario.source}: {err}") from None


def load_world(name_or_path: str | Path) -> WorldConfig:
    return world_from_scenario(load_scenario(name_or_path))
