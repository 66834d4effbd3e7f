"""The simulated world (pure): vehicles' physics, batteries, contacts and the one clock.

- `physics`: the numba kernel (plant, RK4, attitude loop, mixer, battery, ground) that steps every vehicle;
- `quadrotor`: the same model in plain Python, one vehicle at a time (rows, rotations, mixer; tests, tools);
- `params`: `QuadParams`, the airframe and its packed row for the kernel;
- `contacts`: the contact kernel (vehicle-obstacle, vehicle-vehicle, hard ground impact);
- `world`: `World`, `SimVehicle`, `VehicleSpec`: the clock, each vehicle's autopilot tick, batteries, chargers,
  collision events;
- `config`: a scenario's ``[world]`` and ``[[drones]]`` as a `WorldConfig`.

Imports `simvehicle.world`, `simvehicle.autopilot` (each vehicle flies one) and `skybid`; never
`simvehicle.mavlink` or the adapters, and no I/O (`config` reads the scenario file through `skybid.scenario`).
Time is the world's ``t_s``, never the wall clock.
"""
