"""Command-line edges of the onboard module: `daemon` (``skybid onboard`` / ``python -m onboard``: one drone's
process) and `allocate` (``skybid allocate``: allocation alone, centralised or over zenoh). Argument parsing
lives here and nowhere else in `onboard`. The processes behind ``skybid allocate --over-zenoh`` live next to
it: `allocate_worker` (one drone's worker mode: its zenoh bus, JSON events on stdout, commands on stdin) and
`allocate_fleet` (the parent that opens a seed session and launches and drives the workers; tests and
benchmarks use it too). These open zenoh, processes and threads, so they stay out of the pure packages."""
