"""Gossip: how drones agree on the allocation without a centre.

* `bus` — the wire schema of every gossiped message (pure, versioned, golden-byte tested);
* `consensus` — the gossip state machine: epochs, membership, merge of bids, agreement (pure, no clock of
  its own: time comes in as an argument);
* `roster` — epoch 0 from the drones that announce themselves (no scenario file);
* `zenoh_bus`, `zenoh_config`, `zenoh_router` — the adapters: zenoh sessions in peer mode, their configs, and
  the optional router.

The pure modules import only `onboard.allocation`, `onboard.gossip` and `skybid`; only the `zenoh_*` adapters
import zenoh, asyncio or threads. Nothing here speaks MAVLink.
"""
