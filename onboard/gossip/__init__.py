"""Gossip: how drones agree on the allocation without a centre.

* `bus` — the wire schema of every gossiped message (pure, versioned, golden-byte tested): the front door that
  callers use as ``bus.X``; its parts, one per family, are `bus_keys` (zenoh key layout, gossip and ``@mav``),
  `bus_wire` (payload envelope, strict field readers), `bus_records` (epoch records), `bus_states` (gossip
  states), `bus_progress` (progress, tasks, snapshots) and `bus_poses` (poses);
* `consensus` — the gossip state machine `GossipNode`: epochs, merge of bids, agreement (pure, no clock of its
  own: time comes in as an argument); around it, also pure: `events` (its events, outputs and counters),
  `membership` (the mission, which record wins, who should be a member, the next epoch's record) and `timers`
  (`GossipConfig`, re-publish back-off, the loss estimate, the record schedule);
* `roster` — epoch 0 from the drones that announce themselves (no scenario file);
* `zenoh_bus`, `zenoh_worker`, `zenoh_session`, `zenoh_config`, `zenoh_router` — the adapters: a drone's bus
  (asyncio API, declarations, inbox, faults), the worker thread that owns the core, bounded session open and
  close, zenoh sessions' configs in peer mode, and the optional router.

The pure modules import only `onboard.allocation`, `onboard.gossip` and `skybid`; only the `zenoh_*` adapters
import zenoh, asyncio or threads. The parts of `bus` never import `bus`. Nothing here speaks MAVLink.
"""
