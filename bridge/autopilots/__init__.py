"""Real autopilots in the loop (`skybid run --autopilot px4|arducopter`): one SITL process per drone, isolated,
ready, recorded and stopped by the launcher (docs/autopilots.md)."""
