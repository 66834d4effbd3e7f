"""The vehicle: everything that speaks MAVLink to an autopilot (PX4, ArduPilot or skybid's simulated ones).

The sans-I/O link core (fed frames and the vehicle's time; returns frames to send and events), pure, in layers,
each a base class of the next:

* `link_config` — `LinkConfig`, the MAVLink numbers the link uses, its errors;
* `link_events` — what the core reports (`LinkEvent`s, `CommandOutcome`, `ActionKind`) and its `LinkStats`;
* `link_state` — what the core knows of the vehicle, the vehicle clock and deadlines, the output queues;
* `link_commands` — COMMAND_LONG retries and ACK matching, the telemetry streams requested with them;
* `link_setpoints` — answering every sample (lockstep), SET_POSITION_TARGET_LOCAL_NED encoding;
* `link_actions` — arm, takeoff, offboard, land, ...: the procedures and their runner;
* `link_supervision` — our HEARTBEAT, link loss, readiness, operator takeover, failsafe resume;
* `link_receive` — discovery, the vehicle clock from ``time_boot_ms``, one handler per message;
* `link_core` — `LinkCore`, the entry points (receive, tick);
* `telemetry` — the decoded vehicle state (samples in the vehicle's time, `time_boot_ms`).

The asyncio side:

* `link` — `VehicleLink` / `open_link`, the adapter (wall clock, futures, samples, events) around the core;
* `link_errors` — the adapter's errors;
* `transports` — UDP, TCP and serial byte movers, and the endpoints they speak;
* `spinloop` — an event loop that busy-polls before it sleeps (lockstep runs with a core per process);
* `mavtap` — a copy of the vehicle's frames for the ground bridge, over zenoh.

Imports `onboard.gossip.bus` (the tap's schema) and `skybid`; never `onboard.mission`.
"""
