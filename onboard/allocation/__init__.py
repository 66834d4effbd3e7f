"""Allocation (pure): who visits which waypoint.

* `auction` — the replicated auction assembled: the per-drone `AllocationNode` and the centralised replay
  (`allocate`, `allocate_json`), over the same rounds;
* `epoch` — the allocator choice (`AllocatorKind`, `AllocatorConfig`), the shared `EpochInputs` and their
  digest, re-allocation inputs;
* `messages` — bids, round awards, the gossiped `StateMessage`, the protocol errors;
* `rounds` — the replicated round state and the bid-rule interface: closing and applying a round;
* `auction_rule` (SSI MiniMax, cheapest insertion) and `chaos_bid` (the paper's Algorithm 1) — the bid rules;
* `result` — the end of the auction (local search, leftover insertion), metrics, the ``skybid allocate``
  output object; `assignment` — the assignment value and its hash;
* `local_search` — the route improvement; `routing` — obstacle-aware integer-millimetre costs; `optimal` — the
  exact optimum for benchmarks; `instance` — the instance model; `energy` — the battery energy model.

Imports only `onboard.allocation` and `skybid`; no I/O, no zenoh, no pymavlink. Deterministic: the same
instance gives the same assignment bit for bit on every drone (allocation.md §3). The auction's parts are layered
and none imports `auction`, which assembles them: `assignment` and `messages` import no other part, `epoch`
imports `assignment`, `rounds` imports `epoch` and `messages`, and the two rules and `result` import `rounds`.
"""
