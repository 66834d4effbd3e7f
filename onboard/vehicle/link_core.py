"""The onboard computer's MAVLink link to its autopilot (PX4 or ArduPilot), with no I/O: bytes and time in,
bytes and events out.

Theory of operation
-------------------
`LinkCore` owns one `MavCodec` (framing, signing, our ids). The adapter feeds it what arrives
(``receive_data`` for TCP/serial, ``receive_datagram`` for UDP, or ``handle_message`` for decoded messages),
calls ``tick`` every few milliseconds, and writes what ``take_frames`` returns; ``take_events`` says what
happened. Every entry point takes the adapter's *wall* clock ``wall_s`` (monotonic seconds). The core never
reads a clock.

The core is built in layers, each a module of its own with its own part of the theory of operation; each layer
is a base class of the next, and `LinkCore` (here) adds the entry points:

* `link_state` — what the link knows of the vehicle, the vehicle clock and deadlines, the output queues;
* `link_commands` — COMMAND_LONG retries and ACK matching, the telemetry streams requested with them;
* `link_setpoints` — answering every sample (lockstep), SET_POSITION_TARGET_LOCAL_NED encoding;
* `link_actions` — arm, takeoff, offboard, land, ...: procedures and the runner that steps them;
* `link_supervision` — our HEARTBEAT, link loss, readiness, operator takeover and failsafe resume;
* `link_receive` — discovery, the vehicle clock from ``time_boot_ms``, one handler per message.

Configuration, MAVLink numbers and errors are in `link_config`, events and counters in `link_events`.
"""

from __future__ import annotations

from onboard.vehicle.link_config import LinkConfig
from onboard.vehicle.link_receive import LinkReceiver
from onboard.vehicle.link_supervision import FAILSAFE_DECIDE_WALL_S
from skybid.mavcodec import MAVLinkMessage


class LinkCore(LinkReceiver):
    """Sans-I/O state machine of the onboard computer's link to one autopilot (see the module docstring).

    Parameters
    ----------
    config:
        Link configuration.
    """


    def __init__(self, config: LinkConfig = LinkConfig()) -> None:
        super().__init__(config)

    # =========================================================================================================
    # input
    # =========================================================================================================
    def receive_data(self, data: bytes, wall_s: float) -> None:
        """Bytes from a stream transport (TCP, serial): frames may span calls, garbage is skipped."""
        for msg in self.codec.receive_data(data):
            self.handle_message(msg, wall_s)
        self.tick(wall_s)

    def receive_datagram(self, data: bytes, wall_s: float) -> None:
        """One UDP datagram (frames never span datagrams)."""
        for msg in self.codec.receive_datagram(data):
            self.handle_message(msg, wall_s)
        self.tick(wall_s)

    def handle_message(self, msg: MAVLinkMessage, wall_s: float) -> None:
        """One decoded message (from our codec or any other source)."""
        self._wall_s = max(self._wall_s, wall_s)
        try:
            self._dispatch(msg)
        except (ValueError, TypeError, AttributeError, OverflowError, KeyError, IndexError):
            self.stats.bad_values += 1  # a well-framed message with values we cannot use: never a crash

    def tick(self, wall_s: float) -> None:
        """Let time pass: heartbeat, stream checks, command retries, deadlines. Call every ~10-20 ms."""
        self._wall_s = max(self._wall_s, wall_s)
        self._heartbeat_due()
        if self._pending_takeover is not None and self._wall_s - self._pending_takeover[2] > FAILSAFE_DECIDE_WALL_S:
            self._decide_takeover(timed_out=True)  # no telemetry after the mode change: treat it as a takeover
        if self._sysid is not None:
            self._check_link()
            self._check_streams()
            self._check_commands()
        self._update_ready()
        self._advance()
