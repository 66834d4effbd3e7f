"""simvehicle: simulated MAVLink 2 quadrotors that behave like PX4 / ArduPilot, on one world clock.

Pure cores, in dependency order (each imports only those before it, and `skybid`):

- `simvehicle.autopilot`: the flight-mode state machine, one module per flavour behind `FlavorRules`;
- `simvehicle.world`: physics kernel, airframes, contacts, the world and its clock (vehicles fly autopilots);
- `simvehicle.mavlink`: each vehicle's MAVLink server, one part per protocol, and the link faults.

Adapters and assembly at the top, which may import every core: `run` (asyncio UDP/TCP endpoints and the
real-time / lockstep clock), `record` (tlogs, event log, trace CSV), `faults` (a scenario's faults applied
to a run), `cli` (``skybid sim`` / ``python -m simvehicle``). Nothing here imports `onboard` or `bridge`.
"""
