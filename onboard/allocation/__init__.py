"""Allocation (pure): who visits which waypoint. The auction (bidding rounds, chaos-bid), the route local search,
routing costs, the exact optimum for benchmarks, the instance model and the battery energy model.

Imports only `onboard.allocation` and `skybid`; no I/O, no zenoh, no pymavlink. Deterministic: the same
instance gives the same assignment bit for bit on every drone (allocation.md §3).
"""
