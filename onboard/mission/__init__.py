"""A drone's mission: the one loop that joins the vehicle link, the controller, the gossip and the battery.

* `runner` — **the mission runner**: one drone's route mission in a fleet (take-off, fly the agreed
  routes through the CLBF, release tasks on low charge, return, recharge, rejoin, land);
* `circle` — the single-drone circle missions (scenarios S1/S2);
* `phases` — the mission's pure state machine (battery policy included); `plan` — what every drone derives
  from the scenario (epoch 0, energy models);
* `supervisor` — stop, crash and operator takeover around a runner; `options` — the field daemon's options;
* `events`, `certlog`, `faults`, `dryrun` — event lines, certificate logs, injected faults, readiness check.

May import every other `onboard` subpackage and `skybid`; never `bridge` or `simvehicle`.
"""
