"""Control (pure): the backstepping CLBF, the reference trajectories it tracks, the PID-BF and grid baselines, and
the geometry they share (spheres, fences, vectors).

Imports only `onboard.control` and `skybid`; no I/O, no zenoh, no pymavlink. Time and state come in as
arguments: a control step is a function of the vehicle's sample (its `time_boot_ms`) and the reference.
"""
