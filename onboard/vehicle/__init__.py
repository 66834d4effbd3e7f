"""The vehicle: everything that speaks MAVLink to an autopilot (PX4, ArduPilot or skybid's simulated ones).

* `link_core` — the sans-I/O link: handshake, streams, commands, setpoints, failsafes, operator takeover;
  it is fed frames and the vehicle's time and returns frames to send and events;
* `telemetry` — the decoded vehicle state (samples in the vehicle's time, `time_boot_ms`);
* `link` — the asyncio adapter (UDP/TCP/serial, signing) around the core;
* `mavtap` — a copy of the vehicle's frames for the ground bridge, over zenoh.

Imports `onboard.gossip.bus` (the tap's schema) and `skybid`; never `onboard.mission`.
"""
