"""Watching over the link and the vehicle: our HEARTBEAT, link loss, readiness, and what a mode change while we fly
means (an operator takeover, or a failsafe during a link loss that the link resumes from).

We announce ourselves with a 1 Hz HEARTBEAT as an onboard controller (type 18, autopilot 8), sysid = the
vehicle's, compid 191 by default. The link is lost after ``link_timeout_s`` of vehicle time without the
vehicle's HEARTBEAT or ``silence_timeout_wall_s`` of wall time without any frame.

Operator takeover
-----------------
While we fly, a mode outside the set our own actions lead to (e.g. a GCS switching to
Hold, RTL or Land, or a failsafe leaving OFFBOARD) or an uncommanded disarm is reported as `OperatorTakeover`;
the running action is cancelled and the core stops asserting anything until the application acts again.

A mode change right after a silence (the vehicle clock jumped, or the link was lost while we flew) is the
vehicle's link-loss failsafe, not an operator: with ``resume_after_link_loss`` the link re-enters the offboard
mode (`FailsafeResume`) if the vehicle is still armed and flying.
"""

from __future__ import annotations

from onboard.vehicle.link_actions import LinkActions
from onboard.vehicle.link_config import (
    MAV_AUTOPILOT_INVALID,
    MAV_STATE_ACTIVE,
    MAV_STATE_POWEROFF,
    MAV_TYPE_ONBOARD_CONTROLLER,
    LinkConfig,
)
from onboard.vehicle.link_events import ActionKind, FailsafeResume, LinkLost, ReadyChanged
from onboard.vehicle.link_state import Deadline
from onboard.vehicle.telemetry import LandedState
from skybid.flavors import FlightMode

FAILSAFE_GAP_S = 0.5  # vehicle seconds without telemetry that make a mode change a link-loss failsafe
FAILSAFE_DECIDE_WALL_S = 0.5  # wall seconds to wait for the telemetry that decides it
HEARTBEAT_GAP_S = 1.5  # vehicle seconds between two HEARTBEATs (1 Hz) that mean the link was silent


class LinkSupervision(LinkActions):
    """The supervision layer of `LinkCore` (not used on its own)."""

    def __init__(self, config: LinkConfig) -> None:
        super().__init__(config)
        self._ever_connected = False
        self._last_hb_vehicle_s: float | None = None
        self._last_rx_wall_s = 0.0
        self._next_hb: Deadline | None = None
        self._lost_while_flying = False  # the link went while we flew: a failsafe mode change is expected
        self._last_hb_wall_s: float | None = None
        # A mode change seen while flying, waiting for the next vehicle time: (reason, vehicle time, wall time).
        self._pending_takeover: tuple[str, float | None, float] | None = None

    # =========================================================================================================
    # heartbeat, link, readiness
    # =========================================================================================================
    def _heartbeat_due(self) -> None:
        d = self._next_hb
        if d is not None and not self._expired(d):
            return
        self._send(self.codec.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                   MAV_STATE_ACTIVE, 3))
        # 1 Hz of vehicle time, and at least 1 Hz of wall time (a lockstep world may be waiting for us).
        self._next_hb = Deadline(None if self._vehicle_s is None else self._vehicle_s + 1.0, self._wall_s + 1.0)

    def goodbye(self) -> None:
        """Queue a last HEARTBEAT with MAV_STATE_POWEROFF: this companion stops now. A lockstep simulator
        stops waiting for our answers at once instead of after its grace period; an autopilot ignores it."""
        self._send(self.codec.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                   MAV_STATE_POWEROFF, 3))

    def _check_link(self) -> None:
        if not self._connected:
            return
        reason = None
        if (self._vehicle_s is not None and self._last_hb_vehicle_s is not None
                and self._vehicle_s - self._last_hb_vehicle_s > self.config.link_timeout_s):
            reason = f"no HEARTBEAT for {self.config.link_timeout_s:g} s of vehicle time"
        elif self._wall_s - self._last_rx_wall_s > self.config.silence_timeout_wall_s:
            reason = f"nothing received for {self.config.silence_timeout_wall_s:g} s"
        if reason is None:
            return
        self._connected = False
        # Flying on our setpoints when it went: a mode change seen when it is back is the failsafe's doing.
        self._lost_while_flying = self._expected is not None and self._armed and self._proc is None
        self._events.append(LinkLost(reason))
        # Waiting for readiness goes on across a drop (ready needs the link; its own deadline bounds it): a lockstep
        # world that waits its grace for one slow starter silences every other drone for that long at start-up.
        if self._proc is not None and self._proc.kind is not ActionKind.WAIT_READY:
            self._cancel_action(f"link lost: {reason}")

    def _update_ready(self) -> None:
        ready = (self._connected and self._sys_status_seen and self._prearm_ok and self._sample_fresh()
                 and self._home is not None)
        if ready != self._ready:
            self._ready = ready
            self._events.append(ReadyChanged(ready))

    # =========================================================================================================
    # operator takeover, failsafe resume
    # =========================================================================================================
    def _check_takeover(self, was_armed: bool) -> None:
        expected = self._expected
        if expected is None:
            return
        if was_armed and not self._armed:
            self._expected = None
            landing = FlightMode.LAND in expected or FlightMode.RTL in expected
            if self._landed is LandedState.ON_GROUND or landing:
                return  # landed and disarmed: what we asked for
            self._takeover("disarmed by someone else")
        elif self._armed and self._mode not in expected:
            self._expected = None
            name = self._mode.value if self._mode is not None else f"custom_mode {self._custom_mode:#x}"
            reason = f"mode changed to {name}"
            if self.config.resume_after_link_loss and self._proc is None:
                if self._lost_while_flying:
                    self._resume(reason)
                else:
                    # Was the link silent meanwhile? The next vehicle time tells (a HEARTBEAT carries none).
                    self._pending_takeover = (reason, self._vehicle_s, self._wall_s)
                return
            self._takeover(reason)

    def _decide_takeover(self, timed_out: bool = False) -> None:
        """A failsafe while the link was silent (the vehicle clock jumped) -> resume; else a takeover."""
        assert self._pending_takeover is not None
        reason, t0, _ = self._pending_takeover
        self._pending_takeover = None
        gap = None if t0 is None or self._vehicle_s is None else self._vehicle_s - t0
        if not timed_out and gap is not None and gap > FAILSAFE_GAP_S and self._armed:
            self._resume(reason)
        else:
            self._takeover(reason)

    def _resume(self, reason: str) -> None:
        self._lost_while_flying = False
        self._events.append(FailsafeResume(self._mode, f"failsafe during link loss: {reason}"))
        self._start(ActionKind.RESUME, self._proc_offboard())
