"""The autopilot inside each simulated vehicle (pure): the flight-mode state machine and what it flies with.

- `interface`: the values crossing the autopilot's boundary (setpoints, sensed state, inner command, events);
- `flavor`: `FlavorRules`, the one interface a flavour implements (its constants and decision hooks);
- `core`: `Autopilot`, the state machine both flavours share (arming, modes, RTL, missions, the control tick);
- `px4`, `ardupilot`: the flavours, each `Autopilot` subclass holding everything that flavour does differently;
- `factory`: `make_autopilot(flavor, ...)`, the one place that chooses a flavour's class;
- `guidance`: the position/velocity controller (target -> desired acceleration);
- `parameters`: the live parameter table (both flavours' names, defaults and wire encodings).

Imports only `simvehicle.autopilot` and `skybid`: never `simvehicle.world`, `simvehicle.mavlink`, the adapters,
or any I/O. Time comes in as the vehicle's ``now``. Within the package: the flavours import `core`, `core`
imports `flavor`, and only `factory` imports the flavours.
"""
