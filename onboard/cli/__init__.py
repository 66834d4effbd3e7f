"""Command-line edges of the onboard module: `daemon` (``skybid onboard`` / ``python -m onboard``: one drone's
process) and `allocate` (``skybid allocate``: allocation alone, centralised or over zenoh). Argument parsing
lives here and nowhere else in `onboard`."""
