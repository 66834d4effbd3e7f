"""Control (pure): the backstepping CLBF, the reference trajectories it tracks, the PID-BF and grid baselines, and
the geometry they share (spheres, fences, vectors).

The CLBF step is assembled in `clbf` (``clbf_step``, ``filtered_step``, the ``Controller`` interface and
``ClbfController``) from one module per part, in step order: `bypass` (bend the reference around predicted
conflicts), `clf` (the bounded-gradient CLF), `barriers` (one row n_jᵀa ≥ b_j per sphere, agent, fence
face), `switch` (the softplus switch and the filter that runs switch, QP and saturation on a nominal), `qp`
(the exact small QP), `saturation` (the achievable set A, prioritised saturation, attitude inversion);
`gains` holds its gains and inputs, `certificate` its output. The parts never import `clbf`.

Imports only `onboard.control` and `skybid`; no I/O, no zenoh, no pymavlink. Time and state come in as
arguments: a control step is a function of the vehicle's sample (its `time_boot_ms`) and the reference.
"""
