"""COMMAND_LONG sent with retries until its COMMAND_ACK, and the telemetry streams requested through it.

Commands
--------
Commands (COMMAND_LONG) are retried until a matching COMMAND_ACK (command id, target = us or 0) arrives:
``command_attempts`` sends ``command_timeout_s`` of vehicle time apart, ``confirmation`` counting up;
IN_PROGRESS extends the wait. One command per command id is in flight at a time (an ACK names only the id).

Streams
-------
ArduPilot sends nothing unasked, PX4 not at our rates: every stream we need is requested with
SET_MESSAGE_INTERVAL and re-requested whenever it has not been seen for ``stream_timeout_s``; HOME_POSITION
is requested with REQUEST_MESSAGE until it arrives.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from onboard.vehicle.link_config import (
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    MAV_COMP_ID_AUTOPILOT1,
    MSG_ATTITUDE,
    MSG_BATTERY_STATUS,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_SYS_STATUS,
    LinkConfig,
    LocalProtocolError,
)
from onboard.vehicle.link_events import CommandFinished, CommandOutcome, StreamUnavailable
from onboard.vehicle.link_state import Deadline, LinkState
from skybid.flavors import Flavor

Params7 = tuple[float, float, float, float, float, float, float]


@dataclass(slots=True, eq=False)
class PendingCommand:
    """A COMMAND_LONG until its final COMMAND_ACK (or its last retry times out)."""

    ticket: int
    command: int
    params: tuple[float, float, float, float, float, float, float]
    on_done: Callable[[CommandOutcome], None] | None = None
    public: bool = False
    sends: int = 0
    deadline: Deadline | None = None
    outcome: CommandOutcome | None = None


@dataclass(slots=True, eq=False)
class _Stream:
    msg_id: int
    interval_us: float
    seen: bool = False
    pending: bool = False
    denied: bool = False
    unanswered_checks: int = 0
    check: Deadline | None = None


class LinkCommands(LinkState):
    """The command and stream layer of `LinkCore` (not used on its own)."""

    def __init__(self, config: LinkConfig) -> None:
        super().__init__(config)
        # commands
        self._next_ticket = 1
        self._inflight: dict[int, PendingCommand] = {}
        # Refusals that arrive after a command's final ACK, per command id. PX4 ACKs DO_SET_MODE on receipt
        # (ACCEPTED) and then again with its commander's result, which may refuse the mode.
        self._late_refusals: dict[int, int] = {}
        self._queued: dict[int, deque[PendingCommand]] = {}
        # streams
        self._streams: dict[int, _Stream] = {}
        self._home_pending = False
        self._home_check: Deadline | None = None

    # =========================================================================================================
    # commands
    # =========================================================================================================
    def command_long(self, command: int, params: Params7) -> int:
        """Send any COMMAND_LONG with our retry policy; its result comes as `CommandFinished` (same ticket)."""
        if self._sysid is None:
            raise LocalProtocolError("no vehicle yet: wait for VehicleFound before sending commands")
        return self._command(command, params, public=True).ticket

    def _command(self, command: int, params: Params7, on_done: Callable[[CommandOutcome], None] | None = None,
                 public: bool = False) -> PendingCommand:
        cmd = PendingCommand(self._next_ticket, command, params, on_done, public)
        self._next_ticket += 1
        if command in self._inflight:
            self._queued.setdefault(command, deque()).append(cmd)
        else:
            self._inflight[command] = cmd
            self._transmit(cmd)
        return cmd

    def _transmit(self, cmd: PendingCommand) -> None:
        assert self._sysid is not None
        if cmd.sends:
            self.stats.command_retries += 1
        confirmation = min(cmd.sends, 255)
        self._send(self.codec.mav.command_long_encode(self._sysid, MAV_COMP_ID_AUTOPILOT1, cmd.command,
                                                      confirmation, *cmd.params))
        cmd.sends += 1
        cmd.deadline = self._deadline(self.config.command_timeout_s)
        self.stats.commands_sent += 1

    def _check_commands(self) -> None:
        for cmd in list(self._inflight.values()):
            if cmd.deadline is None or not self._expired(cmd.deadline):
                continue
            if cmd.sends < self.config.command_attempts:
                self._transmit(cmd)
            else:
                self._finish_command(cmd, CommandOutcome.TIMEOUT)

    def _finish_command(self, cmd: PendingCommand, outcome: CommandOutcome) -> None:
        if self._inflight.get(cmd.command) is cmd:
            del self._inflight[cmd.command]
        cmd.outcome = outcome
        if cmd.on_done is not None:
            cmd.on_done(outcome)
        if cmd.public:
            self._events.append(CommandFinished(cmd.ticket, cmd.command, outcome))
        queue = self._queued.get(cmd.command)
        if queue and cmd.command not in self._inflight:
            nxt = queue.popleft()
            self._inflight[nxt.command] = nxt
            self._transmit(nxt)

    def _unset(self) -> float:
        """An unused command parameter: NaN for PX4 (and generic), 0 for ArduPilot (what MAVSDK sends)."""
        return 0.0 if self._flavor is Flavor.ARDUPILOT else math.nan

    # =========================================================================================================
    # streams
    # =========================================================================================================
    def _start_streams(self) -> None:
        c = self.config
        rates = {MSG_LOCAL_POSITION_NED: c.control_rate_hz, MSG_ATTITUDE: c.attitude_rate_hz,
                 MSG_SYS_STATUS: c.status_rate_hz, MSG_EXTENDED_SYS_STATE: c.status_rate_hz,
                 MSG_BATTERY_STATUS: c.battery_rate_hz, MSG_GLOBAL_POSITION_INT: c.global_position_rate_hz}
        self._streams = {mid: _Stream(mid, 1e6 / hz) for mid, hz in rates.items()}
        for s in self._streams.values():
            self._request_stream(s)
        self._home_check = None

    def _request_stream(self, s: _Stream) -> None:
        s.pending = True
        s.seen = False
        s.check = self._deadline(self.config.stream_timeout_s * min(2 ** max(0, s.unanswered_checks - 2), 10))
        self.stats.stream_requests += 1

        def done(outcome: CommandOutcome, s: _Stream = s) -> None:
            s.pending = False
            if outcome in (CommandOutcome.DENIED, CommandOutcome.UNSUPPORTED):
                s.denied = True
                self._events.append(StreamUnavailable(s.msg_id, outcome))

        self._command(CMD_SET_MESSAGE_INTERVAL, (float(s.msg_id), float(round(s.interval_us)), 0.0, 0.0, 0.0, 0.0,
                                                 0.0), done)

    def _seen(self, mid: int) -> None:
        s = self._streams.get(mid)
        if s is not None:
            s.seen = True

    def _check_streams(self) -> None:
        for s in self._streams.values():
            if s.denied or s.pending or s.check is None or not self._expired(s.check):
                continue
            if s.seen:
                s.seen = False
                s.unanswered_checks = 0
                s.check = self._deadline(self.config.stream_timeout_s)
            else:
                s.unanswered_checks += 1
                self._request_stream(s)  # it did not start (ArduPilot before its EKF is ready) or it stopped
        if self._home is None and not self._home_pending and (self._home_check is None
                                                               or self._expired(self._home_check)):
            self._home_pending = True
            self._home_check = self._deadline(self.config.home_request_interval_s)

            def done(outcome: CommandOutcome) -> None:
                self._home_pending = False

            self._command(CMD_REQUEST_MESSAGE, (float(MSG_HOME_POSITION), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), done)
