"""The MAVLink 2 face of each simulated vehicle (pure: bytes in, bytes out, vehicle time passed in).

`server.VehicleServer` is one vehicle's endpoint, assembled from one part per protocol, each a class the
next extends (`base` <- `streams` <- `commands`, `mission`; `base` <- `setpoints`, `parameters`):

- `base`: the shared state (vehicle, channels, lockstep marks) and the send path through the link faults;
- `streams`: default stream rates per flavour, SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM, message builders;
- `commands`: COMMAND_LONG / COMMAND_INT and legacy SET_MODE, each answered with COMMAND_ACK;
- `setpoints`: SET_POSITION_TARGET_* and SET_ATTITUDE_TARGET, with each flavour's accepted frames;
- `parameters`: the parameter protocol; `mission`: the mission protocol (`skybid.missionproto`);
- `server`: channels, dispatch of each message to its part, the periodic output (`tick`), lockstep marks;
- `link_faults`: seeded loss, latency and outages of the link (used by `base`; knows nothing of the server).

What a command or setpoint *does* per flavour is the autopilot flavour's (`simvehicle.autopilot.px4`,
`.ardupilot`: mode decoding, acceptance, results). Only the wire dialect stays here, each an explicit
``self.flavor is ...`` branch in the part it belongs to: default streams and EKF_STATUS_REPORT (`streams`),
PX4's refused setpoint frames and force setpoints (`setpoints`), ArduPilot's boot text and unasked
HOME_POSITION (`server`).

Imports `simvehicle.mavlink`, `simvehicle.autopilot`, `simvehicle.world` and `skybid` (pymavlink only through
`skybid.mavcodec`); never the adapters (`simvehicle.run`, `.cli`, `.record`, `.faults`), and no I/O. A part
never imports `server`, which assembles them.
"""
