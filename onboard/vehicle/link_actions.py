"""Actions: the procedures (arm, take off, land, ...) the application starts, one at a time, and the runner that
steps them.

Actions (`wait_ready`, `arm`, `takeoff`, `start_offboard`, `land`, `return_to_launch`, `disarm`,
`set_mode`) are small procedures, written as generators that yield "wait for this ACK" / "wait until this
holds or this deadline" steps; one runs at a time (a new one cancels the old) and ends with
`ActionFinished`. Flavour rules (mavlink-vehicle.md §2c, §2d, §4, §9):

* PX4: NAV_TAKEOFF with param7 = AMSL (home + relative), the vehicle climbs in AUTO.TAKEOFF then holds;
  OFFBOARD (DO_SET_MODE 6) only after setpoints have been streaming, confirmed by the HEARTBEAT.
* ArduPilot: GUIDED (DO_SET_MODE p2=4) before arming, NAV_TAKEOFF with param7 relative; GUIDED is the
  offboard mode. During the climb we hold at the takeoff target (a GUIDED position target is acted on).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Generator
from dataclasses import dataclass

from onboard.vehicle.link_commands import Params7, PendingCommand
from onboard.vehicle.link_config import (
    CMD_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    MODE_FLAG_CUSTOM_MODE_ENABLED,
    MODE_FLAG_SAFETY_ARMED,
    LinkConfig,
)
from onboard.vehicle.link_events import ActionFinished, ActionKind, CommandOutcome, OperatorTakeover
from onboard.vehicle.link_setpoints import LinkSetpoints
from onboard.vehicle.link_state import Deadline
from onboard.vehicle.telemetry import LandedState, PositionSetpoint
from skybid import flavors
from skybid.flavors import Flavor, FlightMode


@dataclass(slots=True, eq=False)
class _Wait:
    cond: Callable[[], bool]
    deadline: Deadline
    timed_out: bool = False


@dataclass(slots=True, eq=False)
class _AwaitCommand:
    command: PendingCommand

    @property
    def outcome(self) -> CommandOutcome:
        assert self.command.outcome is not None
        return self.command.outcome


_Step = _Wait | _AwaitCommand
#: A procedure returns None on success or the reason it failed.
_Proc = Generator[_Step, None, str | None]


@dataclass(slots=True, eq=False)
class _Procedure:
    action_id: int
    kind: ActionKind
    gen: _Proc
    step: _Step | None = None


class LinkActions(LinkSetpoints):
    """The action layer of `LinkCore` (not used on its own)."""

    def __init__(self, config: LinkConfig) -> None:
        super().__init__(config)
        # actions
        self._next_action = 1
        self._proc: _Procedure | None = None
        self._expected: frozenset[FlightMode] | None = None

    @property
    def action_running(self) -> ActionKind | None:
        return None if self._proc is None else self._proc.kind

    @property
    def monitoring(self) -> frozenset[FlightMode] | None:
        """The modes our actions lead to (None: not watching for a takeover)."""
        return self._expected

    # =========================================================================================================
    # actions
    # =========================================================================================================
    def wait_ready(self) -> int:
        """Finish when the vehicle is armable (pre-arm healthy, position flowing, home known)."""
        return self._start(ActionKind.WAIT_READY, self._proc_wait_ready())

    def arm(self) -> int:
        """Arm, retrying while the vehicle is not ready yet (ArduPilot: select GUIDED first)."""
        return self._start(ActionKind.ARM, self._proc_arm())

    def disarm(self) -> int:
        return self._start(ActionKind.DISARM, self._proc_disarm())

    def takeoff(self, alt_rel_m: float) -> int:
        """Take off to ``alt_rel_m`` above home and finish when the altitude is reached."""
        if not (math.isfinite(alt_rel_m) and alt_rel_m > 0):
            raise ValueError(f"takeoff altitude must be positive, got {alt_rel_m}")
        return self._start(ActionKind.TAKEOFF, self._proc_takeoff(alt_rel_m))

    def start_offboard(self) -> int:
        """Enter the mode in which our setpoints fly the vehicle: PX4 OFFBOARD, ArduPilot GUIDED."""
        return self._start(ActionKind.START_OFFBOARD, self._proc_offboard())

    def set_mode(self, mode: FlightMode) -> int:
        """Any mode the flavour has (e.g. HOLD); the HEARTBEAT must confirm it."""
        return self._start(ActionKind.SET_MODE, self._proc_mode_action(mode))

    def land(self, wait_disarmed: bool = False) -> int:
        """Land here; finish on the ground (and, if asked, once the vehicle has disarmed itself)."""
        return self._start(ActionKind.LAND, self._proc_land(wait_disarmed))

    def return_to_launch(self, wait_landed: bool = True) -> int:
        """Return home and land (finish on the ground, or as soon as the vehicle is in RTL)."""
        return self._start(ActionKind.RETURN_TO_LAUNCH, self._proc_rtl(wait_landed))

    def cancel_action(self) -> None:
        self._cancel_action("cancelled")

    def _start(self, kind: ActionKind, gen: _Proc) -> int:
        self._cancel_action(f"superseded by {kind.value}")
        aid = self._next_action
        self._next_action += 1
        self._proc = _Procedure(aid, kind, gen)
        self._advance()
        return aid

    def _cancel_action(self, why: str) -> None:
        p = self._proc
        if p is None:
            return
        self._proc = None
        p.gen.close()  # runs the procedure's `finally` (e.g. ends a quiet window)
        self._events.append(ActionFinished(p.action_id, p.kind, False, why))
        if p.kind is ActionKind.RESUME and not why.startswith(("superseded", "operator took over")):
            self._takeover(f"could not resume after a link-loss failsafe: {why}")

    def _advance(self) -> None:
        p = self._proc
        while p is not None and self._proc is p:
            if p.step is not None and not self._step_done(p.step):
                return
            try:
                p.step = next(p.gen)
            except StopIteration as stop:
                self._proc = None
                failure = stop.value
                self._events.append(ActionFinished(p.action_id, p.kind, failure is None, failure or "ok"))
                if failure is not None and p.kind is ActionKind.RESUME:
                    self._takeover(f"could not resume after a link-loss failsafe: {failure}")
                return

    def _step_done(self, step: _Step) -> bool:
        if isinstance(step, _AwaitCommand):
            return step.command.outcome is not None
        if step.cond():
            return True
        if self._expired(step.deadline):
            step.timed_out = True
            return True
        return False

    # -- helpers for procedures -------------------------------------------------------------------------------
    def _wait(self, cond: Callable[[], bool], duration_s: float) -> _Wait:
        return _Wait(cond, self._deadline(duration_s))

    def _sleep(self, duration_s: float) -> _Wait:
        return _Wait(lambda: False, self._deadline(duration_s))

    def _cmd(self, command: int, params: Params7) -> _AwaitCommand:
        return _AwaitCommand(self._command(command, params))

    def _monitor(self, *modes: FlightMode) -> None:
        self._expected = frozenset(modes)

    def _monitor_also(self, *modes: FlightMode) -> None:
        """Allow the current mode too while a mode change we asked for is on its way."""
        current = () if self._mode is None else (self._mode,)
        self._expected = frozenset((*modes, *current, *(self._expected or ())))

    def _takeover(self, reason: str) -> None:
        self._events.append(OperatorTakeover(self._mode, self._armed, reason))
        self._hold = None
        self._cancel_action(f"operator took over: {reason}")

    def _mode_params(self, mode: FlightMode) -> Params7:
        assert self._flavor is not None
        custom = flavors.encode_mode(self._flavor, mode)
        if self._flavor is Flavor.PX4:
            base = MODE_FLAG_CUSTOM_MODE_ENABLED | (MODE_FLAG_SAFETY_ARMED if self._armed else 0)
            nan = math.nan
            return (float(base), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF), nan, nan, nan, nan)
        return (float(MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom), 0.0, 0.0, 0.0, 0.0, 0.0)

    # -- procedures -------------------------------------------------------------------------------------------
    def _proc_wait_ready(self) -> _Proc:
        w = self._wait(lambda: self._ready, self.config.ready_timeout_s)
        yield w
        if w.timed_out:
            return self._not_ready_reason()
        return None

    def _not_ready_reason(self) -> str:
        if self._sysid is None:
            return "no vehicle heard"
        missing = [name for name, ok in (("pre-arm checks", self._prearm_ok and self._sys_status_seen),
                                         ("position estimate", self._sample_fresh()),
                                         ("home position", self._home is not None)) if not ok]
        return "vehicle not ready: no " + ", no ".join(missing) if missing else "vehicle not ready"

    def _proc_set_mode(self, mode: FlightMode) -> _Proc:
        if self._mode is mode:
            return None
        if self._expected is not None:
            self._monitor_also(mode)
        for _ in range(3):
            c = self._cmd(CMD_DO_SET_MODE, self._mode_params(mode))
            yield c
            if c.outcome is CommandOutcome.TEMPORARILY_REJECTED:
                yield self._sleep(0.5)
                continue
            if c.outcome is not CommandOutcome.ACCEPTED:
                return f"mode {mode.value}: {c.outcome.name}"
            refusals = self._late_refusals.get(CMD_DO_SET_MODE, 0)
            w = self._wait(functools.partial(self._mode_or_refused, mode, refusals), self.config.mode_timeout_s)
            yield w
            if self._mode is mode:
                return None
            if not w.timed_out:  # accepted on receipt, then refused (PX4: "currently not available"): retry soon
                yield self._sleep(0.5)
        return f"mode {mode.value}: not confirmed by the HEARTBEAT"

    def _mode_or_refused(self, mode: FlightMode, refusals_before: int) -> bool:
        return self._mode is mode or self._late_refusals.get(CMD_DO_SET_MODE, 0) > refusals_before

    def _proc_mode_action(self, mode: FlightMode) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        failure = yield from self._proc_set_mode(mode)  # widens what we watch for while it changes
        if failure is None and self._expected is not None:
            self._monitor(mode)
        return failure

    def _proc_arm(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if self._armed:
            return None
        if self._flavor is Flavor.ARDUPILOT and self._mode is not FlightMode.OFFBOARD:
            failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)  # GUIDED: takeoff needs it
            if failure is not None:
                return failure
        deadline = self._deadline(self.config.arm_timeout_s)
        rejected_while_ready = 0
        last = "no answer"
        while not self._armed:
            if self._expired(deadline):
                return f"arming: {last} for {self.config.arm_timeout_s:g} s"
            u = self._unset()
            c = self._cmd(CMD_ARM_DISARM, (1.0, 0.0, u, u, u, u, u))
            yield c
            last = c.outcome.name
            if c.outcome is CommandOutcome.ACCEPTED:
                w = self._wait(lambda: self._armed, self.config.mode_timeout_s)
                yield w
            elif c.outcome in (CommandOutcome.TEMPORARILY_REJECTED, CommandOutcome.FAILED):
                if self._ready:
                    rejected_while_ready += 1
                    if rejected_while_ready > 3:
                        return f"arming {c.outcome.name} although the vehicle reports ready"
                yield self._sleep(self.config.arm_retry_interval_s)
            else:
                return f"arming: {c.outcome.name}"
        return None

    def _proc_disarm(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._expected = None
        u = self._unset()
        while self._armed:
            c = self._cmd(CMD_ARM_DISARM, (0.0, 0.0, u, u, u, u, u))
            yield c
            if c.outcome is not CommandOutcome.ACCEPTED:
                return f"disarming: {c.outcome.name}"
            w = self._wait(lambda: not self._armed, self.config.mode_timeout_s)
            yield w
            if w.timed_out:
                return "disarming: not confirmed by the HEARTBEAT"
        return None

    def _proc_takeoff(self, alt_rel_m: float) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if not self._armed:
            return "takeoff: not armed"
        s = self._sample
        if s is None:
            return "takeoff: no position estimate"
        home = self._home
        if self._flavor is Flavor.PX4 and home is None:
            return "takeoff: home position unknown (PX4's takeoff altitude is AMSL)"
        base_z = home.pos_enu_m[2] if home is not None else s.pos_enu_m[2]
        target = (s.pos_enu_m[0], s.pos_enu_m[1], base_z + alt_rel_m)
        yaw = s.yaw_rad if math.isfinite(s.yaw_rad) else None
        # Samples are answered with a hold at the takeoff target: PX4 ignores it in AUTO.TAKEOFF, and it is
        # where the vehicle will be held afterwards. ArduPilot climbs *in GUIDED*, where any setpoint replaces
        # the takeoff, so by default the link is quiet until the altitude is reached (see guided_takeoff_hold).
        self._hold = PositionSetpoint(target, yaw)
        if self._flavor is Flavor.ARDUPILOT:
            self._monitor_also(FlightMode.OFFBOARD)
            failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)
            if failure is not None:
                return failure
            self._monitor(FlightMode.OFFBOARD)
            self._quiet = not self.config.guided_takeoff_hold
            try:
                return (yield from self._takeoff_climb(
                    self._cmd(CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt_rel_m)), target[2], alt_rel_m))
            finally:
                self._quiet = False
        assert home is not None
        self._monitor_also(FlightMode.TAKEOFF, FlightMode.HOLD)
        nan = math.nan
        c = self._cmd(CMD_NAV_TAKEOFF, (nan, nan, nan, nan, nan, nan, home.alt_amsl_m + alt_rel_m))
        return (yield from self._takeoff_climb(c, target[2], alt_rel_m))

    def _takeoff_climb(self, c: _AwaitCommand, target_up_m: float, alt_rel_m: float) -> _Proc:
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"takeoff: {c.outcome.name}"
        tol = self.config.takeoff_tolerance_m

        def reached() -> bool:
            now = self._sample
            return now is not None and now.pos_enu_m[2] >= target_up_m - tol

        w = self._wait(reached, self.config.takeoff_timeout_s)
        yield w
        if w.timed_out:
            return f"takeoff: {alt_rel_m:g} m not reached in {self.config.takeoff_timeout_s:g} s"
        return None

    def _proc_offboard(self) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        if not self._armed:
            return "offboard: not armed"
        if self._flavor is Flavor.PX4:
            # PX4 accepts OFFBOARD only while setpoints stream (COM_OF_LOSS_T); ours always do.
            w = self._wait(lambda: self._streaming_for(self.config.offboard_prestream_s),
                           self.config.offboard_prestream_s + self.config.mode_timeout_s)
            yield w
            if w.timed_out:
                return "offboard: no setpoint stream (no position samples?)"
        self._monitor_also(FlightMode.OFFBOARD)
        failure = yield from self._proc_set_mode(FlightMode.OFFBOARD)
        if failure is not None:
            return failure
        self._monitor(FlightMode.OFFBOARD)
        return None

    def _wait_on_ground(self, wait_disarmed: bool, what: str) -> _Proc:
        def down() -> bool:
            if wait_disarmed:
                return not self._armed
            return self._landed is LandedState.ON_GROUND or not self._armed

        w = self._wait(down, self.config.land_timeout_s)
        yield w
        if w.timed_out:
            return f"{what}: not on the ground after {self.config.land_timeout_s:g} s"
        self._hold = None
        return None

    def _proc_land(self, wait_disarmed: bool) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._monitor_also(FlightMode.LAND)
        u = self._unset()
        c = self._cmd(CMD_NAV_LAND, (u, u, u, math.nan, u, u, u))
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"land: {c.outcome.name}"
        w = self._wait(lambda: self._mode is FlightMode.LAND or not self._armed, self.config.mode_timeout_s)
        yield w
        if self._armed:
            self._monitor(FlightMode.LAND)
        return (yield from self._wait_on_ground(wait_disarmed, "land"))

    def _proc_rtl(self, wait_landed: bool) -> _Proc:
        if self._sysid is None:
            return "no vehicle"
        self._monitor_also(FlightMode.RTL, FlightMode.LAND)
        u = self._unset()
        c = self._cmd(CMD_NAV_RETURN_TO_LAUNCH, (u, u, u, u, u, u, u))
        yield c
        if c.outcome is not CommandOutcome.ACCEPTED:
            return f"return to launch: {c.outcome.name}"
        w = self._wait(lambda: self._mode is FlightMode.RTL or not self._armed, self.config.mode_timeout_s)
        yield w
        if self._armed:
            self._monitor(FlightMode.RTL, FlightMode.LAND)
        if not wait_landed:
            return None if not w.timed_out else "return to launch: not confirmed by the HEARTBEAT"
        return (yield from self._wait_on_ground(False, "return to launch"))
