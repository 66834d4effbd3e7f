"""The autopilot of a flavour: `autopilot_class` is the `Autopilot` subclass for a `Flavor`, `make_autopilot` one
of them built."""

from __future__ import annotations

from simvehicle.autopilot.ardupilot import ArduPilotAutopilot
from simvehicle.autopilot.core import Autopilot
from simvehicle.autopilot.interface import Vec3, VehicleOptions
from simvehicle.autopilot.parameters import ParamTable
from simvehicle.autopilot.px4 import Px4Autopilot
from skybid.flavors import Flavor
from skybid.frames import GeoOrigin

_BY_FLAVOR: dict[Flavor, type[Autopilot]] = {Flavor.PX4: Px4Autopilot, Flavor.ARDUPILOT: ArduPilotAutopilot}


def autopilot_class(flavor: Flavor) -> type[Autopilot]:
    return _BY_FLAVOR[flavor]


def make_autopilot(flavor: Flavor, params: ParamTable, home_enu_m: Vec3, home_yaw_rad: float = 0.0,
                   options: VehicleOptions = VehicleOptions(), origin: GeoOrigin = GeoOrigin()) -> Autopilot:
    """One vehicle's autopilot, behaving as ``flavor`` does."""
    return _BY_FLAVOR[flavor](params, home_enu_m, home_yaw_rad, options, origin)
